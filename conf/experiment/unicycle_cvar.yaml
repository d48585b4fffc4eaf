# @package _global_
# The paper's System A setting: unicycle, CVaR_0.05, Adam, a longer run.
#   python scripts/train.py experiment=unicycle_cvar
defaults:
  - override /system: unicycle
  - override /risk: cvar
  - override /optimizer: adam

risk:
  alpha: 0.05
algorithm:
  eta: 0.02
  beta: 0.1
  gamma: 0.0
  iterations: 300
scenarios:
  n_paths: 4096
  dtype: float32
logging:
  figure_every: 50
  checkpoint_every: 25
