"""The names a sharded run imports: the communicator (:mod:`.communicator`) and the binding of a
measure to it (:class:`~risk_control.risk.measures.DistributedRisk`). The maths of every measure,
sharded or not, is in :mod:`.measures` and :mod:`.projections`, written once against the
communicator's primitives.
"""
from .communicator import BACKENDS, DEFAULT_TIMEOUT_S, Communicator
from .measures import DistributedRisk

__all__ = ["Communicator", "DistributedRisk", "BACKENDS", "DEFAULT_TIMEOUT_S"]
