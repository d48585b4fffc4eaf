"""A checkpoint's payload, validated as data before any of it is used.

:func:`check_record` holds the one schema of the record that :mod:`risk_control.io.checkpoint`
documents: every key's presence (what the command needs: :data:`NEEDS`), type, dtype, shape
(against the sizes of the file's own config: ``system.steps`` S, ``scenarios.n_paths`` N, the
state and control dimensions n and m, and the feedback's parameters), finiteness and range (the
iteration within 0 … the config's ``algorithm.iterations``; ζ, times, counts non-negative). Keys a
command does not need are checked whenever present. Any failure is one :class:`CheckpointError`
line naming the file and the dotted key (``checkpoint run/checkpoints/final.pt: zeta: shape
(3,), expected (64,)``). Formats 2 and 3 both pass (format 2 is upgraded before).
"""
from __future__ import annotations

import math
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from ..errors import CheckpointError
from ..policy import upgrade_state
from ..simulation.scheme import SCHEMES
from ..systems.limits import check_control_limits
from .record import Checkpoint
from .payload import Bad, integer, number, numbers, of_type, shape_text, tensor_value

__all__ = ["NEEDS", "check_record", "check_feedback_state"]


BASE = ("config", "system", "iteration", "policy")
# the keys each command reads, beyond which every present key is still checked
NEEDS = {"export": BASE, "evaluate": (*BASE, "reference"),
         "warm_start": (*BASE, "reference", "optimizer", "zeta"),
         "resume": (*BASE, "reference", "optimizer", "zeta", "history")}
_TORCH_RNG_BYTES = int(torch.get_rng_state().numel())


def _size(config: DictConfig, key: str, low: int = 1) -> int | None:
    value = OmegaConf.select(config, key, default=None)
    if value is None:
        return None
    try:
        return integer(value, f"config.{key}", low)
    except Bad as error:
        raise Bad(f"config.{key}", str(error).split(": ", 1)[1]) from None


class _Sizes:
    def __init__(self, config: DictConfig, state_dim: int | None, control_dim: int | None):
        self.steps, self.paths = _size(config, "system.steps"), _size(config, "scenarios.n_paths")
        self.budget = _size(config, "algorithm.iterations", 0)
        self.why_steps = f"the config's system.steps={self.steps}" if self.steps is not None else ""
        self.why_paths = f"the config's scenarios.n_paths={self.paths}" if self.paths is not None else ""
        self.n, self.m = state_dim, control_dim
        self.shapes: list[tuple] | None = None


def _policy(state: Any, key: str, sizes: _Sizes) -> None:
    of_type(state, key, dict)
    for name in ("feedforward", "reference"):
        if name not in state:
            raise Bad(f"{key}.{name}", "is missing")
        tensor = tensor_value(state[name], f"{key}.{name}")
        if tensor.dim() != 2:
            raise Bad(f"{key}.{name}", f"shape {shape_text(tensor.shape)}, expected a matrix")
    feedforward, reference = state["feedforward"], state["reference"]
    sizes.m = sizes.m if sizes.m is not None else int(feedforward.shape[1])
    sizes.n = sizes.n if sizes.n is not None else int(reference.shape[1])
    steps = sizes.steps if sizes.steps is not None else int(feedforward.shape[0])
    tensor_value(feedforward, f"{key}.feedforward", (steps, sizes.m), why=sizes.why_steps)
    tensor_value(reference, f"{key}.reference", (steps + 1, sizes.n), why=sizes.why_steps)
    for name, tensor in state.items():
        of_type(name, f"{key} key", str)
        if name not in ("feedforward", "reference"):
            if not name.startswith("feedback.") and name != "gain":
                raise Bad(f"{key}.{name}", "is not a policy entry (feedforward, reference, feedback.*)")
            tensor_value(tensor, f"{key}.{name}")


def _param_shapes(record: dict, feedback: torch.nn.Module | None) -> list[tuple] | None:
    """The shapes of the optimizer's parameters in its order: v, the feedback's parameters, then
    (method=ru) the threshold t; None where the feedback module is not known (only v's is then)."""
    if feedback is None:
        return None
    return ([tuple(record["policy"]["feedforward"].shape), *(tuple(p.shape) for p in feedback.parameters())]
            + ([()] if "threshold" in record else []))


