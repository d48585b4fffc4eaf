# ρ(Z) = E[Z], the risk-neutral objective (ζ ≡ 1).
_target_: risk_control.risk.Expectation
