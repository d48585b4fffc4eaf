# @package _global_
# A tiny study for tests/test_reproduce.py (well under a minute): short horizons, few paths.
size: test
inflations: [0.0, 0.1]
evaluation: {n_trajectories: 10, chunk_size: 4096}
progress: false
unicycle:
  system: {steps: 40}
  reference: {iterations: 20}
  n_paths: 64
  iterations: 6
  gammas: [0.0, eps, 1.0e-2]
  retrain_iterations: 2
  n_eval: 2000
  inflation_n_eval: 500
astrobee:
  system: {steps: 40}
  reference: {iterations: 20}
  n_paths: 64
  iterations: 6
  lr_gain: 0.01               # the short grid (S = 40) is stiffer than the full one
  gammas: [0.0, eps, 1.0e-2]
  retrain_iterations: 2
  n_eval: 2000
  inflation_n_eval: 500
