"""The collision constraint against the α knob: risk_control.study.constrained, from a checkout.

    python scripts/compare_constraint.py --publish docs    # = python -m risk_control.study.constrained ...

The published section names this command; the options are the module's (``--help``).
"""
import sys

from risk_control.study.constrained import main

if __name__ == "__main__":
    sys.exit(main(invoked_as="python scripts/compare_constraint.py"))
