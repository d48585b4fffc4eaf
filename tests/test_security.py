"""Nothing in a checkpoint can name code to run (risk_control/registry.py).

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

from risk_control.checkpoint import load_checkpoint, save_checkpoint
from risk_control.config import ConfigError, build_optimizer, build_risk, build_system, checkpoint_parts
from risk_control.registry import register_system, registered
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
                           "zeta": torch.ones(4), "reference": {}, "history": {}, "metrics": {},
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

    from risk_control.training import train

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
