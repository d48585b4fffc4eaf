"""The trainer: the loop that runs a config's descent–ascent to its returned iterate.

* :mod:`.loop` -- :func:`~risk_control.training.loop.train`: set up, iterate, stop, finish;
* :mod:`.run` -- the training run: its parts, its state and one iteration;
* :mod:`.safeguard` -- the guards that undo a diverging step;
* :mod:`.writer` -- TensorBoard scalars, histograms and figures;
* :mod:`.signals` -- SIGINT and SIGTERM as a graceful stop.

The layer may import the core, :mod:`risk_control.figures`, :mod:`risk_control.io` and
:mod:`risk_control.config`; never the command line or the study.
"""
