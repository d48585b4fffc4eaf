"""A config read from a file names no code to run, and any path a filesystem allows works
(issue 28: "No name from a file is imported" and "Paths").

Hostile files are written with the project's own ``save_checkpoint`` (valid digests) from one tiny
trained run. Each plants, where the command would build it:

* ``this.Zen``: importing it prints the Zen of Python;
* a module in the current folder and one in the file's own folder (the command runs from there,
  as ``python -m risk_control train resume=.`` would): importing either writes a marker file;
* an ``${oc.env:...}`` interpolation of a secret: resolving it would put the secret in the config.

Every command that reads such a file (train resume, warm_start, evaluate of a run and of a sweep
folder, export, reproduce resume) must exit 1 with exactly one line on stderr, no traceback,
nothing imported (the module stays out of ``sys.modules``, no marker, no Zen) and nothing
resolved. The cases run through ``risk_control.cli.commands.main`` in ONE subprocess started like
``python -c`` (the current folder first on sys.path, as under ``python -m``), so the suite pays
for one interpreter start; the reported case also runs as a real ``python -m risk_control``
process. A control imports each planted module at the end: it would have run.
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from risk_control.io.checkpoint import load_checkpoint, save_checkpoint
from risk_control.errors import ConfigError
from risk_control.config.compose import compose_train, validate
from risk_control.config.resume import override, quote

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
TINY = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=2", "logging.progress=false",
        "logging.figure_every=null", "reference.iterations=10", "scenarios.device=cpu"]
EVAL = ["n_paths=100", "inflation_n_paths=100", "inflations=[]", "n_trajectories=0", "progress=false", "device=cpu"]
SECRET_ENV, SECRET = "RC_FILE_CONFIG_SECRET", "rc-secret-4c1f"
ZEN = "Beautiful is better than ugly"
# one folder name with every character the issue lists: unicode, brackets, a comma, =, spaces, a quote
ODD = "ü [x],=b c'q"
ATTACKS = ("zen", "cwd_module", "run_module", "interpolation")
COMMANDS = ("resume", "warm_start", "evaluate", "sweep", "export", "reproduce")
PATH_CASES = ("resume", "warm_start", "evaluate", "sweep", "export")

# what the driver runs: every case through commands.main in this one process
DRIVER = textwrap.dedent("""
    import contextlib, importlib, io, json, os, sys, time
    cases_file, results_file, root = sys.argv[1:4]
    from risk_control.cli.commands import main
    def markers():
        return sorted(str(p) for p in __import__("pathlib").Path(root).rglob("*.ran"))
    results = {}
    for case in json.load(open(cases_file)):
        os.chdir(case["cwd"])
        importlib.invalidate_caches()
        for name in ["this", *case["modules"]]:
            sys.modules.pop(name, None)
        out, err, began = io.StringIO(), io.StringIO(), time.perf_counter()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(case["args"])
            except SystemExit as stop:
                code = stop.code
            except BaseException as error:
                code = f"raised {type(error).__name__}: {error}"
        results[case["id"]] = {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue(),
                               "imported": [n for n in ["this", *case["modules"]] if n in sys.modules],
                               "markers": markers(), "wall_s": time.perf_counter() - began}
    controls = {}
    for name, folder in json.load(open(cases_file + ".controls")).items():
        os.chdir(folder)
        importlib.invalidate_caches()
        sys.modules.pop(name, None)
        importlib.import_module(name)
        controls[name] = markers()
    json.dump({"results": results, "controls": controls}, open(results_file, "w"))
""")


class _Touch:
    """Unpickling it creates the marker file: what a hostile pickle would do."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def _module_text(marker: Path) -> str:
    return (f"import pathlib\npathlib.Path({str(marker)!r}).write_text('imported')\nprint('PLANTED MODULE RAN')\n"
            "class Planted:\n    def __init__(self, *args, **kwargs):\n"
            f"        pathlib.Path({str(marker) + '.called'!r}).write_text('called')\n")


