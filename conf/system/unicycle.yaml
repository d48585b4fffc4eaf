# System A of docs/method.md §5: unicycle steering at constant speed (Setting A).
# Every constructor argument of risk_control.systems.Unicycle, at its default.
_target_: risk_control.systems.Unicycle
speed: 1.0                  # V, m/s
max_turn_rate: 1.5          # ω_max, rad/s (the turn rate is ω_max tanh(u/ω_max))
noise_scale: [0.01, 0.01, 0.02]   # σ = diag(σ_x, σ_y, σ_θ)
horizon: 10.0               # T, s
steps: 200                  # S, grid steps
x0: [0.0, 0.0, 0.0]
goal: [10.0, 0.0]           # goal position (the heading is free)
discs:                      # (c_x, c_y, r); the radii include the robot's own radius
  - [2.5, -0.15, 0.5]
  - [5.5, 0.3, 0.5]
  - [8.0, -0.25, 0.45]
y_max: 1.5                  # corridor |p_y| <= y_max
margin: 1.2                 # m_o > 1: the penalty starts at sqrt(m_o) radii
wall_weight: 100.0          # w_wall
wall_offset: 0.1            # δ
inflation: 0.0              # radii scaled by 1 + inflation
obstacle_weight: 50.0       # w_obs
goal_weight: 20.0           # w_goal (reference solve only)
goal_metric: [1.0, 1.0, 0.0]      # G, diagonal
tracking_weight: 1.0        # Q, diagonal (a number means Q = q I)
feedforward_weight: 1.0     # c_v
gain_weight: 1.0            # c_λ
control_limits: null        # [[lower, upper]] per control (null: unbounded side); u is clipped into them
