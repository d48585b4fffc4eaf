"""The GPU benchmark: one device's training and evaluation rates, against torchsde and a plain loop.

    python benchmarks/benchmark_gpu.py --out outputs/benchmark_gpu.json   # on a CUDA machine (a few minutes)
    python benchmarks/benchmark_gpu.py --device cpu --quick               # a smoke run of the same code here

The problem is benchmarks/benchmark.py's (Astrobee, S = 200, float32, a tracking policy with a
nonzero gain, non-uniform weights), moved to the device. Each figure is timed after a warm-up,
with CUDA events on a GPU (the wall clock elsewhere), over ``--repeats`` rounds, and reported as
min / median / max:

- training: one forward + backward gradient of the weighted mean cost for N = 10^3, 10^5 and
  10^6 paths: the adjoint engine, the compiled engine (torch.compile'd blocks of steps: Triton
  kernels on a GPU; its compile is the warm-up call, reported apart), simulate + autograd,
  torchsde.sdeint (when installed) and the plain autograd loop, each with its peak device
  memory; a method that runs out of memory is reported as such and the run goes on;
- evaluation: ``evaluate_policy`` on 10^7 fresh paths (noise, costs, collisions and the
  statistics), the plain loop without autograd on the same paths, and the noise alone.

Every method's training costs are checked against the adjoint engine's first.
The target on an H100-class GPU: the 10^6-path gradient in at most 0.25 s.
"""
from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import statistics
import sys
import time
from typing import Callable

import torch

from benchmark import EVAL_SEED, TRAIN_SEED, eval_pass, make_problem, make_weights, train_step
from risk_control.io.atomic import atomic_write_text
from risk_control.evaluation import evaluate_policy
from risk_control.simulation import NoiseSource

TRAINING = ("adjoint", "compiled", "autograd", "torchsde", "plain")


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(call: Callable[[], object], device: torch.device, repeats: int) -> dict:
    """Seconds per call after one warm-up call: min / median / max and every round."""
    call()
    synchronize(device)
    seconds = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            call()
            end.record()
            end.synchronize()
            seconds.append(start.elapsed_time(end) / 1e3)
        else:
            began = time.perf_counter()
            call()
            seconds.append(time.perf_counter() - began)
    return {"min": min(seconds), "median": statistics.median(seconds), "max": max(seconds), "all": seconds}


def peak_memory(call: Callable[[], object], device: torch.device) -> int | None:
    """Peak device bytes that one call allocates beyond what was allocated before it (None on a CPU)."""
    if device.type != "cuda":
        return None
    synchronize(device)
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    call()
    synchronize(device)
    return torch.cuda.max_memory_allocated(device) - before


def guarded(measure: Callable[[], dict], device: torch.device) -> dict:
    """``measure()``, or {"error": "out of memory"} where the device runs out of it."""
    try:
        return measure()
    except torch.OutOfMemoryError:
        if device.type == "cuda":
            torch.cuda.empty_cache()
        return {"error": "out of memory"}


def training_rows(system, policy, n_paths: int, methods: list[str], device: torch.device, repeats: int,
                  agreement: dict) -> dict:
    """Each method's timed training step on the same n_paths increments and weights (freed on
    return); its costs' largest relative difference from the adjoint engine's goes into ``agreement``."""
    noise = NoiseSource.for_system(system, TRAIN_SEED).increments(0, n_paths, dtype=system.dtype, device=device)
    weights = make_weights(n_paths).to(device)
    reference = train_step("adjoint", system, policy, noise, weights)
    rows = {}
    for method in methods:
        step = lambda method=method: train_step(method, system, policy, noise, weights)  # noqa: E731

        def measure(step=step, method=method):
            first = None
            if method != "adjoint":
                began = time.perf_counter()
                costs = step()   # the compiled engine's compile, for this N
                synchronize(device)
                first = time.perf_counter() - began
                agreement[f"{method}@{n_paths}"] = float(((costs - reference).abs() / reference.abs()).max())
            return {"seconds": timed(step, device, repeats), "peak_bytes": peak_memory(step, device),
                    "first_call_s": first}

        rows[method] = guarded(measure, device)
        print(f"training N={n_paths} {method}: {_brief(rows[method])}", flush=True)
    return rows


