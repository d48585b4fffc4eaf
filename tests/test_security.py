"""Nothing in a checkpoint can name code to run (risk_control/config/registry.py).

Each attack below is a checkpoint with a valid digest, in the documented format, whose stored
config names something that would touch a marker file if it were imported, called or
unpickled. Rebuilding it for evaluation (config.checkpoint_parts, what scripts/evaluate.py
does) must refuse it with one ConfigError line, and the marker must not exist afterwards.
The list is the starting point of the next adversarial pass: add to it.
"""
import base64
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from risk_control.io.checkpoint import load_checkpoint, save_checkpoint
from risk_control.errors import ConfigError
from risk_control.config.builders import build_optimizer, build_risk, build_system, checkpoint_parts
from risk_control.config.registry import register_system, registered
from risk_control.systems import Unicycle

ROOT = Path(__file__).resolve().parents[1]


class _Touch:
    """Unpickling it creates the marker file: what a malicious pickle payload would do."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def _pickled(marker: Path) -> str:
    return base64.b64encode(pickle.dumps(_Touch(marker))).decode()


def _attacks(marker: Path) -> dict[str, dict]:
    """name -> the system node (or a whole config override) each attack plants."""
    blob, m = _pickled(marker), str(marker)
    bytes_io = {"_target_": "io.BytesIO", "initial_bytes": {"_target_": "base64.b64decode", "s": blob}}
    return {
        "numpy.load of a pickle (the reported one)": {"system": {"_target_": "numpy.load", "allow_pickle": True,
                                                                  "file": bytes_io}},
        "torch.load without weights_only": {"system": {"_target_": "torch.load", "f": bytes_io, "weights_only": False}},
        "pickle.loads": {"system": {"_target_": "pickle.loads", "data": {"_target_": "base64.b64decode", "s": blob}}},
        "os.system": {"system": {"_target_": "os.system", "command": f"touch {m}"}},
        "subprocess.run": {"system": {"_target_": "subprocess.run", "args": ["touch", m]}},
        "builtins.exec": {"system": {"_target_": "builtins.exec", "source": f"open({m!r}, 'w')"}},
        "pathlib.Path.touch": {"system": {"_target_": "pathlib.Path.touch", "self": m}},
        "importlib.import_module of a planted module": {"system": {"_target_": "importlib.import_module",
                                                                    "name": "antigravity"}},
        "a call nested in a registered class's arguments": {"system": {
            "_target_": "risk_control.systems.Unicycle", "speed": {"_target_": "os.system", "command": f"touch {m}"}}},
        "_args_ in a registered class": {"system": {"_target_": "risk_control.systems.Unicycle",
                                                    "_args_": [{"_target_": "os.system", "command": f"touch {m}"}]}},
        "the risk measure as the vehicle": {"risk": {"_target_": "os.system", "command": f"touch {m}"}},
        "an interpolation (a resolver is code)": {"scenarios": {"seed": "${oc.env:HOME}"}},
    }


def _checkpoint(path: Path, overrides: dict) -> Path:
    config = {"system": {"_target_": "risk_control.systems.Unicycle", "steps": 5},
              "risk": {"_target_": "risk_control.risk.CVaR", "alpha": 0.05},
              "scenarios": {"seed": 0, "scheme": "euler", "dtype": "float64", "n_paths": 4}}
    for key, value in overrides.items():
        config[key] = {**config[key], **value} if key == "scenarios" else value
    policy = {"feedforward": torch.zeros(5, 1, dtype=torch.float64), "gain": torch.zeros(1, 3, dtype=torch.float64),
              "reference": torch.zeros(6, 3, dtype=torch.float64)}
    save_checkpoint(path, {"config": OmegaConf.to_yaml(OmegaConf.create(config)), "system": "unicycle",
                           "iteration": 1, "policy": policy, "optimizer": {"state": {}, "param_groups": []},
                           "zeta": torch.ones(4), "history": {}, "metrics": {},
                           "reference": {"feedforward": torch.zeros(5, 1, dtype=torch.float64),
                                         "states": torch.zeros(6, 3, dtype=torch.float64)},
                           "interrupted": False})
    return path


@pytest.mark.parametrize("attack", list(_attacks(Path("x"))))
def test_a_planted_target_is_refused_in_one_line_and_nothing_runs(tmp_path, attack):
    """The checkpoint loads (its digest is valid) but rebuilding it raises one ConfigError line
    naming the key, and the marker the payload would create does not exist."""
    marker = tmp_path / "PWNED"
    file = _checkpoint(tmp_path / "evil.pt", _attacks(marker)[attack])
    record = load_checkpoint(file)
    with pytest.raises(ConfigError) as info:
        checkpoint_parts(record)
    message = str(info.value)
    assert "\n" not in message and str(file) in message, message
    assert not marker.exists()


def test_the_evaluate_command_refuses_the_reported_payload_in_one_line(tmp_path):
    """scripts/evaluate.py checkpoint=<the numpy.load payload>: exit 1, one line, no marker, no traceback."""
    marker = tmp_path / "PWNED"
    file = _checkpoint(tmp_path / "evil.pt", _attacks(marker)["numpy.load of a pickle (the reported one)"])
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), f"checkpoint={file}",
                           f"output_dir={tmp_path / 'out'}", "n_paths=100", "progress=false"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    err = proc.stderr.strip()
    assert proc.returncode == 1 and len(err.splitlines()) == 1 and "not a registered system" in err, err
    assert not marker.exists()


@pytest.mark.parametrize("key", ["resume", "warm_start"])
def test_resume_and_warm_start_refuse_an_interpolation_in_the_checkpoint(tmp_path, key):
    """train(resume=...) and train(warm_start=...) of a checkpoint whose config holds an
    interpolation: one ConfigError line naming it, before anything is resolved or trained."""
    from hydra import compose, initialize_config_dir

    from risk_control.training.loop import train

    file = _checkpoint(tmp_path / "evil.pt", _attacks(tmp_path / "PWNED")["an interpolation (a resolver is code)"])
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[f"output_dir={tmp_path / 'run'}", f"{key}={file}", "system.steps=5",
                                          "scenarios.n_paths=4", "logging.progress=false"])
    with pytest.raises(ConfigError, match=r"config.scenarios.seed='\$\{oc.env:HOME\}' is an interpolation"):
        train(cfg)


def test_a_clean_checkpoint_still_rebuilds(tmp_path):
    """The same file with the project's own classes rebuilds its system and risk measure."""
    parts = checkpoint_parts(load_checkpoint(_checkpoint(tmp_path / "ok.pt", {})))
    assert isinstance(parts.system, Unicycle) and parts.system.steps == 5 and parts.risk.alpha == 0.05


