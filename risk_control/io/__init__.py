"""Files: everything the package writes or reads back, written atomically and read as data.

* :mod:`.atomic` -- crash-safe writes (a temporary file, fsync, rename);
* :mod:`.checkpoint` -- the checkpoint file format (framing, digest, format upgrades, RNG state);
* :mod:`.checkpoint_schema` -- a checkpoint's payload validated key by key before any use, from the
  leaf checks of :mod:`.payload`;
* :mod:`.reference_cache` -- the cache of deterministic reference solves;
* :mod:`.export` -- a trained policy as deployable files;
* :mod:`.run_folder` -- a run's folder: created, locked while a process trains in it, its log file.

The layer may import the core (foundations and simulation); never configuration, training, the
command line or the study.
"""
