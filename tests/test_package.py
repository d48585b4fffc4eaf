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
            "print(sorted(m for m in ('hydra', 'tensorboard', 'risk_control.training') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_typing_marker_and_licence_ship():
    assert (Path(risk_control.__file__).parent / "py.typed").is_file()
    with open(ROOT / "pyproject.toml", "rb") as f:
        declared = tomllib.load(f)["project"]["license"]["text"]
    assert declared == "MIT" and (ROOT / "LICENSE").read_text().startswith("MIT License")
