# ρ(Z) = CVaR_α(Z), the mean of the worst α-tail; α in (0, 1], α = 1 is the mean.
_target_: risk_control.risk.CVaR
alpha: 0.05
