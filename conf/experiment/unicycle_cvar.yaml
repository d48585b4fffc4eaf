# @package _global_
# The paper's System A setting, as the study trains it (risk-control reproduce): the unicycle,
# CVaR_0.05 and N = 2000 training scenarios. Every other knob is the trainer's default
# (conf/train.yaml and its groups), so the study's policies are what `risk-control train` gives.
#   risk-control train experiment=unicycle_cvar                         # the study's α = 0.05 policy of seed 0
#   risk-control train experiment=unicycle_cvar risk.alpha=1 scenarios.seed=12
defaults:
  - override /system: unicycle
  - override /risk: cvar

risk:
  alpha: 0.05
scenarios:
  n_paths: 2000
