"""Widening the epipolar search of trained weights without changing what they compute.

The flow estimator of an epipolar level reads a cost volume of ``(2 h_max + 1)(2 v_max + 1)`` samples (h-major, as
:func:`fmgeo.epipolar_grid`). A network with a wider search (issue 21 item 2: ``v_max`` at levels 2-1) has more cost
channels, at other indices. :func:`widen_search_state` maps a trained state_dict onto the wider network: every
weight that reads the cost samples (the estimator's dense convs and its flow and up-feature convs; the pose head's
confidence conv and the depth network's projection of the level-1 features, which read the cost volume inside the
estimator's features) keeps its old weights at the samples' new indices and gets zeros for the new samples, so the
widened network computes the same flows, poses and depths as the old one until training moves the new weights.
"""

from __future__ import annotations

import dataclasses
import logging

import torch

from fmnet.config import FMDConfig

__all__ = ["widen_search_state", "sample_index_map"]

log = logging.getLogger(__name__)


def sample_index_map(h_old: int, v_old: int, h_new: int, v_new: int) -> torch.Tensor:
    """Index of each old lattice sample in the wider lattice.

    Args:
        h_old, v_old: the old half ranges along and across the epipolar line.
        h_new, v_new: the new ones, each at least the old.

    Returns:
        ``(D_old,)`` long: old sample ``(a, b)`` (h-major) -> its index among the ``(2 h_new + 1)(2 v_new + 1)``.

    Raises:
        ValueError: a new half range smaller than the old one.
    """
    if h_new < h_old or v_new < v_old:
        raise ValueError(f"the search can only be widened: (h_max, v_max) ({h_old}, {v_old}) -> ({h_new}, {v_new})")
    a = torch.arange(-h_old, h_old + 1)
    b = torch.arange(-v_old, v_old + 1)
    aa, bb = torch.meshgrid(a, b, indexing="ij")
    return ((aa + h_new) * (2 * v_new + 1) + (bb + v_new)).reshape(-1)


def _grow(w: torch.Tensor, dim: int, start: int, index: torch.Tensor, old_n: int, new_n: int) -> torch.Tensor:
    """``w`` with its block ``[start, start + old_n)`` along ``dim`` spread to the indices ``start + index`` of a
    block of ``new_n`` channels (zeros elsewhere); the channels before and after the block kept."""
    shape = list(w.shape)
    shape[dim] += new_n - old_n
    out = w.new_zeros(shape)
    before = w.narrow(dim, 0, start)
    after = w.narrow(dim, start + old_n, w.shape[dim] - start - old_n)
    out.narrow(dim, 0, start).copy_(before)
    out.narrow(dim, start + new_n, after.shape[dim]).copy_(after)
    block = out.narrow(dim, start, new_n)
    block.index_copy_(dim, index.to(w.device), w.narrow(dim, start, old_n))
    return out


def widen_search_state(state: dict[str, torch.Tensor], old: FMDConfig, new: FMDConfig) -> dict[str, torch.Tensor]:
    """A state_dict of ``old`` as one of ``new``, whose epipolar search ranges are as wide or wider.

    Only ``flow.h_max`` / ``flow.v_max`` of the epipolar levels (the levels below the coarsest pose level) may
    differ between the two configs; everything else must match.

    Args:
        state: the old network's state_dict (``FMD.state_dict()`` keys).
        old: its config.
        new: the wider config.

    Returns:
        A new state_dict for ``FMD(new)``: the same tensors, with the weights that read the cost samples grown.

    Raises:
        ValueError: configs that differ in more than the epipolar search ranges, or a narrower range.
    """
    of, nf = old.flow, new.flow
    if dataclasses.replace(nf, h_max=of.h_max, v_max=of.v_max) != of or \
            dataclasses.replace(new, flow=of, preset=old.preset) != dataclasses.replace(old, preset=old.preset):
        raise ValueError("widen_search_state: the configs may differ only in flow.h_max / flow.v_max")
    epipolar = [lv for lv in range(1, 6) if lv < max(of.pose_levels)]
    out = dict(state)
    for lv in range(1, 6):
        i = 5 - lv
        if (of.h_max[i], of.v_max[i]) == (nf.h_max[i], nf.v_max[i]):
            continue
        if lv not in epipolar:
            raise ValueError(f"widen_search_state: level {lv} has no epipolar search (h_max / v_max unused there)")
        index = sample_index_map(of.h_max[i], of.v_max[i], nf.h_max[i], nf.v_max[i])
        old_n, new_n = (2 * of.h_max[i] + 1) * (2 * of.v_max[i] + 1), (2 * nf.h_max[i] + 1) * (2 * nf.v_max[i] + 1)
        widths = of.estimator_channels[i]
        upfeat_in = of.upfeat_channels if lv < 5 else 0
        x_old = old_n + of.pyramid_channels[lv - 1] + 2 + upfeat_in  # x = [cost, features, flow, up-features]
        stack = sum(widths)
        for key in list(out):
            w = out[key]
            if w.dim() != 4 or not key.endswith("weight"):
                continue
            if key.startswith(f"flow_motion.estimators.{lv}.dense.layers."):
                k = int(key.split(".")[5])  # layer k reads [y_k-1, ..., y_1, x]
                start = sum(widths[:k])
                if w.shape[1] != start + x_old:
                    raise ValueError(f"widen_search_state: {key} reads {w.shape[1]} channels, expected "
                                     f"{start + x_old}")
                out[key] = _grow(w, 1, start, index, old_n, new_n)
            elif key.startswith((f"flow_motion.estimators.{lv}.", f"flow_motion.pose_heads.{lv}.")):
                # the layers on the stack's output [y_5, ..., y_1, x] (a pose head's: [that, flow])
                dim = 0 if key.startswith(f"flow_motion.estimators.{lv}.upfeat") else 1  # ConvTranspose2d: (in, out, ..)
                if w.shape[dim] in (stack + x_old, stack + x_old + 2):
                    out[key] = _grow(w, dim, stack, index, old_n, new_n)
            elif lv == 1 and key.startswith("depth_net.feature_proj.") and w.shape[1] == stack + x_old:
                out[key] = _grow(w, 1, stack, index, old_n, new_n)  # the depth network reads the level-1 features
        log.info("widened level %d's search (h_max, v_max) (%d, %d) -> (%d, %d): %d cost samples -> %d",
                 lv, of.h_max[i], of.v_max[i], nf.h_max[i], nf.v_max[i], old_n, new_n)
    return out
