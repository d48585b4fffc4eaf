"""Evaluate trained policies on fresh paths (SPEC §6).

    python scripts/evaluate.py checkpoint=outputs/train/<day>/<run>            # a run dir or a .pt file
    python scripts/evaluate.py 'checkpoints=[runA,runB,runC]' 'labels=[alpha 1,alpha 0.2,alpha 0.05]'
    python scripts/evaluate.py checkpoint=<run> n_paths=100000 'inflations=[]'

Writes, under outputs/evaluate/<timestamp>_<unique>/: results.json, results.md (one
column per checkpoint, like the paper's Tables 1-2), cost_density.png (densities
overlaid) and trajectories_<label>.png (100 sample paths over the obstacles).
Exit codes: 0 done, 1 bad configuration or checkpoint (one line on stderr), 130 interrupted.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from risk_control import plots
from risk_control.checkpoint import CheckpointError, atomic_write, atomic_write_text, load_checkpoint
from risk_control.config import (ConfigError, build_system, checkpoint_parts, checkpoint_paths, register_resolvers,
                                 resolve_device, resolve_dtype, validate_evaluation)
from risk_control.evaluation import evaluate_policy, inflation_sweep, inflation_table, markdown_table, sample_trajectories

register_resolvers()
SEED_OFFSET = 1_000_003  # default evaluation seed = training seed + this: fresh paths, reproducibly


def _slug(label: str, taken: set[str]) -> str:
    """A file-name-safe form of ``label``, distinct from those already ``taken``."""
    base = re.sub(r"[^\w.=-]+", "_", label).strip("_") or "policy"
    slug, n = base, 1
    while slug in taken:
        n += 1
        slug = f"{base}_{n}"
    taken.add(slug)
    return slug


def _save_figure(path: Path, figure) -> None:
    atomic_write(path, lambda handle: figure.savefig(handle, format="png", dpi=150))


def _load(cfg: DictConfig) -> list[tuple[str, dict, object]]:
    """(label, checkpoint record, parts) for every checkpoint; every check before any simulation."""
    requested = build_system(cfg.system).name if cfg.get("system") else None
    dtype = resolve_dtype(cfg.dtype) if cfg.dtype else None
    device = resolve_device(cfg.device)
    loaded = []
    for i, path in enumerate(checkpoint_paths(cfg)):
        record = load_checkpoint(path)
        if requested is not None and record["system"] != requested:
            raise ConfigError(f"system={requested} does not match checkpoint {record['path']}, "
                              f"which was trained on {record['system']!r}")
        parts = checkpoint_parts(record, dtype=dtype, device=device)
        if cfg.seed is not None and int(cfg.seed) == parts.training_seed:
            raise ConfigError(f"seed={cfg.seed} is the training seed of {record['path']}; evaluation needs fresh "
                              f"paths: pass another seed (or null for {parts.training_seed + SEED_OFFSET})")
        label = str(cfg.labels[i]) if cfg.labels else repr(parts.risk)
        loaded.append((label, record, parts))
    labels = [label for label, _, _ in loaded]
    # Two checkpoints with the same risk measure: tell them apart by their run directory.
    return [(label if labels.count(label) == 1 else f"{label} [{Path(record['path']).parent.parent.name}]",
             record, parts) for label, record, parts in loaded]


def evaluate(cfg: DictConfig) -> dict:
    """Evaluate every checkpoint the config names; write and return the results."""
    validate_evaluation(cfg)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = _load(cfg)
    results, sweeps, report, slugs = {}, {}, {}, set()
    for label, record, parts in entries:
        seed = int(cfg.seed) if cfg.seed is not None else parts.training_seed + SEED_OFFSET
        scheme = cfg.scheme or parts.scheme
        common = dict(seed=seed, chunk_size=int(cfg.chunk_size), risk=parts.risk, scheme=scheme,
                      progress=bool(cfg.progress))
        print(f"evaluating {label} ({record['path']}) on {int(cfg.n_paths):,} fresh paths, seed {seed}",
              file=sys.stderr)
        result = evaluate_policy(parts.system, parts.policy, n_paths=int(cfg.n_paths), **common)
        sweep = (inflation_sweep(parts.system, parts.policy, [float(p) for p in cfg.inflations],
                                 n_paths=int(cfg.inflation_n_paths), keep_costs=False, **common)
                 if len(cfg.inflations) else [])
        results[label], sweeps[label] = result, sweep
        report[label] = {"checkpoint": record["path"], "system": record["system"],
                         "training_iterations": int(record["iteration"]), "training_seed": parts.training_seed,
                         "evaluation": result.to_dict(), "inflation": [r.to_dict() for r in sweep]}
        if int(cfg.n_trajectories) > 0:
            states = sample_trajectories(parts.system, parts.policy, n=int(cfg.n_trajectories), seed=seed,
                                         scheme=scheme)
            _save_figure(out / f"trajectories_{_slug(label, slugs)}.png", plots.trajectories_figure(
                parts.plot_system, states.cpu().double(), reference=parts.policy.reference.cpu().double(),
                title=f"{record['system']}, {label}: {states.shape[1]} fresh paths"))
    costs = {label: r.costs for label, r in results.items()}
    positive = all(bool((c > 0).all()) for c in costs.values())
    _save_figure(out / "cost_density.png", plots.cost_density_figure(
        costs, title=f"cost density on {int(cfg.n_paths):,} fresh paths", log_x=positive))
    table = markdown_table(results)
    markdown = f"# Evaluation on fresh paths\n\n{table}"
    if any(sweeps.values()):
        markdown += f"\n## Collision rate as the obstacles grow\n\n{inflation_table(sweeps)}"
    payload = {"config": OmegaConf.to_container(cfg, resolve=True), "results": report}
    atomic_write_text(out / "results.json", json.dumps(payload, indent=2) + "\n")
    atomic_write_text(out / "results.md", markdown)
    print(markdown)
    print(f"results in {out}: results.json, results.md, cost_density.png, trajectories_*.png")
    return payload


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    try:
        evaluate(cfg)
    except (ConfigError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted: nothing written for the unfinished evaluation", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
