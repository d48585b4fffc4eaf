"""Configuration: what a run is asked to do, checked before anything is built.

* :mod:`.fields` -- the typed fields a schema is made of;
* :mod:`.check` -- a config checked against its schema in one line, and ``_target_`` classes found;
* :mod:`.schema` -- the schemas of the train, evaluate and export configs;
* :mod:`.compose` -- Hydra composition of ``conf/`` and the full validation of a config,
  its memory budget included (:mod:`.memory`);
* :mod:`.registry` -- the allowlist of the classes a ``_target_`` may name; nothing read from a
  file is imported;
* :mod:`.builders` -- the system, the policy, the risk measure and the optimizer built from a
  config or a checkpoint;
* :mod:`.resume` -- which keys a resumed run may change, and configs read from files.

The layer may import the core (systems, simulation, engines, risk, algorithms, evaluation) and
:mod:`risk_control.io`; never training, the command line or the study.
"""
