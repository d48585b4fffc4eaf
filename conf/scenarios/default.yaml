# The fixed training scenario set: N Brownian paths, each of probability 1/N.
n_paths: 2048         # N (102 paths in the 5 % tail; at 1024 the run ended in a worse local
                      # optimum of the gain at some seeds: docs/training.md §4c)
seed: 0               # path i's noise depends only on (seed, i)
scheme: euler         # euler | milstein (they coincide for additive noise)
dtype: float32        # float32 | float64
device: auto          # cpu | cuda | auto (cuda when available)
