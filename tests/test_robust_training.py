"""What keeps training converging without hand-tuning (risk_control/algorithms/schedule.py, the trainer's
use of it, and the relative ζ step of risk_control/algorithms/gda.py), each against a known answer:
the step schedules' values, Adam with scaled updates against Adam with per-entry learning
rates, the ζ step against an independent projection, the safeguard recovering a step that
would blow the run up, the returned iterate against the history, the stopping rule, the
baselines through the one trainer, and an allowed step change on resume reaching the optimizer.

Tiny runs (steps=20, N=64) keep each to seconds.
"""
import math

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from pathlib import Path
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from risk_control.algorithms.gda import GDA
from risk_control.algorithms.schedule import Tracker, lr_factor, problem_scales, scale_steps
from risk_control.io.checkpoint import load_checkpoint
from risk_control.errors import ConfigError
from risk_control.training.loop import train
from risk_control.policy import Policy
from risk_control.risk import CVaR

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = ["system.steps=20", "scenarios.n_paths=64", "logging.figure_every=null", "logging.checkpoint_every=0",
        "logging.n_trajectories=0", "logging.progress=false", "reference.iterations=30", "scenarios.device=cpu",
        "scenarios.dtype=float64"]


def _cfg(out, *overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=[*TINY, f"output_dir={out}", *overrides])


# ----------------------------------------------------------------- schedules
def test_schedules_have_their_closed_forms():
    """constant ≡ 1; cosine = (1 + cos(π n/T))/2 (1 at 0, 1/2 at T/2, 0 at T); tail over the last
    40 % of 10: 1 for n < 6, then (10 − n)/4: 1, 3/4, 1/2, 1/4."""
    assert [lr_factor("constant", n, 10) for n in range(10)] == [1.0] * 10
    assert lr_factor("cosine", 0, 10) == 1.0 and lr_factor("cosine", 5, 10) == pytest.approx(0.5)
    assert lr_factor("cosine", 10, 10) == pytest.approx(0.0, abs=1e-15)
    assert [lr_factor("tail", n, 10, 0.4) for n in range(10)] == pytest.approx([1.0] * 7 + [0.75, 0.5, 0.25])
    assert [lr_factor("tail", n, 10, 0.0) for n in range(10)] == [1.0] * 10
    with pytest.raises(ValueError, match="schedule='linear'"):
        lr_factor("linear", 0, 10)


# ----------------------------------------------------------------- tracker
def test_the_safeguard_accepts_within_the_tolerance_and_rejects_beyond_it():
    """Best ρ = 10, tolerance 0.5: 14.9 is acceptable, 15.1, inf and NaN are not; before any
    iterate everything finite is."""
    t = Tracker(tolerance=0.5)
    assert t.acceptable(1e30) and not t.acceptable(math.nan)
    t.observe(0, 10.0, lambda: {"x": 1})
    assert t.acceptable(14.9) and not t.acceptable(15.1)
    assert not t.acceptable(math.inf) and not t.acceptable(math.nan)


def test_recovery_restores_the_best_state_and_shrinks_the_steps_until_none_are_left():
    """After iterates of ρ 5, 3, 4 the best state is iteration 1's; a recovery restores a copy of
    it and halves the step scale; with max_recoveries = 2 the third raises."""
    t = Tracker(shrink=0.5, max_recoveries=2)
    for n, risk in enumerate([5.0, 3.0, 4.0]):
        t.observe(n, risk, lambda n=n: {"iteration": n})
    restored = []
    t.recover(restored.append)
    t.recover(restored.append)
    assert restored == [{"iteration": 1}] * 2 and t.lr_scale == 0.25 and t.recoveries == 2
    with pytest.raises(RuntimeError):
        t.recover(restored.append)



