import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def one_thread():
    """One torch thread: the tests' many small ops are faster so, and far faster on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
