"""The command line as an installed tool (risk_control/cli/commands.py): ``risk-control <command>``
and ``python -m risk_control`` run from any folder on the configs shipped with the package; a
user's own system joins through ``--config-dir`` from a folder outside the package; and a
non-editable ``pip install .`` of the repository carries the configs and the entry point."""
from __future__ import annotations

import os
import re
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from risk_control.config.compose import CONF_DIR

ROOT = Path(__file__).resolve().parents[1]
TINY = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=3", "logging.progress=false",
        "logging.figure_every=null", "logging.n_trajectories=0", "reference.iterations=20", "scenarios.device=cpu"]


def _run(args, cwd, env=None, timeout=300):
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _readme_block(after_heading: str, index: int = 0, language: str = "python") -> str:
    """The ``index``-th ```<language> block of the docs' "own system" page after the line
    ``after_heading``."""
    text = (ROOT / "docs" / "extending.md").read_text()
    section = text[text.index(after_heading):]
    return re.findall(rf"```{language}\n(.*?)```", section, flags=re.S)[index]


def test_usage_lists_every_command_and_an_unknown_one_is_one_line(tmp_path):
    out = _run([sys.executable, "-m", "risk_control", "--help"], cwd=tmp_path)
    assert out.returncode == 0
    for name in ("train", "evaluate", "reproduce", "export"):
        assert re.search(rf"^\s+{name}\s", out.stdout, flags=re.M), out.stdout
    bad = _run([sys.executable, "-m", "risk_control", "trian"], cwd=tmp_path)
    assert bad.returncode == 1
    assert bad.stderr.strip().splitlines() == [
        "error: unknown command 'trian'; expected one of train, evaluate, reproduce, export (risk-control --help)"]


def test_each_command_help_lists_its_own_groups_from_any_folder(tmp_path):
    """Run outside the repository: the groups come from the package's configs, not from cwd."""
    out = _run([sys.executable, "-m", "risk_control", "train", "--help"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "system: astrobee, unicycle" in out.stdout and "reproduce:" not in out.stdout
    assert "reproduce: full, quick, test" in _run([sys.executable, "-m", "risk_control", "reproduce", "--help"],
                                                  cwd=tmp_path).stdout


@pytest.mark.skipif(shutil.which("risk-control") is None, reason="the console script is not installed")
def test_console_script_trains_in_the_current_folder_and_refuses_in_one_line(tmp_path):
    out = _run(["risk-control", "train", *TINY, "hydra.run.dir=run"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "run" / "checkpoints" / "final.pt").is_file()
    assert (tmp_path / "run" / "train.log").is_file()  # the job's name, whichever door ran it
    bad = _run(["risk-control", "train", "algorithm.etaa=1"], cwd=tmp_path)
    assert bad.returncode == 1
    assert len(bad.stderr.strip().splitlines()) == 1 and "algorithm.etaa=1 is not a config key" in bad.stderr


def _own_system_folder(folder: Path) -> None:
    """What the README's "Add your own system" tells a user to write: the class in a module of
    their own, and a system config in a folder of their own."""
    (folder / "my_systems.py").write_text(_readme_block("## Add your own system", 0))
    (folder / "my_conf" / "system").mkdir(parents=True)
    (folder / "my_conf" / "system" / "point_mass.yaml").write_text(
        _readme_block("## Add your own system", 0, language="yaml"))


def test_own_system_from_a_temporary_folder_through_config_dir(tmp_path):
    """The README's PointMass, its config in my_conf/system/, trained and evaluated by the
    command line run from that folder: no edit inside the package or the repository."""
    _own_system_folder(tmp_path)
    train = _run([sys.executable, "-m", "risk_control", "train", "--config-dir", "my_conf", "system=point_mass",
                  *TINY, "hydra.run.dir=run"], cwd=tmp_path)
    assert train.returncode == 0, train.stderr
    assert "point_mass" in train.stdout
    evaluate = _run([sys.executable, "-m", "risk_control", "evaluate", "--config-dir", "my_conf",
                     "system=point_mass", "checkpoint=run", "n_paths=2000", "inflations=[]", "n_trajectories=0",
                     "progress=false", "hydra.run.dir=eval"], cwd=tmp_path)
    assert evaluate.returncode == 0, evaluate.stderr
    assert (tmp_path / "eval" / "results.json").is_file()
    assert not list(CONF_DIR.glob("system/point_mass*")) and not (ROOT / "conf" / "system" / "point_mass.yaml").exists()


def _venv_seeing_this_interpreter(venv: Path) -> Path:
    """A fresh venv whose python sees the running interpreter's packages (torch and the rest);
    returns its python. ``venv --system-site-packages`` is not enough: made from a venv, it sees
    the *base* Python's site-packages (no torch there), so the running interpreter's own site
    directories are listed in a .pth file instead (pip among them: ``python -m pip`` there installs
    into the venv). The venv's site-packages come first on its path, so what is installed into it
    shadows the running interpreter's copy."""
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=venv.parent)
    assert made.returncode == 0, f"python -m venv {venv} failed: {made.stderr[-2000:]}"
    python = venv / "bin" / "python"
    found = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=venv.parent)
    assert found.returncode == 0 and found.stdout.strip(), f"the new venv's python does not run: {found.stderr}"
    site_dirs = {*site.getsitepackages(), site.getusersitepackages()}
    seen = [entry for entry in sys.path if entry in site_dirs and Path(entry).is_dir()]
    assert seen, f"the running interpreter ({sys.executable}) has no site-packages on sys.path: {sys.path}"
    (Path(found.stdout.strip()) / "_running_interpreter.pth").write_text("\n".join(seen) + "\n")
    return python


def test_a_non_editable_install_carries_the_configs_and_the_entry_point(tmp_path):
    """``pip install .`` (a wheel, not editable) into a fresh venv that sees the running
    interpreter's dependencies (also when that interpreter is a venv's): from an empty folder,
    ``risk-control train`` finds the packaged configs and trains, and the package imported is
    the installed copy, not the repository."""
    wheels = tmp_path / "wheels"
    build = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
                  str(ROOT)], cwd=tmp_path, timeout=600)
    assert build.returncode == 0, build.stderr
    venv = tmp_path / "venv"
    python = _venv_seeing_this_interpreter(venv)
    (wheel,) = wheels.glob("risk_control-*.whl")
    install = _run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], cwd=tmp_path, timeout=600)
    assert install.returncode == 0, install.stderr
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _run([str(python), "-c", "import risk_control, risk_control.config.compose as c; "
                  "print(risk_control.__file__); print(c.CONF_DIR)"], cwd=work)
    assert where.returncode == 0, f"the venv's python cannot import the installed package:\n{where.stderr[-3000:]}"
    module_file, conf_dir = where.stdout.strip().splitlines()
    assert Path(module_file).is_relative_to(venv) and Path(conf_dir).is_relative_to(venv), where.stdout
    assert sorted(p.name for p in Path(conf_dir).glob("*.yaml")) == ["evaluate.yaml", "export.yaml",
                                                                       "reproduce.yaml", "train.yaml"]
    assert (Path(conf_dir) / "system" / "astrobee.yaml").is_file()
    out = _run([str(venv / "bin" / "risk-control"), "train", *TINY, "hydra.run.dir=run"], cwd=work)
    assert out.returncode == 0, out.stderr
    assert (work / "run" / "checkpoints" / "final.pt").is_file()


