"""Algorithms: one descent step of the policy, with or without an ascent step on ζ.

:mod:`.gda` is the paper's gradient descent–ascent; :mod:`.baselines` the
Rockafellar–Uryasev and exact-max methods; all three implement the one protocol of
:mod:`.protocol`, and :mod:`.methods` is their registry by name; :mod:`.schedule` the step-size
schedules and the stopping rule.
The layer may import the gradient engines, the risk measures, the simulation and the
foundations, never the evaluation or any layer above it.
"""
