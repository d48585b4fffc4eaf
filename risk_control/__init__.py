"""risk_control: risk-averse stochastic optimal control by gradient descent–ascent."""