def test_the_dependencies_are_ranges_and_ci_installs_the_constrained_build():
    """pyproject.toml states ranges (an exact pin clashes with an existing CUDA or robotics
    environment); the exact torch the suite runs on is in constraints.txt, which CI installs with."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    with open(ROOT / "pyproject.toml", "rb") as f:
        project = tomllib.load(f)["project"]
    declared = [*project["dependencies"], *(d for extra in project["optional-dependencies"].values() for d in extra)]
    assert not [d for d in declared if "==" in d], declared
    assert [d for d in project["dependencies"] if re.fullmatch(r"torch>=\d+\.\d+", d.replace(" ", ""))], declared
    pins = [line.split("#")[0].strip() for line in (ROOT / "constraints.txt").read_text().splitlines()]
    assert [p for p in pins if re.fullmatch(r"torch==\d+\.\d+\.\d+", p)], pins
    assert '-e ".[test]" -c constraints.txt' in (ROOT / ".ci" / "run").read_text()


def test_a_sweep_job_resumes_from_its_own_config_with_nothing_restated(tmp_path):
    """``resume=<job>`` rebuilds the job's saved config (its α from the sweep, the tiny sizes):
    only the new budget is on the command line. A change on top is refused as before, also one
    back to the library default (named on the command line, so it counts)."""
    from risk_control.io.checkpoint import load_checkpoint
    from omegaconf import OmegaConf

    sweep = _run([sys.executable, "-m", "risk_control", "train", "-m", "risk.alpha=0.2,1", *TINY,
                  "algorithm.iterations=2", "hydra.sweep.dir=sweep"], cwd=tmp_path)
    assert sweep.returncode == 0, sweep.stderr
    (job,) = (tmp_path / "sweep").glob("0_*")
    resumed = _run([sys.executable, "-m", "risk_control", "train", f"resume={job}", "algorithm.iterations=4"],
                   cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    saved = OmegaConf.create(load_checkpoint(job / "checkpoints" / "final.pt")["config"])
    assert ((saved.risk.alpha, saved.algorithm.iterations, saved.scenarios.n_paths, saved.system.steps)
            == (0.2, 4, 64, 20))
    assert load_checkpoint(job / "checkpoints" / "final.pt")["iteration"] == 4
    for change, shown in (("risk.alpha=0.5", "risk.alpha: 0.2 → 0.5"), ("risk.alpha=0.05", "risk.alpha: 0.2 → 0.05")):
        refused = _run([sys.executable, "-m", "risk_control", "train", f"resume={job}", "algorithm.iterations=6",
                        change], cwd=tmp_path)
        assert refused.returncode == 1 and shown in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
