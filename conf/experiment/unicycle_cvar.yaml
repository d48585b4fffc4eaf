# @package _global_
# The paper's System A setting, as the study trains it (scripts/reproduce.py): unicycle, CVaR_0.05,
# N = 2000 scenarios, and the steps the study was run with: the library's defaults of that time
# (η = 0.05, a 50-iteration stopping window, no regrowth of a shrunk step), pinned here so that the
# preset keeps giving the published policies (docs/results.md) while the defaults move on.
#   python scripts/train.py experiment=unicycle_cvar                      # the study's α = 0.05 policy of seed 0
#   python scripts/train.py experiment=unicycle_cvar risk.alpha=1 scenarios.seed=12
defaults:
  - override /system: unicycle
  - override /risk: cvar
  - override /optimizer: adam

risk:
  alpha: 0.05
reference:
  solver: lbfgs         # the study's reference (docs/results.md), until the study reruns on the defaults
algorithm:
  initial_gain: zero    # the study started from the open loop
  eta: 0.05
  stopping: {window: 50}
  schedule: {name: tail, fraction: 0.2}   # the study's decay (the default is now cosine)
  safeguard: {regrow: 0}
optimizer:
  betas: [0.9, 0.99]
scenarios:
  n_paths: 2000
  dtype: float32
logging:
  figure_every: 200
  checkpoint_every: 50
