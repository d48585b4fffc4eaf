"""The README: short (what it is, install, quickstart, one example per command, one Python
example, a results summary, links onward), every relative link resolves, and its Python
snippet runs verbatim (in a fresh interpreter, in an empty folder) and prints what it says it
prints. The rest lives in the docs site (tests/test_docs.py)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text()
SNIPPETS = re.findall(r"^```python\n(.*?)^```", TEXT, flags=re.S | re.M)


def test_the_readme_is_short_and_has_its_one_python_example():
    assert len(TEXT.splitlines()) <= 250
    assert len(SNIPPETS) == 1, "the README has one Python example; the others live in docs/"


def test_the_readme_gives_the_quickstart_and_one_example_per_command():
    assert "pip install -e . -c constraints.txt && risk-control train" in TEXT
    assert 'pip install -e ".[test]" -c constraints.txt && python -m pytest' in TEXT
    for command in ("train", "evaluate", "export", "reproduce"):
        assert re.search(rf"^risk-control {command} ", TEXT, flags=re.M), command


def test_every_relative_link_and_image_of_the_readme_exists():
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", TEXT)
    local = [t for t in targets if "://" not in t]
    assert local, "the README links onward to the docs"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, missing


@pytest.mark.parametrize("index", range(len(SNIPPETS)), ids=lambda i: f"snippet{i}")
def test_snippet_runs_verbatim(tmp_path, index):
    code = SNIPPETS[index]
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    if "result.summary()" in code:  # the trainer: its summary line, and the run's files where it says
        (line,) = [ln for ln in out.stdout.splitlines() if "Final policy on the training paths" in ln]
        end, start = map(float, re.findall(r"ρ\(J\) = ([\d.]+)", line)[:2])
        assert end < 0.5 * start, line  # the first iterate is (v_ref, Λ₀), the linearised start: ρ ≈ 2.6 → ≈ 0.5
        assert "not converged" in line.lower(), line  # as the README says: the budget ends first
        assert (tmp_path / "outputs" / "python_quickstart" / "checkpoints" / "final.pt").is_file()
