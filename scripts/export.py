"""Export a trained policy as files that run without risk_control (risk_control/io/export.py).

    python scripts/export.py checkpoint=outputs/train/<day>/<run>          # a run dir or a .pt file
    python scripts/export.py checkpoint=<run> 'formats=[npz]' output_dir=robot/

Writes policy.pt2 (torch.export: ``torch.export.load(f).module()(t, x)``) and policy.npz (the
arrays of u(t, x) = v(t) + Λ (x − x_ref(t))) under <run>/export/ unless output_dir is given.
Exit codes: 0 done; 1 a bad configuration or checkpoint (one line on stderr).

A thin wrapper of ``risk-control export`` (risk_control/cli/commands.py).
"""

from risk_control.cli.commands import run

if __name__ == "__main__":
    run("export", invoked_as="python scripts/export.py")
