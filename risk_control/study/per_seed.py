"""Every stage of one system at one training seed, in two shares that two workers can run at once.

:func:`study_stages` runs (or, finished before, reads) one share's trainings, evaluations,
inflation sweeps and retrainings through :class:`~risk_control.study.stages.SystemRun`;
:func:`study_system` runs both shares and gathers them into the :class:`SystemOutcome` the
report reads. :mod:`.reproduce` schedules the shares of every (system, seed).
"""
from __future__ import annotations

import torch

from ..evaluation import sample_trajectories, tail_trajectories
from .outcome import SystemOutcome, alpha_label
from .stages import SystemRun, key_of

__all__ = ["SHARES", "study_stages", "study_system"]

# A (system, seed)'s stages in two shares that need nothing of each other, so that two workers
# can run them at once: the α policies with their inflation sweeps and retrainings (Table 1-2),
# and the rest (Fig. 1's γ variants, the baselines).
SHARES = ("alphas", "others")


def _trainings(run: SystemRun, share: str) -> list[tuple[str, float, float]]:
    """(method, α, γ) of the policies one share trains, in order of importance."""
    c = run.c
    if share == "alphas":
        return [("gda", a, 0.0) for a in c.alphas]
    with_gammas = run.seed in c.training_seeds[:c.gamma_seeds]  # Fig. 1's γ variants: the first seeds only
    return [("gda", c.gamma_alpha, g) for g in run.gammas if g != 0 and with_gammas] + \
           [(m, c.baseline_alpha, 0.0) for m in ("ru", "exact")]


def study_stages(run: SystemRun, share: str, o: SystemOutcome | None = None) -> None:
    """One share's stages (:data:`SHARES`), each trained or evaluated once and left on disk (or,
    finished before, read back), what a worker runs; with an outcome ``o``, also recorded in it."""
    c, s = run.c, run.s
    for method, alpha, gamma in _trainings(run, share):
        key = key_of(method, alpha, gamma)
        policy, record = run.train(method, alpha, gamma)
        evaluation = run.evaluate(key, policy, alpha, keep_costs=method == "gda" and gamma == 0)
        if o is not None:
            o.trainings[key], o.evaluations[key] = record, evaluation
            o.labels[key] = f"{method.upper() if method != 'exact' else 'exact max'} {alpha_label(alpha)}" + \
                (f" γ={gamma:.3g}" if gamma else "")
        if share != "alphas":
            continue
        label = alpha_label(alpha)
        fixed, retrained = run.sweep(key, policy, alpha), []
        for p in c.inflations:
            rkey = key_of("gda", alpha, inflation=p)
            again, record = run.train("gda", alpha, inflation=p, warm=key)
            retrained.append(run.evaluate(rkey, again, alpha, inflation=p, n_paths=s.inflation_n_eval))
            if o is not None:
                o.trainings[rkey] = record
        if o is not None:
            o.policies[label], o.fixed[label], o.retrained[label] = policy, fixed, retrained


def study_system(run: SystemRun) -> SystemOutcome:
    """Every stage of one system at one training seed (Table 1 first), run here or read back from
    a worker's files, as one outcome."""
    c, s = run.c, run.s
    o = SystemOutcome(name=s.name, plot_system=run.plot_system, alphas=c.alphas, baseline_alpha=c.baseline_alpha,
                      reference={k: v for k, v in run.reference.items() if not isinstance(v, torch.Tensor)},
                      reference_states=run.reference["states"], seed=run.seed,
                      settings={"n_paths": int(run.cfg.scenarios.n_paths),
                                "iterations": int(run.cfg.algorithm.iterations),
                                "gamma_alpha": c.gamma_alpha, "retrain": list(s.retrain),
                                "beta": float(run.cfg.algorithm.beta)})
    o.labels["open_loop"] = "open loop"
    o.evaluations["open_loop"] = run.evaluate_open_loop()
    for share in SHARES:
        study_stages(run, share, o)
    with_gammas = run.seed in c.training_seeds[:c.gamma_seeds]
    o.gamma_keys = {g: key_of("gda", c.gamma_alpha, g) for g in run.gammas if with_gammas or g == 0}
    smallest, policy = key_of("gda", c.alphas[-1]), o.policies[alpha_label(c.alphas[-1])]
    o.trajectories = sample_trajectories(run.system, policy, n=c.n_trajectories, seed=c.eval_seed, scheme=run.scheme)
    o.tail, o.tail_label = tail_trajectories(run.system, policy, o.evaluations[smallest].costs,
                                             seed=c.eval_seed, scheme=run.scheme)
    o.reference_feedforward = run.reference["feedforward"]
    return o
