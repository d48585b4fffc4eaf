# Plain SGD: u_{n+1} = u_n − lr · E[ζ_n (1 − γ ζ_n) ∇J(u_n)] in U, the step scaled entry by entry
# by algorithm.step_scale (problem, the default: a diagonal preconditioner from the problem's
# scales). The paper's constant step in the units of v and Λ: experiment=paper_gda.
_target_: torch.optim.SGD
_partial_: true
lr: ${algorithm.eta}
momentum: 0.0
