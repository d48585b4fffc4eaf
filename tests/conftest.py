"""Fixtures that several test modules share."""
from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

from risk_control.io.reference_cache import CACHE_ENV

# The reference-solve cache of the whole session (subprocesses inherit it): never the user's.
# Under pytest-xdist the controller makes it and removes it at exit; its workers, which it
# starts after loading this file, inherit it, so that each reference is solved once per run.
_PREFIX = "risk_control_test_cache_"
if not (os.environ.get("PYTEST_XDIST_WORKER") and Path(os.environ.get(CACHE_ENV, "")).name.startswith(_PREFIX)):
    os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix=_PREFIX)
    atexit.register(shutil.rmtree, os.environ[CACHE_ENV], True)

ROOT = Path(__file__).resolve().parents[1]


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
