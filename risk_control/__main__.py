"""``python -m risk_control <command> [overrides]``: the same as ``risk-control`` (risk_control/commands.py)."""
import sys

from risk_control.commands import main

sys.exit(main())
