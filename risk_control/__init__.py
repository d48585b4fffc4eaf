"""risk_control: risk-averse stochastic optimal control by gradient descent–ascent.

The names most scripts need, importable from the top level::

    from risk_control import compose_train, train, load_checkpoint, checkpoint_parts, evaluate_policy

Each is loaded on first use (PEP 562), so ``import risk_control`` stays cheap and importing
one submodule does not pull in the trainer's Hydra and TensorBoard.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("risk_control")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

# public name -> the submodule that defines it
_EXPORTS = {
    "compose_train": "app.config", "checkpoint_parts": "app.builders", "build_parts": "app.builders",
    "train": "app.training", "TrainResult": "app.training", "TrainingDiverged": "app.training",
    "load_checkpoint": "app.checkpoint", "CheckpointError": "app.checkpoint",
    "evaluate_policy": "evaluation", "EvaluationResult": "evaluation",
    "Policy": "policy", "LinearFeedback": "feedback", "TimeVaryingFeedback": "feedback", "MLPFeedback": "feedback",
    "GDA": "algorithms.gda", "GDAStep": "algorithms.gda", "solve_reference": "simulation.reference",
    "NoiseSource": "simulation", "weighted_gradient": "engines",
    "Expectation": "risk", "CVaR": "risk", "WorstCase": "risk", "MeanCVaR": "risk",
    "MeanUpperSemideviation": "risk", "make_risk": "risk",
    "Unicycle": "systems", "Astrobee": "systems", "System": "systems",
}
# Modules that moved into the layer subpackages: old name -> new home. ``import
# risk_control.sde`` and ``from risk_control.gda import GDA`` keep working (with a
# DeprecationWarning), so scripts written against the flat layout still run.
MOVED = {
    "sde": "simulation", "reference": "simulation.reference",
    "adjoint": "engines.adjoint", "pathwise": "engines.pathwise", "gradients": "engines",
    "distributed": "risk.distributed",
    "gda": "algorithms.gda", "baselines": "algorithms.baselines", "methods": "algorithms.methods",
    "schedule": "algorithms.schedule",
    **{name: f"app.{name}" for name in (
        "schema", "checkpoint", "cli", "memory", "registry", "export", "reference_cache", "builders", "config_schema",
        "resume", "config", "plots", "guards", "training_log", "training_run", "training", "evaluation_run", "launch")},
    "reproduce_report": "study.report", "reproduce_stages": "study.stages", "reproduce": "study.reproduce",
}
__all__ = ["__version__", *_EXPORTS]


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``risk_control.<old>`` for each old name of :data:`MOVED` and hands out the module
    at its new home: one module object under both names, so state and patches are shared."""

    def find_spec(self, fullname, path=None, target=None):
        package, _, old = fullname.partition(".")
        if package != __name__ or old not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = f"{__name__}.{MOVED[spec.name.partition('.')[2]]}"
        warnings.warn(f"{spec.name} moved to {new}; import it from there", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module) -> None:
        pass  # the module at its new home is already executed


# First in line, so that a stale file left at an old path (an upgrade over the flat layout) is never
# imported instead of the module at its new home.
if not any(isinstance(finder, _MovedModules) for finder in sys.meta_path):
    sys.meta_path.insert(0, _MovedModules())


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'risk_control' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"risk_control.{module}"), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
