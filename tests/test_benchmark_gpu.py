"""benchmarks/benchmark_gpu.py, the command to run when a GPU is lent, runs its whole path here on the CPU.

Without a GPU these tests check that the device-generic code (problem on the device, every
method's agreement with the adjoint engine, the evaluation rows, the table, the atomic JSON)
works; the CUDA-events clock and the memory figures run only in the CUDA test.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "benchmark_gpu.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})


def _check(results: dict, device: str) -> None:
    assert set(results["training"]) == {"2000", "8000"}
    for rows in results["training"].values():
        assert {"adjoint", "autograd", "plain"} <= set(rows)
        for row in rows.values():
            s = row["seconds"]
            assert 0 < s["min"] <= s["median"] <= s["max"] and len(s["all"]) == results["repeats"]
            assert (row["peak_bytes"] is None) == (device == "cpu")
    # every method computed the same costs as the adjoint engine (float32 rounding)
    assert results["agreement"] and max(results["agreement"].values()) < 1e-5
    assert set(results["evaluation"]["methods"]) == {"project", "plain", "noise"}
    assert "| training N = 8e+03 adjoint |" in results["table"]


def test_smoke_run_on_the_cpu(tmp_path):
    """Every row but the compiled engine's (its two compiles take minutes here: the slow test runs it)."""
    out = tmp_path / "sub" / "bench.json"
    proc = _run("--device", "cpu", "--quick", "--steps", "20", "--methods", "adjoint,autograd,torchsde,plain",
                "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    _check(results, "cpu")
    assert not (out.parent / "bench.json.partial").exists()
    assert results["table"] in proc.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for machines without CUDA")
def test_cuda_without_a_gpu_is_a_one_line_error():
    proc = _run("--quick")
    assert proc.returncode == 2
    assert "--device cuda" in proc.stderr and "use --device cpu" in proc.stderr


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_smoke_run_on_the_gpu(tmp_path):
    out = tmp_path / "bench.json"
    proc = _run("--quick", "--steps", "20", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    _check(json.loads(out.read_text()), "cuda")


@pytest.mark.slow
def test_smoke_run_with_the_compiled_engine(tmp_path):
    """The compiled engine's rows (its first call, the compile, reported apart) run through the same
    path and compute the adjoint engine's costs."""
    out = tmp_path / "bench.json"
    proc = _run("--device", "cpu", "--quick", "--steps", "20", "--methods", "adjoint,compiled", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    for rows in results["training"].values():
        assert rows["compiled"]["first_call_s"] > 0
    assert max(v for k, v in results["agreement"].items() if k.startswith("compiled")) < 1e-5


def test_methods_outside_the_rows_are_refused():
    proc = _run("--device", "cpu", "--quick", "--methods", "adjoint,tpu")
    assert proc.returncode == 2 and "--methods adjoint,tpu" in proc.stderr
