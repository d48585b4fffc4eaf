"""Export a trained policy as files that run without risk_control (risk_control/export.py).

    python scripts/export.py checkpoint=outputs/train/<day>/<run>          # a run dir or a .pt file
    python scripts/export.py checkpoint=<run> 'formats=[npz]' output_dir=robot/

Writes policy.pt2 (torch.export: ``torch.export.load(f).module()(t, x)``) and policy.npz (the
arrays of u(t, x) = v(t) + Λ (x − x_ref(t))) under <run>/export/ unless output_dir is given.
Exit codes: 0 done; 1 a bad configuration or checkpoint (one line on stderr).
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from risk_control.checkpoint import CheckpointError, load_checkpoint, run_directory
from risk_control.cli import StartupErrors, make_run_dir
from risk_control.config import EXPORT_SCHEMA, ConfigError, checkpoint_parts, register_resolvers
from risk_control.export import export_policy
from risk_control.schema import check

register_resolvers()
STARTUP = StartupErrors(EXPORT_SCHEMA)


def export(cfg: DictConfig) -> list[Path]:
    check(cfg, EXPORT_SCHEMA)
    if cfg.checkpoint is None:
        raise ConfigError("checkpoint is missing: pass checkpoint=<file or run dir>")
    record = load_checkpoint(cfg.checkpoint)
    parts = checkpoint_parts(record)
    run = run_directory(record["path"])
    target = Path(cfg.output_dir) if cfg.output_dir else (run or Path(record["path"]).parent) / "export"
    make_run_dir(target, "output_dir")
    return export_policy(parts.policy, target, list(cfg.formats), system=str(record["system"]))


@hydra.main(version_base="1.3", config_path="../conf", config_name="export")
def main(cfg: DictConfig) -> None:
    STARTUP.release()
    try:
        for path in export(cfg):
            print(path)
    except (ConfigError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    with STARTUP:
        main()