BOOL_FIELDS = ("amsgrad", "maximize", "capturable", "differentiable", "nesterov", "decoupled_weight_decay")


def _group_field(value: Any, key: str, name: str) -> None:
    if name in ("lr", "eps", "weight_decay", "momentum", "dampening", "initial_lr"):
        number(value, key, nonnegative=True)
    elif name == "betas":
        numbers(value, key, nonnegative=True)
        if len(value) != 2 or not all(0 <= b < 1 for b in value):
            raise Bad(key, f"is {value!r:.60}, expected two numbers in [0, 1)")
    elif name in BOOL_FIELDS:
        of_type(value, key, bool)
    elif name in ("foreach", "fused"):
        if value is not None:
            of_type(value, key, bool)
    elif not isinstance(value, (bool, str, type(None), int, float)):
        raise Bad(key, f"is {type(value).__name__}, expected a plain value")
    elif isinstance(value, float) and not math.isfinite(value):
        raise Bad(key, f"is {value}, expected a finite number")


def _optimizer(state: Any, key: str, shapes: list[tuple] | None, v: tuple, threshold: bool,
               used: bool = True) -> None:
    """Torch's ``state_dict()`` of the run's optimizer: groups ``[v], [feedback...]`` (+ ``[t]``),
    every group with the same fields, every parameter's state with the same entries, shaped like
    the parameter (a scalar step count aside). Where the command does not ``use`` it, an empty
    one (no groups, no state) passes too."""
    of_type(state, key, dict)
    for name in ("state", "param_groups"):
        if name not in state:
            raise Bad(f"{key}.{name}", "is missing")
    groups, fields = [], None
    for i, group in enumerate(of_type(state["param_groups"], f"{key}.param_groups", list)):
        where = f"{key}.param_groups.{i}"
        of_type(group, where, dict)
        for name in ("params", "lr"):
            if name not in group:
                raise Bad(f"{where}.{name}", "is missing")
        params = of_type(group["params"], f"{where}.params", list)
        groups.append([integer(p, f"{where}.params.{j}") for j, p in enumerate(params)])
        if fields is not None and set(group) != fields:
            raise Bad(where, f"has the fields {sorted(group)}, the first group {sorted(fields)}")
        fields = set(group)
        for name, value in group.items():
            if name != "params":
                _group_field(value, f"{where}.{name}", name)
    if not used and not groups and state["state"] == {}:
        return
    count = sum(len(g) for g in groups)
    feedback = (len(shapes) if shapes is not None else count) - 1 - int(threshold)
    expected = [[0], list(range(1, 1 + feedback))] + ([[1 + feedback]] if threshold else [])
    if groups != expected:
        raise Bad(f"{key}.param_groups", f"group the parameters as {groups}, expected {expected} (v, the "
                                          "feedback's" + (", t)" if threshold else ")"))
    entries = None
    for index, entry in of_type(state["state"], f"{key}.state", dict).items():
        where = f"{key}.state.{index}"
        integer(index, f"{key}.state key {index!r}", 0, count - 1)
        if entries is not None and set(of_type(entry, where, dict)) != entries:
            raise Bad(where, f"has the entries {sorted(entry)}, another parameter's {sorted(entries)}")
        entries = set(of_type(entry, where, dict))
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                shape = (None if name == "step" else v if index == 0 else
                         shapes[index] if shapes is not None else None)
                tensor = tensor_value(value, f"{where}.{name}", shape)
                if name == "step" and tensor.numel() != 1:
                    raise Bad(f"{where}.{name}", f"shape {shape_text(tensor.shape)}, expected a scalar")
            else:
                number(value, f"{where}.{name}", nonnegative=name == "step")