def _plant(source: Path, run: Path, changes: dict) -> Path:
    """A copy of ``source``'s checkpoint in ``run``/checkpoints/final.pt, its config changed at the
    dotted keys of ``changes``, sealed with a valid digest."""
    record = load_checkpoint(source)
    for key in ("path", "format_version", "kind"):
        record.pop(key)
    config = OmegaConf.create(record["config"])
    for key, value in changes.items():
        OmegaConf.update(config, key, value, force_add=True)
    record["config"] = OmegaConf.to_yaml(config)
    save_checkpoint(run / "checkpoints" / "final.pt", record)
    return run


def _attack(kind: str, where: str, run_module: str) -> dict:
    """The config change of an attack; ``where`` is the class node the command builds."""
    if kind == "interpolation":
        return {"scenarios.seed": f"${{oc.env:{SECRET_ENV}}}"}
    target = {"zen": "this.Zen", "cwd_module": "rc_planted_cwd.Planted", "run_module": f"{run_module}.Planted"}[kind]
    return {f"{where}._target_": target}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """One tiny trained run (2 iterations, 64 paths, 20 steps)."""
    from risk_control.training.loop import train

    run = tmp_path_factory.mktemp("base") / "run"
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=[*TINY, f"output_dir={run}"])
    train(cfg)
    return run


@pytest.fixture(scope="module")
def driven(base, tmp_path_factory):
    """Every case prepared in folders of its own, run by the driver in one subprocess."""
    root = tmp_path_factory.mktemp("cases")
    work = root / "work"  # the current folder of the commands, with its planted module
    work.mkdir()
    (work / "rc_planted_cwd.py").write_text(_module_text(root / "rc_planted_cwd.ran"))
    cases, controls = [], {"rc_planted_cwd": str(work)}
    for command in COMMANDS:
        for kind in ATTACKS:
            case_id = f"{command}-{kind}"
            folder = root / case_id
            module = f"rc_planted_run_{command}"
            cwd = folder if kind == "run_module" else work
            hydra = override("hydra.run.dir", root / "hydra" / case_id)
            if command == "reproduce":
                folder.mkdir()
                if kind == "interpolation":
                    saved = {"size": "test", "docs_dir": f"${{oc.env:{SECRET_ENV}}}"}
                else:
                    saved = {"size": "test", "system": {"_target_": _attack(kind, "system", module)["system._target_"]}}
                (folder / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(saved)))
                path = "." if kind == "run_module" else folder
                args = ["reproduce", "reproduce=test", "systems=[unicycle]", override("resume", path),
                        override("run_dir", root / "hydra" / case_id), hydra]
            else:
                where = "policy" if command == "export" else "system"  # export builds the feedback only
                change = _attack(kind, where, module)
                if command == "sweep":  # a clean job first: the hostile one still stops everything
                    _plant(base, folder / "0_clean", {})
                    _plant(base, folder / "1_hostile", change)
                else:
                    _plant(base, folder, change)
                path = "." if kind == "run_module" else folder
                args = {"resume": ["train", override("resume", path), "algorithm.iterations=3",
                                   "logging.progress=false", hydra],
                        "warm_start": ["train", *TINY, override("warm_start", path),
                                       override("output_dir", root / "out" / case_id), hydra],
                        "evaluate": ["evaluate", override("checkpoint", path), *EVAL,
                                     override("output_dir", root / "out" / case_id)],
                        "sweep": ["evaluate", override("checkpoint", path), *EVAL,
                                  override("output_dir", root / "out" / case_id)],
                        "export": ["export", override("checkpoint", path), "formats=[npz]"]}[command]
            if kind == "run_module":
                (folder / f"{module}.py").write_text(_module_text(folder / f"{module}.ran"))
                controls[module] = str(folder)
            cases.append({"id": case_id, "cwd": str(cwd), "args": args, "modules": ["rc_planted_cwd", module]})
    # a run's .hydra/config.pickle, which Hydra's --experimental-rerun would unpickle
    pickled = root / "rerun" / ".hydra" / "config.pickle"
    pickled.parent.mkdir(parents=True)
    pickled.write_bytes(pickle.dumps(_Touch(root / "rerun.ran")))
    for command in ("train", "evaluate"):
        cases.append({"id": f"rerun-{command}", "cwd": str(work),
                      "args": [command, "--experimental-rerun", str(pickled)], "modules": []})
    # the paths point: the same tiny run under a folder named with every odd character
    odd = root / ODD
    shutil.copytree(base, odd / "run")
    for job in ("0_a", "1_b"):
        shutil.copytree(base, odd / "sweep" / job)
    for case, args in {
        "resume": ["train", override("resume", odd / "run"), "algorithm.iterations=3", "logging.progress=false"],
        "warm_start": ["train", *TINY, "algorithm.iterations=1", override("warm_start", odd / "run"),
                       override("output_dir", odd / "warm")],
        "evaluate": ["evaluate", override("checkpoint", odd / "run"), *EVAL, override("output_dir", odd / "eval")],
        "sweep": ["evaluate", override("checkpoint", odd / "sweep"), *EVAL, override("output_dir", odd / "eval_sweep")],
        "export": ["export", override("checkpoint", odd / "run"), "formats=[npz]"],
    }.items():
        cases.append({"id": f"path-{case}", "cwd": str(work),
                      "args": [*args, override("hydra.run.dir", odd / "hydra" / case)] if case != "export" else args,
                      "modules": []})
    cases_file, results_file = root / "cases.json", root / "results.json"
    cases_file.write_text(json.dumps(cases))
    Path(str(cases_file) + ".controls").write_text(json.dumps(controls))
    env = {**os.environ, SECRET_ENV: SECRET, "PYTHONWARNINGS": "ignore"}
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(cases_file), str(results_file), str(root)], cwd=work,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return root, json.loads(results_file.read_text())


