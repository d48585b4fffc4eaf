# The γ-modified gradient descent–ascent of SPEC §3 (γ = 0: the plain rule).
eta: 0.02             # η, descent step (the optimizer's lr); >= 0
eta_feedforward: null # the step of v alone (its own optimizer group); null: eta. 0 freezes v at v_ref
eta_gain: null        # the step of the gain λ alone; null: eta
beta: 0.1             # β, ascent step on ζ; >= 0 (0.1: the unicycle study's tuned value; at 1.0 the default run ends at 11 % collisions, at 0.1 at 0.8 %)
gamma: 0.0            # γ; >= 0
iterations: 150       # GDA iterations
engine: adjoint       # gradient of J: adjoint (hand-derived discrete adjoint, fastest) | reverse (autograd through the scheme) | pathwise (the paper's formula)
chunk_size: null      # paths per backward pass (bounds memory); null: all at once
