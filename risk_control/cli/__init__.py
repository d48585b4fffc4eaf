"""The command line: ``risk-control train | evaluate | export | reproduce``.

* :mod:`.commands` -- the entry point and one Hydra app per command;
* :mod:`.arguments` -- the command line checked before Hydra parses it, and Hydra's own
  errors turned into one line;
* :mod:`.help` -- ``--help``: every key with its value, range and description;
* :mod:`.evaluate` -- the evaluate command: checkpoints in, results.json, tables and figures out;
* :mod:`.launch` -- ``--nproc`` through torchrun.

The layer may import every layer below it and the study; only the package's entry points import it.
"""
