"""Algorithms: one descent step of the policy, with or without an ascent step on ζ.

:mod:`.gda` is the paper's gradient descent–ascent; :mod:`.baselines` the
Rockafellar–Uryasev and exact-max methods behind the same step protocol, which
:mod:`.methods` builds by name; :mod:`.schedule` the step-size schedules and the stopping rule.
The layer may import the gradient engines, the risk measures, the simulation and the
foundations, never the evaluation, the app or the study.
"""