def test_the_allowlist_is_the_projects_classes_and_torch_optim():
    """Registered: the two systems, the five risk measures, every torch.optim optimizer; a
    user's class only once registered, and then a checkpoint naming it rebuilds."""
    assert {"risk_control.systems.Astrobee", "risk_control.systems.Unicycle"} <= set(registered("system"))
    assert len(registered("risk")) == 5 and "torch.optim.Adam" in registered("optimizer")
    node = OmegaConf.create({"_target_": "test_security.Mine", "steps": 5})
    with pytest.raises(ConfigError, match="not a registered system"):
        build_system(node, trusted=False)

    @register_system(name="test_security.Mine")
    class Mine(Unicycle):
        name = "mine"

    assert isinstance(build_system(node, trusted=False), Mine)
    with pytest.raises(ConfigError, match="_partial_ must be true"):
        build_optimizer(OmegaConf.create({"_target_": "torch.optim.SGD", "lr": 0.1}))
    with pytest.raises(ConfigError, match="risk._target_='builtins.eval' is not a registered risk"):
        build_risk(OmegaConf.create({"_target_": "builtins.eval", "source": "1"}), trusted=True)


# ----------------------------------------------------------------- files that are not checkpoints
def _refused_fast(path) -> str:
    """load_checkpoint(path) raises CheckpointError within 10 s (an alarm ends a hang); its message."""
    import signal

    from risk_control.errors import CheckpointError

    def hang(signum, frame):
        raise AssertionError(f"load_checkpoint({path}) blocked")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(10)
    try:
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(path)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert "\n" not in str(info.value)
    return str(info.value)


