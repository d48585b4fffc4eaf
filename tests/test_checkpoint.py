"""Tests of risk_control.io.checkpoint: round trips under weights_only, the documented file
layout, refusal of every flipped byte and every truncation, no code run from a malicious
file, run-directory resolution, one-line errors naming the file, atomic replacement,
stale temporary files and RNG states."""
import hashlib
import io
import os
import random
import subprocess

import numpy as np
import pytest
import torch

from risk_control.io.checkpoint import (FORMAT_VERSION, capture_rng_state, load_checkpoint, non_finite_entries,
    restore_rng_state, save_checkpoint, seal, unseal)
from risk_control.errors import CheckpointError
from risk_control.io.atomic import atomic_write, atomic_write_text, remove_stale_temporaries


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
    data = unseal((tmp_path / "a.pt").read_bytes(), tmp_path / "a.pt")
    raw = torch.load(io.BytesIO(data), weights_only=True)  # would raise on any non-allowlisted object
    assert raw["format_version"] == FORMAT_VERSION == 3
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
    assert "truncated" in _error(tmp_path / "cut.pt")
    _sealed(tmp_path / "foreign.pt", {"state_dict": {}})  # a sound file of someone else's
    assert "not a risk_control checkpoint" in _error(tmp_path / "foreign.pt")
    _sealed(tmp_path / "new.pt", {"kind": "risk_control.checkpoint", "format_version": FORMAT_VERSION + 1})
    assert "newer" in _error(tmp_path / "new.pt")
    torch.save(_payload(), tmp_path / "bare.pt")  # format 1: a bare torch.save archive, nothing to verify
    assert "without a digest" in _error(tmp_path / "bare.pt")


def _sealed(path, obj):
    """Write ``obj`` in the checkpoint layout, sound digest and all, bypassing save_checkpoint's checks."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    path.write_bytes(seal(buffer.getvalue()))


def test_file_layout_is_the_documented_one(tmp_path):
    """The file is MAGIC b"RCCKPT2\\n", the payload length L (8 bytes, little-endian), the payload
    (a torch.save archive) and the SHA-256 of everything before it: decoded here by hand."""
    save_checkpoint(tmp_path / "a.pt", _payload(iteration=5))
    data = (tmp_path / "a.pt").read_bytes()
    assert data[:8] == b"RCCKPT2\n"
    length = int.from_bytes(data[8:16], "little")
    assert len(data) == 16 + length + 32
    assert hashlib.sha256(data[:16 + length]).digest() == data[16 + length:]
    record = torch.load(io.BytesIO(data[16:16 + length]), weights_only=True)
    assert record["iteration"] == 5 and record["kind"] == "risk_control.checkpoint"


class _Evil:
    """Unpickling this creates ``marker``: what a malicious checkpoint would do, harmlessly."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_malicious_pickle_is_refused_without_running(tmp_path):
    """A checkpoint whose payload runs code when unpickled (its digest sound, so the framing
    passes) is refused by the weights_only loader, and the code never runs: no marker file.
    The same bytes loaded unsafely DO create the marker, so the payload is really malicious."""
    marker = tmp_path / "pwned"
    payload = {**_payload(), "kind": "risk_control.checkpoint", "format_version": FORMAT_VERSION,
               "x": _Evil(marker)}
    _sealed(tmp_path / "evil.pt", payload)
    assert "objects other than tensors" in _error(tmp_path / "evil.pt")
    torch.save(payload, tmp_path / "bare_evil.pt")  # and as a bare archive: refused before unpickling
    _error(tmp_path / "bare_evil.pt")
    assert not marker.exists()
    data = unseal((tmp_path / "evil.pt").read_bytes(), "evil.pt")
    torch.load(io.BytesIO(data), weights_only=False)  # the unsafe load this module never does
    assert marker.exists()


def _tiny_payload():
    """The smallest payload save_checkpoint takes: small enough to flip every byte of."""
    return {"config": "a: 1\n", "system": "unicycle", "iteration": 2,
            "policy": {"feedforward": torch.arange(4.0).reshape(4, 1)}}


def _refused(path, data) -> None:
    path.write_bytes(data)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def _flipped(data: bytes, i: int, mask: int) -> bytes:
    return data[:i] + bytes([data[i] ^ mask]) + data[i + 1:]


def test_every_flipped_byte_and_every_truncation_is_refused(tmp_path):
    """In a small checkpoint, flipping any one byte (its lowest bit, or all 8) at EVERY position,
    cutting it to ANY shorter length (0 included) or appending a byte is refused before anything
    is unpickled. unseal is load_checkpoint's gate (it reads the file, unseals, then unpickles),
    so every variant is put through it; 300 of them also go through load_checkpoint as files
    (4 ms each here, too slow for all ~5000), which must raise one CheckpointError naming the file."""
    save_checkpoint(tmp_path / "good.pt", _tiny_payload())
    good = (tmp_path / "good.pt").read_bytes()
    assert torch.equal(load_checkpoint(tmp_path / "good.pt")["policy"]["feedforward"], torch.arange(4.0)[:, None])
    variants = [_flipped(good, i, mask) for i in range(len(good)) for mask in (0x01, 0xFF)]
    variants += [good[:n] for n in range(len(good))] + [good + b"\x00"]
    for data in variants:
        with pytest.raises(CheckpointError):
            unseal(data, "good.pt")
    bad = tmp_path / "bad.pt"
    for data in random.Random(1).sample(variants, 300) + [b"", good[:16], good[:-1]]:  # a fixed sample
        _refused(bad, data)


def test_sampled_flips_in_a_full_checkpoint_are_refused(tmp_path):
    """A full checkpoint (Adam state, RNG states, history) loaded as files: the first and last
    64 bytes and 200 random positions (seeded) each with one random bit flipped, and 50 random
    truncations, are all refused with one CheckpointError naming the file."""
    save_checkpoint(tmp_path / "good.pt", _payload())
    good = (tmp_path / "good.pt").read_bytes()
    gen = random.Random(0)  # a fixed sample: the test is reproducible
    positions = [*range(64), *range(len(good) - 64, len(good)), *gen.sample(range(64, len(good) - 64), 200)]
    bad = tmp_path / "bad.pt"
    for i in positions:
        _refused(bad, _flipped(good, i, 1 << gen.randrange(8)))
    for n in gen.sample(range(len(good)), 50):
        _refused(bad, good[:n])


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path):
    """A temporary file named after a process that no longer runs (a writer killed mid-write) is
    removed by the next write into the directory; one of a running process is left alone."""
    dead = subprocess.Popen(["true"])
    dead.wait()  # reaped: its pid now names no process
    stale = tmp_path / f".last.pt.{dead.pid}.0badc0de.tmp"
    live = tmp_path / f".last.pt.{os.getpid()}.c0ffee00.tmp"
    stale.write_bytes(b"half a checkpoint")
    live.write_bytes(b"being written")
    save_checkpoint(tmp_path / "last.pt", _payload())
    assert not stale.exists() and live.exists()
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 3
    live.unlink()
    assert remove_stale_temporaries(tmp_path / "nowhere") == []


def test_non_finite_entries_names_every_bad_tensor_and_float():
    """NaN and ±inf are found in nested tensors, lists and floats, named by their key path."""
    state = {"policy": {"gain": torch.tensor([1.0, float("nan")]), "feedforward": torch.ones(2)},
             "history": {"risk": [1.0, float("inf")]}, "steps": torch.tensor([3]), "name": "x"}
    assert non_finite_entries(state) == ["policy.gain", "history.risk.1"]
    assert non_finite_entries(_payload()) == []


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
