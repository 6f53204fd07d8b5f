"""Fixtures of the network tests: one ONNX export of the shipped network per test session, shared by the xdist
workers, and the tests that use it first in the run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# The exported network: the shipped weights (the essential pose solve with its Sampson refinement steps, the
# triangulation-anchored depth: the options whose export is the hard part), at a size that is not a multiple of 32
# (the padding and the crop are inside the graph), two target views. An export's cost is the pose solves' graph, not
# the widths (a tiny network with 2 refinement steps: 18 600 nodes, the shipped one with 8: 29 400), so the session
# exports the shipped network once instead of a tiny one and the shipped one (docs/performance.md, "Test suite").
ONNX_W, ONNX_H, ONNX_N = 70, 40, 2
ONNX_FIXTURE = "onnx_export"


@pytest.hookimpl(tryfirst=True)  # before pytest's own -m selection, which must see the marker
def pytest_collection_modifyitems(config, items):
    """The tests of the shared export are marked ``slow`` (its set-up is the suite's largest single cost: about
    20 s of CPU to trace and 10 s for the onnxruntime session; ``make test-slow`` runs them, and CI runs both
    ``make test`` and ``make test-slow``), and come first (a stable sort, the same order on every worker): xdist's
    ``worksteal`` gives the first worker the front of the collection and steals from the back, so one worker
    exports and makes the onnxruntime session while the other runs other tests, instead of both waiting for it or
    both making one. They are also one ``xdist_group``: ``make test-slow`` runs with ``--dist loadgroup``, so one
    worker takes all of them (one export, one onnxruntime session) and the other worker the rest of the slow group,
    instead of waiting for the first one's export."""
    for item in items:
        if ONNX_FIXTURE in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
            item.add_marker(pytest.mark.xdist_group("onnx_export"))
    items.sort(key=lambda item: ONNX_FIXTURE not in getattr(item, "fixturenames", ()))


@pytest.fixture(scope="session")
def onnx_export(tmp_path_factory):
    """``(model, path)``: the shipped network (``fmnet.load()``) and its ONNX export at ``ONNX_W x ONNX_H`` with
    ``ONNX_N`` targets. Exported once per session: the first xdist worker to need it writes it (under a file lock)
    into the session's shared temporary folder, any other reads that file."""
    pytest.importorskip("onnxruntime", reason="onnxruntime is a test dependency (pip install -e .[test])")
    from filelock import FileLock

    import fmnet
    from fmnet.export_onnx import export_onnx

    model = fmnet.load().eval()
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # every worker's basetemp is a folder of the session's
        root = root.parent
    path = Path(root) / "onnx_export" / "fmd.onnx"
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        if not path.is_file():  # export_onnx renames its file into place when complete
            export_onnx(model, path, width=ONNX_W, height=ONNX_H, views=ONNX_N)
    return model, path


@pytest.fixture(scope="session")
def onnx_export_session(onnx_export):
    """An onnxruntime session of the :func:`onnx_export` file (made once per worker that needs it: a session's graph
    optimisation costs about as much as a run), on one thread as the worker's torch (onnxruntime's own thread pool
    would spin on the core of the other worker)."""
    from fmnet.export_onnx import onnx_session

    return onnx_session(onnx_export[1], threads=1)