@pytest.mark.skipif(not hasattr(__import__("os"), "mkfifo"), reason="needs FIFOs (POSIX)")
def test_a_fifo_is_refused_at_once_instead_of_waiting_for_a_writer(tmp_path):
    import os

    fifo = tmp_path / "last.pt"
    os.mkfifo(fifo)
    assert "a FIFO, not a regular file" in _refused_fast(fifo)


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="needs /dev/zero")
def test_a_symlink_to_dev_zero_is_refused_without_reading_it(tmp_path):
    """The reported attack grew one process to 23.5 GB: now nothing is read from a device."""
    link = tmp_path / "final.pt"
    link.symlink_to("/dev/zero")
    assert "a device, not a regular file" in _refused_fast(link)


def test_a_file_longer_than_its_header_declares_is_refused(tmp_path):
    """A valid checkpoint with a gigabyte-sized tail (here a few bytes stand for it): the size
    disagrees with the declared length, so the file is refused before its body is read."""
    file = _checkpoint(tmp_path / "ok.pt", {})
    with open(file, "ab") as handle:
        handle.write(b"\0" * 1000)
    assert "its header promises" in _refused_fast(file)


# ----------------------------------------------------------------- sizes bounded by memory
@pytest.mark.parametrize("override, key", [
    ("scenarios.n_paths=1000000000000", "scenarios.n_paths=1000000000000 needs about"),
    ("system.steps=100000000", "system.steps=100000000 needs about"),
])
def test_a_size_that_cannot_fit_is_refused_before_anything_is_allocated(tmp_path, override, key):
    """validate() estimates the scenarios and the tape from the shapes and refuses, in one line
    naming the key, the estimate and the limit, what the available memory cannot hold."""
    from hydra import compose, initialize_config_dir

    from risk_control.config.compose import validate

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[f"output_dir={tmp_path}", override])
    with pytest.raises(ConfigError) as info:
        validate(cfg)
    message = str(info.value)
    assert message.startswith(key) and "this run may use" in message and "\n" not in message, message


def test_an_evaluation_chunk_beyond_the_2_gib_promise_is_refused():
    """10^6 Astrobee paths in one chunk would hold ~7 GB of noise: refused naming chunk_size; the
    default chunk (65536) fits, and 10^12 paths cannot keep their costs."""
    from risk_control.config.compose import check_evaluation_memory
    from risk_control.systems import Astrobee

    bee = Astrobee().to(torch.float32)
    check_evaluation_memory(10**6, 65536, bee)
    with pytest.raises(ConfigError, match="chunk_size=1000000 needs about .* evaluation promises 10\\^6 paths"):
        check_evaluation_memory(10**6, 10**6, bee)
    with pytest.raises(ConfigError, match="n_paths=1000000000000 needs about"):
        check_evaluation_memory(10**12, 65536, bee)


@pytest.mark.parametrize("override", ["risk.alpha=1e-300", "risk=mean_cvar risk.alpha=1e-45"])
def test_a_vanishing_alpha_is_refused_at_validation(tmp_path, override):
    """α below 1e-9 (its bound 1/α overflows float32) ends in one line naming risk.alpha, not a
    traceback from the projection."""
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *override.split(),
                           f"output_dir={tmp_path}", f"hydra.run.dir={tmp_path}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    err = proc.stderr.strip()
    assert (proc.returncode == 1
            and err.splitlines() == [f"error: {override.split()[-1]} must be a number in [1e-09, 1]"]), err


