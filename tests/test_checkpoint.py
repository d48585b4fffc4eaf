"""Tests of risk_control.checkpoint: round trips under weights_only, run-directory
resolution, one-line errors naming the file, atomic replacement and RNG states."""
import os
import random

import numpy as np
import pytest
import torch

from risk_control.checkpoint import (FORMAT_VERSION, CheckpointError, atomic_write, atomic_write_text,
                                     capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint)


def _payload(iteration=3):
    policy = {"feedforward": torch.randn(5, 1, dtype=torch.float64), "gain": torch.zeros(1, 3),
              "reference": torch.randn(6, 3)}
    adam = torch.optim.Adam([torch.nn.Parameter(torch.zeros(2))], lr=0.1)
    adam.param_groups[0]["params"][0].grad = torch.ones(2)
    adam.step()  # so that the state holds moment tensors and a step count
    return {"config": "system:\n  steps: 5\n", "system": "unicycle", "iteration": iteration, "policy": policy,
            "optimizer": adam.state_dict(), "zeta": torch.ones(7), "rng": capture_rng_state(),
            "reference": {"feedforward": torch.zeros(5, 1), "states": torch.zeros(6, 3), "cost": 1.5,
                          "miss_distance": 0.1, "min_clearance": 1.1, "min_wall_gap": 0.5, "collision_free": True},
            "history": {"risk": [3.0, 2.0, 1.0]}, "metrics": {"risk": 1.0}, "interrupted": False}


def test_round_trip_loads_with_weights_only(tmp_path):
    """What save_checkpoint writes, torch.load(weights_only=True) reads back unchanged, with the version."""
    payload = _payload()
    save_checkpoint(tmp_path / "a.pt", payload)
    raw = torch.load(tmp_path / "a.pt", weights_only=True)  # would raise on any non-allowlisted object
    assert raw["format_version"] == FORMAT_VERSION == 1
    loaded = load_checkpoint(tmp_path / "a.pt")
    assert loaded["path"] == str(tmp_path / "a.pt")
    for key in ("feedforward", "gain", "reference"):
        assert torch.equal(loaded["policy"][key], payload["policy"][key])
    assert loaded["history"] == payload["history"] and loaded["iteration"] == 3
    assert loaded["optimizer"]["state"][0]["exp_avg"].shape == (2,)
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(2))], lr=0.1)
    opt.load_state_dict(loaded["optimizer"])  # the optimizer accepts its own state back


def test_run_directory_prefers_final_then_last(tmp_path):
    """A run dir resolves to checkpoints/final.pt if present, else checkpoints/last.pt."""
    save_checkpoint(tmp_path / "checkpoints" / "last.pt", _payload(iteration=1))
    assert load_checkpoint(tmp_path)["iteration"] == 1
    save_checkpoint(tmp_path / "checkpoints" / "final.pt", _payload(iteration=9))
    assert load_checkpoint(tmp_path)["iteration"] == 9
    assert load_checkpoint(tmp_path / "checkpoints")["iteration"] == 9  # the checkpoints folder itself


def _error(path) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message, message
    return message


def test_bad_files_raise_one_line_errors_naming_the_file(tmp_path):
    """Missing path, empty dir, text file, truncated file, a foreign torch file and a newer version
    each raise CheckpointError whose one line names the file and the reason."""
    assert "no such file" in _error(tmp_path / "missing.pt")
    assert "without checkpoints/final.pt" in _error(tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    assert "not a checkpoint" in _error(tmp_path / "notes.txt")
    save_checkpoint(tmp_path / "good.pt", _payload())
    (tmp_path / "cut.pt").write_bytes((tmp_path / "good.pt").read_bytes()[:2000])  # torn write, by hand
    assert "not a torch.save archive" in _error(tmp_path / "cut.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    assert "not a risk_control checkpoint" in _error(tmp_path / "foreign.pt")
    torch.save({"kind": "risk_control.checkpoint", "format_version": FORMAT_VERSION + 1}, tmp_path / "new.pt")
    assert "newer" in _error(tmp_path / "new.pt")


def test_arbitrary_objects_are_refused_not_executed(tmp_path):
    """A file holding a pickled non-tensor object is refused by the weights_only loader."""
    torch.save({"kind": "risk_control.checkpoint", "format_version": 1, "x": object()}, tmp_path / "evil.pt")
    assert "not a checkpoint" in _error(tmp_path / "evil.pt")


def test_save_refuses_payload_without_required_keys(tmp_path):
    """A payload lacking config/system/iteration/policy is a programming error, caught at save."""
    with pytest.raises(ValueError, match="lacks the keys"):
        save_checkpoint(tmp_path / "x.pt", {"config": ""})
    assert not (tmp_path / "x.pt").exists()


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    """If writing fails midway (or is interrupted), the previous file stays intact and no temp file remains."""
    target = tmp_path / "last.pt"
    save_checkpoint(target, _payload(iteration=1))
    before = target.read_bytes()

    def torn(handle):
        handle.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, torn)
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]
    atomic_write_text(tmp_path / "r.json", "{}\n")
    assert (tmp_path / "r.json").read_text() == "{}\n"


def test_rng_states_restore_every_generator_through_a_checkpoint(tmp_path):
    """After save/load (weights_only) and restore, torch, python and numpy draw the same numbers again."""
    state = capture_rng_state()
    first = (torch.rand(3), random.random(), np.random.rand())
    save_checkpoint(tmp_path / "r.pt", {**_payload(), "rng": state})
    restore_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    again = (torch.rand(3), random.random(), np.random.rand())
    assert torch.equal(first[0], again[0]) and first[1] == again[1] and first[2] == again[2]