def run(device: torch.device, sizes: tuple[int, ...], eval_paths: int, eval_chunk: int, steps: int,
        repeats: int, chosen: tuple[str, ...] = TRAINING) -> dict:
    system, policy = make_problem(steps)
    system, policy = system.to(device), policy.to(device)
    methods = [m for m in chosen if m != "torchsde" or importlib.util.find_spec("torchsde") is not None]
    results = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
               "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
               "torch": torch.__version__, "steps": steps, "repeats": repeats, "training": {},
               "agreement": {}, "skipped": [m for m in chosen if m not in methods]}
    for n_paths in sizes:
        results["training"][str(n_paths)] = training_rows(system, policy, n_paths, methods, device, repeats,
                                                          results["agreement"])
    evaluation = {
        "project": lambda: evaluate_policy(system, policy, n_paths=eval_paths, seed=EVAL_SEED, chunk_size=eval_chunk,
                                           keep_costs=False).collision_rate,
        "plain": lambda: eval_pass("plain", system, policy, eval_paths, eval_chunk),
        "noise": lambda: eval_pass("noise", system, policy, eval_paths, eval_chunk),
    }
    results["evaluation"] = {"paths": eval_paths, "chunk": eval_chunk, "methods": {}}
    for name, call in evaluation.items():
        row = guarded(lambda call=call: {"seconds": timed(call, device, max(1, repeats // 2)),
                                         "peak_bytes": peak_memory(call, device)}, device)
        results["evaluation"]["methods"][name] = row
        print(f"evaluation {name}: {_brief(row)}", flush=True)
    return results


def _brief(row: dict) -> str:
    if "error" in row:
        return row["error"]
    s = row["seconds"]
    memory = "" if row["peak_bytes"] is None else f", peak {row['peak_bytes'] / 2**30:.2f} GiB"
    first = "" if row.get("first_call_s") is None else f", first call {row['first_call_s']:.1f} s"
    return f"{s['min']:.4f} / {s['median']:.4f} / {s['max']:.4f} s (min / median / max){memory}{first}"


def table(results: dict) -> str:
    """A markdown table: each figure's median seconds, its spread, the rate and the ratios."""
    lines = [f"{results['device']}, torch {results['torch']}, S = {results['steps']}, {results['date']}, "
             f"{results['repeats']} rounds", "",
             "| figure | median s (min–max) | M sample-steps/s | vs plain | vs torchsde | peak GiB |",
             "|---|---|---|---|---|---|"]

    def rows(group: dict, paths: int, label: str) -> None:
        medians = {m: r["seconds"]["median"] for m, r in group.items() if "error" not in r}
        for method, row in group.items():
            if "error" in row:
                lines.append(f"| {label} {method} | {row['error']} | | | | |")
                continue
            s = row["seconds"]
            ratio = {b: (f"{medians[b] / s['median']:.1f}×" if b in medians and method not in (b, "noise") else "—")
                     for b in ("plain", "torchsde")}
            memory = "—" if row["peak_bytes"] is None else f"{row['peak_bytes'] / 2**30:.2f}"
            lines.append(f"| {label} {method} | {s['median']:.4f} ({s['min']:.4f}–{s['max']:.4f}) | "
                         f"{paths * results['steps'] / s['median'] / 1e6:.3g} | {ratio['plain']} | "
                         f"{ratio['torchsde']} | {memory} |")

    for n_paths, group in results["training"].items():
        rows(group, int(n_paths), f"training N = {int(n_paths):.0e}")
    rows(results["evaluation"]["methods"], results["evaluation"]["paths"],
         f"evaluation N = {results['evaluation']['paths']:.0e}")
    if results["skipped"]:
        lines.append(f"\nnot installed, so not measured: {', '.join(results['skipped'])}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda", help="cuda (default), cuda:1, or cpu for a smoke run")
    parser.add_argument("--quick", action="store_true", help="small sizes and 2 rounds: a smoke run")
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds per training figure (default 5)")
    parser.add_argument("--steps", type=int, default=None, help="time steps (default 200; quick 50)")
    parser.add_argument("--out", default=None, help="write the results and the table as JSON here")
    parser.add_argument("--methods", default=",".join(TRAINING),
                        help=f"the training rows, comma-separated (default: all of {', '.join(TRAINING)})")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this torch ({torch.__version__}) sees no CUDA device; "
                     "use --device cpu for a smoke run")
    chosen = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if "adjoint" not in chosen or any(m not in TRAINING for m in chosen):
        parser.error(f"--methods {args.methods}: expected a comma-separated subset of {', '.join(TRAINING)} "
                     "that includes adjoint (the reference every row is checked against)")
    if args.repeats is not None and args.repeats < 1:
        parser.error(f"--repeats {args.repeats}: expected a positive integer")
    sizes, eval_paths, eval_chunk = ((2000, 8000), 40_000, 16_384) if args.quick else \
        ((10**3, 10**5, 10**6), 10**7, 2**20)
    steps = args.steps or (50 if args.quick else 200)
    results = run(device, sizes, eval_paths, eval_chunk, steps, args.repeats or (2 if args.quick else 5), chosen)
    results["table"] = table(results)
    print(results["table"])
    print("cost agreement with the adjoint engine (max relative):",
          ", ".join(f"{k} {v:.1e}" for k, v in results["agreement"].items()) or "—")
    if args.out:  # atomically, its folder made if missing
        atomic_write_text(args.out, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
