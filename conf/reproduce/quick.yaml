# @package _global_
# The same pipeline at a small size (under 2 minutes on an idle 2-core machine, jobs=2):
#   python scripts/reproduce.py reproduce=quick
# A 100-step grid, 256 training paths and 30 iterations per run: its numbers are too few and
# too short-trained for the checks to mean much; it shows that every stage runs and what the
# outputs look like.
size: quick
training_seeds: [11, 12]
inflations: [0.0, 0.1]
unicycle:
  train: [system.steps=100, scenarios.n_paths=256, algorithm.iterations=30]
  retrain: [algorithm.iterations=5]
  n_eval: 20000
  inflation_n_eval: 5000
astrobee:
  train: [system.steps=100, scenarios.n_paths=256, algorithm.iterations=30]
  retrain: [algorithm.iterations=5]
  n_eval: 20000
  inflation_n_eval: 5000