def _reference(ref: Any, key: str, sizes: _Sizes) -> None:
    of_type(ref, key, dict)
    steps = sizes.steps
    for name, shape in (("feedforward", (steps, sizes.m)), ("states", (steps + 1, sizes.n))):
        if name not in ref:
            raise Bad(f"{key}.{name}", "is missing")
        tensor_value(ref[name], f"{key}.{name}", shape, why=sizes.why_steps)
    for name in ("cost", "miss_distance"):
        if name in ref:
            number(ref[name], f"{key}.{name}")
    for name in ("min_clearance", "min_wall_gap"):  # inf where the system has no obstacle or wall
        if name in ref:
            number(ref[name], f"{key}.{name}", finite=False)
    for name in ("gradient_norm", "initial_gradient_norm"):
        if name in ref:
            number(ref[name], f"{key}.{name}", finite=False, nonnegative=True)
    for name in ("collision_free", "converged"):
        if name in ref:
            of_type(ref[name], f"{key}.{name}", bool)
    if "iterations" in ref:
        integer(ref["iterations"], f"{key}.iterations")
    for name in ("solver", "start"):
        if name in ref:
            of_type(ref[name], f"{key}.{name}", str)
    for name, kind in (("start_names", str), ("start_valid", bool)):
        for i, value in enumerate(of_type(ref.get(name, []), f"{key}.{name}", list)):
            of_type(value, f"{key}.{name}.{i}", kind)
    if "start_costs" in ref:
        numbers(ref["start_costs"], f"{key}.start_costs", finite=False)


def _rng(rng: Any, key: str) -> None:
    of_type(rng, key, dict)
    for name in ("torch", "python", "numpy"):
        if name not in rng:
            raise Bad(f"{key}.{name}", "is missing")
    tensor_value(rng["torch"], f"{key}.torch", (_TORCH_RNG_BYTES,), (torch.uint8,))
    for i, state in enumerate(of_type(rng.get("cuda", []), f"{key}.cuda", list)):
        tensor_value(state, f"{key}.cuda.{i}", None, (torch.uint8,))
    python = of_type(rng["python"], f"{key}.python", (tuple, list))
    if len(python) != 3:
        raise Bad(f"{key}.python", f"has {len(python)} entries, expected 3")
    integer(python[0], f"{key}.python.0", 1, 3)
    internal = of_type(python[1], f"{key}.python.1", (tuple, list))
    if len(internal) != 625:
        raise Bad(f"{key}.python.1", f"has {len(internal)} entries, expected 625")
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**32 for v in internal[:624]):
        raise Bad(f"{key}.python.1", "holds entries other than 32-bit words")
    integer(internal[624], f"{key}.python.1.624", 0, 624)
    if python[2] is not None:
        number(python[2], f"{key}.python.2")
    numpy = of_type(rng["numpy"], f"{key}.numpy", dict)
    for name in ("bit_generator", "key", "pos", "has_gauss", "cached_gaussian"):
        if name not in numpy:
            raise Bad(f"{key}.numpy.{name}", "is missing")
    if numpy["bit_generator"] != "MT19937":
        raise Bad(f"{key}.numpy.bit_generator", f"is {numpy['bit_generator']!r:.40}, expected 'MT19937'")
    words = of_type(numpy["key"], f"{key}.numpy.key", list)
    if len(words) != 624 or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**32
                                    for v in words):
        raise Bad(f"{key}.numpy.key", "is not 624 32-bit words")
    integer(numpy["pos"], f"{key}.numpy.pos", 0, 624)
    integer(numpy["has_gauss"], f"{key}.numpy.has_gauss", 0, 1)
    number(numpy["cached_gaussian"], f"{key}.numpy.cached_gaussian")


def _history(history: Any, key: str, iteration: int) -> None:
    for name, values in of_type(history, key, dict).items():
        of_type(name, f"{key} key", str)
        numbers(values, f"{key}.{name}")
        if len(values) > iteration:
            raise Bad(f"{key}.{name}", f"has {len(values)} entries, more than the iteration {iteration}")


