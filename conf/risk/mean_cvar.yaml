# ρ(Z) = (1 − w) E[Z] + w CVaR_α(Z), w in [0, 1], α in (0, 1].
_target_: risk_control.risk.MeanCVaR
weight: 0.5
alpha: 0.05
