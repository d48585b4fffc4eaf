"""The chance constraint through the one trainer (docs/method.md §7, docs/training.md): the
checkpoint holds ξ and μ and a stopped-and-resumed run equals the straight one bitwise; TensorBoard
shows μ, the constraint's CVaR and the collision rate; the summary says whether the constraint is
met and active; evaluate certifies against the checkpoint's own ε; bad values are one line.
"""
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from risk_control.errors import CheckpointError, ConfigError
from risk_control.io.checkpoint import load_checkpoint, save_checkpoint
from risk_control.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
# N = 64 paths and ε = 0.05: about 3 paths in the constraint's tail; the start collides on ~20 %,
# so the constraint binds from the first iterate
TINY = ["system.steps=20", "scenarios.n_paths=64", "logging.figure_every=null", "logging.checkpoint_every=1",
        "logging.interval=2", "logging.progress=false", "reference.iterations=30", "scenarios.device=cpu",
        "logging.num_threads=1", "algorithm.schedule.name=constant",
        "constraint=collision", "constraint.probability=0.05", "scenarios.dtype=float64"]
N_ITERATIONS = 6


def _cfg(out, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("train", overrides=[*TINY, f"output_dir={out}", *overrides])


def _assert_same(a: dict, b: dict) -> None:
    assert a["iteration"] == b["iteration"]
    for key in a["policy"]:
        assert torch.equal(a["policy"][key], b["policy"][key]), key
    assert torch.equal(a["zeta"], b["zeta"])
    assert torch.equal(a["constraint"]["xi"], b["constraint"]["xi"])
    assert a["constraint"]["mu"] == b["constraint"]["mu"] and a["constraint"]["scale"] == b["constraint"]["scale"]
    assert a["history"] == b["history"] and a["metrics"] == b["metrics"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    result = train(_cfg(out, f"algorithm.iterations={N_ITERATIONS}"))
    return result, out


def test_the_checkpoint_holds_xi_and_mu_and_tensorboard_shows_them(straight):
    """final.pt's ``constraint`` holds ξ (N,) in CVaR_ε's dual set, μ and c; TensorBoard has μ,
    CVaR_ε(G), P(G > 0) and the collision rate at every iteration; μ > 0 where the constraint binds;
    the summary states the constraint, met or not and active or not."""
    result, out = straight
    record = load_checkpoint(out)
    xi = record["constraint"]["xi"]
    assert xi.shape == (64,) and float(xi.mean()) == pytest.approx(1.0) and float(xi.max()) <= 1 / 0.05 + 1e-9
    assert record["constraint"]["scale"] > 0
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    for tag in ("constraint_mu", "constraint_cvar", "constraint_margin_rate", "collision_rate"):
        assert [e.step for e in acc.Scalars(f"train/{tag}")] == list(range(N_ITERATIONS)), tag
    first = acc.Scalars("train/constraint_cvar")[0].value
    assert first > 0 and acc.Scalars("train/constraint_mu")[0].value > 0   # the start violates it: μ̂ > 0
    summary = result.summary()
    assert "s.t. P(collision) <= 0.05 (CVaR constraint)" in summary
    assert "Constraint CVaR_ε(G) = " in summary and "multiplier μ = " in summary
    assert {"constraint_cvar", "constraint_mu", "constraint_margin_rate", "merit"} <= result.final.keys()
    missed = [line for line in result.warnings() if "does not meet its collision constraint" in line]
    assert bool(missed) == (result.final["constraint_cvar"] > 0)


@pytest.mark.parametrize("k", [2, 4])
def test_stop_and_resume_under_the_constraint_is_bitwise_the_straight_run(tmp_path, straight, k):
    """k iterations, then resume to n: the policy, ζ, ξ, μ, c, history and metrics equal the straight run's bitwise."""
    _, out = straight
    train(_cfg(tmp_path, f"algorithm.iterations={k}"))
    train(_cfg(tmp_path, f"algorithm.iterations={N_ITERATIONS}", f"resume={tmp_path}"))
    _assert_same(load_checkpoint(tmp_path), load_checkpoint(out))


def test_evaluate_certifies_against_the_checkpoints_own_epsilon(tmp_path, straight):
    """Without ``requirement=``, a constrained checkpoint is certified against its constraint.probability."""
    from risk_control.cli.evaluate import evaluate

    _, out = straight
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("evaluate", overrides=[f"checkpoint={out}", "n_paths=400", "inflations=[]", "progress=false",
                                             "n_trajectories=0", f"output_dir={tmp_path}", "device=cpu"])
    payload = evaluate(cfg)
    (entry,) = payload["results"].values()
    assert entry["requirement"]["probability"] == 0.05
    assert entry["requirement"]["met"] == (entry["requirement"]["upper_bound"] <= 0.05)


def test_a_resume_checkpoint_without_the_constraints_state_is_refused(tmp_path, straight):
    """A constrained run's checkpoint that lost its ``constraint`` entry, or whose ξ is negative, is one line."""
    _, out = straight
    record = load_checkpoint(out)
    del record["constraint"]
    save_checkpoint(tmp_path / "lost.pt", {k: v for k, v in record.items() if k != "path"})
    with pytest.raises(CheckpointError, match="constraint: is missing"):
        train(_cfg(tmp_path / "r1", f"algorithm.iterations={N_ITERATIONS + 1}", f"resume={tmp_path / 'lost.pt'}",
                   f"output_dir={tmp_path / 'r1'}"))
    record = load_checkpoint(out)
    record["constraint"]["xi"] = -record["constraint"]["xi"]
    save_checkpoint(tmp_path / "negative.pt", {k: v for k, v in record.items() if k != "path"})
    with pytest.raises(CheckpointError, match="constraint.xi"):
        train(_cfg(tmp_path / "r2", f"algorithm.iterations={N_ITERATIONS + 1}",
                   f"resume={tmp_path / 'negative.pt'}", f"output_dir={tmp_path / 'r2'}"))


@pytest.mark.parametrize("overrides,message", [
    (["constraint.probability=0"], "constraint.probability=0"),
    (["constraint.probability=1.5"], "constraint.probability=1.5"),
    (["constraint.probability=0.001"], "constraint.probability=0.001 with scenarios.n_paths=64 puts 0.064 paths in "
                                       "the constraint's tail; expected n_paths >= 1000"),
    (["constraint.temperature=0.005", "scenarios.dtype=float32"], "constraint.temperature=0.005 must be >= "),
    (["algorithm.method=exact"], "constraint=collision trains with algorithm.method=gda; got algorithm.method=exact"),
    (["constraint.penalty=0"], "constraint.penalty=0"),
])
def test_bad_constraint_settings_are_one_line(tmp_path, overrides, message):
    from risk_control.config.compose import validate

    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")) as error:
        validate(_cfg(tmp_path, *overrides))
    assert "\n" not in str(error.value)
