# @package _global_
# A tiny study for tests/test_reproduce.py (well under a minute): short horizons, few paths.
size: test
training_seeds: [11, 12]
inflations: [0.0, 0.1]
evaluation: {n_trajectories: 10, chunk_size: 4096}
progress: false
unicycle:
  train: [system.steps=40, reference.iterations=20, scenarios.n_paths=64, algorithm.iterations=6]
  retrain: [algorithm.iterations=2]
  gammas: [0.0, eps, 1.0e-2]
  n_eval: 2000
  inflation_n_eval: 500
astrobee:
  train: [system.steps=40, reference.iterations=20, scenarios.n_paths=64, algorithm.iterations=6]
  retrain: [algorithm.iterations=2]
  gammas: [0.0, eps, 1.0e-2]
  n_eval: 2000
  inflation_n_eval: 500
