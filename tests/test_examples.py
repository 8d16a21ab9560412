"""The ``Examples:`` blocks of the public classes' docstrings run and print what they claim (standard doctest)."""

import doctest
import importlib

import pytest
import torch

MODULES = [
    "rp_torchrl.envs.transforms",
    "rp_torchrl.evaluation.protocol",
    "rp_torchrl.evaluation.results",
    "rp_torchrl.evaluation.returns",
    "rp_torchrl.game.mdp",
    "rp_torchrl.game.spec",
    "rp_torchrl.game.theta_samplers",
    "rp_torchrl.inference.base",
    "rp_torchrl.inference.bayes",
    "rp_torchrl.inference.mce_irl",
    "rp_torchrl.policies.base",
    "rp_torchrl.policies.baselines",
    "rp_torchrl.policies.pool",
    "rp_torchrl.policies.risk",
    "rp_torchrl.policies.dqn",
    "rp_torchrl.run",
    "rp_torchrl.envs.gathering",
    "rp_torchrl.game.partners",
    "rp_torchrl.game.sampling",
    "rp_torchrl.inference.bayes_tau",
    "rp_torchrl.stop",
    "rp_torchrl.training.adaptdqn",
    "rp_torchrl.algos",
    "rp_torchrl.game.soft_bellman",
    "rp_torchrl.game.solvers",
    "rp_torchrl.game.tables",
    "rp_torchrl.inference.run",
    "rp_torchrl.report.runs",
    "rp_torchrl.report.statistics",
    "rp_torchrl.report.summary",
    "rp_torchrl.report.labels",
    "rp_torchrl.theory.bound",
    "rp_torchrl.theory.constants",
    "rp_torchrl.theory.proof",
    "rp_torchrl.evaluation.figures",
    "rp_torchrl.bench.core",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    rng = torch.random.get_rng_state()  # some examples draw from torch's global generator (a network's init)
    try:
        failed, attempted = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                                            raise_on_error=False, verbose=False)
    finally:
        torch.random.set_rng_state(rng)
    assert attempted > 0, f"{name} has no examples"
    assert failed == 0, f"{failed} of {attempted} examples of {name} failed (doctest's report above)"
