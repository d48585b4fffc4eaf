"""The package as an installed library sees it: its version, its top-level names, its typing
marker and its licence."""
import subprocess
import sys

from importlib.metadata import version
from pathlib import Path

import pytest

import risk_control

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_the_installed_distributions():
    assert risk_control.__version__ == version("risk_control")
    with open(ROOT / "pyproject.toml", "rb") as f:
        assert risk_control.__version__ == tomllib.load(f)["project"]["version"]


@pytest.mark.parametrize("name", [n for n in risk_control.__all__ if n != "__version__"])
def test_every_public_name_is_the_submodules_object(name):
    """``risk_control.X`` is the very object of the submodule that defines it (not a copy)."""
    import importlib
    module = importlib.import_module(f"risk_control.{risk_control._EXPORTS[name]}")
    assert getattr(risk_control, name) is getattr(module, name)
    assert name in dir(risk_control)


def test_an_unknown_name_raises_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'tarin'"):
        risk_control.tarin  # noqa: B018


def test_importing_the_package_loads_no_trainer():
    """``import risk_control`` alone does not import Hydra, TensorBoard or the trainer."""
    code = ("import sys, risk_control; "
            "print(sorted(m for m in ('hydra', 'tensorboard', 'risk_control.training.loop') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_typing_marker_and_licence_ship():
    assert (Path(risk_control.__file__).parent / "py.typed").is_file()
    with open(ROOT / "pyproject.toml", "rb") as f:
        declared = tomllib.load(f)["project"]["license"]["text"]
    assert declared == "MIT" and (ROOT / "LICENSE").read_text().startswith("MIT License")


def test_no_module_of_an_old_layout_imports():
    """The flat layout (8fb4b20) and the app/ package were never released: their names are gone,
    not aliased, so one module has one name."""
    code = ("import importlib\n"
            "for name in ('sde', 'gda', 'reference', 'training', 'commands', 'app', 'app.training', 'app.config'):\n"
            "    try:\n"
            "        importlib.import_module('risk_control.' + name)\n"
            "    except ModuleNotFoundError:\n"
            "        continue\n"
            "    print(name)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ["training"]  # risk_control.training is the trainer's package now


def test_saved_targets_keep_resolving(tmp_path):
    """The ``_target_`` paths that checkpoints hold name the core classes, whose homes did not
    move: a format-2 checkpoint of 8fb4b20 and a format-3 one written now both rebuild."""
    from risk_control import checkpoint_parts, compose_train, load_checkpoint, train
    from risk_control.systems import Unicycle

    old = checkpoint_parts(load_checkpoint(ROOT / "tests" / "data" / "format2_8fb4b20_unicycle.pt"))
    assert isinstance(old.system, Unicycle)
    assert old.policy.feedforward.shape == (old.system.steps, old.system.control_dim)
    result = train(compose_train(["scenarios.n_paths=32", "algorithm.iterations=2", "logging.progress=false",
                                  "system.steps=20", "reference.cache=false", "reference.iterations=5",
                                  f"output_dir={tmp_path}"]))
    new = load_checkpoint(result.checkpoint)
    from omegaconf import OmegaConf
    assert new["format_version"] == 3
    assert OmegaConf.create(new["config"]).system._target_ == "risk_control.systems.Unicycle"
    assert isinstance(checkpoint_parts(new).system, Unicycle)


def test_a_checkpoint_crosses_modules_as_one_typed_record(tmp_path):
    """What the trainer, evaluate and export are handed is a Checkpoint, not the file's dict: its
    fields are the file's keys, format 2 (upgraded on load) as format 3, and record() gives back
    exactly the keys that were read, so checking it again checks the same data."""
    import torch

    from risk_control import checkpoint_parts, load_checkpoint
    from risk_control.io.record import Checkpoint

    raw = load_checkpoint(ROOT / "tests" / "data" / "format2_8fb4b20_unicycle.pt")
    parts = checkpoint_parts(raw)
    checkpoint = parts.checkpoint
    assert isinstance(checkpoint, Checkpoint)
    assert (checkpoint.path, checkpoint.system, checkpoint.iteration) == (raw["path"], "unicycle", raw["iteration"])
    assert set(checkpoint.record()) == set(raw) - {"kind"}
    assert torch.equal(checkpoint.zeta, raw["zeta"])
    state = checkpoint.method_state(2, 5)
    assert torch.equal(state["zeta"], raw["zeta"][2:5]) and state["iteration"] == raw["iteration"]
    again = checkpoint_parts(checkpoint)  # a Checkpoint is accepted where the dict is, and checked again
    assert torch.equal(again.policy.feedforward, parts.policy.feedforward)


def test_every_target_a_config_names_is_a_registered_class():
    """Each ``_target_`` of the shipped configs (what a saved config or checkpoint names) is in
    the allowlist and is the class its dotted path reaches by import."""
    import importlib
    import re

    from risk_control.config import registry
    targets = {m for p in (ROOT / "conf").rglob("*.yaml") for m in re.findall(r"_target_:\s*([\w.]+)", p.read_text())}
    assert {"risk_control.risk.CVaR", "risk_control.systems.Unicycle", "risk_control.systems.Astrobee",
            "risk_control.feedback.TimeVaryingFeedback"} <= targets
    for target in sorted(targets):
        kind = "optimizer" if target.startswith("torch.") else "system" if ".systems." in target \
            else "feedback" if ".feedback." in target else "risk"
        assert target in registry.registered(kind), target
        module, _, name = target.rpartition(".")
        assert isinstance(getattr(importlib.import_module(module), name), type)
