"""The README's Python snippets, run verbatim (each in a fresh interpreter, in an empty folder):
what a newcomer copies must run as shown and print what it says it prints."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
SNIPPETS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_the_snippets_this_file_runs():
    assert len(SNIPPETS) >= 3, "the README's Python snippets moved: update tests/test_readme.py"


@pytest.mark.parametrize("index", range(len(SNIPPETS)), ids=lambda i: f"snippet{i}")
def test_snippet_runs_verbatim(tmp_path, index):
    code = SNIPPETS[index]
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    if "result.summary()" in code:  # the trainer: its summary line, and the run's files where it says
        (line,) = [l for l in out.stdout.splitlines() if "Final policy on the training paths" in l]
        end, start = map(float, re.findall(r"ρ\(J\) = ([\d.]+)", line)[:2])
        assert end < 0.1 * start, line  # the first iterate is the reference control: CVaR ≈ 40 → ≈ 1.2
        assert "converged" in line.lower(), line  # the verdict is stated, whichever it is
        assert (tmp_path / "outputs" / "python_quickstart" / "checkpoints" / "final.pt").is_file()
    if "GDA.step" in code or "gda.step" in code:  # the hand loop: its one line, with a lower risk than at the start
        (line,) = [l for l in out.stdout.splitlines() if l.startswith("CVaR_0.05 of the cost")]
        start, end = map(float, re.findall(r"([\d.]+) at the reference, ([\d.]+) after", line)[0])
        assert end < start, line