def test_only_recoveries_in_a_row_without_a_better_iterate_end_the_run():
    """max_recoveries = 2: five recoveries, each after a new best iterate, are progress (a step
    that grew back and overshot), not divergence; the count of 'in a row' restarts at each
    better iterate, and two more without one then raise. The total is kept for the record."""
    t = Tracker(shrink=0.5, max_recoveries=2)
    t.observe(0, 10.0, dict)
    for n in range(1, 6):
        t.observe(n, 10.0 - n, dict)       # a better iterate
        t.recover(lambda state: None)
    assert t.recoveries == 5 and t.failures == 1
    t.recover(lambda state: None)
    with pytest.raises(RuntimeError, match="2 recoveries in a row"):
        t.recover(lambda state: None)
    assert t.recoveries == 6


def test_a_shrunk_step_grows_back_after_regrow_accepted_iterates_never_above_the_configured():
    """regrow = 3, shrink 0.5: two recoveries leave the steps × 0.25; every 3 accepted iterates
    double them, up to × 1 and no further. A recovery restarts the count; regrow 0 never grows."""
    t = Tracker(shrink=0.5, regrow=3)
    t.observe(0, 5.0, dict)
    t.recover(lambda state: None)
    t.recover(lambda state: None)
    scales = []
    for n in range(1, 11):
        t.observe(n, 5.0 - 0.1 * n, dict)
        scales.append(t.lr_scale)
    assert scales == [0.25, 0.25, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0]
    t.observe(11, 3.0, dict)
    t.observe(12, 3.0, dict)
    t.recover(lambda state: None)      # the count restarts: 2 accepted iterates do not regrow
    t.observe(13, 3.0, dict)
    t.observe(14, 3.0, dict)
    assert t.lr_scale == 0.5
    again = Tracker(shrink=0.5)
    again.load_state_dict(t.state_dict())   # the count is part of a checkpoint's state
    again.regrow = 3
    again.observe(15, 3.0, dict)
    assert again.lr_scale == 1.0
    never = Tracker(shrink=0.5, regrow=0)
    never.observe(0, 5.0, dict)
    never.recover(lambda state: None)
    for n in range(1, 100):
        never.observe(n, 4.0, dict)
    assert never.lr_scale == 0.5

def test_the_stopping_rule_fires_when_rho_settles_at_its_best_and_not_before():
    """window 5, rtol 1e-3: ρ falling 1 % per iteration never stops; ρ that rose from a best of 1
    to a flat 1.2 (a plateau above the best) does not stop either; ρ flat at its best for 5
    iterations stops, and the verdict names the rule; an unfinished run says ρ still moved."""
    falling = Tracker(window=5, rtol=1e-3)
    for n in range(20):
        falling.observe(n, 100.0 * 0.99 ** n, dict)
        assert not falling.converged()
    assert not falling.verdict(False).converged and "still moving" in falling.verdict(False).criterion
    plateau = Tracker(window=5, rtol=1e-3)
    for n, risk in enumerate([1.0] + [1.2] * 10):
        plateau.observe(n, risk, dict)
    assert not plateau.converged()
    flat = Tracker(window=5, rtol=1e-3)
    for n in range(6):
        flat.observe(n, 1.0, dict)
    assert flat.converged() and flat.verdict(True).converged
    assert "less than 0.001 (relative) over the last 5 iterations" in flat.verdict(True).criterion


# ----------------------------------------------------------------- problem-scaled steps
def test_problem_scales_are_the_control_and_deviation_rms():
    """v_ref with columns of rms 2 and 0 (floored at 1e-3 of 2), deviations of rms 0.5 and 4 of
    n = 2 states: v's multipliers (2, 0.002) per row, Λ[i, j] = u_i / (n d_j)."""
    v = torch.tensor([[2.0, 0.0], [-2.0, 0.0]], dtype=torch.float64)
    dev = torch.empty(3, 4, 2, dtype=torch.float64)
    dev[..., 0], dev[..., 1] = 0.5, -4.0
    sv, sg = problem_scales(v, dev)
    assert torch.allclose(sv, torch.tensor([[2.0, 0.002], [2.0, 0.002]], dtype=torch.float64))
    assert torch.allclose(sg, torch.tensor([[2.0, 0.25], [0.002, 0.00025]], dtype=torch.float64))
    # a unit step of every gain entry at once moves control i by Σ_j s_ij d_j = u_i: no more than v's step
    assert torch.allclose((sg * torch.tensor([0.5, 4.0], dtype=torch.float64)).sum(1), sv[0])


