"""The schemas of the configs: every key of conf/train.yaml, conf/evaluate.yaml and
conf/export.yaml with its type and range (:mod:`risk_control.config.fields` checks a config against
them, and :func:`risk_control.config.compose.validate` runs that check first).
"""
from __future__ import annotations

from ..algorithms.gda import BETA_SCALES
from ..algorithms.methods import METHODS
from ..algorithms.schedule import SCHEDULES, SELECTIONS, STEP_SCALES
from ..engines import ENGINES
from ..feedback import INTERPOLATIONS
from ..io.export import FORMATS as EXPORT_FORMATS
from ..simulation import SCHEMES
from ..simulation.linearised import INITIAL_GAINS
from ..simulation.reference import SOLVERS
from .builders import DEVICES, DTYPES
from .fields import (
    Bool,
    Choice,
    Choices,
    ControlLimits,
    Discs,
    Int,
    Node,
    Real,
    RealOrReals,
    Reals,
    Text,
    TextOrTexts,
    Texts,
    Variants,
)

__all__ = ["TRAIN_SCHEMA", "EVALUATE_SCHEMA", "EXPORT_SCHEMA", "SYSTEM_SCHEMA", "POLICY_SCHEMA", "RISK_SCHEMA",
           "OPTIMIZER_SCHEMA", "MIN_EVALUATION_PATHS", "MAX_SEED", "POSITIVE", "NON_NEGATIVE",
           "MAX_HORIZON", "MAX_STEP", "MAX_TIMEOUT_S"]


# evaluate_policy's ρ interval cuts the paths into 20 sections (its default ``batches``).
MIN_EVALUATION_PATHS = 20
# NoiseSource keys its streams by the seed's low 64 bits; larger seeds would alias smaller ones.
MAX_SEED = 2**63 - 1


POSITIVE = dict(lo=0.0, lo_open=True)   # (0, inf)
NON_NEGATIVE = dict(lo=0.0)             # [0, inf)

# Finite upper bounds where the physics has them, so that an absurd value is one line here
# rather than an overflow later (Δt = T / S, exp of a step's cost, a step of 1e308):
# - a horizon of at most 10^6 s (11.6 days; the presets fly 10 s and 60 s);
MAX_HORIZON = 1e6
HORIZON = dict(lo=0.0, hi=MAX_HORIZON, lo_open=True)
# - step sizes (η, its per-group forms, β, the optimizer's lr, the RU threshold's relative step) of at
#   most 10^30: past that the step's own arithmetic (η times the problem's scale, squared in the
#   cost) overflows float64 before a step is taken; a step that is merely too large (the defaults
#   are 0.1 in step_scale's / beta_scale's units) is the safeguard's to undo or to name
#   (TrainingDiverged names algorithm.eta);
MAX_STEP = 1e30
STEP = dict(lo=0.0, hi=MAX_STEP)
# - a collective's timeout of at most 10^6 s (what a timedelta and the process group accept, with room).
MAX_TIMEOUT_S = 1e6
_TIMEOUT = Node({"timeout_s": Real(0.0, MAX_TIMEOUT_S, lo_open=True, required=False)}, required=False)


def _obstacle_fields() -> dict:
    return {"discs": Discs(), "y_max": Real(**POSITIVE), "margin": Real(1.0, lo_open=True),
            "wall_weight": Real(**NON_NEGATIVE), "wall_offset": Real(**NON_NEGATIVE),
            "inflation": Real(-1.0, lo_open=True)}


