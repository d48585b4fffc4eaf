# The fixed training scenario set: N Brownian paths, each of probability 1/N.
n_paths: 4096         # N (204 paths in the 5 % tail; with 2048, and 1024 more often, some seeds'
                      # Astrobee runs ended in a worse local optimum of the gain: docs/training.md §4c-d)
seed: 0               # path i's noise depends only on (seed, i)
scheme: euler         # euler | milstein (they coincide for additive noise)
dtype: float32        # float32 | float64
device: auto          # cpu | cuda | auto (cuda when available)