def test_scaled_adam_steps_equal_adam_with_per_entry_learning_rates():
    """Adam (lr 1) whose updates are scaled by s entry by entry makes, over 5 steps on the same
    gradients, exactly the iterates of one Adam per entry with lr s_i."""
    torch.manual_seed(0)
    scales = torch.tensor([0.5, 2.0, 1e-3], dtype=torch.float64)
    grads = [torch.randn(3, dtype=torch.float64) * 10 ** k for k in range(5)]
    p = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([p], lr=1.0)
    scale_steps(opt, [p], [scales])
    singles = [torch.zeros(1, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    refs = [torch.optim.Adam([q], lr=float(s)) for q, s in zip(singles, scales)]
    for g in grads:
        p.grad = g.clone()
        opt.step()
        for q, ref, gi in zip(singles, refs, g):
            q.grad = gi.reshape(1).clone()
            ref.step()
    assert torch.allclose(p.detach(), torch.cat([q.detach() for q in singles]), rtol=1e-12, atol=1e-15)


# ----------------------------------------------------------------- the relative ζ step
def test_the_spread_scaled_ascent_step_is_beta_over_the_costs_standard_deviation():
    """With beta_scale="spread", ζ_1 = P(ζ_0 + (β / sd(J_0)) J_0), sd over the N paths (population),
    checked against CVaR's projection called directly; "absolute" uses β itself."""
    n = 40
    costs = torch.linspace(1.0, 300.0, n, dtype=torch.float64) ** 1.5
    risk = CVaR(0.1)
    for scale, step in (("spread", 0.3 / float(costs.std(unbiased=False))), ("absolute", 0.3)):
        policy = Policy.zeros(4, 1, 2, horizon=1.0)
        gda = GDA(policy, torch.optim.SGD(policy.parameters(), lr=0.0), risk, n, beta=0.3, beta_scale=scale)

        def oracle(w, policy=policy):
            for p in policy.parameters():
                p.grad = torch.zeros_like(p)
            from risk_control.simulation import Rollout
            return Rollout(costs=costs, running=costs, terminal=costs * 0, collided=costs > 1e9)

        gda.step(oracle)
        assert torch.allclose(gda.zeta, risk.project(torch.ones(n, dtype=torch.float64) + step * costs),
                              rtol=1e-12, atol=1e-12), scale


# ----------------------------------------------------------------- the trainer
def test_a_too_large_step_is_undone_and_the_run_ends_finite_and_no_worse(tmp_path):
    """SGD at η = 1e3 blows the closed loop up at once: the safeguard goes back to the best
    iterate with halved steps until a step is acceptable. The run ends without an error, every
    number finite, its policy no worse on the training objective than the start, and the
    recoveries are counted in the result and the checkpoint."""
    result = train(_cfg(tmp_path, "optimizer=sgd", "algorithm.eta=1000", "algorithm.iterations=8",
                        "algorithm.safeguard.max_recoveries=30"))
    assert result.recoveries >= 1
    # (1e-12: the same policy's ρ from two rollouts may differ in the last digit)
    assert math.isfinite(result.final["risk"]) and result.final["risk"] <= result.start["risk"] * (1 + 1e-12)
    record = load_checkpoint(result.checkpoint)
    assert record["trainer"]["recoveries"] == result.recoveries
    assert record["trainer"]["lr_scale"] == pytest.approx(0.5 ** result.recoveries)
    assert all(math.isfinite(v) for v in record["policy"]["feedforward"].flatten().tolist())


def test_a_run_whose_steps_keep_overshooting_ends_at_its_best_iterate_not_as_diverged(tmp_path):
    """tolerance 1e-9: every step that raises ρ at all is undone; with max_recoveries = 1 the
    second such step in a row, after some progress, has no recovery left. ρ is finite and the run
    has improved on its start, so that is no divergence: the run ends before its budget at its
    best iterate, writes final.pt, and its verdict says it did not converge and why."""
    result = train(_cfg(tmp_path, "algorithm.iterations=300", "algorithm.stopping.window=0",
                        "algorithm.safeguard.tolerance=1e-9", "algorithm.safeguard.max_recoveries=1",
                        "algorithm.safeguard.regrow=0",
                        "algorithm.initial_gain=zero"))   # from the open loop: progress first
    assert result.iterations < 200 and result.recoveries >= 1
    assert not result.convergence.converged and "the safeguard gave up" in result.convergence.criterion
    record = load_checkpoint(result.checkpoint)
    assert result.checkpoint.name == "final.pt" and record["convergence"]["converged"] is False
    best = min([*result.history["risk"], result.start["risk"]])
    assert result.final["risk"] == pytest.approx(best, rel=1e-6) and best < result.start["risk"]   # progress first
    assert any("safeguard gave up" in line for line in result.warnings())


def test_the_returned_policy_is_the_best_iterate_the_start_included(tmp_path):
    """selection=best: the returned policy's training ρ is the lowest of every iterate's (the
    history's ρ(J(u_n)) and the last one's), hence never above the start's ρ(J(u_0))."""
    result = train(_cfg(tmp_path, "algorithm.iterations=6", "algorithm.eta=0.05"))
    lowest = min(result.history["risk"])
    assert result.final["risk"] <= lowest * (1 + 1e-12)
    assert (result.final["risk"] <= result.start["risk"] * (1 + 1e-12)
            and result.start["risk"] == result.history["risk"][0])


def test_the_stopping_rule_ends_a_converged_run_early_and_says_so(tmp_path):
    """A step of 0 changes nothing, so the best ρ is flat: with window 3 the run stops after 4
    iterations of a budget of 50, converged, and the checkpoint and TensorBoard record it."""
    result = train(_cfg(tmp_path, "algorithm.eta=0", "algorithm.beta=0", "algorithm.iterations=50",
                        "algorithm.stopping.window=3"))
    assert result.iterations == 4 and result.convergence.converged
    assert load_checkpoint(result.checkpoint)["convergence"]["converged"] is True
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    assert [e.value for e in events.Scalars("final/converged")] == [1.0]
    assert not result.warnings()
    short = train(_cfg(tmp_path / "short", "algorithm.iterations=2"))
    assert not short.convergence.converged and short.warnings()[0].startswith("warning: not converged")


@pytest.mark.parametrize("method", ["ru", "exact"])
def test_the_baselines_train_through_the_same_trainer(tmp_path, method):
    """algorithm.method=ru|exact: a run of 4 iterations writes final.pt with the method in its
    config, the threshold t for Rockafellar–Uryasev, and a finite history; its summary names the method."""
    result = train(_cfg(tmp_path, f"algorithm.method={method}", "algorithm.iterations=4",
                        "algorithm.stopping.window=0"))
    name = {"ru": "Rockafellar–Uryasev", "exact": "exact-max"}[method]
    assert f"for 4 {name} iterations" in result.summary()
    record = load_checkpoint(result.checkpoint)
    assert OmegaConf.create(record["config"]).algorithm.method == method
    assert len(record["history"]["risk"]) == 4 and all(math.isfinite(r) for r in record["history"]["risk"])
    assert ("threshold" in record) == (method == "ru")


def test_rockafellar_uryasev_on_the_expectation_is_refused_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="algorithm.method=ru minimises CVaR_α with α < 1"):
        train(_cfg(tmp_path, "algorithm.method=ru", "risk=expectation"))


def test_an_allowed_step_change_on_resume_reaches_the_optimizer(tmp_path):
    """Resume with allow_config_change=true and a new algorithm.eta: the resumed iterations step
    with it (the optimizer's lr, logged as train/lr, is the new η × the constant schedule's 1) and
    the stored config says the same value."""
    zero = "algorithm.initial_gain=zero"   # from Λ = 0 no step of these 4 is undone (which would halve lr)
    train(_cfg(tmp_path, "algorithm.iterations=2", "algorithm.schedule.name=constant", zero))
    resumed = train(_cfg(tmp_path, "algorithm.iterations=4", "algorithm.schedule.name=constant", zero,
                         "algorithm.eta=0.005", "allow_config_change=true", f"resume={tmp_path}"))
    record = load_checkpoint(resumed.checkpoint)
    assert [g["lr"] for g in record["optimizer"]["param_groups"]] == [0.005, 0.005]
    assert OmegaConf.create(record["config"]).algorithm.eta == 0.005


def test_a_warm_start_begins_at_iteration_zero_from_the_checkpoints_policy(tmp_path):
    """warm_start=<final.pt> on inflated obstacles: the new run's first iterate is the trained
    policy (its ρ at iteration 0 differs from the open loop's), it counts its own iterations
    from 0, and its checkpoint records the inflation."""
    first = train(_cfg(tmp_path / "a", "algorithm.iterations=5"))
    warm = train(_cfg(tmp_path / "b", "algorithm.iterations=2", "system.inflation=0.1",
                      f"warm_start={first.checkpoint}"))
    assert warm.iterations == len(warm.history["risk"]) == 2
    record = load_checkpoint(warm.checkpoint)
    assert OmegaConf.create(record["config"]).system.inflation == 0.1
    trained = load_checkpoint(first.checkpoint)["policy"]["feedback.gain"]
    assert not torch.equal(trained, torch.zeros_like(trained))


def test_a_run_ended_at_any_point_of_a_recovery_reports_the_iterate_it_returns(tmp_path):
    """SGD at η = 1e3 makes the first steps blow up, and the safeguard undoes them: a budget of
    k = 1 … 5 ends the run before, during and after those recoveries. Whatever k, the summary's
    ρ(J) is the training ρ of final.pt's policy, recomputed here from the file on the training
    noise, finite and no worse than the start's, and the checkpoint names the iterate it holds."""
    from risk_control import checkpoint_parts
    from risk_control.simulation import NoiseSource, simulate

    recoveries = set()
    for k in range(1, 6):
        result = train(_cfg(tmp_path / f"k{k}", "optimizer=sgd", "algorithm.eta=1000", f"algorithm.iterations={k}",
                            "algorithm.safeguard.max_recoveries=30", "algorithm.stopping.window=0"))
        recoveries.add(result.recoveries)
        record = load_checkpoint(result.checkpoint)
        parts = checkpoint_parts(record)
        noise = NoiseSource.for_system(parts.system, parts.training_seed).increments(
            0, 64, dtype=parts.policy.feedforward.dtype)
        with torch.no_grad():
            rho = float(parts.risk.value(simulate(parts.system, parts.policy, noise, scheme=parts.scheme).costs))
        assert math.isfinite(result.final["risk"]) and result.final["risk"] == pytest.approx(rho, rel=1e-9), k
        assert result.final["risk"] <= result.start["risk"] * (1 + 1e-12), k
        assert record["convergence"]["returned_iteration"] == result.best_iteration <= k
        assert record["metrics"]["risk"] == pytest.approx(rho, rel=1e-9)
    assert len(recoveries) > 1  # the budgets did end the run at different points of the recoveries


def test_the_stopping_rule_ends_a_run_whose_best_stopped_falling_however_its_iterates_bounce():
    """A trace that bounces within the safeguard's band (regrown steps undone) never settles, but
    once its best ρ has fallen by less than rtol over the window, which comes back to the best,
    the run stops (selection best);
    a best still falling by more, or selection last, keeps it going."""
    bouncing = [10.0, 5.0, 4.0] + [4.0 + (1.5 if k % 7 == 0 else 0.01 * (k % 3)) for k in range(1, 12)]
    t = Tracker(window=10, rtol=1e-3)
    t.best_risk, t.trace = min(bouncing), list(bouncing)
    assert not t._settled() and t.converged()
    assert t.verdict(stopped_early=True).criterion.startswith("the best training ρ fell by less than 0.001")
    falling = bouncing[:-1] + [3.99]                      # the best fell 0.25 % inside the window
    t.best_risk, t.trace = min(falling), falling
    assert not t.converged()
    last = Tracker(window=10, rtol=1e-3, selection="last")
    last.best_risk, last.trace = min(bouncing), list(bouncing)
    assert not last.converged()