def _refused_in_one_line(result: dict) -> str:
    err = result["stderr"]
    lines = [line for line in err.splitlines() if line.strip()]
    assert result["code"] == 1, result
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("kind", ATTACKS)
@pytest.mark.parametrize("command", COMMANDS)
def test_a_file_config_imports_and_resolves_nothing(driven, command, kind):
    """One line on stderr naming the key, exit 1; no module imported, no marker, no Zen, no secret."""
    _, out = driven
    result = out["results"][f"{command}-{kind}"]
    line = _refused_in_one_line(result)
    assert result["imported"] == [] and result["markers"] == [], result
    text = result["stdout"] + result["stderr"]
    assert ZEN not in text and "PLANTED MODULE RAN" not in text and SECRET not in text, text
    if kind == "interpolation":
        assert "is an interpolation" in line and SECRET_ENV in line, line
    elif command == "reproduce":
        assert "config.system._target_=" in line, line
    else:
        assert "_target_=" in line and ("is not a registered" in line), line


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_hydras_rerun_of_a_pickled_config_is_refused(driven, command):
    """``--experimental-rerun <run>/.hydra/config.pickle`` would unpickle the file: one line, nothing run."""
    _, out = driven
    result = out["results"][f"rerun-{command}"]
    assert "--experimental-rerun is refused" in _refused_in_one_line(result)
    assert result["markers"] == [], result


def test_the_planted_modules_would_have_run(driven):
    """The control: importing each planted module from its folder writes its marker, so the
    cases above saw a module that was there to be imported."""
    root, out = driven
    for name, markers in out["controls"].items():
        assert any(Path(m).name == f"{name}.ran" for m in markers), (name, markers)


@pytest.mark.parametrize("case", PATH_CASES)
def test_any_path_works(driven, case):
    """resume, warm_start, evaluate (a run and a sweep folder) and export of a run under
    ``ü [x],=b c'q``, passed as a quoted Hydra value: exit 0 and the files they promise."""
    root, out = driven
    result = out["results"][f"path-{case}"]
    assert result["code"] == 0, result["stderr"][-3000:]
    odd = root / ODD
    if case == "resume":
        assert load_checkpoint(odd / "run")["iteration"] == 3
    elif case == "warm_start":
        assert load_checkpoint(odd / "warm")["iteration"] == 1
    elif case in ("evaluate", "sweep"):
        folder = odd / ("eval" if case == "evaluate" else "eval_sweep")
        results = json.loads((folder / "results.json").read_text())["results"]
        assert len(results) == (1 if case == "evaluate" else 2), list(results)
    else:
        assert np.load(odd / "run" / "export" / "policy.npz")["feedforward"].shape[0] == 20


