# The paper's study on both systems, at several training seeds, in one command:
#   python scripts/reproduce.py                      # the full study (see the report for its time)
#   python scripts/reproduce.py reproduce=quick      # the same pipeline, small
#   python scripts/reproduce.py resume=true          # go on with the latest run of the same size
#   python scripts/reproduce.py publish=true         # also copy results.md and the figures to docs/
# Every policy is trained by the same trainer as scripts/train.py, on conf/train.yaml composed with
# `experiment=<system.experiment>`, the block's `train` overrides and scenarios.seed=<seed>: so
#   python scripts/train.py experiment=astrobee_cvar risk.alpha=0.05 scenarios.seed=2
# trains exactly the study's α = 0.05 Astrobee policy of seed 2. Change a training knob for the study with
#   python scripts/reproduce.py 'astrobee.train=["algorithm.iterations=400"]'
# Writes everything under outputs/reproduce/<run>/ (see risk_control/study/reproduce.py).
defaults:
  - _self_
  - reproduce: full          # the size preset: full | quick | test (conf/reproduce/)
  - override hydra/job_logging: stdout   # no <run>/reproduce.log: the progress lines go to stderr

systems: [unicycle, astrobee]
alphas: [1.0, 0.2, 0.05]     # Table 1, γ = 0; decreasing, the first is the risk-neutral one
gamma_alpha: 0.05            # the α trained with every γ of <system>.gammas (Fig. 1)
inflations: [0.0, 0.05, 0.10, 0.15, 0.20]   # Table 2: radii scaled by 1 + p
baselines:
  alpha: 0.05                # Rockafellar–Uryasev and exact max train CVaR_alpha
# The training scenarios of every policy: paths 0..N-1 of these noise streams, one study per seed.
# The settings were tuned on seeds 1 and 2 (and 7, the seed that broke the previous recipe); these
# five were never trained on before this list was fixed.
training_seeds: [11, 12, 13, 14, 15]
gamma_seeds: 1               # the first this many seeds also train α = gamma_alpha at every γ (Fig. 1 draws the first)
evaluation:
  seed: 1000003              # fresh paths, the same for every policy (common random numbers)
  chunk_size: 32768
  n_trajectories: 100        # Fig. 2

num_threads: 1               # torch CPU threads per worker: jobs workers then keep jobs cores busy; null: torch's default
jobs: 2                      # worker processes, each running one share of a (system, seed) at a time (its α policies, or its γ variants and baselines); 1: all in this process
progress: true               # tqdm bars per evaluation (in this process only)
resume: false                # false | true (latest run of the same size) | a run directory
publish: false               # copy results.md and figures to docs_dir
docs_dir: docs
strict: false                # exit 1 when a check fails
command: null                # the command line shown in results.md (scripts/reproduce.py fills it in)
run_dir: ${hydra:runtime.output_dir}

# ---- per-system blocks ----
unicycle:
  experiment: unicycle_cvar  # conf/experiment/unicycle_cvar.yaml: the system, risk, α and N; the rest is the trainer's defaults
  train: []                  # further conf/train.yaml overrides for every policy of this system
  retrain: [algorithm.iterations=30]   # the warm-started retraining on each inflated system (Table 2)
  gammas: [0.0, eps, 2.0e-2] # at gamma_alpha; eps: the dtype's machine epsilon; γ ≤ α/2 keeps 1 − 2γζ ≥ 0
  n_eval: 1000000            # fresh paths per policy (Table 1, baselines, γ policies)
  inflation_n_eval: 200000   # fresh paths per inflation level and policy (Table 2)

astrobee:
  experiment: astrobee_cvar
  train: []
  retrain: [algorithm.iterations=30]
  gammas: [0.0, eps, 2.0e-2]
  n_eval: 1000000
  inflation_n_eval: 200000

hydra:
  run:
    dir: outputs/reproduce/${now:%Y-%m-%d_%H-%M-%S}_${hydra:runtime.choices.reproduce}
  output_subdir: null        # config.yaml in the run directory holds the resolved config
  job:
    name: reproduce           # the log file's name (reproduce.log), whichever door ran the command
    chdir: false
  help:   # Hydra's template, with this script's own groups only (conf/ is shared by the scripts)
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      ${config_groups:reproduce}

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
