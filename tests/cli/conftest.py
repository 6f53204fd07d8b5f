"""Fixtures shared by the command-line tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def derotate_calls(monkeypatch):
    """The ``derotate`` argument of every ``FMD.predict`` call (0 where not given), in call order; the calls run."""
    from fmnet.model import FMD

    calls: list[int] = []
    orig = FMD.predict

    def spy(self, *a, **kw):
        calls.append(kw.get("derotate", 0))
        return orig(self, *a, **kw)

    monkeypatch.setattr(FMD, "predict", spy)
    return calls
