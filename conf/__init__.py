"""The configs (Hydra's search path), shipped as package data: installed, this folder is
``risk_control.conf``; ``risk_control.config.compose.CONF_DIR`` finds it either way."""
