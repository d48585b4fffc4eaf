"""Many command lines in one interpreter: :func:`run_cases` calls
``risk_control.cli.commands.main`` once per case in ONE subprocess and returns each case's exit
code, stderr and wall time. A test of many one-line refusals pays for one interpreter start and
one torch import, not one per case (about 3 s of CPU each on the CI machine kind).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

DRIVER = textwrap.dedent("""
    import contextlib, io, json, sys, time
    cases_file, results_file = sys.argv[1:3]
    from risk_control.cli.commands import main
    results = {}
    for case in json.load(open(cases_file)):
        out, err = io.StringIO(), io.StringIO()
        began = time.perf_counter()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(case["args"])
            except SystemExit as stop:
                code = stop.code
            except BaseException as error:
                code = f"raised {type(error).__name__}: {error}"
        results[case["id"]] = {"code": code, "stderr": err.getvalue(), "wall_s": time.perf_counter() - began}
    json.dump(results, open(results_file, "w"))
""")


def run_cases(cases: list[dict], folder: Path, timeout_s: float = 600) -> dict[str, dict]:
    """``cases``: dicts with an ``id`` and the command's ``args`` (``["train", "key=value", ...]``),
    run in this order in one process whose working directory is ``folder``; returns id ->
    {"code", "stderr", "wall_s"}."""
    folder = Path(folder)
    cases_file, results_file = folder / "cases.json", folder / "results.json"
    cases_file.write_text(json.dumps(cases))
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(cases_file), str(results_file)], cwd=folder, env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(results_file.read_text())
