# The feedback K_λ(t, δ) = Λ δ, δ = x − x_ref(t): one constant gain matrix Λ (m × n), the
# paper's choice and the default. λ = vec Λ starts at 0; c_λ |Λ|² is its penalty.
_target_: risk_control.feedback.LinearFeedback
