"""The documentation site (mkdocs.yml, docs/): it builds with ``mkdocs build --strict`` (every
link and anchor resolves, the API reference renders from the docstrings), every hand-written
page is in the navigation, and every Python block of the pages runs verbatim (each in a fresh
interpreter, in an empty folder) and prints what the page says it prints."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# Pages written by a script, not by hand: the study's report and the feedback comparison
# (risk-control reproduce publish=true, scripts/compare_feedback.py --publish docs).
GENERATED = {"results.md", "held_out.md", "feedback_comparison.md"}
PAGES = sorted(p for p in DOCS.glob("*.md"))
BLOCKS = [(page.name, i, code) for page in PAGES
          for i, code in enumerate(re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.S | re.M))]


def _nav_pages(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, list):
        return [page for item in node for page in _nav_pages(item)]
    if isinstance(node, dict):
        return [page for value in node.values() for page in _nav_pages(value)]
    return []


def test_the_site_builds_strictly(tmp_path):
    """``mkdocs build --strict`` fails on any warning: a broken link or anchor, a page missing
    from the nav, a docstring mkdocstrings cannot render."""
    site = tmp_path / "site"
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
                          str(ROOT / "mkdocs.yml"), "--site-dir", str(site)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-4000:]
    assert (site / "index.html").is_file()
    api = (site / "api" / "index.html").read_text()
    for name in ("compose_train", "evaluate_policy", "GDA", "CVaR", "register_system"):
        assert name in api, f"the API reference lacks {name}"
    assert (site / "figures" / "fig4_cost_tail_unicycle.png").is_file()


def test_every_hand_written_page_is_in_the_nav():
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    listed = set(_nav_pages(config["nav"]))
    assert {p.name for p in PAGES} <= listed, (f"pages missing from mkdocs.yml's nav: "
                                               f"{sorted({p.name for p in PAGES} - listed)}")
    assert all((DOCS / page).is_file() for page in listed), "mkdocs.yml's nav names a page that does not exist"


@pytest.mark.parametrize("page", [p for p in PAGES if p.name not in GENERATED], ids=lambda p: p.name)
def test_pages_state_what_holds_not_a_diary(page):
    """No commit hashes, dates or load averages: a figure states its setup and its source command."""
    text = page.read_text()
    assert not re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b", text), "a commit hash"
    assert not re.search(r"load average|\b20\d\d-\d\d-\d\d\b", text, flags=re.I), "a run's date or load"


def test_the_pages_have_the_blocks_this_file_runs():
    assert {name for name, _, _ in BLOCKS} >= {"python.md", "extending.md"}, "the docs' Python blocks moved"


@pytest.mark.parametrize("page,index,code", BLOCKS, ids=[f"{name}-{i}" for name, i, _ in BLOCKS])
def test_python_block_runs_verbatim(tmp_path, page, index, code):
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    if "evaluate_policy(" in code:  # train, then evaluate: the verdict and the interval it prints
        assert "converged=" in out.stdout, out.stdout
        (line,) = [ln for ln in out.stdout.splitlines() if "fresh paths: collision rate" in ln]
        estimate, low, high = map(float, re.findall(r"rate ([\d.]+) % \[([\d.]+), ([\d.]+)\]", line)[0])
        assert low <= estimate <= high < 100, line
    if "gda.step" in code:  # the hand loop: a lower risk than at the reference
        (line,) = [ln for ln in out.stdout.splitlines() if ln.startswith("CVaR_0.05 of the cost")]
        start, end = map(float, re.findall(r"([\d.]+) at the reference, ([\d.]+) after", line)[0])
        assert end < start, line
    if "make_risk(" in code:  # the dual form equals the formula: both print 98.0
        assert out.stdout.split() == ["98.0", "98.0"], out.stdout
    if "dJ/dΛ" in code:  # a gradient through a user's feedback, finite
        assert "dJ/dΛ: tensor(" in out.stdout and "nan" not in out.stdout, out.stdout
