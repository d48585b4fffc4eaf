"""Linear vs time-varying vs MLP feedback at α = 0.05: risk_control.study.feedback_comparison, from a checkout.

    python scripts/compare_feedback.py --publish docs    # = python -m risk_control.study.feedback_comparison ...

The published pages name this command; the options are the module's (``--help``).
"""
import sys

from risk_control.study.feedback_comparison import main

if __name__ == "__main__":
    sys.exit(main(invoked_as="python scripts/compare_feedback.py"))
