"""Each path's closest approach to a disc (risk_control.simulation.sweep, evaluation): the fast
rollout's value against the clearance of the states that simulate stores, its agreement with the
collision flags, its quantiles against numpy's, and their independence of the chunking."""
import numpy as np
import pytest
import torch

from risk_control.evaluation import CLOSEST_QUANTILES, closest_quantiles, evaluate_policy, markdown_table
from risk_control.policy import Policy
from risk_control.simulation import NoiseSource, fast_rollout, simulate
from risk_control.systems import Unicycle

F64 = torch.float64


def _problem(dtype=F64):
    """A 20-step unicycle with large noise past two discs, under a stabilising gain: about half
    the paths collide, so both sides of r = 1 are populated."""
    system = Unicycle(steps=20, noise_scale=(0.1, 0.1, 0.2), discs=((5.0, 0.6, 0.5), (7.5, -0.7, 0.5))).to(dtype)
    reference = torch.zeros(system.steps + 1, 3, dtype=dtype)
    reference[:, 0] = torch.linspace(0, 10, system.steps + 1, dtype=dtype)
    policy = Policy(torch.zeros(system.steps, 1, dtype=dtype), reference, system.horizon,
                    torch.tensor([[0.0, -0.5, -1.0]], dtype=dtype))
    return system, policy


def test_closest_is_the_smallest_clearance_of_the_stored_states():
    """Known answer: min over t_0..t_S of obstacles.clearance(p(x_k)) on simulate's states, per path,
    and below 1 exactly on the paths that entered a disc (the collision flag, walls aside)."""
    system, policy = _problem()
    noise = NoiseSource.for_system(system, 3).increments(0, 500, dtype=F64)
    fast = fast_rollout(system, policy, noise, closest=True)
    with torch.no_grad():
        states = simulate(system, policy, noise, keep_states=True).states  # (S+1, N, n)
    positions = system.position(states)
    expected = system.obstacles.clearance(positions).min(0).values
    torch.testing.assert_close(fast.closest, expected, rtol=1e-12, atol=0.0)
    wall = (positions[..., 1].abs() > system.obstacles.y_max).any(0)
    assert torch.equal(fast.collided, (fast.closest < 1) | wall)
    assert 0.2 < float((fast.closest < 1).double().mean()) < 0.8
    assert fast_rollout(system, policy, noise).closest is None  # only when asked


def test_quantiles_are_numpys_and_do_not_depend_on_the_chunking():
    """evaluate_policy's closest quantiles equal numpy's linear quantiles of the per-path values,
    whatever the chunk size and the number of worker threads; the table shows min / q0.1% / q5%."""
    system, policy = _problem()
    results = [evaluate_policy(system, policy, n_paths=3000, seed=5, chunk_size=c, workers=w, closest=True)
               for c, w in ((3000, 1), (700, 2))]
    assert results[0].closest == results[1].closest
    assert evaluate_policy(system, policy, n_paths=300, seed=5).closest is None  # only when asked
    values = results[0].closest_values.numpy()
    for key, q in CLOSEST_QUANTILES.items():
        assert results[0].closest[key] == pytest.approx(float(np.quantile(values, q)), rel=1e-12, abs=0.0), key
    assert results[0].closest["min"] == float(values.min()) < 1.0 < float(values.max())
    row = next(line for line in markdown_table({"a": results[0]}).splitlines() if line.startswith("| closest"))
    assert row == "| closest to a disc, r: min / q0.1% / q5% | " + " / ".join(
        f"{results[0].closest[k]:.3g}" for k in ("min", "q0.1%", "q5%")) + " |"
    with pytest.raises(ValueError, match="closest_quantiles: closest has 0 entries"):
        closest_quantiles(torch.zeros(0, dtype=F64))


def test_a_system_without_discs_has_no_closest_approach():
    system, policy = _problem()
    free = system.with_obstacles(None)
    result = evaluate_policy(free, policy, n_paths=200, seed=5, chunk_size=200, closest=True)
    assert result.closest is None and result.closest_values is None and "closest" not in result.to_dict()
    assert "| closest to a disc, r: min / q0.1% / q5% | – |" in markdown_table({"a": result})
