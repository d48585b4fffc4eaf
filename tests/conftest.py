"""Fixtures that several test modules share."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def evaluate_script():
    """``scripts/evaluate.py`` loaded as a module (it is a script, outside the package), once."""
    spec = importlib.util.spec_from_file_location("evaluate_script", ROOT / "scripts" / "evaluate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def interrupt_on_call(monkeypatch):
    """``interrupt_on_call(module, name, n)`` replaces ``module.name`` by a wrapper whose n-th call
    (1-based) raises KeyboardInterrupt, as Ctrl-C there would; the others pass through.
    Returns the original, so a test can put it back before the fixture's teardown does."""
    def install(module, name: str, n: int):
        real, calls = getattr(module, name), []

        def flaky(*args, **kw):
            calls.append(1)
            if len(calls) == n:
                raise KeyboardInterrupt
            return real(*args, **kw)

        monkeypatch.setattr(module, name, flaky)
        return real
    return install
