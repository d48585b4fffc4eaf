# The paper's study on both systems, in one command (issue 4):
#   python scripts/reproduce.py                      # the full study (see the report for its time)
#   python scripts/reproduce.py reproduce=quick      # the same pipeline, small (about 70 s on 2 cores)
#   python scripts/reproduce.py resume=true          # go on with the latest run of the same size
#   python scripts/reproduce.py publish=true         # also copy results.md and the figures to docs/
# Per-system settings live in the `unicycle:` and `astrobee:` blocks below, e.g.
#   python scripts/reproduce.py astrobee.system.gain_weight=0.3 astrobee.lr_gain=0.05 unicycle.iterations=200
# Writes everything under outputs/reproduce/<run>/ (see risk_control/reproduce.py).
defaults:
  - system@unicycle.system: unicycle
  - optimizer@unicycle.optimizer: adam
  - system@astrobee.system: astrobee
  - optimizer@astrobee.optimizer: adam
  - _self_
  - reproduce: full          # the size preset: full | quick | test (conf/reproduce/)
  - override hydra/job_logging: stdout   # no <run>/reproduce.log: the progress lines go to stderr

systems: [unicycle, astrobee]
alphas: [1.0, 0.2, 0.05]     # Table 1, γ = 0; decreasing, the first is the risk-neutral one
gamma_alpha: 0.05            # the α trained with every γ of <system>.gammas (Fig. 1)
inflations: [0.0, 0.05, 0.10, 0.15, 0.20]   # Table 2: radii scaled by 1 + p
baselines:
  alpha: 0.05                # Rockafellar–Uryasev and exact max train CVaR_alpha
dtype: float32
scheme: euler
engine: auto                 # gradient engine of every method: auto (adjoint if available, else reverse) | reverse | pathwise | adjoint
chunk_size: null             # training paths per gradient pass; null: all at once
training_seed: 1             # (1: the seed the tuned values were measured with) the N training scenarios: paths 0..N-1 of this noise stream
evaluation:
  seed: 1000003              # fresh paths, the same for every policy (common random numbers)
  chunk_size: 32768
  n_trajectories: 100        # Fig. 2
  engine: null               # passed to evaluate_policy(engine=...) when set

num_threads: 1               # torch CPU threads (1 is fastest on this loaded 2-core machine); null: torch's default
jobs: 2                      # worker processes, one system each (2 cores here); 1: all in this process
progress: true               # tqdm bars per training run / evaluation
resume: false                # false | true (latest run of the same size) | a run directory
publish: false               # copy results.md and figures to docs_dir
docs_dir: docs
strict: false                # exit 1 when a check fails
command: null                # the command line shown in results.md (scripts/reproduce.py fills it in)
run_dir: ${hydra:runtime.output_dir}

# ---- per-system blocks: system overrides, sizes and step sizes (best known values) ----
unicycle:
  system: {}                 # overrides of conf/system/unicycle.yaml
  reference: {iterations: 100, continuation: [0.0, 0.1, 1.0]}
  n_paths: 2000              # N training scenarios
  iterations: 300            # GDA iterations = the gradient-evaluation budget of every method
  optimizer: {lr: 0.02, betas: [0.9, 0.99]}
  lr_feedforward: null       # null: optimizer.lr
  lr_gain: null
  lr_decay: 0.0              # every lr falls linearly to 0 over this last fraction of each training; 0: constant
  beta: 0.1                  # ζ ascent step
  gammas: [0.0, eps, 2.0e-2]   # at gamma_alpha; eps: the dtype's machine epsilon; γ ≤ α/2 keeps 1 − 2γζ ≥ 0
  retrain_iterations: 30     # warm-started retraining on each inflated system
  retrain_lr_feedforward: null   # null: the training step sizes (the loaded optimizer state's)
  retrain_lr_gain: null
  ru_threshold_lr: 0.02      # Rockafellar–Uryasev: t's step (its own Adam group) as a fraction of |t|
  n_eval: 1000000            # fresh paths per policy (Table 1, baselines, γ policies)
  inflation_n_eval: 1000000  # fresh paths per inflation level (Table 2): every policy, fixed or retrained, on 10^6

astrobee:
  # The defaults do not train with Adam at lr >= 1e-3 (the gain destabilises): a gain-only step,
  # the feedforward frozen at v_ref. With c_λ = 1 (gain_weight 1.0) a well-trained gain tracks so
  # tightly that α = 1 collides on 0.02 % after 800 iterations (below SPEC §5's 0.1 %): feedback
  # is made ten times dearer, c_λ = 10, so that the risk-neutral gain leaves a tail of ≈ 3 %.
  # 800 iterations on 4000 scenarios: at 300 on 2000 every policy is still far from converged
  # (risk falling, and the α ordering then reflects training speed, not the risk measure).
  system: {gain_weight: 10.0}
  reference: {iterations: 100, continuation: [0.0, 0.1, 1.0]}   # 100: the reference the tuned values were measured with
  n_paths: 4000
  iterations: 800
  optimizer: {lr: 0.0, betas: [0.9, 0.99]}
  lr_feedforward: null
  lr_gain: 0.1
  lr_decay: 0.2
  beta: 0.03
  gammas: [0.0, eps, 2.0e-2]
  retrain_iterations: 30
  # The reference clears the discs by 3.9 % only, so from +5 % on x_ref runs into them; a gain-only
  # retraining cannot leave it. Moving v at 1e-3 (quick size, 10 it) made +0 % and +5 % worse.
  retrain_lr_feedforward: null
  retrain_lr_gain: 0.01      # a tenth of the training step: at 0.1, 30 iterations at +0 % took α = 0.2 from 0.65 % to 4.7 %
  ru_threshold_lr: 0.02
  n_eval: 1000000
  inflation_n_eval: 1000000

hydra:
  run:
    dir: outputs/reproduce/${now:%Y-%m-%d_%H-%M-%S}_${hydra:runtime.choices.reproduce}
  output_subdir: null        # config.yaml in the run directory holds the resolved config
  job:
    chdir: false
