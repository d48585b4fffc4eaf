"""risk_control: risk-averse stochastic optimal control by gradient descent–ascent.

The names most scripts need, importable from the top level::

    from risk_control import compose_train, train, load_checkpoint, checkpoint_parts, evaluate_policy

Each is loaded on first use (PEP 562), so ``import risk_control`` stays cheap and importing
one submodule does not pull in the trainer's Hydra and TensorBoard.
"""
from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("risk_control")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

# public name -> the submodule that defines it
_EXPORTS = {
    "compose_train": "config.compose", "checkpoint_parts": "config.builders", "build_parts": "config.builders",
    "train": "training.loop", "TrainResult": "training.result", "TrainingDiverged": "training.safeguard",
    "load_checkpoint": "io.checkpoint", "CheckpointError": "errors", "ConfigError": "errors",
    "evaluate_policy": "evaluation", "EvaluationResult": "evaluation",
    "Policy": "policy", "LinearFeedback": "feedback", "TimeVaryingFeedback": "feedback", "MLPFeedback": "feedback",
    "GDA": "algorithms.gda", "GDAStep": "algorithms.gda", "solve_reference": "simulation.reference",
    "NoiseSource": "simulation", "weighted_gradient": "engines",
    "Expectation": "risk", "CVaR": "risk", "WorstCase": "risk", "MeanCVaR": "risk",
    "MeanUpperSemideviation": "risk", "make_risk": "risk",
    "Unicycle": "systems", "Astrobee": "systems", "System": "systems",
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'risk_control' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"risk_control.{module}"), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
