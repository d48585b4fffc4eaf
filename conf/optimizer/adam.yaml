# Adam on (v, λ), an adaptive descent step (the paper mentions it as an option).
# The gradient it sees is the Riesz gradient in U.
_target_: torch.optim.Adam
_partial_: true
lr: ${algorithm.eta}
betas: [0.9, 0.999]
eps: 1.0e-8
