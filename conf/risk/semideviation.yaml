# ρ(Z) = E[Z] + c E[(Z − E Z)+], mean-upper-semideviation of order 1, c in [0, 1].
_target_: risk_control.risk.MeanUpperSemideviation
c: 0.5
