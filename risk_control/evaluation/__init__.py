"""Evaluation: a trained policy measured on fresh paths, with confidence intervals.

:mod:`.paths` simulates the fresh paths and keeps their costs, :mod:`.statistics` turns costs
and collision counts into intervals and quantiles, :mod:`.tables` prints them. The layer sits
above the algorithms and below the figures, files, configs and the trainer: it may import the
engines, the simulation, the risk measures, the policy and the systems, nothing above them. Its public names are
re-exported here, so ``from risk_control.evaluation import evaluate_policy`` works.
"""
from .paths import (SEED_OFFSET, TAIL_ALPHA, TAIL_LIMIT, EvaluationResult, chunk_rollouts, default_workers,
                    evaluate_policy, inflation_sweep, sample_trajectories, simulation_threads, tail_indices,
                    tail_trajectories)
from .statistics import (CLOSEST_QUANTILES, QUANTILES, Certificate, Interval, as_count, certify, closest_quantiles,
                         collision_interval, collision_upper_bound, mean_interval, quantiles, risk_interval,
                         student_t_quantile, summary_fields)
from .tables import (TABLE_ROWS, format_collision, format_interval, inflation_table, markdown, markdown_table,
                     requirement_table)

__all__ = ["SEED_OFFSET", "EvaluationResult", "chunk_rollouts", "default_workers", "evaluate_policy", "inflation_sweep",
           "sample_trajectories", "simulation_threads",
           "TAIL_ALPHA", "TAIL_LIMIT", "tail_indices", "tail_trajectories",
           "CLOSEST_QUANTILES", "closest_quantiles", "QUANTILES", "Interval", "Certificate", "as_count", "certify",
           "collision_interval",
           "collision_upper_bound", "mean_interval", "quantiles", "risk_interval",
           "student_t_quantile", "summary_fields",
           "TABLE_ROWS", "format_collision", "format_interval", "inflation_table", "markdown", "markdown_table",
           "requirement_table"]
