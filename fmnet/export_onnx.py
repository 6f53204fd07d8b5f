"""ONNX export of the whole network for a fixed image size and number of target views.

The exported graph is :meth:`FMD._forward` behind a thin wrapper (:class:`ExportWrapper`): inputs
``source (1, 3, H, W)``, ``targets (1, N, 3, H, W)``, ``K (1, 3, 3)`` in that order; outputs ``depth (1, 1, H, W)``,
``R (1, N, 3, 3)``, ``t (1, N, 3)``, ``flows (1, N, 2, H, W)`` and ``depth_network (1, 1, H, W)``, the quantities of
:meth:`FMD.predict` (replicate padding to a multiple of 32 and the crop back happen inside the graph, since the size
is fixed). ``depth`` is ``predict``'s default (``depth_scale="triangulation"``: the network's depth times the median
ratio of its own flow's triangulation to it, :func:`fmnet.model.triangulation_scale`, computed inside the graph by
:func:`traceable_triangulation_scale`); ``depth_network`` is ``predict(depth_scale="network")``. The argument
checks of ``predict`` (shapes, finiteness, values in [0, 1], intrinsics) are **not** in the graph: a caller of the
ONNX model must validate its inputs itself, e.g. with :func:`check_export_inputs`, which runs ``predict``'s checks.

Example:
    >>> import fmnet
    >>> from fmnet.export_onnx import export_onnx
    >>> path = export_onnx(fmnet.load(), "fmd.onnx", width=320, height=256, views=2)  # doctest: +SKIP
    >>> report = check_onnx(fmnet.load(), path)  # onnxruntime vs predict, other inputs  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import logging
import os
import warnings
from pathlib import Path
from typing import Iterable, Iterator

import torch
from torch import nn

import fmgeo
from fmnet.blocks import upsample_flow
from fmnet.model import _MULTIPLE, FMD, MIN_PARALLAX_DEG, _check_inputs, _check_predict_inputs
from fmnet.padding import InputPadder

__all__ = ["ExportWrapper", "export_onnx", "check_export_inputs", "onnx_session", "run_onnx", "compare_with_predict",
           "traceable_triangulation_scale", "check_inputs_generated", "check_inputs_from_dataset", "check_onnx",
           "CHECK_TOLERANCES", "INPUT_NAMES", "OUTPUT_NAMES"]

logger = logging.getLogger(__name__)

INPUT_NAMES = ("source", "targets", "K")
OUTPUT_NAMES = ("depth", "R", "t", "flows", "depth_network")
# What check_onnx accepts between onnxruntime and predict (measured with the shipped weights: about 1e-6 in depth and
# 1e-7 in R; an untrained tiny network agrees to about 2.5e-3 in depth, docs/performance.md#onnx-export)
CHECK_TOLERANCES = {"depth_log_ratio_median": 1e-2, "depth_network_log_ratio_median": 1e-2, "R_max_abs": 1e-3,
                    "t_max_abs": 1e-3, "flow_max_abs": 0.05}
DEFAULT_OPSET = 17
_DYNAMO = bool(int(os.environ.get("FMD_DYNAMO", "0")))


class ExportWrapper(nn.Module):
    """Traceable inference graph of an :class:`~fmnet.model.FMD` at one fixed size.

    Args:
        model: the network (put in eval mode).
        height: image height ``H``.
        width: image width ``W``.

    ``forward(source, targets, K)`` returns ``(depth, R, t, flows, depth_network)``: the depth, poses and flows of
    :meth:`FMD.predict` (default ``depth_scale="triangulation"``) and the depth of
    ``predict(depth_scale="network")``, without its checks.
    """

    def __init__(self, model: FMD, height: int, width: int) -> None:
        super().__init__()
        self.model = model.eval()
        self.padder = InputPadder(height, width, _MULTIPLE)

    def forward(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor):
        out = self.model._forward(self.padder.pad(source), self.padder.pad(targets), K, None, None, None, "all")
        B, N = targets.shape[:2]
        flow = upsample_flow(out["flows"][-1].flatten(0, 1)).reshape(B, N, 2, *self.padder.padded_size)
        flows, depth = self.padder.unpad(flow), self.padder.unpad(out["depth"])
        scale = traceable_triangulation_scale(depth, flows, K, out["R"], out["t"])
        return depth * scale[:, None, None, None], out["R"], out["t"], flows, depth


def traceable_triangulation_scale(depth: torch.Tensor, flows: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                                  t: torch.Tensor, min_parallax_deg: float = 1.0,
                                  min_fraction: float = 0.02) -> torch.Tensor:
    """:func:`fmnet.model.triangulation_scale` as :meth:`FMD.predict` applies it (no view mask: the first target is
    the scale reference), in operations a trace records: the median over the qualifying pixels is a sort and a
    gather at ``(count - 1) // 2`` (torch's lower median) instead of a per-image boolean selection.

    Args:
        depth: ``(B, 1, H, W)`` the network's depth; flows ``(B, N, 2, H, W)``; K ``(B, 3, 3)``; R ``(B, N, 3, 3)``;
            t ``(B, N, 3)``.
        min_parallax_deg: as :func:`~fmnet.model.triangulation_scale` (pixels of the first target's triangulation,
            made with ``MIN_PARALLAX_DEG`` as ``predict`` does, with at least this parallax).
        min_fraction: fewer qualifying pixels than ``max(16, min_fraction * H * W)`` give the factor 1.

    Returns:
        ``(B,)`` factors (finite, positive), those of :func:`~fmnet.model.triangulation_scale`.
    """
    dt = torch.float64 if flows.dtype == torch.float64 else torch.float32
    tri, ok, par = fmgeo.triangulate_depth(flows[:, 0].to(dt), K.to(dt), R[:, 0].to(dt), t[:, 0].to(dt),
                                           min_parallax_deg=MIN_PARALLAX_DEG, return_parallax=True)
    d = depth.to(dt)
    ok = ok & (par >= min_parallax_deg) & (d > 0) & torch.isfinite(d) & (tri > 0)
    ratio = torch.where(ok, tri / torch.where(ok, d, torch.ones_like(d)), torch.full_like(d, float("inf")))
    ratio, ok = ratio.flatten(1), ok.flatten(1)
    count = ok.to(torch.int64).sum(dim=1)
    lower_median = torch.sort(ratio, dim=1).values.gather(1, ((count - 1).clamp(min=0) // 2)[:, None])[:, 0]
    usable = (count >= max(16, min_fraction * ok.shape[1])) & torch.isfinite(lower_median) & (lower_median > 0)
    return torch.where(usable, lower_median, torch.ones_like(lower_median)).to(depth.dtype)


def _inv3(A: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse (adjugate / determinant) of ``(..., 3, 3)`` matrices, in ops ONNX has: the adjugate's
    columns are the cross products of the rows (``r1 x r2, r2 x r0, r0 x r1``), gathered with constant indices
    (26 ONNX nodes, a third of the entry-by-entry cofactors')."""
    r1, r2 = A[..., [1, 2, 0], :], A[..., [2, 0, 1], :]
    i, j = [1, 2, 0], [2, 0, 1]
    C = r1[..., i] * r2[..., j] - r1[..., j] * r2[..., i]  # rows: r1 x r2, r2 x r0, r0 x r1
    det = (A[..., :1, :] * C[..., :1, :]).sum((-2, -1), keepdim=True)
    return C.transpose(-2, -1) / det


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
        ValueError: as :meth:`FMD.predict` would: bad shapes, non-finite values, images outside ``[0, 1]``
            (e.g. 0..255), invalid intrinsics.
    """
    _check_inputs(source, targets, K, None, None, None, None)
    _check_predict_inputs(source, targets, None, None)


def _parse_positive(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def export_onnx(model: FMD, path: str | os.PathLike, width: int, height: int, views: int = 1,
                opset: int = DEFAULT_OPSET) -> Path:
    """Export ``model`` to an ONNX file for ``(height, width)`` images and ``views`` targets.

    Args:
        model: the network (its parameters' dtype is the graph's).
        path: output ``.onnx`` file (its folder is created; written to a temporary file that replaces ``path``
            only when complete).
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
    K = _plausible_K(height, width, dtype)
    was_training = model.training
    # written to a temporary file beside path, renamed over it when complete: a failed (re-)export (a full disk,
    # Ctrl-C) leaves the earlier file as it was
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.onnx")
    try:
        with torch.no_grad(), warnings.catch_warnings(), _onnx_friendly_linalg():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", UserWarning)  # the exporter's notes on constant folding and indexing
            torch.onnx.export(wrapper, (source, targets, K), str(tmp), input_names=list(INPUT_NAMES),
                              output_names=list(OUTPUT_NAMES), opset_version=opset, dynamo=_DYNAMO)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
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
    """Run an exported graph; returns ``{"depth", "R", "t", "flows", "depth_network"}`` as tensors (the outputs the
    file has: a graph exported before ``depth_network`` existed has the first four, its ``depth`` the network's).

    Args:
        session: from :func:`onnx_session`.
        source, targets, K: as :meth:`FMD.predict` takes them, at the exported size and number of views.
        check: run :func:`check_export_inputs` first (the graph itself has no checks).
    """
    if check:
        check_export_inputs(source, targets, K)
    feeds = {name: x.detach().cpu().float().numpy() for name, x in zip(INPUT_NAMES, (source, targets, K))}
    names = [o.name for o in session.get_outputs()]
    outs = session.run(names, feeds)
    return {name: torch.from_numpy(o) for name, o in zip(names, outs)}


