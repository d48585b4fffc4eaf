# Take a trained policy out of the project: python scripts/export.py checkpoint=<file or run dir>
#   writes policy.pt2 (a torch.export program: u = program(t, x)) and policy.npz (v, Λ, x_ref, the grid);
#   neither needs risk_control to run (risk_control/io/export.py says how to use them).
defaults:
  - _self_
  - system: null        # not needed (export reads only the checkpoint); accepted so that training's --config-dir my_conf system=... works here too
  - policy: null        # your own feedback's config (--config-dir my_conf policy=mine): admits its class, so that a checkpoint naming it loads
  - override hydra/job_logging: stdout

checkpoint: null        # a checkpoint file or a training run directory
formats: [pt2, npz]     # pt2 | npz
output_dir: null        # null: <the checkpoint's run directory>/export

hydra:
  run:
    dir: .
  output_subdir: null   # no .hydra/ folder: export writes only its files
  job:
    name: export
  help:   # Hydra's template (risk-control export --help prints its own: risk_control/cli/help.py)
    template: |
      ${hydra.help.header}
      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
