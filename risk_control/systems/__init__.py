"""The systems: dynamics, noise and costs of the controlled SDE, and the obstacles.

:class:`System` (Setting A: any drift) and :class:`ControlAffineSystem` (Setting B: drift
affine in u) are what a new system subclasses; :class:`Obstacles` is the corridor and its discs;
:class:`Unicycle` and :class:`Astrobee` are the two presets. A foundation of the package: it
may import only :mod:`risk_control.checks`, and every other layer may import it.
"""
from .astrobee import Astrobee
from .base import ControlAffineSystem, System
from .obstacles import Obstacles
from .unicycle import Unicycle

SYSTEMS = {"unicycle": Unicycle, "astrobee": Astrobee}

__all__ = ["System", "ControlAffineSystem", "Obstacles", "Unicycle", "Astrobee", "SYSTEMS"]