def _system_fields(state_dim: int, control_dim: int) -> dict:
    """The keyword arguments every preset System passes on to the base class (state dimension n,
    control dimension m)."""
    return {"horizon": Real(**HORIZON), "steps": Int(1), "x0": RealOrReals(state_dim),
            "goal": Reals(min_length=1, max_length=state_dim), **_obstacle_fields(),
            "obstacle_weight": Real(**NON_NEGATIVE), "goal_weight": Real(**NON_NEGATIVE),
            "goal_metric": RealOrReals(state_dim, **NON_NEGATIVE),
            "tracking_weight": RealOrReals(state_dim, **NON_NEGATIVE),
            "feedforward_weight": Real(**NON_NEGATIVE), "gain_weight": Real(**NON_NEGATIVE),
            "control_limits": ControlLimits(control_dim, nullable=True, required=False)}


SYSTEM_SCHEMA = Variants({
    "risk_control.systems.Unicycle": Node({
        "speed": Real(**POSITIVE), "max_turn_rate": Real(**POSITIVE), "noise_scale": Reals(3, **NON_NEGATIVE),
        **_system_fields(3, 1)}),
    "risk_control.systems.Astrobee": Node({
        "mass": Real(**POSITIVE), "inertia": Real(**POSITIVE), "velocity_noise": Real(**NON_NEGATIVE),
        "rate_noise": Real(**NON_NEGATIVE), **_system_fields(6, 3)}),
})
POLICY_SCHEMA = Variants({
    "risk_control.feedback.LinearFeedback": Node({}),
    "risk_control.feedback.TimeVaryingFeedback": Node({
        "segments": Int(1), "interpolation": Choice(INTERPOLATIONS),
        "penalty_scale": Real(**NON_NEGATIVE, nullable=True, required=False)}),
    "risk_control.feedback.MLPFeedback": Node({
        "hidden": Int(1), "depth": Int(1), "scale": RealOrReals(None, **POSITIVE, min_length=1),
        "penalty_scale": Real(**NON_NEGATIVE, required=False), "seed": Int(0, required=False)}),
})
# Below 1e-9 the dual set's bound 1/α overflows float32 (and below 1/N CVaR is the worst case: risk=worst_case).
_ALPHA = Real(1e-9, 1.0)
RISK_SCHEMA = Variants({
    "risk_control.risk.Expectation": Node({}),
    "risk_control.risk.CVaR": Node({"alpha": _ALPHA}),
    "risk_control.risk.WorstCase": Node({}),
    "risk_control.risk.MeanCVaR": Node({"weight": Real(0.0, 1.0), "alpha": _ALPHA}),
    "risk_control.risk.MeanUpperSemideviation": Node({"c": Real(0.0, 1.0)}),
})
_OPTIONAL_DECAY = Real(**NON_NEGATIVE, required=False)
OPTIMIZER_SCHEMA = Variants({
    "torch.optim.SGD": Node({
        "_partial_": Bool(only=True), "lr": Real(**STEP), "momentum": Real(0.0, 1.0, hi_open=True),
        "dampening": Real(0.0, 1.0, required=False), "weight_decay": _OPTIONAL_DECAY,
        "nesterov": Bool(required=False)}),
    "torch.optim.Adam": Node({
        "_partial_": Bool(only=True), "lr": Real(**STEP), "betas": Reals(2, 0.0, 1.0, hi_open=True),
        "eps": Real(**POSITIVE), "weight_decay": _OPTIONAL_DECAY, "amsgrad": Bool(required=False)}),
})
_DEVICE = Choice(DEVICES, prefixes=("cuda:",))

