"""The study: the paper's experiments end to end, as one resumable pipeline with a report.

:mod:`.stages` trains and evaluates each (system, α, seed) job, :mod:`.reproduce` runs the
stages and writes the report, :mod:`.report` checks the claims and renders tables and figures.
The study may import the app and every layer below it; only the entry points import it.
"""
