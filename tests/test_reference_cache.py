"""The reference solve cached by digest (risk_control/io/reference_cache.py): a second run reuses
exactly the first one's solve and says so; the digest follows what the solve depends on and
nothing else; racing processes, a damaged file and a planted pickle are all safe."""
from __future__ import annotations

import multiprocessing
import os
import pickle
from pathlib import Path

import pytest
import torch

from risk_control.io import reference_cache
from risk_control.io.checkpoint import load_checkpoint
from risk_control.config.builders import build_system
from risk_control.config.compose import compose_train
from risk_control.io.reference_cache import CACHE_ENV, reference_digest, reference_for
from risk_control.training.loop import train
from risk_control.training.start import reference_record, solve_config_reference

TINY = ["system.steps=20", "scenarios.n_paths=64", "algorithm.iterations=2", "logging.progress=false",
        "logging.figure_every=null", "logging.n_trajectories=0", "logging.checkpoint_every=0",
        "reference.iterations=20", "scenarios.device=cpu"]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv(CACHE_ENV, str(folder))
    return folder


def _cfg(tmp_path, *extra):
    return compose_train([*TINY, f"output_dir={tmp_path / 'run'}", *extra])


def _records(folder: Path) -> list[Path]:
    return sorted((folder / "reference").glob("*.pt"))


def test_a_second_run_reuses_the_first_solve_and_says_so(tmp_path, cache, capsys):
    """With the progress bar on, the note is on stderr (and in train.log, tested through the CLI)."""
    first = train(_cfg(tmp_path / "a", "logging.progress=true"))
    assert "reference: solved in" in capsys.readouterr().err and len(_records(cache)) == 1
    second = train(_cfg(tmp_path / "b", "scenarios.seed=5", "risk.alpha=0.2", "logging.progress=true"))
    assert "reference: reused the cached solve" in capsys.readouterr().err
    assert len(_records(cache)) == 1
    fresh = reference_record(solve_config_reference(_cfg(tmp_path)))  # the known answer: a solve now
    for key, value in fresh.items():
        for result in (first, second):
            cached = load_checkpoint(result.checkpoint)["reference"][key]
            assert torch.equal(cached, value) if isinstance(value, torch.Tensor) else cached == value, key


def test_the_digest_follows_the_solve_s_inputs_only(tmp_path):
    base = _cfg(tmp_path)
    system = build_system(base.system)
    digest = reference_digest(base, system)
    assert reference_digest(_cfg(tmp_path, "scenarios.seed=3", "risk.alpha=0.5", "algorithm.eta=0.3",
                                 "reference.cache=false"), system) == digest
    for change in ("reference.iterations=21", "reference.continuation=[0.0,1.0]", "system.obstacle_weight=40.0",
                   "system=astrobee"):
        cfg = _cfg(tmp_path, change)
        assert reference_digest(cfg, build_system(cfg.system)) != digest, change


