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
            "print(sorted(m for m in ('hydra', 'tensorboard', 'risk_control.app.training') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_typing_marker_and_licence_ship():
    assert (Path(risk_control.__file__).parent / "py.typed").is_file()
    with open(ROOT / "pyproject.toml", "rb") as f:
        declared = tomllib.load(f)["project"]["license"]["text"]
    assert declared == "MIT" and (ROOT / "LICENSE").read_text().startswith("MIT License")


@pytest.mark.filterwarnings("ignore:risk_control.* moved to:DeprecationWarning")
@pytest.mark.parametrize("old, new", sorted(risk_control.MOVED.items()))
def test_a_moved_module_imports_under_its_old_name_as_the_same_object(old, new):
    """``risk_control.<old>`` (the flat layout's name) is the module at its new home, not a copy:
    one set of globals, so a patch through either name is seen through both."""
    import importlib
    assert importlib.import_module(f"risk_control.{old}") is importlib.import_module(f"risk_control.{new}")


def test_an_old_import_path_warns_and_names_the_new_home():
    """A fresh interpreter that imports ``risk_control.gda`` is told where it went, in one line."""
    proc = subprocess.run([sys.executable, "-W", "error::DeprecationWarning", "-c", "import risk_control.gda"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "risk_control.gda moved to risk_control.algorithms.gda" in proc.stderr.strip().splitlines()[-1]


def test_the_flat_layouts_readme_imports_still_work():
    """The Python snippet of the README before the layer subpackages (8fb4b20) imported these
    names from these modules; each still gives the object at its new home."""
    code = ("from risk_control.systems import Unicycle\n"
            "from risk_control.reference import solve_reference\n"
            "from risk_control.policy import Policy\n"
            "from risk_control.sde import NoiseSource\n"
            "from risk_control.risk import CVaR\n"
            "from risk_control.gda import GDA\n"
            "from risk_control.gradients import weighted_gradient\n"
            "from risk_control.evaluation import evaluate_policy\n"
            "from risk_control.config import compose_train\n"
            "from risk_control.training import train\n"
            "from risk_control.checkpoint import load_checkpoint\n"
            "import risk_control as rc, risk_control.algorithms.gda as g, risk_control.engines as e\n"
            "assert GDA is g.GDA and weighted_gradient is e.weighted_gradient and train is rc.train\n"
            "assert solve_reference is rc.solve_reference and NoiseSource is rc.NoiseSource\n"
            "assert compose_train is rc.compose_train and load_checkpoint is rc.load_checkpoint\n"
            "print('ok')\n")
    proc = subprocess.run([sys.executable, "-W", "ignore::DeprecationWarning", "-c", code],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


def test_every_target_a_config_names_is_a_registered_class():
    """Each ``_target_`` of the shipped configs (what a saved config or checkpoint names) is in
    the allowlist and is the class its dotted path reaches by import."""
    import importlib
    import re

    from risk_control.app import registry
    targets = {m for p in (ROOT / "conf").rglob("*.yaml") for m in re.findall(r"_target_:\s*([\w.]+)", p.read_text())}
    assert {"risk_control.risk.CVaR", "risk_control.systems.Unicycle", "risk_control.systems.Astrobee",
            "risk_control.feedback.TimeVaryingFeedback"} <= targets
    for target in sorted(targets):
        kind = "optimizer" if target.startswith("torch.") else "system" if ".systems." in target \
            else "feedback" if ".feedback." in target else "risk"
        assert target in registry.registered(kind), target
        module, _, name = target.rpartition(".")
        assert isinstance(getattr(importlib.import_module(module), name), type)
