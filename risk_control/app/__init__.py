"""The application: configs, checkpoints, the trainer, the evaluation command, logs and figures.

Everything that reads a file, writes one or talks to a user lives here: the Hydra config
composition and its schema (:mod:`.config`, :mod:`.config_schema`, :mod:`.schema`), the
allowlist of buildable classes (:mod:`.registry`, :mod:`.builders`), resume (:mod:`.resume`),
checkpoints written atomically (:mod:`.checkpoint`), the training run (:mod:`.training`,
:mod:`.training_run`, :mod:`.guards`, :mod:`.training_log`), the evaluation command
(:mod:`.evaluation_run`), signals and run folders (:mod:`.cli`), memory budgets
(:mod:`.memory`), the reference cache, export and figures. The layer may import every layer
below it (evaluation, algorithms, risk, engines, simulation, foundations), never the study.
"""