def _graph_shape(session) -> tuple[int, int, int]:
    """``(N, H, W)`` of an exported graph's ``targets`` input."""
    _, N, _, H, W = {i.name: i.shape for i in session.get_inputs()}["targets"]
    return int(N), int(H), int(W)


def _plausible_K(H: int, W: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    f = 0.9 * max(W, H)
    return torch.tensor([[[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]], dtype=dtype)


def _log_ratio_median(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double().cpu()
    ok = (a > 0) & (b > 0)
    return float((a[ok].log() - b[ok].log()).abs().median()) if bool(ok.any()) else float("inf")


def compare_with_predict(model: FMD, path: str | os.PathLike, source: torch.Tensor | None = None,
                         targets: torch.Tensor | None = None, K: torch.Tensor | None = None, seed: int = 0,
                         session=None) -> dict:
    """Run the exported file with onnxruntime and :meth:`FMD.predict` on the same inputs and compare.

    Missing inputs are random images (seeded; ``seed=0`` gives the images the graph was traced with) of the graph's
    size with a plausible ``K``. The graph's ``depth`` is compared with ``predict``'s default depth
    (``depth_scale="triangulation"``), its ``depth_network`` with ``predict(depth_scale="network")``.

    Args:
        session: an :func:`onnx_session` of ``path`` to reuse (None = a new one).

    Returns:
        ``depth_log_ratio_median`` (median ``|log(d_onnx / d_predict)|`` over pixels where both are > 0),
        ``depth_network_log_ratio_median`` (the same for the network's own scale), ``depth_scale`` (predict's
        triangulation factor: its default depth over its network depth, median over pixels), ``R_max_abs``,
        ``t_max_abs``, ``flow_max_abs``.

    Raises:
        ValueError: the inputs fail :func:`check_export_inputs`, or the file has no ``depth_network`` output (exported
            by an earlier version, which held the network's scale as ``depth``: export it again).
    """
    session = onnx_session(path) if session is None else session
    N, H, W = _graph_shape(session)
    g = torch.Generator().manual_seed(seed)
    source = torch.rand(1, 3, H, W, generator=g) if source is None else source
    targets = torch.rand(1, N, 3, H, W, generator=g) if targets is None else targets
    K = _plausible_K(H, W) if K is None else K
    out = run_onnx(session, source, targets, K)
    if "depth_network" not in out:
        raise ValueError(f"{path}: the graph has no 'depth_network' output (exported by an earlier fmd, whose 'depth' "
                         "is predict(depth_scale='network')): export it again")
    # fp32: the graph is float32 (predict's default "auto" may run bf16 on this CPU)
    ref = model.predict(source, targets, K, working_size=None, precision="fp32")  # the graph runs at its exported size
    ref_net = model.predict(source, targets, K, depth_scale="network", working_size=None, precision="fp32")
    return {"depth_log_ratio_median": _log_ratio_median(out["depth"], ref.depth),
            "depth_network_log_ratio_median": _log_ratio_median(out["depth_network"], ref_net.depth),
            "depth_scale": float((ref.depth.double() / ref_net.depth.double()).median()),
            "R_max_abs": float((out["R"] - ref.R.cpu()).abs().max()),
            "t_max_abs": float((out["t"] - ref.t.cpu()).abs().max()),
            "flow_max_abs": float((out["flows"] - ref.flows.cpu()).abs().max())}


#: an input of :func:`check_onnx`: ``(name, source (1, 3, H, W), targets (1, N, 3, H, W), K (1, 3, 3))``
CheckInput = tuple[str, torch.Tensor, torch.Tensor, torch.Tensor]


def check_inputs_generated(height: int, width: int, views: int, seed: int = 1) -> list[CheckInput]:
    """Inputs for :func:`check_onnx` that are not the trace's: random images of another seed than the trace's
    (which uses seed 0) and, with the ``cli`` extra installed, a scene of the generator rendered at the graph's size
    (without it: skipped, with a log line)."""
    g = torch.Generator().manual_seed(seed)
    inputs = [(f"random images (seed {seed})", torch.rand(1, 3, height, width, generator=g),
               torch.rand(1, views, 3, height, width, generator=g), _plausible_K(height, width))]
    try:
        from fmnet.data import make_dataset
    except ModuleNotFoundError as exc:
        logger.info("no generated scene for the check (%s)", exc)
        return inputs
    s = make_dataset("synthetic", num_views=views + 1, size=(width, height), seed=seed, length=1)[0]
    inputs.append((f"generated scene (seed {seed})", s["source"][None], s["targets"][None], s["K"][None]))
    return inputs


def check_inputs_from_dataset(format: str, path: str | os.PathLike | None, height: int, width: int, views: int,
                              limit: int = 2, **options) -> list[CheckInput]:
    """The first ``limit`` samples of any :func:`fmnet.data.make_dataset` loader at the graph's size (resized with
    ``K`` adjusted), for :func:`check_onnx`: e.g. real 7-Scenes pairs.

    Raises:
        ValueError: a non-positive ``limit``, an unknown format, or a dataset with no samples.
        FileNotFoundError: the data path does not exist.
    """
    limit = _parse_positive(limit, "limit")
    from fmnet.data import make_dataset

    ds = make_dataset(format, path, num_views=views + 1, size=(width, height), **options)
    if len(ds) == 0:
        raise ValueError(f"check data {path!r} ({format}): no samples of {views + 1} views")
    out = []
    for i in range(min(limit, len(ds))):
        s = ds[i]
        out.append((f"{format}: {s.get('name') or i}", s["source"][None], s["targets"][None], s["K"][None]))
    return out


def check_onnx(model: FMD, path: str | os.PathLike, inputs: Iterable[CheckInput] | None = None,
               tolerances: dict | None = None, session=None) -> list[dict]:
    """:func:`compare_with_predict` on each input (default: :func:`check_inputs_generated`), one onnxruntime session.

    Args:
        model: the network that was exported.
        path: the exported file.
        inputs: ``(name, source, targets, K)`` tuples at the graph's size.
        tolerances: largest accepted differences (default :data:`CHECK_TOLERANCES`).
        session: an :func:`onnx_session` of ``path`` to reuse (None = a new one).

    Returns:
        One dict per input: ``name``, the figures of :func:`compare_with_predict`, and ``ok`` (every figure within
        its tolerance).
    """
    tolerances = CHECK_TOLERANCES if tolerances is None else tolerances
    session = onnx_session(path) if session is None else session
    N, H, W = _graph_shape(session)
    inputs = check_inputs_generated(H, W, N) if inputs is None else inputs
    report = []
    for name, source, targets, K in inputs:
        err = compare_with_predict(model, path, source, targets, K, session=session)
        ok = all(err[k] <= v for k, v in tolerances.items())
        if not ok:
            logger.warning("onnxruntime differs from predict on %s: %s", name,
                           ", ".join(f"{k} {err[k]:.2e} > {v:.0e}" for k, v in tolerances.items() if err[k] > v))
        report.append({"name": name, **err, "ok": ok})
    return report