# ----------------------------------------------------------------- failures end in one line, nothing left behind
def test_a_full_disk_while_writing_leaves_the_previous_file_and_says_so_in_one_line(tmp_path):
    """An ENOSPC in the middle of a write: WriteError naming the file and the cause, the file
    there before unchanged byte for byte, no temporary file left."""
    import errno

    from risk_control.errors import WriteError
    from risk_control.io.atomic import atomic_write

    target = tmp_path / "last.pt"
    target.write_bytes(b"the previous checkpoint")

    def fill(handle):
        handle.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(WriteError) as info:
        atomic_write(target, fill)
    assert "No space left on device" in str(info.value) and str(target) in str(info.value)
    assert "\n" not in str(info.value)
    assert (target.read_bytes() == b"the previous checkpoint"
            and sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"])


@pytest.mark.parametrize("limit_kb, every", [(20, 0), (60, 10)])
def test_a_file_size_limit_on_the_logs_ends_training_in_one_line_and_keeps_the_last_checkpoint(tmp_path, limit_kb,
                                                                                               every):
    """RLIMIT_FSIZE (the kernel's EFBIG, as a full disk's ENOSPC) hits TensorBoard's event file,
    which its writer thread appends to: the run stops with one line naming tb/ and the cause,
    exit 1, no traceback from either thread. Without checkpoints it says none was written; at
    60 KB with one every 10 iterations the last one it names is loadable at that iteration."""
    import re
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_kb * 1024, limit_kb * 1024))

    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), "system.steps=20",
                           "scenarios.n_paths=64", "algorithm.iterations=400", "algorithm.stopping.window=0",
                           "logging.progress=false", "reference.iterations=10", f"logging.checkpoint_every={every}",
                           f"output_dir={run}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=180, preexec_fn=limit)
    errors = [line for line in proc.stderr.splitlines() if not line.startswith("iteration ")]  # recoveries
    assert proc.returncode == 1 and len(errors) == 1, proc.stderr
    prefix = f"error: {run / 'tb'}: the run's logs could not be written (File too large); "
    assert errors[0].startswith(prefix), errors
    kept = re.fullmatch(r"checkpoints/last\.pt \(iteration (\d+)\) is kept", errors[0][len(prefix):])
    if not every:
        assert errors[0][len(prefix):] == "no checkpoint was written"
    else:
        assert kept and load_checkpoint(run / "checkpoints" / "last.pt")["iteration"] == int(kept[1]) >= 10


@pytest.mark.parametrize("script, args", [
    ("train.py", ["output_dir=/proc/nope", "system.steps=20", "scenarios.n_paths=64"]),
    ("evaluate.py", ["output_dir=/proc/nope", "checkpoint=CHECKPOINT"]),
    ("reproduce.py", ["reproduce=test", "run_dir=/proc/nope"]),
])
def test_an_unwritable_output_dir_is_one_line_and_exit_1(tmp_path, script, args):
    """/proc refuses new folders: each script says so in one line naming the key, and exits 1."""
    checkpoint = _checkpoint(tmp_path / "final.pt", {})
    args = [a.replace("CHECKPOINT", str(checkpoint)) for a in args]
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    key = args[-1].split("=")[0] if script == "reproduce.py" else "output_dir"
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
        f"error: {key}=/proc/nope cannot be created (No such file or directory)"], proc.stderr


@pytest.mark.parametrize("script, args", [("train.py", ["risk.alpha=2"]), ("evaluate.py", ["checkpoint=/nonexistent"])])
def test_a_refused_run_leaves_no_folder_behind(tmp_path, script, args):
    """Hydra creates the run folder before the config is checked; a refusal removes it again."""
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    runs = [p for p in (tmp_path / "outputs").rglob("*") if (p / ".hydra").is_dir()]
    assert runs == [], runs


def test_the_log_file_holds_the_runs_lines(tmp_path):
    """train.log (Hydra's job log) holds the closing summary the console shows."""
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), "system.steps=20",
                           "scenarios.n_paths=64", "algorithm.iterations=2", "logging.progress=false",
                           "reference.iterations=10", "logging.figure_every=null"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (log,) = (tmp_path / "outputs" / "train").glob("*/*/train.log")
    text = log.read_text()
    assert "Trained unicycle" in text and "warning: not converged" in text, text
