# Training: python scripts/train.py [group=option ...] [key=value ...]
#   groups: system, policy, risk, optimizer, algorithm, scenarios, logging, constraint, experiment
#   e.g.   python scripts/train.py system=astrobee risk=cvar risk.alpha=0.05 algorithm.gamma=1e-8
#          python scripts/train.py -m risk.alpha=1,0.2,0.05
defaults:
  - _self_
  - system: unicycle
  - policy: linear       # the feedback K_λ: linear | time_varying | mlp
  - risk: cvar
  - optimizer: adam
  - algorithm: gda
  - scenarios: default
  - logging: default
  - constraint: null     # collision: at most constraint.probability of paths may collide (conf/constraint/)
  - experiment: null     # a preset from conf/experiment/, applied last

# The deterministic reference solve (σ = 0, λ = 0) that gives v_ref and x_ref:
# L-BFGS per continuation stage on the obstacle weight (obstacles off first).
reference:
  solver: newton  # newton (stagewise Newton from several starts, to a first-order test) | lbfgs (capped per stage); docs/method.md §5
  iterations: 100
  continuation: [0.0, 0.1, 1.0]
  cache: true    # reuse the solve of the same system and settings (risk_control/io/reference_cache.py:
                 # $RISK_CONTROL_CACHE, default ~/.cache/risk_control); false: solve every run

# Continue from a checkpoint (a file or a run directory) up to algorithm.iterations, in the
# checkpoint's own run directory unless output_dir is given: its tb/ and checkpoints/ go on,
# and TensorBoard steps logged after the checkpoint are dropped. algorithm.iterations,
# algorithm.chunk_size, logging.* and scenarios.device may change; any other difference from
# the checkpoint's config is refused (listed as key: old → new) unless allow_config_change=true.
# system.steps, scenarios.n_paths and the system class fix the saved shapes: never changeable.
# The step schedule is a function of (iteration, algorithm.iterations): with the default cosine,
# a resume to a larger budget goes on along the new budget's cosine (schedule.name=constant does not).
resume: null
allow_config_change: false

# Start from a trained checkpoint's policy, ζ and optimizer state at iteration 0 (a retraining,
# e.g. on inflated obstacles: system.inflation=0.1); the step sizes are this config's.
warm_start: null

# Where this run writes tb/ and checkpoints/: Hydra's run directory (with its .hydra/ logs),
# or the resumed run's own directory.
output_dir: ${resume_dir:${resume},${hydra:runtime.output_dir}}

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}_${hydra.runtime.choices.system}_${hydra.runtime.choices.risk}${oc.select:risk.alpha,""}_${unique:}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${unique:}
    subdir: ${hydra.job.num}_${hydra.runtime.choices.system}_${hydra.runtime.choices.risk}${oc.select:risk.alpha,""}
  job:
    name: train           # the log file's name (train.log), whichever door ran the command
    chdir: false
  help:   # Hydra's template, with training's own groups only (conf/ also holds reproduce.py's)
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      ${config_groups:system,policy,risk,optimizer,algorithm,scenarios,logging,constraint,experiment}

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
