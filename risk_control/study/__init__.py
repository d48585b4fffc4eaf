"""The study: the paper's experiments end to end, as one resumable pipeline with a report, and
the experiments that go with it.

:mod:`.stages` trains and evaluates each (system, α, seed) job, :mod:`.reproduce` runs the
stages and writes the report; the report is computed by :mod:`.claims` (the checks of the
claims), :mod:`.tables`, :mod:`.figures` and :mod:`.results_page` (results.md), all from the
:class:`~.outcome.SystemOutcome` records. :mod:`.feedback_comparison` (linear vs time-varying
vs MLP feedback, which owns a section of results.md) and :mod:`.convergence` (gradient
evaluations to convergence, the old recipe against the defaults) are commands of their own,
``python -m risk_control.study.<name>``.
The study may import the trainer (:mod:`risk_control.training`) and every layer below it; only
the command line imports it.
"""