# Checked in this order: the plain groups first, so that a bad algorithm.eta is named as
# such rather than as the optimizer.lr that interpolates it.
TRAIN_SCHEMA = Node({
    "algorithm": Node({"method": Choice(METHODS), "eta": Real(**STEP),
                       "eta_feedforward": Real(**STEP, nullable=True),
                       "eta_gain": Real(**STEP, nullable=True), "beta": Real(**STEP),
                       "beta_scale": Choice(BETA_SCALES), "step_scale": Choice(STEP_SCALES),
                       "initial_gain": Choice(INITIAL_GAINS, required=False),
                       "gamma": Real(**NON_NEGATIVE),
                       "iterations": Int(0), "engine": Choice(ENGINES), "chunk_size": Int(1, nullable=True),
                       "schedule": Node({"name": Choice(SCHEDULES), "fraction": Real(0.0, 1.0)}),
                       "selection": Choice(SELECTIONS),
                       "stopping": Node({"window": Int(0), "rtol": Real(**NON_NEGATIVE)}),
                       "safeguard": Node({"tolerance": Real(**POSITIVE), "shrink": Real(0.0, 1.0, lo_open=True,
                                                                                         hi_open=True),
                                          "max_recoveries": Int(0), "regrow": Int(0)}),
                       "ru_threshold_lr": Real(0.0, MAX_STEP, lo_open=True)}),
    "scenarios": Node({"n_paths": Int(1), "seed": Int(0, MAX_SEED, hi_name="2^63 - 1"), "scheme": Choice(SCHEMES),
                       "dtype": Choice(tuple(DTYPES)), "device": _DEVICE}),
    "logging": Node({"interval": Int(1), "figure_every": Int(0, nullable=True), "checkpoint_every": Int(0),
                     "n_trajectories": Int(0), "progress": Bool(), "num_threads": Int(1, nullable=True)}),
    "reference": Node({"solver": Choice(SOLVERS, required=False), "iterations": Int(1),
                       "continuation": Reals(lo=0.0, last=1.0),
                           "cache": Bool(required=False)}),
    "system": SYSTEM_SCHEMA,
    "policy": POLICY_SCHEMA,
    "risk": RISK_SCHEMA,
    "optimizer": OPTIMIZER_SCHEMA,
    "constraint": Node({"name": Choice(("collision",)), "probability": Real(0.0, 1.0, lo_open=True, hi_open=True),
                        "temperature": Real(**POSITIVE), "penalty": Real(0.0, MAX_STEP, lo_open=True),
                        "beta": Real(**STEP, nullable=True),
                        "integral": Real(0.0, 1.0, lo_open=True)},
                       nullable=True, required=False),
    "resume": Text(nullable=True),
    "warm_start": Text(nullable=True),
    "allow_config_change": Bool(),
    "output_dir": Text(),
    # torchrun only; absent from conf/ (added with +distributed.timeout_s=...)
    "distributed": _TIMEOUT,
})

EVALUATE_SCHEMA = Node({
    "system": Variants(SYSTEM_SCHEMA.schemas, required=False, nullable=True),
    "policy": Variants(POLICY_SCHEMA.schemas, required=False, nullable=True),
    "checkpoint": TextOrTexts(nullable=True),
    "checkpoints": Texts(),
    "labels": Texts(names=True),
    "n_paths": Int(MIN_EVALUATION_PATHS),
    "seed": Int(0, MAX_SEED, hi_name="2^63 - 1", nullable=True),
    "chunk_size": Int(1),
    "scheme": Choice(SCHEMES, nullable=True),
    "dtype": Choice(tuple(DTYPES), nullable=True),
    "device": _DEVICE,
    "num_threads": Int(1, nullable=True),
    "progress": Bool(),
    "inflations": Reals(**NON_NEGATIVE),
    "inflation_n_paths": Int(MIN_EVALUATION_PATHS),
    "n_trajectories": Int(0),
    "requirement": Real(0.0, 1.0, lo_open=True, hi_open=True, nullable=True, required=False),
    "closest": Bool(required=False),
    "output_dir": Text(),
    "distributed": _TIMEOUT,  # as for training
})

EXPORT_SCHEMA = Node({
    "system": Variants(SYSTEM_SCHEMA.schemas, required=False, nullable=True),   # accepted, not needed
    "policy": Variants(POLICY_SCHEMA.schemas, required=False, nullable=True),
    "checkpoint": Text(nullable=True),
    "formats": Choices(EXPORT_FORMATS),
    "output_dir": Text(nullable=True),
})
