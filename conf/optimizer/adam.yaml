# Adam on (v, λ), an adaptive descent step (the paper mentions it as an option).
# The gradient it sees is the Riesz gradient in U.
_target_: torch.optim.Adam
_partial_: true
lr: ${algorithm.eta}
betas: [0.9, 0.99]     # β₂ 0.99: a 100-iteration memory of |g|²; at 0.999 the first steps' gradients
                        # (10⁴–10⁵× the later ones) held the step down for thousands of iterations
                        # (docs/training.md §4c)
eps: 1.0e-8
