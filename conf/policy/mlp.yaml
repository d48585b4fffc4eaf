# The feedback K_λ(t, δ) = scale · tanh(G(t / T, δ) δ): a small network G gives a gain matrix that
# depends on the time and the state; K is bounded and Lipschitz (the paper's assumptions on K),
# K(t, 0) = 0, and K = 0 at the start (the network's output layer starts at 0).
#   python scripts/train.py policy=mlp policy.hidden=64 algorithm.eta_gain=0.003
# algorithm.step_scale applies to v only: the network's weights step by 0.1 × eta_gain (or eta).
_target_: risk_control.feedback.MLPFeedback
hidden: 16                 # units per hidden layer
depth: 1                   # hidden layers (tanh); each one more costs about as much again per step
scale: 1.0                 # the bound on |K_i|: one number, or one per control (in the control's units)
penalty_scale: 0.01        # c_λ · penalty_scale · |weights|² (a light weight decay: the random start alone has |weights|² ≈ 6)
seed: 0                    # the first layers' initial weights (the same on every rank)
