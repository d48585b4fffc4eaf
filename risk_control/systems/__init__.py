"""Physics and costs. A new system subclasses :class:`System` or :class:`ControlAffineSystem`."""
from .astrobee import Astrobee
from .base import ControlAffineSystem, System
from .obstacles import Obstacles
from .unicycle import Unicycle

SYSTEMS = {"unicycle": Unicycle, "astrobee": Astrobee}

__all__ = ["System", "ControlAffineSystem", "Obstacles", "Unicycle", "Astrobee", "SYSTEMS"]
