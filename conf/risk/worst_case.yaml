# ρ(Z) = max Z over the training paths.
_target_: risk_control.risk.WorstCase
