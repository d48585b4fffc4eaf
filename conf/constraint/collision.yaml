# Safety as a requirement: at most a share ε of paths may collide (docs/method.md §7).
#   risk-control train constraint=collision constraint.probability=1e-3
# imposed as CVaR_ε(G) <= 0 on each path's collision margin G (> 0 on every path that collides),
# which implies P(collision) <= ε; solved by the same descent-ascent with ξ and a multiplier μ.
name: collision
probability: 1.0e-3   # ε in (0, 1); ε N of the training paths make the constraint's tail (at least 1)
temperature: 0.02     # τ of the smooth maximum over the grid times and the discs (in units of the margin, 1 − d²/r²)
penalty: 1.0          # c: the descent sees the multiplier max(0, μ + c C), c in units of |ρ(J)| at the start per unit of CVaR_ε(G)
integral: 0.1         # μ's own step as a fraction of c: μ ← max(0, μ + integral · c · C); 1 is the method of multipliers (its μ oscillated: docs/method.md §7)
beta: null           # ξ's ascent step in units of sd(G) (ξ + β G / sd(G), projected); null: ξ = the exact maximiser, CVaR_ε(G)'s tail weights