def _trainer(trainer: Any, key: str, sizes: _Sizes, record: dict, iteration: int) -> None:
    of_type(trainer, key, dict)
    for name in ("best_risk", "best_iteration", "best_state", "lr_scale", "recoveries", "start", "trace"):
        if name not in trainer:
            raise Bad(f"{key}.{name}", "is missing")
    number(trainer["best_risk"], f"{key}.best_risk", finite=False)
    integer(trainer["best_iteration"], f"{key}.best_iteration", -1, iteration)
    number(trainer["lr_scale"], f"{key}.lr_scale", positive=True)
    integer(trainer["recoveries"], f"{key}.recoveries")
    for name in ("streak", "failures"):
        if name in trainer:
            integer(trainer[name], f"{key}.{name}")
    for name, value in of_type(trainer["start"], f"{key}.start", dict).items():
        number(value, f"{key}.start.{name}", finite=False)
    numbers(trainer["trace"], f"{key}.trace", finite=False)
    for i, value in enumerate(of_type(trainer.get("rejected_at", []), f"{key}.rejected_at", list)):
        integer(value, f"{key}.rejected_at.{i}", 0, iteration)
    best = trainer["best_state"]
    if best is None:
        return
    where = f"{key}.best_state"
    of_type(best, where, dict)
    for name in ("policy", "method"):
        if name not in best:
            raise Bad(f"{where}.{name}", "is missing")
    _policy(best["policy"], f"{where}.policy", sizes)
    method = of_type(best["method"], f"{where}.method", dict)
    for name in ("zeta", "iteration", "optimizer"):
        if name not in method:
            raise Bad(f"{where}.method.{name}", "is missing")
    tensor_value(method["zeta"], f"{where}.method.zeta", (sizes.paths,) if sizes.paths else None, nonnegative=True,
            why=sizes.why_paths)
    integer(method["iteration"], f"{where}.method.iteration", 0, iteration)
    if "constraint" in method:
        _constraint(method["constraint"], f"{where}.method.constraint", sizes)
    _optimizer(method["optimizer"], f"{where}.method.optimizer", sizes.shapes,
               tuple(record["policy"]["feedforward"].shape), "threshold" in record)


def _constraint(state: Any, key: str, sizes: _Sizes) -> None:
    """A chance constraint's state: ξ (N,) >= 0, μ >= 0 and the penalty scale c > 0 (None before
    the first iterate)."""
    of_type(state, key, dict)
    if missing := [name for name in ("xi", "mu", "scale") if name not in state]:
        raise Bad(f"{key}.{missing[0]}", "is missing")
    tensor_value(state["xi"], f"{key}.xi", (sizes.paths,) if sizes.paths else None, nonnegative=True,
                 why=sizes.why_paths)
    number(state["mu"], f"{key}.mu", nonnegative=True)
    if state["scale"] is not None:
        number(state["scale"], f"{key}.scale", positive=True)


def _check(record: dict, config: DictConfig, needs: tuple, sizes: _Sizes, feedback: torch.nn.Module | None) -> None:
    for name in needs:
        if name not in record:
            raise Bad(name, "is missing")
    of_type(record["config"], "config", str)
    of_type(record["system"], "system", str)
    iteration = integer(record["iteration"], "iteration")
    if sizes.budget is not None and iteration > sizes.budget:
        raise Bad("iteration", f"is {iteration}, more than the config's budget algorithm.iterations={sizes.budget}")
    scheme = OmegaConf.select(config, "scenarios.scheme", default=None)
    if scheme is not None and scheme not in SCHEMES:  # the scheme every command simulates the policy with
        raise Bad("config.scenarios.scheme", f"is {scheme!r}; expected one of {', '.join(SCHEMES)}")
    if "horizon" in record:
        number(record["horizon"], "horizon", positive=True)
    _policy(record["policy"], "policy", sizes)
    if "control_limits" in record:  # one pair per control of the policy just checked
        try:
            check_control_limits(record["control_limits"], int(record["policy"]["feedforward"].shape[1]))
        except ValueError as error:
            raise Bad("control_limits", str(error).removeprefix("control_limits ")) from None
    if sizes.steps is None:
        sizes.steps = int(record["policy"]["feedforward"].shape[0])
    if "last_policy" in record:
        _policy(record["last_policy"], "last_policy", sizes)
    if feedback is not None:
        check_feedback_state(record, feedback, policies_only=True)
        sizes.shapes = _param_shapes(record, feedback)
    if "zeta" in record:
        tensor_value(record["zeta"], "zeta", (sizes.paths,) if sizes.paths else None, nonnegative=True,
                why=sizes.why_paths)
        if record["zeta"].dim() != 1:
            raise Bad("zeta", f"shape {shape_text(record['zeta'].shape)}, expected a vector")
    if "constraint" in record:
        _constraint(record["constraint"], "constraint", sizes)
    elif "optimizer" in needs and OmegaConf.select(config, "constraint", default=None) is not None:
        raise Bad("constraint", "is missing (the config trains under a chance constraint)")
    if "threshold" in record:
        value = record["threshold"]
        tensor_value(value, "threshold", ()) if isinstance(value, torch.Tensor) else number(value, "threshold")
    if "optimizer" in record:
        _optimizer(record["optimizer"], "optimizer", sizes.shapes, tuple(record["policy"]["feedforward"].shape),
                   "threshold" in record, used="optimizer" in needs)
    if "reference" in record:
        _reference(record["reference"], "reference", sizes)
    if "rng" in record:
        _rng(record["rng"], "rng")
    if "history" in record:
        _history(record["history"], "history", iteration)
    if "times" in record:
        numbers(record["times"], "times", nonnegative=True)
    for name, value in of_type(record.get("metrics", {}), "metrics", dict).items():
        number(value, f"metrics.{name}", finite=False)
    if "interrupted" in record:
        of_type(record["interrupted"], "interrupted", bool)
    if "world_size" in record:
        integer(record["world_size"], "world_size", 1)
    if "trainer" in record:
        _trainer(record["trainer"], "trainer", sizes, record, iteration)
    if "convergence" in record:
        convergence = of_type(record["convergence"], "convergence", dict)
        if "converged" in convergence:
            of_type(convergence["converged"], "convergence.converged", bool)
        if "criterion" in convergence:
            of_type(convergence["criterion"], "convergence.criterion", str)
        if "returned_iteration" in convergence:
            integer(convergence["returned_iteration"], "convergence.returned_iteration", -1, iteration)


