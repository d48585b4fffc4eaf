"""Risk measures: the coherent measures ρ, their dual sets and the projections onto them.

:mod:`.measures` holds the measures (expectation, CVaR, worst case, mean–CVaR, mean upper
semideviation) with ρ(Z), an argmax ζ of the dual set and the projection of the ascent step onto
it (:mod:`.projections`), each written once against a :class:`~.communicator.Communicator`: the
process group of a run, whose primitives (sums, max, k-th largest, root finding) are the local
algorithms in one process and all-reduces under torchrun. :mod:`.distributed` gathers the names a
sharded run imports. The layer sits above the gradient engines and below the algorithms; it may
import only the foundations (:mod:`risk_control.checks`). The measures are re-exported here, and
``risk_control.risk.CVaR`` and its siblings are the ``_target_`` paths that configs and
checkpoints name.
"""
from .communicator import DEFAULT_TIMEOUT_S, LOCAL, Communicator
from .measures import (REGISTRY, CVaR, DistributedRisk, Expectation, MeanCVaR, MeanUpperSemideviation, RiskMeasure,
                       WorstCase, make_risk, project_box_mean, var_rank)

__all__ = ["RiskMeasure", "Expectation", "CVaR", "WorstCase", "MeanCVaR", "MeanUpperSemideviation", "REGISTRY",
           "make_risk", "project_box_mean", "var_rank", "Communicator", "DistributedRisk", "LOCAL",
           "DEFAULT_TIMEOUT_S"]
