# The fixed training scenario set: N Brownian paths, each of probability 1/N.
n_paths: 1024         # N
seed: 0               # path i's noise depends only on (seed, i)
scheme: euler         # euler | milstein (they coincide for additive noise)
dtype: float32        # float32 | float64
device: auto          # cpu | cuda | auto (cuda when available)