def test_the_run_log_says_whether_the_solve_was_reused(tmp_path, cache):
    """Through the command line with the bar off: train.log has the note, stderr does not (it
    holds only the run's warnings, one line each)."""
    import subprocess
    import sys

    for run, said in (("a", "reference: solved in"), ("b", "reference: reused the cached solve")):
        out = subprocess.run([sys.executable, "-m", "risk_control", "train", *TINY, f"hydra.run.dir={run}"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0 and "reference:" not in out.stderr, out.stderr
        assert said in (tmp_path / run / "train.log").read_text()


def test_cache_off_writes_nothing(tmp_path, cache):
    train(_cfg(tmp_path, "reference.cache=false"))
    assert not cache.exists()


def _race(args):
    folder, out, barrier = args
    os.environ[CACHE_ENV] = folder
    cfg = compose_train([*TINY, f"output_dir={out}"])
    system = build_system(cfg.system)
    barrier.wait()  # both look for the file before either has written it
    record = reference_for(cfg, system, lambda: reference_record(solve_config_reference(cfg, system)))
    return {k: v.tolist() if isinstance(v, torch.Tensor) else v for k, v in record.items()}


def test_two_processes_racing_both_get_the_solve_and_leave_one_whole_file(tmp_path, cache):
    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager:
        barrier = manager.Barrier(2)
        with context.Pool(2) as pool:
            one, two = pool.map(_race, [(str(cache), str(tmp_path / f"r{i}"), barrier) for i in range(2)])
    assert one == two
    (path,) = _records(cache)
    assert not list((cache / "reference").glob(".*.tmp"))
    loaded = torch.load(path, weights_only=True)
    assert loaded["feedforward"].tolist() == one["feedforward"]


class _Planted:
    def __reduce__(self):
        return (Path.touch, (Path(os.environ["PLANTED_MARKER"]),))


@pytest.mark.parametrize("damage", ["garbage", "wrong shapes", "a pickle that runs code"])
def test_an_unusable_file_is_solved_again_and_replaced(tmp_path, cache, capsys, monkeypatch, damage):
    cfg = _cfg(tmp_path)
    system = build_system(cfg.system)
    solve = lambda: reference_record(solve_config_reference(cfg, system))  # noqa: E731
    good = reference_for(cfg, system, solve)
    (path,) = _records(cache)
    marker = tmp_path / "marker"
    monkeypatch.setenv("PLANTED_MARKER", str(marker))
    if damage == "garbage":
        path.write_bytes(b"\x00not a torch file")
    elif damage == "wrong shapes":
        torch.save({**good, "feedforward": torch.zeros(3, 1)}, path)
    else:
        path.write_bytes(pickle.dumps({"feedforward": _Planted()}))
    lines = []
    again = reference_for(cfg, system, solve, say=lines.append)
    assert len(lines) == 2 and "is unusable" in lines[0] and "solving again" in lines[0], lines
    assert "cached as" in lines[1]
    assert not marker.exists()
    assert torch.equal(again["feedforward"], good["feedforward"])
    assert torch.equal(torch.load(path, weights_only=True)["feedforward"], good["feedforward"])


def _damaged(good: dict, damage: str) -> dict:
    """A cache entry that loads (tensors and plain values) but is not the solve."""
    v, x = good["feedforward"], good["states"]
    bad = dict(good)
    if damage == "NaN feedforward":
        bad["feedforward"] = torch.full_like(v, float("nan"))
    elif damage == "inf states":
        bad["states"] = x.clone().index_fill_(0, torch.tensor([3]), float("inf"))
    elif damage == "zeroed tensors":
        bad["feedforward"], bad["states"] = torch.zeros_like(v), torch.zeros_like(x)
    elif damage == "zeroed feedforward, its own rollout":  # consistent tensors: the figures give it away
        from risk_control.simulation.reference import deterministic_states
        bad["feedforward"] = torch.zeros_like(v)
        bad["states"] = deterministic_states(build_system(_cfg(Path(".")).system, dtype=torch.float64),
                                             bad["feedforward"])
    elif damage == "int tensor":
        bad["feedforward"] = v.round().long()
    elif damage == "complex tensor":
        bad["states"] = x.to(torch.complex128)
    elif damage == "float32 tensor":
        bad["feedforward"] = v.float()
    elif damage == "string miss_distance":
        bad["miss_distance"] = "0.17"
    elif damage == "edited miss_distance":
        bad["miss_distance"] = good["miss_distance"] + 0.5
    elif damage == "NaN cost":
        bad["cost"] = float("nan")
    elif damage == "states off the rollout":
        bad["states"] = x.clone().index_add_(0, torch.tensor([10]), torch.full_like(x[:1], 1e-3))
    elif damage == "collision flag flipped":
        bad["collision_free"] = not good["collision_free"]
    elif damage == "int flag":
        bad["converged"] = int(good["converged"])
    elif damage == "missing key":
        del bad["iterations"]
    elif damage == "start lists of two lengths":
        bad["start_costs"] = [*good["start_costs"], 1.0]
    return bad


DAMAGES = ["NaN feedforward", "inf states", "zeroed tensors", "zeroed feedforward, its own rollout", "int tensor",
           "complex tensor", "float32 tensor", "string miss_distance", "edited miss_distance", "NaN cost",
           "states off the rollout", "collision flag flipped", "int flag", "missing key", "start lists of two lengths"]


def test_a_cache_entry_is_checked_as_data_and_a_bad_one_solved_again_and_replaced(tmp_path, cache):
    """Each damage (before: reused, cast silently or a traceback on every run) gives one line
    naming what is wrong, a fresh solve equal to the first one, and a replaced file."""
    cfg = _cfg(tmp_path)
    system = build_system(cfg.system)
    solve = lambda: reference_record(solve_config_reference(cfg, system))  # noqa: E731
    good = reference_for(cfg, system, solve)
    (path,) = _records(cache)
    checked = reference_cache.check_record(torch.load(path, weights_only=True), system)  # a fresh solve passes
    assert checked.keys() == good.keys()
    for damage in DAMAGES:
        torch.save(_damaged(good, damage), path)
        with pytest.raises(reference_cache.CacheEntryError):
            reference_cache.check_record(torch.load(path, weights_only=True), system)
        lines = []
        again = reference_for(cfg, system, solve, say=lines.append)
        assert len(lines) == 2 and "is unusable" in lines[0] and "solving again" in lines[0], (damage, lines)
        assert "cached as" in lines[1], (damage, lines)
        for key, value in good.items():
            same = torch.equal(again[key], value) if isinstance(value, torch.Tensor) else again[key] == value
            assert same, (damage, key)
        assert torch.equal(torch.load(path, weights_only=True)["feedforward"], good["feedforward"]), damage
