# @package _global_
# The paper's System B setting, as the study trains it (risk-control reproduce): Astrobee,
# CVaR_0.05 and N = 4000 training scenarios. Every other knob is the trainer's default
# (conf/train.yaml and its groups), so the study's policies are what `risk-control train` gives.
#   risk-control train experiment=astrobee_cvar                         # the study's α = 0.05 policy of seed 0
#   risk-control train experiment=astrobee_cvar risk.alpha=1 scenarios.seed=12
defaults:
  - override /system: astrobee
  - override /risk: cvar

risk:
  alpha: 0.05
scenarios:
  n_paths: 4000
