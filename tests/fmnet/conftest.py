"""Fixtures of the network tests: one ONNX export of a tiny network per test session, shared by the xdist workers."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
import torch

# The exported network: narrow, with the options of the shipped weights whose export is the hard part (the
# essential pose solve with Sampson refinement steps, the triangulation-anchored depth), at a size that is not a
# multiple of 32 (the padding and the crop are inside the graph), two target views.
ONNX_W, ONNX_H, ONNX_N = 70, 40, 2
ONNX_REFINE_STEPS = 2


def onnx_tiny_config():
    """The config of the :func:`onnx_tiny` network."""
    from tests.fmnet._pair import tiny_config

    c = tiny_config()
    return c.replace(flow=dataclasses.replace(c.flow, pose_solver="essential", pose_refine_steps=ONNX_REFINE_STEPS),
                     depth=dataclasses.replace(c.depth, anchor="triangulation"))


@pytest.fixture(scope="session")
def onnx_tiny(tmp_path_factory):
    """``(model, path)``: a seeded tiny FMD (:func:`onnx_tiny_config`) and its ONNX export at ``ONNX_W x ONNX_H`` with
    ``ONNX_N`` targets. Exported once per session: the first xdist worker to need it writes it (under a file lock)
    into the session's shared temporary folder, the others read that file."""
    pytest.importorskip("onnxruntime", reason="onnxruntime is a test dependency (pip install -e .[test])")
    from filelock import FileLock

    import fmnet
    from fmnet.export_onnx import export_onnx

    torch.manual_seed(0)
    model = fmnet.FMD(onnx_tiny_config()).eval()
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # every worker's basetemp is a folder of the session's
        root = root.parent
    path = Path(root) / "onnx_tiny" / "fmd.onnx"
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        if not path.is_file():  # export_onnx renames its file into place when complete
            export_onnx(model, path, width=ONNX_W, height=ONNX_H, views=ONNX_N)
    return model, path


@pytest.fixture(scope="session")
def onnx_tiny_session(onnx_tiny):
    """An onnxruntime session of the :func:`onnx_tiny` file (made once per worker: a session's graph optimisation
    costs about as much as a run)."""
    from fmnet.export_onnx import onnx_session

    return onnx_session(onnx_tiny[1])
