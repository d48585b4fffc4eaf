# @package _global_
# The paper's System B setting: Astrobee free-flyer, CVaR_0.05, Adam, at the values tuned for
# the reproduce study (conf/reproduce.yaml, docs/results.md):
#   python scripts/train.py experiment=astrobee_cvar
# v's U-gradient is ~10^6 and any shared step drifts the free-flyer off its path, so only the
# gain moves (eta_feedforward 0: v stays at v_ref); feedback is priced at c_λ = 10.
defaults:
  - override /system: astrobee
  - override /risk: cvar
  - override /optimizer: adam

system:
  gain_weight: 10.0
risk:
  alpha: 0.05
algorithm:
  eta: 0.1
  eta_feedforward: 0.0
  eta_gain: 0.1
  beta: 0.03
  gamma: 0.0
  iterations: 800
optimizer:
  betas: [0.9, 0.99]
scenarios:
  n_paths: 4000
  seed: 1
  dtype: float32
logging:
  figure_every: 100
  checkpoint_every: 50
