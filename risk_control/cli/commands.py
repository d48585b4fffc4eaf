"""The command line: ``risk-control train|evaluate|reproduce|export [Hydra overrides]``.

The same commands run as ``python -m risk_control <command> ...`` and as the repository's
``python scripts/<command>.py ...`` (thin wrappers of :func:`run`). Each is a Hydra app on the
configs shipped with the package (:data:`risk_control.config.compose.CONF_DIR`, the repository's
conf/), so every override, ``-m`` sweep, ``--help`` and ``--config-dir`` works the same way
through each door::

    risk-control train system=astrobee
    risk-control train --config-dir my_conf system=my_system     # your own system's config
    risk-control evaluate checkpoint=outputs/train/<day>/<run>
    risk-control reproduce reproduce=quick
    risk-control export checkpoint=<run>

A user's own system, its class in ``my_systems.py`` and its config in ``my_conf/system/``, from
that folder (tests/test_own_system.py runs each line)::

    PYTHONPATH=. risk-control train --config-dir my_conf system=point_mass
    PYTHONPATH=. risk-control evaluate --config-dir my_conf system=point_mass checkpoint=<run>
    risk-control export checkpoint=<run>                          # reads only the checkpoint
    PYTHONPATH=. risk-control train --config-dir my_conf resume=<run> algorithm.iterations=<more>
    PYTHONPATH=. risk-control train -m --config-dir my_conf system=point_mass risk.alpha=0.2,1

The training summary ends with the evaluate command of its run, these flags included.
``--help`` lists the command's groups and every key with its value, range and meaning
(:mod:`risk_control.cli.help`); ``--version`` prints the versions. Hydra's flags may stand
anywhere on the line.

Exit codes: 0 done; 1 a bad configuration or checkpoint, or a diverged run (one line on
stderr, also for a misspelled key, option or group choice, with "did you mean", an unknown
``--option``, a bare path, ``use checkpoint=<path>``, or an unknown command); 128 + signal
number when stopped by a signal (130 SIGINT, 143 SIGTERM) after writing what the stop promises.
"""
from __future__ import annotations

import logging
import os
import shlex
import signal
import sys
from pathlib import Path
from typing import Callable, Sequence

import hydra
from omegaconf import DictConfig, OmegaConf, open_dict

from ..config.compose import CONF_DIR, register_resolvers
from ..config.check import check
from ..config.fields import Node
from ..config.resume import shown_value
from ..config.schema import EVALUATE_SCHEMA, EXPORT_SCHEMA, TRAIN_SCHEMA
from ..errors import CheckpointError, ConfigError
from ..io.checkpoint import load_checkpoint, non_finite_entries, run_directory
from ..io.record import Checkpoint
from ..io.run_folder import file_log, make_run_dir
from ..training.signals import GracefulStop, signal_exit_code
from .arguments import EXIT_ERROR, StartupErrors, check_arguments, discard_refused_run, flags_first, hydra_run_dir

__all__ = ["main", "run", "COMMANDS"]


register_resolvers()
_state: dict[str, object] = {"startup": None, "invoked_as": "risk-control"}


def _hydra_app(config_name: str) -> Callable[[Callable[[DictConfig], object]], Callable[[], object]]:
    return hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=config_name)


def _begin(on_signal: Callable) -> None:
    """First thing in each app: give stderr back, and make SIGINT / SIGTERM stop it (SIGINT too
    when a background launch set it to "ignore")."""
    startup = _state["startup"]
    if isinstance(startup, StartupErrors):
        startup.release()
    for signum in GracefulStop.SIGNALS:
        signal.signal(signum, on_signal)


def _refuse(error: Exception) -> None:
    """One line on stderr (and in the run's log), no empty run folder left behind, exit 1."""
    print(f"error: {error}", file=sys.stderr)
    file_log(f"error: {error}", logging.ERROR)
    discard_refused_run(hydra_run_dir())
    sys.exit(EXIT_ERROR)


def _exit_now(signum, frame):
    # Until train() installs its graceful stop (after validation), a signal just ends the process.
    raise SystemExit(signal_exit_code(signum))


def _interrupt(signum, frame):
    raise KeyboardInterrupt(signum)


