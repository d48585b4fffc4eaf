# @package _global_
# The paper's System B setting, as the study trains it (scripts/reproduce.py): Astrobee, CVaR_0.05,
# N = 4000 scenarios, and only the feedback gain trains (algorithm.eta_feedforward = 0: v stays at
# v_ref). Nothing diverges with v free (algorithm.step_scale=problem, the default, moves it at a
# step relative to its own size), but with v free the CVaR-optimal policy of this cost saves
# c_v∫|v|² and tracking cost at the price of more collisions (about 1.3 % at α = 0.05, against
# 0.2-0.5 % with v at v_ref), so the collision pattern the study checks belongs to the gain-only policy.
#   python scripts/train.py experiment=astrobee_cvar                        # the study's α = 0.05 policy of seed 0
#   python scripts/train.py experiment=astrobee_cvar risk.alpha=1 scenarios.seed=12
defaults:
  - override /system: astrobee
  - override /risk: cvar
  - override /optimizer: adam

risk:
  alpha: 0.05
reference:
  solver: lbfgs         # the study's reference (docs/results.md), until the study reruns on the defaults
algorithm:
  initial_gain: zero    # the study started from the open loop
  step_scale: absolute   # the gain's step in its own units, as tuned (0.1 per entry)
  eta: 0.1
  eta_feedforward: 0.0
  eta_gain: 0.1
  iterations: 1000
  stopping: {window: 50}   # as the study ran (docs/results.md)
  schedule: {name: tail, fraction: 0.2}   # the study's decay (the default is now cosine)
  safeguard: {regrow: 0}
optimizer:
  betas: [0.9, 0.99]
scenarios:
  n_paths: 4000
  dtype: float32
logging:
  figure_every: 200
  checkpoint_every: 50
