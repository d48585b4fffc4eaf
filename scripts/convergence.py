"""Gradient evaluations to convergence, the old recipe against the defaults: risk_control.study.convergence.

    python scripts/convergence.py --out outputs/convergence.json    # = python -m risk_control.study.convergence ...

The options are the module's (``--help``).
"""
import sys

from risk_control.study.convergence import main

if __name__ == "__main__":
    sys.exit(main())