def check_record(record: dict | Checkpoint, config: DictConfig, command: str, *, state_dim: int | None = None,
                 control_dim: int | None = None, feedback: torch.nn.Module | None = None) -> Checkpoint:
    """The typed :class:`~risk_control.io.record.Checkpoint` of a loaded record (what
    :func:`~risk_control.io.checkpoint.load_checkpoint` returns, or a Checkpoint to check again
    with the run's dimensions). Refuse, in one CheckpointError line naming the file and the key, a
    payload that does not match the schema (module docstring) for ``command`` (a key of
    :data:`NEEDS`). ``config`` is the file's own config, already checked as data;
    ``state_dim``/``control_dim`` (n, m) and ``feedback`` (the module its config builds) where the
    command has them, else the shapes only need to agree with one another."""
    if isinstance(record, Checkpoint):
        record = record.record()
    path = record.get("path", "?")
    try:
        _check(record, config, NEEDS[command], _Sizes(config, state_dim, control_dim), feedback)
    except Bad as error:
        raise CheckpointError(path, str(error)) from None
    if feedback is not None:
        check_feedback_state(record, feedback)
    return Checkpoint.from_record(record)


def check_feedback_state(record: dict, feedback: torch.nn.Module, policies_only: bool = False) -> None:
    """The policy's ``feedback.*`` entries (and the last and best iterates', unless
    ``policies_only``) are exactly the parameters and buffers of the module its config builds,
    shape for shape; else one line."""
    expected = {f"feedback.{k}": tuple(v.shape) for k, v in feedback.state_dict().items()}
    states = [("policy", record["policy"])]
    if isinstance(record.get("last_policy"), dict):
        states.append(("last_policy", record["last_policy"]))
    trainer = record.get("trainer")
    best = trainer.get("best_state") if isinstance(trainer, dict) and not policies_only else None
    if isinstance(best, dict) and isinstance(best.get("policy"), dict):
        states.append(("trainer.best_state.policy", best["policy"]))
    for key, state in states:
        found = {k: tuple(v.shape) for k, v in upgrade_state(state).items() if k.startswith("feedback.")}
        for name in sorted(set(expected) | set(found)):
            if name not in found:
                raise CheckpointError(record.get("path", "?"), f"{key}.{name}: is missing (the config's policy "
                                                               "has it)")
            if name not in expected:
                raise CheckpointError(record.get("path", "?"), f"{key}.{name}: is not a parameter of the config's "
                                                               "policy")
            if found[name] != expected[name]:
                raise CheckpointError(record.get("path", "?"), f"{key}.{name}: shape {shape_text(found[name])}, "
                                                               f"expected {shape_text(expected[name])} (the config's "
                                                               "policy)")