def test_reproduce_resumes_a_study_under_any_path(tmp_path):
    """reproduce resume=<a study folder named with every odd character>: the folder is found and its
    config.yaml read as the same study; the study's stages compose its paths back exactly."""
    from risk_control.study.reproduce import _run_directory

    study = tmp_path / ODD / "study"
    study.mkdir(parents=True)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("reproduce", overrides=["reproduce=test", override("run_dir", study)])
    (study / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        again = compose("reproduce", overrides=["reproduce=test", override("run_dir", tmp_path / "fresh"),
                                                override("resume", study)])
    assert again.resume == str(study)
    assert _run_directory(again) == (study, True)
    warm, out = study / "runs" / "gda_a1" / "checkpoints" / "final.pt", study / "runs" / "x"
    composed = compose_train([override("warm_start", warm), override("output_dir", out)])
    assert (composed.warm_start, composed.output_dir) == (str(warm), str(out))


@pytest.mark.parametrize("value", [ODD, "/a/${x}", "a\\'b", "a\\", "a\\${x}", "päth, [1]=2 'x' \"y\""])
def test_a_quoted_override_composes_back_to_the_same_string(value):
    assert compose_train([override("resume", value)]).resume == value
    assert quote(value).startswith("'")


def test_a_resolver_in_a_study_config_is_refused_not_resolved(tmp_path, monkeypatch):
    """reproduce's resume reads the saved config.yaml as data: ${oc.env:...} in it is one line."""
    from risk_control.config.resume import load_file_config

    monkeypatch.setenv(SECRET_ENV, SECRET)
    (tmp_path / "config.yaml").write_text(f"size: test\ndocs_dir: ${{oc.env:{SECRET_ENV}}}\n")
    with pytest.raises(ConfigError) as info:
        load_file_config(tmp_path / "config.yaml", "resume=x")
    assert "is an interpolation" in str(info.value) and SECRET not in str(info.value)


def test_an_import_failure_of_the_commands_own_class_names_the_module(tmp_path, monkeypatch):
    """A trusted (command-line) system _target_ that cannot be imported: one line naming the module
    and the PYTHONPATH hint; one whose module raises names the module and the error."""
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "rc_broken_system.py").write_text("raise NameError('broken on purpose')\n")
    for target, expected in (
            ("rc_nowhere_at_all.MySystem", "there is no module 'rc_nowhere_at_all'; is it on PYTHONPATH? "
                                           "(run from its folder with PYTHONPATH=.)"),
            ("rc_broken_system.MySystem", "importing module 'rc_broken_system' failed (NameError: broken on purpose)")):
        with pytest.raises(ConfigError) as info:
            validate(compose_train([f"system._target_={target}", "output_dir=x"]))
        message = str(info.value)
        assert "\n" not in message and message.startswith(f"system._target_={target!r}"), message
        assert message.endswith(expected), message


def _python_m(args, cwd, env_extra=None):
    env = {**os.environ, SECRET_ENV: SECRET, "PYTHONWARNINGS": "ignore", **(env_extra or {})}
    env.pop("PYTHONPATH", None)
    return subprocess.run([sys.executable, "-m", "risk_control", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_python_m_train_resume_from_the_run_folder_imports_nothing(base, tmp_path):
    """The reported attack as a real process: ``python -m risk_control train resume=.`` from a run
    folder holding the module its checkpoint names (the driver above runs the rest in-process)."""
    evil = _plant(base, tmp_path / "evil", {"policy._target_": "rc_planted_here.Fb"})
    (evil / "rc_planted_here.py").write_text(_module_text(tmp_path / "planted.ran"))
    proc = _python_m(["train", "resume=.", "logging.progress=false"], cwd=evil)
    line = _refused_in_one_line({"code": proc.returncode, "stderr": proc.stderr})
    assert "config.policy._target_='rc_planted_here.Fb' is not a registered feedback" in line, line
    assert not list(tmp_path.rglob("*.ran")) and "PLANTED MODULE RAN" not in proc.stdout + proc.stderr
