# Evaluation on fresh paths: python scripts/evaluate.py checkpoint=<file or run dir>
#   several: python scripts/evaluate.py 'checkpoints=[runA,runB,runC]' "labels=['α=1','α=0.2','α=0.05']"
defaults:
  - _self_
  - system: null         # optional check: system=astrobee errors on a unicycle checkpoint
  - policy: null         # your own feedback's config (--config-dir my_conf policy=mine): admits its class, so that a checkpoint naming it loads

checkpoint: null         # a checkpoint file, a training run directory, or a -m sweep folder (each of its jobs)
checkpoints: []          # or several, evaluated on the same fresh paths
labels: []               # column names for `checkpoints` (default: the training risk measure)

n_paths: 1000000         # fresh evaluation paths
seed: null               # null: the training seed + 1000003; the training seed itself is refused
chunk_size: 65536        # paths simulated at once by each of the (two) workers (bounds memory)
scheme: null             # null: the training scheme
dtype: null              # null: the training dtype (float32 | float64)
device: auto             # cpu | cuda | auto
num_threads: 1           # torch CPU threads (1: see conf/logging/default.yaml); null: torch's default
progress: true           # tqdm progress bars

inflations: [0.0, 0.05, 0.10, 0.15, 0.20]   # obstacle inflation sweep (docs/method.md §6); [] skips it
inflation_n_paths: 100000                   # fresh paths per inflation level
n_trajectories: 100      # sample trajectories drawn per checkpoint
requirement: null        # ε in (0, 1): certify P(collision) <= ε at 95 % (exact one-sided Clopper–Pearson bound); null: a checkpoint trained under constraint=collision is certified against its own constraint.probability
closest: true            # each path's closest approach to a disc (its tail, in radii); false: ~1.8x faster simulation

output_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}_${unique:}
  sweep:
    dir: outputs/multirun_evaluate/${now:%Y-%m-%d_%H-%M-%S}_${unique:}
    subdir: ${hydra.job.num}
  job:
    name: evaluate           # the log file's name (evaluate.log), whichever door ran the command
    chdir: false
  help:   # Hydra's template, with this script's own groups only (conf/ is shared by the scripts)
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      ${config_groups:system,policy}

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
