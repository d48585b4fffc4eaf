"""The library's default training settings on two systems nobody tuned them for (tests/problems.py).

Each system is configured the way a user's own system is (README "Add your own system"): a
``system`` node with ``_target_: problems.<Class>`` and constructor arguments; the schema takes
an unlisted ``_target_`` with its constructor's keyword names as the keys. Everything in
``algorithm``, ``optimizer`` and ``risk`` stays at conf/train.yaml's defaults; only the sizes
(N, the iteration budget) and the logging are set, for speed.
"""
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from problems import DoubleIntegrator, PlanarQuadrotor, open_loop
from risk_control.training.loop import train
from risk_control.simulation import NoiseSource, fast_rollout
from risk_control.simulation.reference import solve_reference

ROOT = Path(__file__).resolve().parents[1]
SIZES = ["scenarios.n_paths=512", "algorithm.iterations=150", "scenarios.device=cpu", "logging.progress=false",
         "logging.figure_every=null", "logging.checkpoint_every=0"]
# The system nodes, as a conf/system/<name>.yaml would hold them: the class and its arguments.
SYSTEM_NODES = {
    "double_integrator": {"_target_": "problems.DoubleIntegrator", "noise": 0.015, "horizon": 5.0, "steps": 50},
    "planar_quadrotor": {"_target_": "problems.PlanarQuadrotor", "velocity_noise": 0.01, "rate_noise": 0.005,
                         "horizon": 5.0, "steps": 50},
}
CLASSES = {"double_integrator": DoubleIntegrator, "planar_quadrotor": PlanarQuadrotor}
VELOCITIES = {"double_integrator": [2, 3], "planar_quadrotor": [3, 4, 5]}


def _system(name: str):
    return CLASSES[name](**{k: v for k, v in SYSTEM_NODES[name].items() if k != "_target_"})


def _config(name: str, output_dir):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[*SIZES, f"output_dir={output_dir}"])
    cfg.system = OmegaConf.create(SYSTEM_NODES[name])
    return cfg


def _finite(values) -> bool:
    return all(math.isfinite(float(v)) for v in values)


@pytest.fixture(scope="module")
def references():
    """Each system (float64) and its deterministic reference, solved once."""
    out = {}
    for name in SYSTEM_NODES:
        system = _system(name)
        out[name] = system, solve_reference(system)
    return out


@pytest.mark.parametrize("name", list(SYSTEM_NODES))
def test_system_is_a_sound_benchmark(name, references):
    """The reference is collision-free and ends at the goal at rest (position miss < 0.05 m, speed
    < 0.05); the open-loop reference control collides on 10-60 % of 2000 noisy paths, so feedback
    has something to fix; and the constants are buffers, so system.to(float32) moves them."""
    system, ref = references[name]
    assert ref.collision_free and ref.min_clearance > 1.0 and ref.min_wall_gap > 0.0
    assert ref.miss_distance < 0.05
    assert float(ref.states[-1, VELOCITIES[name]].norm()) < 0.05
    noise = NoiseSource.for_system(system, 0).increments(0, 2000)
    rollout = fast_rollout(system, open_loop(system, ref), noise)
    rate = float(rollout.collided.double().mean())
    # seen: 49.5 % (double integrator), 30.8 % (quadrotor)
    assert 0.10 <= rate <= 0.60, rate
    assert _finite(rollout.costs)
    assert all(b.dtype == torch.float32 for b in system.to(torch.float32).buffers())


def test_quadrotor_hovers_at_zero_control():
    """u = 0 is hover thrust: at θ = 0 and rest the drift vanishes, gravity included; tilted, the
    hover thrust pushes sideways (ẍ = −g sin θ) and no longer holds the height."""
    system = PlanarQuadrotor()
    x = torch.tensor([[1.0, 0.3, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.2, 0.0, 0.0, 0.0]], dtype=torch.float64)
    drift = system.drift(0.0, x, torch.zeros(2, 2, dtype=torch.float64))
    assert torch.equal(drift[0], torch.zeros(6, dtype=torch.float64))
    assert drift[1, 3] == pytest.approx(-9.81 * math.sin(0.2)) and drift[1, 4] < 0


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "planar_quadrotor" else n
                                  for n in SYSTEM_NODES])  # the quadrotor's run: 20 s
def test_default_training_settings_work_on_an_untuned_system(name, tmp_path):
    """With the library's default algorithm, optimizer and risk (CVaR_0.05, Adam, GDA), training
    does not diverge (no exception) and every reported number is finite; the returned policy is
    never worse on its training objective than the start (the open-loop reference), is at least
    20 % better there, and collides no more often than the open loop on the training paths."""
    result = train(_config(name, tmp_path))
    start, final = result.start, result.final
    print(f"\n{name}: ρ {start['risk']:.4g} -> {final['risk']:.4g}, collisions "
          f"{100 * start['collision_rate']:.2f} % -> {100 * final['collision_rate']:.2f} %, "
          f"{result.iterations} iterations, {result.recoveries} recoveries, returned iterate "
          f"{result.best_iteration}, {result.wall_time_s:.1f} s; {result.convergence}")
    assert not result.interrupted and result.convergence is not None
    assert _finite(start.values()) and _finite(final.values())
    assert all(_finite(values) for values in result.history.values())
    assert _finite(v for v in result.reference.values() if isinstance(v, (int, float)) and not isinstance(v, bool))
    assert result.reference["collision_free"]
    assert final["risk"] <= start["risk"]
    assert final["risk"] <= 0.8 * start["risk"]
    assert final["collision_rate"] <= start["collision_rate"]
