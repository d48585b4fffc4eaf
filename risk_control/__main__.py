"""``python -m risk_control <command> [overrides]``: the same as ``risk-control`` (risk_control/cli/commands.py)."""
import sys

from .cli.commands import main

sys.exit(main())
