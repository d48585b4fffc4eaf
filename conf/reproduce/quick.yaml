# @package _global_
# The same pipeline at a small size (about 70 s on an idle 2-core machine, jobs=2):
#   python scripts/reproduce.py reproduce=quick
# Its numbers are too few and too short-trained for the checks to mean much; it shows that
# every stage runs and what the outputs look like.
size: quick
unicycle:
  n_paths: 256
  iterations: 80
  gammas: [0.0, eps, 2.0e-2]
  retrain_iterations: 10
  n_eval: 20000
  inflation_n_eval: 5000
astrobee:
  n_paths: 256
  iterations: 80
  gammas: [0.0, eps, 2.0e-2]
  retrain_iterations: 10
  n_eval: 20000
  inflation_n_eval: 5000
