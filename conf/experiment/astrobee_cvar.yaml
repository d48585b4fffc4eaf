# @package _global_
# The paper's System B setting: Astrobee free-flyer, CVaR_0.05, Adam.
#   python scripts/train.py experiment=astrobee_cvar
# Stiff obstacle penalties need small steps (SPEC §5), hence η below the unicycle's.
defaults:
  - override /system: astrobee
  - override /risk: cvar
  - override /optimizer: adam

risk:
  alpha: 0.05
algorithm:
  eta: 0.005
  beta: 1.0
  gamma: 0.0
  iterations: 300
scenarios:
  n_paths: 4096
  dtype: float32
reference:
  iterations: 200
logging:
  figure_every: 50
  checkpoint_every: 25
