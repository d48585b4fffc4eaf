"""The evaluation driver: every checkpoint a config (conf/evaluate.yaml) names, on fresh paths.

:func:`evaluate` loads each checkpoint (every check before any simulation), simulates
``n_paths`` fresh paths per policy (and ``inflation_n_paths`` per obstacle inflation), and
writes under ``output_dir``: results.json, results.md (one column per checkpoint, like the
paper's Tables 1-2), cost_density.png and trajectories_<label>.png. With ``requirement=ε`` (by
default, for a checkpoint trained under ``constraint=collision``, its own ε) each policy is also
certified against "P(collision) <= ε": the exact one-sided Clopper–Pearson upper
bound on its collision probability, and whether it is at most ε (met) at 95 %. Every file is written
atomically at the end, so a stopped evaluation leaves none half-written; run again (the fresh
paths are keyed by seed and path index) it gives the same result.

Every checkpoint keeps its own result: labels that collide (two runs of one risk measure, or
two sweeps' jobs of one name) are told apart by where the checkpoint is
(:func:`unique_labels`), and a checkpoint named twice (a run and its file, a sweep and one of
its jobs) is refused in one line before anything is loaded.

Under ``torchrun --nproc_per_node=K`` each process simulates a contiguous shard of the fresh
paths; collision counts are all-reduced (exactly the single-process counts) and the costs
gathered for the statistics; rank 0 writes. The command line is ``risk-control evaluate``
(risk_control/cli/commands.py).
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from .. import figures as plots
from ..config import registry
from ..config.builders import CheckpointParts, build_system, checkpoint_parts, resolve_device, resolve_dtype
from ..config.compose import check_evaluation_memory, checkpoint_paths, validate_evaluation
from ..config.schema import MIN_EVALUATION_PATHS
from ..errors import ConfigError
from ..evaluation import (
    SEED_OFFSET,
    TAIL_ALPHA,
    certify,
    closest_quantiles,
    evaluate_policy,
    format_collision,
    inflation_table,
    markdown_table,
    requirement_table,
    sample_trajectories,
    summary_fields,
    tail_trajectories,
)
from ..io.atomic import atomic_write, atomic_write_text
from ..io.checkpoint import load_checkpoint, resolve_checkpoint_path, run_directory
from ..io.run_folder import file_log, make_run_dir
from ..risk import DEFAULT_TIMEOUT_S, Communicator

__all__ = ["evaluate"]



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


def _load(cfg: DictConfig, progress: bool = False) -> list[tuple[str, CheckpointParts]]:
    """(label, parts) for every checkpoint; every check before any simulation (with ``progress``,
    a bar on stderr while two or more are read and checked)."""
    requested = build_system(cfg.system).name if cfg.get("system") else None
    if cfg.get("policy"):  # the user's own feedback class, named by the command's own config
        registry.admit("feedback", cfg.policy)
    dtype = resolve_dtype(cfg.dtype) if cfg.dtype else None
    device = resolve_device(cfg.device)
    loaded = []
    paths = checkpoint_paths(cfg)
    _refuse_duplicates(paths)
    bar = tqdm(paths, desc="reading checkpoints", unit="file", file=sys.stderr, leave=False,
               disable=not progress or len(paths) < 2)
    for i, path in enumerate(bar):
        parts = checkpoint_parts(load_checkpoint(path), dtype=dtype, device=device)
        record = parts.checkpoint
        if requested is not None and record.system != requested:
            raise ConfigError(f"system={requested} does not match checkpoint {record.path}, "
                              f"which was trained on {record.system!r}")
        for key, chunk_key in (("n_paths", "chunk_size"), ("inflation_n_paths", "chunk_size")):
            check_evaluation_memory(int(cfg[key]), int(cfg.chunk_size), parts.system, key=key, chunk_key=chunk_key,
                                    feedback=parts.policy.feedback,
                                    n_trajectories=int(cfg.n_trajectories) if key == "n_paths" else 0)
        if cfg.seed is not None and int(cfg.seed) == parts.training_seed:
            raise ConfigError(f"seed={cfg.seed} is the training seed of {record.path}; evaluation needs fresh "
                              f"paths: pass another seed (or null for {parts.training_seed + SEED_OFFSET})")
        label = str(cfg.labels[i]) if cfg.labels else repr(parts.risk)
        loaded.append((label, parts))
    labels = unique_labels([label for label, _ in loaded], [parts.checkpoint.path for _, parts in loaded])
    return [(label, parts) for label, (_, parts) in zip(labels, loaded)]


def _refuse_duplicates(paths: list[str]) -> None:
    """One line when two entries (a file, a run, a sweep's job) are the same checkpoint file:
    it would be evaluated twice under two labels, or one result would hide the other."""
    seen: dict[str, int] = {}
    for i, path in enumerate(paths):
        file = os.path.realpath(resolve_checkpoint_path(path))
        if file in seen:
            j = seen[file]
            same = f"{paths[j]} and {path} are" if paths[j] != path else f"{path} is"
            raise ConfigError(f"checkpoints: {same} the same checkpoint {file} (entries {j + 1} and {i + 1}); "
                              "name each checkpoint once")
        seen[file] = i


def _where(file: str, depth: int, with_file: bool) -> str:
    """The last ``depth`` folders of a checkpoint's run (``<sweep>/<job>``), with its file name when asked."""
    path = Path(os.path.abspath(file))
    run = run_directory(path) or path.parent
    name = "/".join(run.parts[-depth:]) if depth < len(run.parts) else str(run)
    return f"{name}/{path.name}" if with_file else name


def unique_labels(labels: list[str], files: list[str]) -> list[str]:
    """The labels, each colliding one told apart by where its checkpoint is: its run folder's name
    (``CVaR(alpha=0.05) [0_unicycle_cvar0.05]``), then as many folders above it as it takes, so that
    a job of sweep A and the same-named job of sweep B get their sweep's name
    (``[sweepA/0_unicycle_cvar0.05]``), then the file's name (last.pt and final.pt of one run).
    Every result keeps its own entry in results.json and its own column."""
    out = list(labels)
    for label in dict.fromkeys(labels):
        group = [i for i, other in enumerate(labels) if other == label]
        if len(group) == 1:
            continue
        deepest = max(len(Path(os.path.abspath(files[i])).parts) for i in group)
        for with_file, depth in [(w, d) for w in (False, True) for d in range(1, deepest + 1)]:
            names = [_where(files[i], depth, with_file) for i in group]
            if len(set(names)) == len(names):
                break
        for i, name in zip(group, names):
            out[i] = f"{label} [{name}]"
    if len(set(out)) != len(out):  # a given label equal to another's disambiguated one
        counts: dict[str, int] = {}
        for i, label in enumerate(out):
            counts[label] = counts.get(label, 0) + 1
            if counts[label] > 1:
                out[i] = f"{label} ({counts[label]})"
    return out


def _evaluate_paths(comm: Communicator, system, policy, *, n_paths: int, keep_costs: bool = True,
                    closest: bool = False, **common):
    """``evaluate_policy`` over paths 0..n_paths-1; under torchrun each rank simulates its shard.

    The collision count is all-reduced and the costs gathered, so every statistic is over all
    n_paths. The gathered costs are evaluate_policy's float32 copies: exact for a float32 run,
    rounded to float32 (the statistics to ~1e-7 relative) for a float64 one.
    """
    if not comm.distributed:
        return evaluate_policy(system, policy, n_paths=n_paths, keep_costs=keep_costs, closest=closest, **common)
    start, stop = comm.shard(n_paths)
    # the ranks share the machine's cores already: each simulates on one worker of its own
    local = evaluate_policy(system, policy, n_paths=stop - start, start=start, keep_costs=True, workers=1,
                            closest=closest, **common)
    collisions = int(comm.all_reduce_sum_(torch.tensor([local.collisions], device=comm.device))[0])
    costs = comm.all_gather(local.costs.to(comm.device)).to("cpu", torch.float64)
    wall = float(comm.all_reduce_max(torch.tensor([local.wall_time_s], dtype=torch.float64, device=comm.device))[0])
    nearest = None if local.closest_values is None else \
        comm.all_gather(local.closest_values.to(comm.device)).to("cpu", torch.float64)
    return dataclasses.replace(
        local, n_paths=n_paths, start=0, wall_time_s=wall, costs=costs.float() if keep_costs else None,
        closest=None if nearest is None else closest_quantiles(nearest), closest_values=nearest,
        **summary_fields(costs, collisions, common["risk"], local.collision_rate.confidence))


def _trajectories(parts, result, label: str, system_name: str, n: int, seed: int, scheme: str):
    """A light sample of ``n`` fresh paths, the costliest of the α-tail on top, collisions marked."""
    sample = sample_trajectories(parts.system, parts.policy, n=n, seed=seed, scheme=scheme)
    tail, tail_label = tail_trajectories(parts.system, parts.policy, result.costs, seed=seed, scheme=scheme)
    rate = format_collision(result.collision_rate)
    return plots.trajectories_figure(
        parts.plot_system, sample.cpu().double(), reference=parts.policy.reference.cpu().double(),
        tail=tail.cpu().double(), tail_label=tail_label,
        title=f"{system_name}, {label}: collisions {rate} on {result.n_paths:,} fresh paths")


def _by_system(entries: list[tuple[str, CheckpointParts]]) -> dict[str, dict[str, CheckpointParts]]:
    """The loaded checkpoints, label → parts, grouped by system (one policy figure per system: same shapes)."""
    groups: dict[str, dict[str, CheckpointParts]] = {}
    for label, parts in entries:
        groups.setdefault(parts.checkpoint.system, {})[label] = parts
    return groups


def _requirement(cfg: DictConfig, record) -> float | None:
    """The ε to certify: ``requirement=`` if given, else the checkpoint's own chance constraint's
    (``constraint.probability`` of a run trained under one), else none."""
    if cfg.get("requirement") is not None:
        return float(cfg.requirement)
    trained = OmegaConf.select(record.settings, "constraint.probability", default=None)
    return None if trained is None else float(trained)


def evaluate(cfg: DictConfig) -> dict:
    """Evaluate every checkpoint the config names; write (rank 0) and return the results."""
    validate_evaluation(cfg)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    # before _load: under torchrun with CUDA it makes "cuda" mean this rank's GPU
    with Communicator.from_env(timeout_s=float(OmegaConf.select(cfg, "distributed.timeout_s",
                                                                default=DEFAULT_TIMEOUT_S)),
                               device=str(cfg.device)) as comm:
        return _evaluate_all(cfg, comm)


def _evaluate_all(cfg: DictConfig, comm: Communicator) -> dict:
    for key in ("n_paths", "inflation_n_paths"):
        if int(cfg[key]) // comm.world_size < MIN_EVALUATION_PATHS:
            raise ConfigError(f"{key}={cfg[key]} gives {int(cfg[key]) // comm.world_size} paths to some of the "
                              f"{comm.world_size} processes; expected at least {MIN_EVALUATION_PATHS} each")
    out = Path(cfg.output_dir)
    if comm.is_main:
        make_run_dir(out, "output_dir")
    entries = _load(cfg, progress=bool(cfg.progress) and comm.is_main)
    results, sweeps, report, slugs, certificates = {}, {}, {}, set(), {}
    for label, parts in entries:
        record = parts.checkpoint
        seed = int(cfg.seed) if cfg.seed is not None else parts.training_seed + SEED_OFFSET
        scheme = cfg.scheme or parts.scheme
        common = dict(seed=seed, chunk_size=int(cfg.chunk_size), risk=parts.risk, scheme=scheme,
                      progress=bool(cfg.progress) and comm.is_main)
        if comm.is_main:
            line = f"evaluating {label} ({record.path}) on {int(cfg.n_paths):,} fresh paths, seed {seed}"
            print(line, file=sys.stderr)
            file_log(line)
        result = _evaluate_paths(comm, parts.system, parts.policy, n_paths=int(cfg.n_paths),
                                 closest=bool(cfg.get("closest", True)), **common)
        # as inflation_sweep, shard by shard: the same noise at every inflation
        sweep = [_evaluate_paths(comm, parts.system.inflated(p),
                                 parts.policy, n_paths=int(cfg.inflation_n_paths), keep_costs=False, **common)
                 for p in cfg.inflations]
        results[label], sweeps[label] = result, sweep
        report[label] = {"checkpoint": record.path, "system": record.system,
                         "training_iterations": record.iteration, "training_seed": parts.training_seed,
                         "evaluation": result.to_dict(), "inflation": [r.to_dict() for r in sweep]}
        requirement = _requirement(cfg, record)
        if requirement is not None:
            certificate = certify(result.collisions, result.n_paths, requirement, result.collision_rate.confidence)
            certificates[label] = certificate
            report[label]["requirement"] = certificate.to_dict()
            if comm.is_main:
                print(f"{label}: {certificate.line()}", file=sys.stderr)
                file_log(f"{label}: {certificate.line()}")
        if int(cfg.n_trajectories) > 0 and comm.is_main:
            _save_figure(out / f"trajectories_{_slug(label, slugs)}.png",
                         _trajectories(parts, result, label, record.system, int(cfg.n_trajectories), seed, scheme))
    payload = {"config": OmegaConf.to_container(cfg, resolve=True), "results": report}
    if not comm.is_main:
        return payload
    costs = {label: r.costs for label, r in results.items()}
    positive = all(bool((c > 0).all()) for c in costs.values())
    _save_figure(out / "cost_density.png", plots.cost_density_figure(
        costs, title=f"cost density on {int(cfg.n_paths):,} fresh paths", log_x=positive))
    if positive:
        _save_figure(out / "cost_tail.png", plots.cost_tail_figure(
            costs, alpha=TAIL_ALPHA, title=f"the cost's tail on {int(cfg.n_paths):,} fresh paths"))
    for system_name, group in _by_system(entries).items():
        first = next(iter(group.values()))
        policies = {label: parts.policy for label, parts in group.items()}
        names = dict(control_names=first.system.control_names, state_names=first.system.state_names)
        _save_figure(out / f"policy_{system_name}.png", plots.policy_figure(
            policies, first.system.horizon, v_ref=first.checkpoint.reference["feedforward"], **names,
            title=f"{system_name}: the learned feedforward and gain"))
        _save_figure(out / f"gain_{system_name}.png", plots.gain_figure(
            policies, first.system.horizon, **names, title=f"{system_name}: the feedback gain along the path"))
    table = markdown_table(results)
    markdown = f"# Evaluation on {int(cfg.n_paths):,} fresh paths per policy\n\n{table}"
    if any(sweeps.values()):
        n_inflation = int(cfg.inflation_n_paths)
        fewer = (f"; fewer than the {int(cfg.n_paths):,} above, so its +0% row differs from that table within the "
                 "intervals" if n_inflation < int(cfg.n_paths) else "")
        markdown += (f"\n## Collision rate as the obstacles grow\n\nOn {n_inflation:,} fresh paths per policy and "
                     f"inflation (the same paths at every inflation{fewer}).\n\n{inflation_table(sweeps)}")
    if certificates:
        markdown += "\n" + requirement_table(certificates)
    atomic_write_text(out / "results.json", json.dumps(payload, indent=2) + "\n")
    atomic_write_text(out / "results.md", markdown)
    print(markdown)
    done = (f"results in {out}: results.json, results.md, cost_tail.png, cost_density.png, policy_*.png, gain_*.png, "
            "trajectories_*.png")
    print(done)
    file_log(done)
    return payload
