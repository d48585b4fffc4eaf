"""A checkpoint is validated as data before it is used (issue 28, points 3, 7 and 8).

Hostile checkpoints are generated from one valid tiny trained run and written with the project's
own ``save_checkpoint`` (valid digests): each key in turn, nested keys included, is retyped,
reshaped, made NaN or dropped (where the command needs it), and a few cases of the issue are
added (``iteration=10**18`` and ``-5``, a config that is a list, ``system.steps`` against a policy
of another length). Every command that reads checkpoints (evaluate, export, train resume=,
train warm_start=) must exit 1 with exactly one line on stderr, naming the file and the key, and
no traceback. The cases run through ``risk_control.cli.commands.main`` in ONE subprocess, so the
suite pays for one interpreter start; the unchanged file passes every command (the control).
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from risk_control.io.checkpoint import FORMAT_VERSION, KIND, load_checkpoint, seal
from risk_control.io.atomic import atomic_write
from risk_control.io.checkpoint_schema import NEEDS
from risk_control.config.resume import override

from cli_driver import run_cases

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
TINY = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=2", "logging.progress=false",
        "logging.figure_every=null", "reference.iterations=10", "scenarios.device=cpu"]
EVAL = ["n_paths=100", "inflation_n_paths=100", "inflations=[]", "n_trajectories=0", "progress=false", "device=cpu"]
COMMANDS = ("evaluate", "export", "resume", "warm_start")
SKIP = {"path", "format_version", "kind"}  # the loader's and save_checkpoint's own keys
# keys whose absence must be refused wherever their parent is present ('*': any one segment)
_OPTIMIZER = ("state", "param_groups", "param_groups.*.*", "state.*.*")
REQUIRED = {"policy.feedforward", "policy.reference", "policy.feedback.gain", "reference.feedforward",
            "reference.states", "rng.torch", "rng.python", "rng.numpy", "rng.numpy.*",
            *(f"trainer.{k}" for k in ("best_risk", "best_iteration", "best_state", "lr_scale", "recoveries",
                                       "start", "trace")),
            "trainer.best_state.policy", "trainer.best_state.policy.*", "trainer.best_state.method",
            "trainer.best_state.method.zeta", "trainer.best_state.method.iteration",
            "trainer.best_state.method.optimizer",
            *(f"{p}.{k}" for p in ("optimizer", "trainer.best_state.method.optimizer") for k in _OPTIMIZER)}
# lists of a fixed length: one entry fewer is a reshape
FIXED_LENGTH = {"rng.python.1", "rng.numpy.key", "optimizer.param_groups",
                "trainer.best_state.method.optimizer.param_groups"}

def _matches(path: str, pattern: str) -> bool:
    parts, wanted = path.split("."), pattern.split(".")
    return len(parts) == len(wanted) and all(w in ("*", p) for p, w in zip(parts, wanted))


# dicts whose entries are all alike: their first entry stands for the rest
ALIKE = {("history",), ("metrics",), ("trainer", "start")}
# the best iterate's policy and optimizer state are checked by the same code as ``policy`` and
# ``optimizer``: below these nodes they are fuzzed there only
_BEST = {("trainer", "best_state", "policy"), ("trainer", "best_state", "method", "optimizer", "state"),
         ("trainer", "best_state", "method", "optimizer", "param_groups")}
# a param group's fields: one of each kind the schema checks (a step size, a pair, a flag, an
# optional flag, the parameter indices) stands for the others
_GROUP, GROUP_FIELDS = ("optimizer", "param_groups", 0), ("lr", "betas", "amsgrad", "foreach", "params")
# the issue's own cases (Found, 8) run through every command; every other variant through one,
# the commands in turn, to keep the suite's time
EVERY_COMMAND = {"nan:policy.feedback.gain", "reshape:policy.reference", "reshape:zeta", "drop:reference",
                 "reshape:optimizer.state.1.exp_avg", "reshape:rng.torch", "drop:trainer.best_state",
                 "retype:history", "config:a list", "config:system.steps=21", "config:scenarios.scheme=rk4",
                 "iteration=1000000000000000000",
                 "iteration=-5"}


def _walk(value, path=()):
    """(path, value) of every node under the record, depth first; tuples of ints (the RNG's
    words) and lists of them are leaves. Of a list's entries (the history, the param groups'
    betas) only the first is walked, and the first of a dict in :data:`ALIKE` (one entry of a
    kind stands for the others: the schema checks them alike; the suite's time is bounded)."""
    yield path, value
    if path in _BEST:
        return
    if isinstance(value, dict):
        for i, (key, item) in enumerate(value.items()):
            if (i == 0 or path not in ALIKE) and (path != _GROUP or key in GROUP_FIELDS):
                yield from _walk(item, (*path, key))
    elif isinstance(value, (list, tuple)) and not all(isinstance(v, int) for v in value):
        for i, item in enumerate(value):
            if i == 0 or path == ("rng", "python"):
                yield from _walk(item, (*path, i))


def _retyped(value):
    if isinstance(value, torch.Tensor):
        return value.tolist() if value.dim() else [value.item()]
    if isinstance(value, dict):
        return ["x"]
    if isinstance(value, (list, tuple)):
        return "x"
    if isinstance(value, bool):
        return "yes"
    if isinstance(value, (int, float)):
        return str(value)
    return 7 if isinstance(value, str) else "x"


def _reshaped(value, dotted: str):
    if isinstance(value, torch.Tensor):
        return torch.zeros(2, dtype=value.dtype) if value.dim() == 0 else value[:-1] if value.shape[0] > 1 \
            else value.unsqueeze(-1).repeat_interleave(2, -1)
    if dotted in FIXED_LENGTH:
        return type(value)(list(value)[:-1])
    return None


def _nan(value):
    if isinstance(value, torch.Tensor) and value.is_floating_point():
        bad = value.clone()
        bad.view(-1)[0] = math.nan if bad.dim() != 2 else math.inf  # NaN, and inf in the matrices
        return bad
    if isinstance(value, float):
        return math.nan
    return None


def _set(record: dict, path: tuple, value) -> dict:
    """A copy of ``record`` with ``path`` replaced (a ``_DROP`` value deletes it)."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(record, dict):
        copy = dict(record)
        if rest or value is not _DROP:
            copy[head] = _set(record[head], rest, value)
        else:
            del copy[head]
        return copy
    items = list(record)
    items[head] = _set(items[head], rest, value)
    return type(record)(items)


_DROP = object()


def _save(path: Path, payload: dict) -> None:
    """What ``save_checkpoint`` writes (a valid digest), also for a payload it would refuse to write
    (one without ``config`` or ``policy``)."""
    buffer = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, "kind": KIND, **payload}, buffer)
    atomic_write(path, lambda handle: handle.write(seal(buffer.getvalue())))


def mutations(record: dict):
    """(name, changed record, commands that must refuse it) for every hostile variant."""
    for path, value in _walk(record):
        if not path or path[0] in SKIP:
            continue
        dotted = ".".join(map(str, path))
        yield f"retype:{dotted}", _set(record, path, _retyped(value)), COMMANDS
        if (reshaped := _reshaped(value, dotted)) is not None:
            yield f"reshape:{dotted}", _set(record, path, reshaped), COMMANDS
        if (bad := _nan(value)) is not None:
            yield f"nan:{dotted}", _set(record, path, bad), COMMANDS
        if len(path) == 1:
            needed_by = tuple(c for c in COMMANDS if dotted in NEEDS[c])
        else:
            parent = record
            for key in path[:-1]:
                parent = parent[key]
            needed_by = COMMANDS if isinstance(parent, dict) and any(_matches(dotted, p) for p in REQUIRED) else ()
        if needed_by:
            yield f"drop:{dotted}", _set(record, path, _DROP), needed_by
    config = OmegaConf.create(record["config"])
    for key, value in (("system.steps", 21), ("scenarios.n_paths", 65), ("system.steps", "many"),
                       ("scenarios.scheme", "rk4")):
        changed = config.copy()
        OmegaConf.update(changed, key, value)
        yield f"config:{key}={value}", {**record, "config": OmegaConf.to_yaml(changed)}, COMMANDS
    for key, value in (("system.horizon", 1e308), ("risk.alpha", 7.0)):  # out of the schema's bounds
        changed = config.copy()
        OmegaConf.update(changed, key, value)  # export builds only the feedback, so reads neither
        yield f"config:{key}={value}", {**record, "config": OmegaConf.to_yaml(changed)}, ("evaluate", "resume",
                                                                                           "warm_start")
    yield "config:a list", {**record, "config": "- 1\n- 2\n"}, COMMANDS
    for iteration in (10**18, -5, True):
        yield f"iteration={iteration}", {**record, "iteration": iteration}, COMMANDS


# every key's variants, nested keys included: the default suite runs every sixth one (and all
# that some test names), the slow suite all of them; each kept variant goes to the next command
COVERED_KEYS = ("policy.feedback.gain", "zeta", "optimizer.state.0.exp_avg", "reference.states", "rng.torch",
                "trainer.best_state.method.zeta", "history.grad_norm.0", "config")


def _kept(number: int, name: str, stride: int) -> bool:
    return (number % stride == 0 or name == "control" or name in EVERY_COMMAND
            or any(name.endswith(":" + key) for key in COVERED_KEYS))


@pytest.fixture(scope="module", params=[6, pytest.param(1, marks=pytest.mark.slow)], ids=["sixth", "all"])
def fuzzed(tmp_path_factory, request):
    """The hostile variants of one tiny run (2 iterations, 64 paths, 20 steps), every sixth one
    (``sixth``) or all (``all``, slow), run by the commands in one subprocess."""
    from risk_control.training.loop import train

    root = tmp_path_factory.mktemp("fuzz")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=[*TINY, f"output_dir={root / 'base'}"])
    train(cfg)
    record = load_checkpoint(root / "base")
    for key in SKIP:
        record.pop(key)
    cases, expected = [], {}
    variants = [("control", record, COMMANDS)] + list(mutations(record))
    kept = [(number, *variant) for number, variant in enumerate(variants) if _kept(number, variant[0], request.param)]
    for index, (number, name, changed, refusing) in enumerate(kept):
        run = root / "runs" / str(number)
        _save(run / "checkpoints" / "final.pt", changed)
        if name not in EVERY_COMMAND and name != "control":
            refusing = (refusing[index % len(refusing)],)
        for command in refusing:
            case_id = f"{command} {name}"
            hydra = override("hydra.run.dir", root / "hydra" / command)
            args = {"evaluate": ["evaluate", override("checkpoint", run), *EVAL,
                                 override("output_dir", root / "eval" / str(number)), hydra],
                    "export": ["export", override("checkpoint", run), "formats=[npz]",
                               override("output_dir", root / "export" / str(number))],
                    "resume": ["train", override("resume", run), "algorithm.iterations=3", "logging.progress=false",
                               hydra],
                    "warm_start": ["train", *TINY, "algorithm.iterations=1", override("warm_start", run),
                                   override("output_dir", root / "warm" / str(number)), hydra]}[command]
            cases.append({"id": case_id, "args": args})
            expected[case_id] = (name, str(run))
    return expected, run_cases(cases, root)


def _key_named(line: str, name: str) -> bool:
    """The line names the mutated key, or one of the keys above it (a group's missing field is
    named by the group), or, for a config change, the config key."""
    kind, _, dotted = name.partition(":")
    if kind == "config":
        return "config" in line and (dotted.split("=")[0] in line or "list" in line)
    if name.startswith("iteration"):
        return "iteration" in line
    parts = dotted.split(".")
    return any(".".join(parts[:n]) in line for n in range(len(parts), 0, -1))


def test_the_valid_checkpoint_passes_every_command(fuzzed):
    expected, results = fuzzed
    for command in COMMANDS:
        result = results[f"{command} control"]
        assert result["code"] in (0, None), result


def test_every_hostile_checkpoint_is_refused_in_one_line_by_every_command(fuzzed):
    """Exit 1, one line on stderr that names the file (or its run folder) and the key, no traceback."""
    expected, results = fuzzed
    failures = []
    for case_id, result in results.items():
        name, run = expected[case_id]
        if name == "control":
            continue
        lines = [line for line in result["stderr"].splitlines() if line.strip()]
        good = (result["code"] == 1 and len(lines) == 1 and lines[0].startswith("error: ")
                and "Traceback" not in result["stderr"] and run in lines[0] and _key_named(lines[0], name))
        if not good:
            failures.append(f"{case_id}: code {result['code']!r}: {result['stderr'][-600:]!r}")
    assert not failures, f"{len(failures)} of {len(results)} cases:\n" + "\n".join(failures[:40])


def test_the_fuzz_covers_every_key_and_kind(fuzzed):
    expected, _ = fuzzed
    names = {name for name, _ in expected.values()}
    for kind in ("retype", "reshape", "nan", "drop"):
        for command in COMMANDS:
            assert any(n.startswith(kind + ":") and case.startswith(command + " ") for case, (n, _) in
                       expected.items()), (kind, command)
    for name in EVERY_COMMAND:
        key = name.partition(":")[2]
        commands = [c for c in COMMANDS if key in NEEDS[c]] if name.startswith("drop:") and "." not in key else COMMANDS
        assert all(f"{command} {name}" in expected for command in commands), name
    for key in COVERED_KEYS:
        assert any(n.endswith(":" + key) for n in names), key