def _shown_path(path: str | Path) -> str:
    """A path as a command line shows it: relative to the current folder when inside it."""
    path = Path(path).resolve()
    try:
        relative = path.relative_to(Path.cwd().resolve())
    except ValueError:
        return str(path)
    return str(relative) if str(relative) != "." else "."


def _import_root(target: str) -> str | None:
    """The folder ``PYTHONPATH`` needs for ``target``'s module, or None when an installed package holds it."""
    import importlib.util
    import site
    import sysconfig

    try:
        spec = importlib.util.find_spec(target.split(".")[0])
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or spec.origin in ("built-in", "frozen"):
        return None
    origin = Path(spec.origin).resolve()
    root = origin.parent.parent if origin.name == "__init__.py" else origin.parent
    installed = {Path(p).resolve() for p in (*site.getsitepackages(), site.getusersitepackages(),
                                             sysconfig.get_paths()["stdlib"], sysconfig.get_paths()["purelib"])}
    return None if root in installed else _shown_path(root)


def _option_naming(dirs: list[Path], group: str, target: str, chosen: str | None) -> str:
    """The ``group`` option whose config builds ``target``: the one chosen when it does, else the
    first of the search path's ``<group>/*.yaml`` that names it (a resume that named none)."""
    options = ([chosen] if chosen else []) + sorted({p.stem for d in dirs for p in (d / group).glob("*.yaml")})
    for option in options:
        for directory in dirs:
            file = directory / group / f"{option}.yaml"
            if file.is_file():
                try:
                    if str(OmegaConf.load(file).get("_target_")) == target:
                        return option
                except Exception:  # noqa: BLE001 - an unreadable option is no answer
                    pass
                break
    return f"<your {group} config of {target}>"


def evaluate_command(cfg: DictConfig, run_dir: str | Path) -> str:
    """The exact command that evaluates run ``run_dir`` of the running training app: a system or a
    feedback of the user's own (a class outside risk_control) comes with its group choice, the
    ``--config-dir`` that holds it and the ``PYTHONPATH`` that imports it, since a checkpoint's
    config imports nothing."""
    from hydra.core.hydra_config import HydraConfig

    try:
        runtime = HydraConfig.get().runtime
    except ValueError:  # outside a Hydra app
        return f"risk-control evaluate {shlex.quote('checkpoint=' + shown_value(_shown_path(run_dir)))}"
    own, roots = [], []
    dirs = [Path(s.path) for s in runtime.config_sources if s.schema == "file" and s.path]
    for group in ("system", "policy"):
        target = OmegaConf.select(cfg, f"{group}._target_", default=None)
        if target is None or str(target).startswith("risk_control."):
            continue
        own.append(f"{group}={_option_naming(dirs, group, str(target), runtime.choices.get(group))}")
        root = _import_root(str(target))
        if root is not None and root not in roots:
            roots.append(root)
    words = [f"PYTHONPATH={os.pathsep.join(roots)}"] if roots else []
    words += ["risk-control", "evaluate"]
    if own:
        for source in runtime.config_sources:
            if source.provider == "command-line" and source.schema == "file":
                words += ["--config-dir", _shown_path(source.path)]
        words += own
    words.append(f"checkpoint={shown_value(_shown_path(run_dir))}")  # any path: quoted for Hydra when it must be
    return " ".join(w if w.startswith("PYTHONPATH=") else shlex.quote(w) for w in words)


@_hydra_app("train")
def _train(cfg: DictConfig) -> float:
    from ..io.run_folder import run_lock
    from ..training.loop import train
    from ..training.safeguard import TrainingDiverged

    _begin(_exit_now)
    try:  # one process trains in a run folder at a time: a second resume of it is refused in one line
        run_dir = OmegaConf.select(cfg, "output_dir", default=None, throw_on_resolution_failure=False)
        with run_lock(run_dir, f"resume={cfg.resume}" if cfg.get("resume") else "output_dir"):
            result = train(cfg)
    except (ConfigError, CheckpointError, TrainingDiverged) as error:
        _refuse(error)
    if cfg.get("resume") and result.checkpoint is not None:  # the run's own classes, not the defaults'
        try:
            cfg = OmegaConf.create(load_checkpoint(result.checkpoint)["config"])
        except (CheckpointError, ValueError):
            pass
    result.evaluate_command = evaluate_command(cfg, result.run_dir)
    print(result.summary())
    file_log(result.summary())
    for line in result.warnings():  # not converged, or colliding more than the start: one line each
        print(line, file=sys.stderr)
        file_log(line, logging.WARNING)
    if result.interrupted:
        sys.exit(signal_exit_code(result.stop_signal or signal.SIGINT))
    return result.final["risk"]  # the objective a Hydra sweeper (e.g. Optuna) minimises


