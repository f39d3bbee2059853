"""``python -m torchvol``: the ``torchvol`` command (:mod:`torchvol.fit.cli`)."""
import sys

from .fit.cli import main

if __name__ == "__main__":
    sys.exit(main())
