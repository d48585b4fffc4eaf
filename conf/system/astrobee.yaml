# System B of docs/method.md §5: NASA's Astrobee free-flyer in the plane (Setting B, control-affine).
# Every constructor argument of risk_control.systems.Astrobee, at its default.
_target_: risk_control.systems.Astrobee
mass: 9.58                  # M, kg
inertia: 0.162              # I, kg m^2
velocity_noise: 1.0e-3      # σ_v, m s^-3/2
rate_noise: 1.0e-3          # σ_ω, rad s^-3/2
horizon: 60.0               # T, s
steps: 200                  # S, grid steps
x0: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
goal: [6.0, 0.0, 0.0, 0.0, 0.0, 0.0]    # at rest
discs:                      # (c_x, c_y, r); the radii include the robot's own radius
  - [1.5, 0.25, 0.45]
  - [3.0, -0.3, 0.45]
  - [4.5, 0.25, 0.45]
y_max: 0.85                 # corridor |p_y| <= y_max
margin: 1.5                 # m_o > 1
wall_weight: 100.0          # w_wall
wall_offset: 0.1            # δ
inflation: 0.0              # radii scaled by 1 + inflation
obstacle_weight: 50.0       # w_obs
goal_weight: 50.0           # w_goal (reference solve only)
goal_metric: [1.0, 1.0, 1.0, 100.0, 100.0, 10.0]     # G, diagonal
tracking_weight: [1.0, 1.0, 0.1, 10.0, 10.0, 1.0]    # Q, diagonal
feedforward_weight: 30.0    # c_v
gain_weight: 10.0           # c_λ: the paper starts at 1e-3; at 10 feedback is dear enough that the risk-neutral policy keeps a tail of collisions (docs/results.md)
control_limits: null        # [[lower, upper]] per control (null: unbounded side); u is clipped into them
