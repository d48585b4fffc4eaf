# The feedback K_λ(t, δ) = Λ(t) δ: a gain that changes along the path, as in time-varying LQR.
#   python scripts/train.py policy=time_varying policy.segments=20
#   python scripts/train.py policy=time_varying policy.interpolation=linear
_target_: risk_control.feedback.TimeVaryingFeedback
segments: 10               # M: Λ(t) piecewise constant on M equal parts of [0, T] (or M + 1 knots, below)
interpolation: constant    # constant: one Λ_j per segment | linear: Λ(t) interpolates between M + 1 knots
penalty_scale: null        # c_λ · penalty_scale · Σ_j |Λ_j|²; null: 1 / (number of matrices), so a constant profile costs what the linear gain does
