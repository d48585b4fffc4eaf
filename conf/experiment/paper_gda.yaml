# @package _global_
# The paper's plain update rules and nothing else (risk_control/algorithms/gda.py states them):
# a constant SGD step η in the units of v and Λ, the absolute ζ step β, the last iterate, no
# schedule, no safeguard, no stopping rule. Gradients in U are large (hundreds), so η is small.
#   python scripts/train.py experiment=paper_gda system=unicycle algorithm.eta=1e-4
defaults:
  - override /optimizer: sgd

algorithm:
  eta: 1.0e-4
  step_scale: absolute
  beta_scale: absolute
  schedule: {name: constant, fraction: 0.0}
  selection: last
  stopping: {window: 0, rtol: 1.0e-3}
  safeguard: {tolerance: 1.0e+300, shrink: 0.5, max_recoveries: 0}   # only a non-finite number stops it