@_hydra_app("evaluate")
def _evaluate(cfg: DictConfig) -> None:
    from .evaluate import evaluate

    _begin(_interrupt)
    try:
        evaluate(cfg)
    except (ConfigError, CheckpointError) as error:
        _refuse(error)
    except KeyboardInterrupt as stop:
        print("interrupted: nothing written for the unfinished evaluation; run it again for the same result",
              file=sys.stderr)
        sys.exit(signal_exit_code(stop.args[0] if stop.args else signal.SIGINT))


@_hydra_app("reproduce")
def _reproduce(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from ..study.reproduce import run_study
    from ..study.stages import StudyDiverged

    _begin(_interrupt)
    if cfg.command is None:  # how to run this study again, for the report
        with open_dict(cfg):
            cfg.command = " ".join([str(_state["invoked_as"]), *map(shlex.quote, HydraConfig.get().overrides.task)])
    try:
        summary = run_study(cfg)
    except (ConfigError, CheckpointError, StudyDiverged) as error:
        _refuse(error)
    except KeyboardInterrupt as stop:
        print("interrupted: the finished stages are on disk; go on with resume=true", file=sys.stderr)
        sys.exit(signal_exit_code(stop.args[0] if stop.args else signal.SIGINT))
    if cfg.strict and summary["passed"] < len(summary["checks"]):
        sys.exit(EXIT_ERROR)


def export(cfg: DictConfig) -> list[Path]:
    """Write the checkpoint's policy in each of ``cfg.formats`` (conf/export.yaml); the paths written.

    Only the checkpoint is read: the policy's tensors and its feedback's registered name. No
    System is built, so a checkpoint of your own system exports without its class (a ``system=``
    on the command line is accepted and not needed); your own feedback module's class comes
    from ``policy=`` (``--config-dir``), as for evaluation."""
    from ..config import registry
    from ..config.builders import checkpoint_policy
    from ..io.export import export_note, export_policy

    check(cfg, EXPORT_SCHEMA)
    if cfg.checkpoint is None:
        raise ConfigError("checkpoint is missing: pass checkpoint=<file or run dir>")
    if cfg.get("policy"):
        registry.admit("feedback", cfg.policy)
    record = load_checkpoint(cfg.checkpoint)
    if bad := non_finite_entries(record["policy"], "policy."):  # a NaN controller is no controller
        raise CheckpointError(record["path"], f"{bad[0]} holds NaN or inf; export writes only a finite policy")
    policy = checkpoint_policy(record)
    checkpoint = Checkpoint.from_record(record)  # checked by checkpoint_policy
    run_dir = run_directory(checkpoint.path)
    target = Path(cfg.output_dir) if cfg.output_dir else (run_dir or Path(checkpoint.path).parent) / "export"
    make_run_dir(target.parent, "output_dir")  # the folder itself is made only whole, by export_policy
    _state["export_note"] = export_note(policy, list(cfg.formats), checkpoint.control_limits)
    try:
        return export_policy(policy, target, list(cfg.formats), system=checkpoint.system,
                             control_limits=checkpoint.control_limits, say=lambda line: print(line, file=sys.stderr))
    except ValueError as error:  # a feedback that npz or torch.export cannot hold
        raise ConfigError(str(error)) from None


@_hydra_app("export")
def _export(cfg: DictConfig) -> None:
    _begin(_exit_now)
    try:
        written = export(cfg)
    except (ConfigError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(EXIT_ERROR)
    for path in written:
        print(path)
    if _state.get("export_note"):
        print(_state["export_note"], file=sys.stderr)


def _reproduce_schema() -> Node:
    from ..study.reproduce import SCHEMA

    return SCHEMA


# the config groups each command's --help lists (conf/ is shared by the commands)
GROUPS = {"train": ("system", "policy", "risk", "optimizer", "algorithm", "scenarios", "logging", "constraint",
                    "experiment"),
          "evaluate": ("system", "policy"), "reproduce": ("reproduce",), "export": ("system", "policy")}

# name: (the Hydra app, its schema for one-line startup errors, what it does)
COMMANDS: dict[str, tuple[Callable[[], object], Callable[[], Node], str]] = {
    "train": (_train, lambda: TRAIN_SCHEMA, "train a policy (conf/train.yaml)"),
    "evaluate": (_evaluate, lambda: EVALUATE_SCHEMA, "evaluate checkpoints on fresh paths (conf/evaluate.yaml)"),
    "reproduce": (_reproduce, _reproduce_schema, "the paper's study on both systems (conf/reproduce.yaml)"),
    "export": (_export, lambda: EXPORT_SCHEMA, "write a trained policy as files that need no risk_control"),
}


def version() -> str:
    """``risk-control <version> (Hydra ..., torch ...)``: what ``--version`` prints."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    def of(package: str) -> str:
        try:
            return installed(package)
        except PackageNotFoundError:
            return "not installed"
    return f"risk-control {of('risk_control')} (Hydra {of('hydra-core')}, torch {of('torch')})"


def _help(name: str, app: Callable[[], object], schema: Node, invoked_as: str) -> str:
    """The command's help: its groups, then each key with its value, range and meaning."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from .help import capture_stdout, render_help

    parser = OverridesParser.create()

    def swept(arg: str) -> bool:  # a sweep's values (a=1,2): the help shows the config of one run
        if arg.startswith("-") or "=" not in arg:
            return False
        try:
            return parser.parse_override(arg).is_sweep_override()
        except Exception:  # noqa: BLE001 - Hydra reports it, in one line
            return False
    args = [a for a in sys.argv[1:] if a not in ("--help", "-h", "-m", "--multirun") and not swept(a)]
    program = sys.argv[0]

    def compose() -> str:
        sys.argv = [program, *args, "--cfg", "all"]
        try:
            return capture_stdout(app)
        finally:
            sys.argv = [program, *args]
    usage = (f"usage: {invoked_as} [group=option ...] [key=value ...]\n"
             f"  -m: a sweep, one run per comma-separated value (risk.alpha=0.2,1); --config-dir DIR: your own "
             f"configs beside the package's")
    return render_help(name, compose, schema, name, GROUPS[name], usage)


def run(name: str, *, invoked_as: str | None = None) -> None:
    """Run command ``name`` on the overrides in ``sys.argv[1:]`` (Hydra reads them there)."""
    app, schema_of, _ = COMMANDS[name]
    _state["invoked_as"] = invoked_as or f"risk-control {name}"
    schema = schema_of()
    argv = sys.argv[1:]
    if "--version" in argv:
        print(version())
        return
    complaint = check_arguments(name, argv, schema)
    if complaint is not None:
        print(f"error: {complaint}", file=sys.stderr)
        sys.exit(EXIT_ERROR)
    sys.argv = [sys.argv[0], *flags_first(argv)]
    startup = StartupErrors(schema)
    _state["startup"] = startup
    if "--help" in argv or "-h" in argv:
        with startup:
            text = _help(name, app, schema, str(_state["invoked_as"]))
        print(text)
        return
    with startup:
        app()


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {about}" for name, (_, _, about) in COMMANDS.items())
    return (f"usage: risk-control <command> [Hydra overrides ...]   (or python -m risk_control ...)\n\n"
            f"commands:\n{rows}\n\n'risk-control <command> --help' lists the command's config groups and keys.")


def main(argv: Sequence[str] | None = None) -> int:
    """``risk-control <command> [overrides]``: the console entry point."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] in ("--version", "-V", "version"):
        print(version())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; expected one of {', '.join(COMMANDS)} "
              f"(risk-control --help)", file=sys.stderr)
        return EXIT_ERROR
    sys.argv = [f"risk-control {name}", *rest]
    run(name)
    return 0
