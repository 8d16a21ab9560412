"""``python -m rp_torchrl.report <sweep>``: see :mod:`rp_torchrl.report`."""

import sys

from .writing import main

if __name__ == "__main__":
    main(sys.argv[1:])
