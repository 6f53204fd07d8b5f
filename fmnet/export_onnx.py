"""ONNX export of the whole network for a fixed image size and number of target views.

The exported graph is :meth:`FMD._forward` behind a thin wrapper (:class:`ExportWrapper`): inputs
``source (1, 3, H, W)``, ``targets (1, N, 3, H, W)``, ``K (1, 3, 3)`` in that order; outputs ``depth (1, 1, H, W)``,
``R (1, N, 3, 3)``, ``t (1, N, 3)`` and ``flows (1, N, 2, H, W)``, the same quantities as :meth:`FMD.predict` (replicate
padding to a multiple of 32 and the crop back happen inside the graph, since the size is fixed). The argument
checks of ``predict`` (shapes, finiteness, intrinsics) are **not** in the graph: a caller of the ONNX model must
validate its inputs itself, e.g. with :func:`check_export_inputs`, which runs the same checks as ``predict``.

Example:
    >>> import fmnet
    >>> from fmnet.export_onnx import export_onnx
    >>> path = export_onnx(fmnet.load(), "fmd.onnx", width=320, height=256, views=2)  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import logging
import os
import warnings
from typing import Iterator
from pathlib import Path

import torch
from torch import nn

from fmnet.blocks import upsample_flow
from fmnet.model import _MULTIPLE, FMD, _check_inputs
from fmnet.padding import InputPadder

__all__ = ["ExportWrapper", "export_onnx", "check_export_inputs", "onnx_session", "run_onnx", "compare_with_predict",
           "INPUT_NAMES", "OUTPUT_NAMES"]

logger = logging.getLogger(__name__)

INPUT_NAMES = ("source", "targets", "K")
OUTPUT_NAMES = ("depth", "R", "t", "flows")
DEFAULT_OPSET = 17
_DYNAMO = bool(int(os.environ.get("FMD_DYNAMO", "0")))


class ExportWrapper(nn.Module):
    """Traceable inference graph of an :class:`~fmnet.model.FMD` at one fixed size.

    Args:
        model: the network (put in eval mode).
        height: image height ``H``.
        width: image width ``W``.

    ``forward(source, targets, K)`` returns ``(depth, R, t, flows)`` as :meth:`FMD.predict` does, without its
    checks.
    """

    def __init__(self, model: FMD, height: int, width: int) -> None:
        super().__init__()
        self.model = model.eval()
        self.padder = InputPadder(height, width, _MULTIPLE)

    def forward(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor):
        out = self.model._forward(self.padder.pad(source), self.padder.pad(targets), K, None, None, None, "all")
        B, N = targets.shape[:2]
        flow = upsample_flow(out["flows"][-1].flatten(0, 1)).reshape(B, N, 2, *self.padder.padded_size)
        return self.padder.unpad(out["depth"]), out["R"], out["t"], self.padder.unpad(flow)


def _inv3(A: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse (adjugate / determinant) of ``(..., 3, 3)`` matrices, in ops ONNX has."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co = [e * i - f * h, c * h - b * i, b * f - c * e,
          f * g - d * i, a * i - c * g, c * d - a * f,
          d * h - e * g, b * g - a * h, a * e - b * d]
    det = a * co[0] + b * co[3] + c * co[6]
    return (torch.stack(co, -1) / det.unsqueeze(-1)).reshape(A.shape)


@contextlib.contextmanager
def _onnx_friendly_linalg() -> Iterator[None]:
    """While tracing, ``torch.linalg.inv`` / ``torch.inverse`` of 3x3 matrices (intrinsics; kornia inverts with
    ``torch.inverse``) become :func:`_inv3`: ONNX has no matrix inverse. Restored on exit."""
    inv, inverse = torch.linalg.inv, torch.inverse

    def patch(orig):
        def patched(A: torch.Tensor, *args, **kwargs) -> torch.Tensor:
            if not args and not kwargs and A.shape[-2:] == (3, 3):
                return _inv3(A)
            return orig(A, *args, **kwargs)
        return patched

    torch.linalg.inv, torch.inverse = patch(inv), patch(inverse)
    try:
        yield
    finally:
        torch.linalg.inv, torch.inverse = inv, inverse


def check_export_inputs(source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor) -> None:
    """The checks :meth:`FMD.predict` runs on its inputs (which the exported graph leaves out).

    Raises:
        ValueError: as :meth:`FMD.predict` would.
    """
    _check_inputs(source, targets, K, None, None, None, None)


def _parse_positive(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def export_onnx(model: FMD, path: str | os.PathLike, width: int, height: int, views: int = 1,
                opset: int = DEFAULT_OPSET) -> Path:
    """Export ``model`` to an ONNX file for ``(height, width)`` images and ``views`` targets.

    Args:
        model: the network (its parameters' dtype is the graph's).
        path: output ``.onnx`` file (its folder is created).
        width: image width ``W`` in pixels (any size; padding to a multiple of 32 is inside the graph).
        height: image height ``H``.
        views: number of target views ``N``.
        opset: ONNX opset version.

    Returns:
        The path written.

    Raises:
        ValueError: a non-positive size or number of views.
    """
    width = _parse_positive(width, "width")
    height = _parse_positive(height, "height")
    views = _parse_positive(views, "views")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dtype = next(model.parameters()).dtype
    wrapper = ExportWrapper(model, height, width)
    g = torch.Generator().manual_seed(0)
    source = torch.rand(1, 3, height, width, generator=g, dtype=dtype)
    targets = torch.rand(1, views, 3, height, width, generator=g, dtype=dtype)
    f = 0.9 * max(width, height)
    K = torch.tensor([[[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]]], dtype=dtype)
    was_training = model.training
    try:
        with torch.no_grad(), warnings.catch_warnings(), _onnx_friendly_linalg():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", UserWarning)  # the exporter's notes on constant folding and indexing
            torch.onnx.export(wrapper, (source, targets, K), str(path), input_names=list(INPUT_NAMES),
                              output_names=list(OUTPUT_NAMES), opset_version=opset, dynamo=_DYNAMO)
    finally:
        model.train(was_training)
    logger.info("exported %s (%dx%d, %d views, opset %d)", path, width, height, views, opset)
    return path


def onnx_session(path: str | os.PathLike, threads: int | None = None):
    """An onnxruntime CPU session of an exported file (``threads`` intra-op threads, None = its default).

    Raises:
        RuntimeError: onnxruntime is not installed (``pip install onnxruntime``; it is in the ``[test]`` extra).
    """
    try:
        import onnxruntime as ort
    except ModuleNotFoundError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("onnxruntime is not installed: pip install onnxruntime (or the package's [test] "
                           "extra)") from exc
    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def run_onnx(session, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
             check: bool = True) -> dict:
    """Run an exported graph; returns ``{"depth", "R", "t", "flows"}`` as tensors.

    Args:
        session: from :func:`onnx_session`.
        source, targets, K: as :meth:`FMD.predict` takes them, at the exported size and number of views.
        check: run :func:`check_export_inputs` first (the graph itself has no checks).
    """
    if check:
        check_export_inputs(source, targets, K)
    feeds = {name: x.detach().cpu().float().numpy() for name, x in zip(INPUT_NAMES, (source, targets, K))}
    outs = session.run(list(OUTPUT_NAMES), feeds)
    return {name: torch.from_numpy(o) for name, o in zip(OUTPUT_NAMES, outs)}


def compare_with_predict(model: FMD, path: str | os.PathLike, source: torch.Tensor | None = None,
                         targets: torch.Tensor | None = None, K: torch.Tensor | None = None, seed: int = 0) -> dict:
    """Run the exported file with onnxruntime and :meth:`FMD.predict` on the same inputs and compare.

    Missing inputs are random images (seeded) of the graph's size with a plausible ``K``. The exported graph gives
    the network's own depth scale (``predict(depth_scale="network")``): the data-dependent median of
    :func:`fmnet.model.triangulation_scale` is applied after it, outside the graph, as the input checks are.

    Returns:
        ``depth_log_ratio_median`` (median ``|log(d_onnx / d_predict)|`` over pixels where both are > 0),
        ``R_max_abs``, ``t_max_abs``, ``flow_max_abs``.
    """
    session = onnx_session(path)
    shapes = {i.name: i.shape for i in session.get_inputs()}
    _, N, _, H, W = shapes["targets"]
    g = torch.Generator().manual_seed(seed)
    source = torch.rand(1, 3, H, W, generator=g) if source is None else source
    targets = torch.rand(1, N, 3, H, W, generator=g) if targets is None else targets
    if K is None:
        f = 0.9 * max(W, H)
        K = torch.tensor([[[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]])
    ref = model.predict(source, targets, K, depth_scale="network")  # the graph holds the network's own scale
    out = run_onnx(session, source, targets, K)
    d_o, d_p = out["depth"].double(), ref.depth.double().cpu()
    ok = (d_o > 0) & (d_p > 0)
    return {"depth_log_ratio_median": float((d_o[ok].log() - d_p[ok].log()).abs().median()),
            "R_max_abs": float((out["R"] - ref.R.cpu()).abs().max()),
            "t_max_abs": float((out["t"] - ref.t.cpu()).abs().max()),
            "flow_max_abs": float((out["flows"] - ref.flows.cpu()).abs().max())}
