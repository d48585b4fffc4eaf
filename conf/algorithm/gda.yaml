# The γ-modified gradient descent–ascent (γ = 0: the plain rule), and what keeps it converging
# without hand-tuning (risk_control/algorithms/schedule.py). The baselines run through the same trainer:
#   python scripts/train.py algorithm.method=ru      # Rockafellar–Uryasev joint descent on (u, t)
#   python scripts/train.py algorithm.method=exact   # exact inner maximisation (ζ = argmax)
method: gda           # gda | ru | exact
eta: 0.1              # η, descent step (the optimizer's lr, in step_scale's units); >= 0
step_scale: problem   # problem: a step η moves each control by about η of its own scale, through v (η·rms v_ref_i) or Λ (η·rms v_ref_i / (n·rms dev_j)): all n gain terms together move u_i by about η | control: Λ's columns share one deviation scale | absolute: η in the units of v and Λ
eta_feedforward: null # the step of v alone (its own optimizer group); null: eta. 0 freezes v at v_ref
eta_gain: null        # the step of the gain λ alone; null: eta
beta: 0.1             # β, ascent step on ζ (in beta_scale's units); >= 0
beta_scale: spread    # absolute: ζ + β J (the paper's rule) | spread: ζ + β J / sd(J_n), β in units of the costs' spread
gamma: 0.0            # γ; >= 0
initial_gain: linearised   # the gain Λ₀ at the start: linearised | zero (the minimiser of the expected cost of the problem linearised along the reference; docs/method.md §5)
iterations: 3000      # the iteration budget: the stopping rule ends a settled run sooner (unicycle: ~160, Astrobee: ~400)
engine: adjoint       # gradient of J: adjoint (hand-derived discrete adjoint, fastest from N ~ 2000) | compiled (torch.compile'd blocks of steps: fastest at small N, after a one-off compile) | reverse (autograd through the scheme) | pathwise (the paper's formula)
chunk_size: null      # paths per backward pass (bounds memory); null: all at once
schedule:             # every step size × a factor of the iteration: constant | cosine (1 → 0) | tail (1, then linear to 0 over the last fraction)
  name: cosine
  fraction: 0.2
selection: best       # the returned policy: best (lowest training ρ, the start included) | last
stopping:             # converged when the training ρ varied by < rtol (relative) over the last window iterations, at its best; window 0: run the whole budget
  window: 50          # progress slower than rtol / window = 1e-5 (relative) per iteration counts as settled
  rtol: 5.0e-4
safeguard:            # a step whose iterate has ρ > (1 + tolerance) × the best, or non-finite numbers, is undone: back to the best, steps × shrink
  tolerance: 0.5
  shrink: 0.5
  max_recoveries: 10  # this many in a row with no better iterate between them: the run stops as diverged; 0: stop at the first
  regrow: 50          # after this many accepted steps a shrunk step grows back (× 1/shrink, up to the configured one); 0: never
ru_threshold_lr: 0.02 # method=ru only: t's step as a fraction of |t|
