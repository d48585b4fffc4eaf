"""Export (risk_control/io/export.py, scripts/export.py): the files reproduce the trained Policy and
run without risk_control."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from risk_control.io.checkpoint import load_checkpoint
from risk_control.config.builders import checkpoint_parts
from risk_control.io.export import FeedbackLaw, export_policy
from risk_control.training.loop import train
from risk_control.policy import Policy

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "export.py"
TINY = ["system=astrobee", "system.steps=20", "scenarios.n_paths=32", "algorithm.iterations=3",
        "logging.figure_every=null", "logging.checkpoint_every=0", "logging.n_trajectories=0", "logging.progress=false",
        "reference.iterations=20", "scenarios.device=cpu"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A float32 Astrobee run of 3 iterations, with a non-zero gain."""
    run_dir = tmp_path_factory.mktemp("run")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[*TINY, f"output_dir={run_dir}"])
    result = train(cfg)
    return run_dir, checkpoint_parts(load_checkpoint(result.checkpoint)).policy


def _times_and_states(policy: Policy, n: int, seed: int = 0):
    """Random times in [0, T) and on the grid points k·Δt themselves, random states near x_ref."""
    g = torch.Generator().manual_seed(seed)
    dtype, steps = policy.gain.dtype, policy.steps
    k = torch.randint(0, steps, (n,), generator=g)
    inside = torch.rand(n, generator=g, dtype=torch.float64) * 0.98 + 0.01
    on_grid = torch.arange(n) % 2 == 0
    t = (k.double() + torch.where(on_grid, torch.zeros_like(inside), inside)) * policy.dt
    x = policy.reference[k].detach() + torch.randn(n, policy.reference.shape[1], generator=g, dtype=dtype)
    return k, t.to(dtype), x


def _expected(policy: Policy, k, x):
    with torch.no_grad():
        return torch.stack([policy(int(j), x[i:i + 1])[0] for i, j in enumerate(k)])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_feedback_law_is_the_policy_at_each_grid_step(dtype):
    """u(t, x) = v[k] + Λ (x − x_ref[k]) with k the step holding t, also at t = k·Δt exactly,
    and clamped outside [0, T)."""
    g = torch.Generator().manual_seed(1)
    policy = Policy(torch.randn(37, 3, generator=g, dtype=dtype), torch.randn(38, 6, generator=g, dtype=dtype), 60.0,
                    torch.randn(3, 6, generator=g, dtype=dtype))
    k, t, x = _times_and_states(policy, 400)
    law = FeedbackLaw(policy)
    with torch.no_grad():
        assert torch.allclose(law(t, x), _expected(policy, k, x), rtol=1e-6, atol=1e-6)
        edges = torch.tensor([-1.0, 60.0, 1e3], dtype=dtype)
        xs = x[:3]
        assert torch.equal(law(edges, xs), torch.stack([policy(0, xs[:1])[0], policy(36, xs[1:2])[0],
                                                        policy(36, xs[2:3])[0]]))


def test_exported_files_reproduce_the_policy_without_risk_control(trained, tmp_path):
    """policy.pt2 through torch.export.load and policy.npz through numpy, in a process where
    importing risk_control fails, agree with Policy to 1e-6 on random times and states."""
    _, policy = trained
    assert float(policy.gain.detach().abs().max()) > 0  # training moved the gain: Λ is part of the test
    files = export_policy(policy, tmp_path / "out", system="astrobee")
    assert [f.name for f in files] == ["policy.pt2", "policy.npz"]
    k, t, x = _times_and_states(policy, 500, seed=3)
    np.save(tmp_path / "t.npy", t.numpy())
    np.save(tmp_path / "x.npy", x.numpy())
    code = f"""
import sys; sys.modules["risk_control"] = None   # any import of it now fails
import numpy as np, torch
out = "{tmp_path / 'out'}"
t = torch.from_numpy(np.load("{tmp_path / 't.npy'}")); x = torch.from_numpy(np.load("{tmp_path / 'x.npy'}"))
u = torch.export.load(out + "/policy.pt2").module()(t, x).numpy()
d = np.load(out + "/policy.npz")
S = d["feedforward"].shape[0]
k = np.clip(np.floor(t.numpy() / (float(d["horizon"]) / S) + 1e-6), 0, S - 1).astype(int)
u_np = d["feedforward"][k] + np.einsum("ij,nj->ni", d["gain"], x.numpy() - d["reference"][k])
np.save("{tmp_path / 'u.npy'}", u); np.save("{tmp_path / 'u_np.npy'}", u_np)
print(str(d["system"]), d["times"].shape[0] == S + 1)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["astrobee", "True"]
    expected = _expected(policy, k, x).numpy()
    for name in ("u.npy", "u_np.npy"):
        got = np.load(tmp_path / name)
        assert got.shape == expected.shape
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)


def test_export_rejects_unknown_formats(trained, tmp_path):
    with pytest.raises(ValueError, match=r"formats=\['onnx'\]; expected"):
        export_policy(trained[1], tmp_path, ["onnx"])


def test_the_script_writes_into_the_run_and_refuses_bad_input_in_one_line(trained, tmp_path):
    run_dir, _ = trained
    ok = subprocess.run([sys.executable, str(SCRIPT), f"checkpoint={run_dir}"], cwd=tmp_path,
                        capture_output=True, text=True, timeout=180)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.split() == [str(run_dir / "export" / "policy.pt2"), str(run_dir / "export" / "policy.npz")]
    assert list(tmp_path.iterdir()) == []  # nothing written where it ran
    for args, message in ((["formats=[onnx]"], "formats=['onnx'] must be"), ([], "checkpoint is missing"),
                          ([f"checkpoint={tmp_path / 'nope'}"], "no such file"), (["chekpoint=x"], "not a config key")):
        bad = subprocess.run([sys.executable, str(SCRIPT), *args], cwd=tmp_path, capture_output=True, text=True,
                             timeout=180)
        assert bad.returncode == 1 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        assert message in bad.stderr
