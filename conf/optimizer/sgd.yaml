# The paper's constant step: u_{n+1} = u_n − η E[ζ_n (1 − γ ζ_n) ∇J(u_n)] in U.
# Gradients in U are large here (hundreds), so pair it with a small algorithm.eta, e.g. 1e-4.
_target_: torch.optim.SGD
_partial_: true
lr: ${algorithm.eta}
momentum: 0.0
