"""The depth network: per-pair inputs (triangulation layer), the two-view encoder, and fusion of N pairs.

Input of the encoder for each source-target pair, all at the input resolution ``(H, W)``:

- the triangulation layer ``tri = [x + w, a = K R K^-1 [x, 1], b = K t]`` (``fmgeo.triangulation_layer``),
  normalised: ``x + w`` to grid coordinates in [-1, 1] (``fmgeo.normalize_pixels``), and ``a``, ``b`` both
  divided by ``|a|`` per pixel. The triangulation constraint ``x + w ~ a d + b`` is invariant to a common scale
  of ``a`` and ``b``, so this normalisation keeps the depth ``d`` (in units of the translation the layer was
  given) determined by the inputs, while bounding them (``|a / |a|| = 1``, ``|b| / |a| ~ f |t| / |[x, 1]|``).
  With ``tri=False`` (the ablation) the layer is replaced by the directly triangulated depth
  (``fmgeo.triangulate_depth``, invalid = 0, clipped to ``DepthConfig.max_tri_depth``);
- the source image minus 0.5 (3 ch);
- the flow, upsampled from level 1 and normalised like ``x + w`` (``2 w / (W - 1, H - 1)``, 2 ch);
- the level-1 flow-estimator features through a 1x1 conv to ``DepthConfig.feature_channels``, upsampled.

The encoder's five stride-2 stages give depth codes at levels 1..5; the codes of the N pairs are mean-pooled
over the valid views at every level (:func:`fmnet.fusion.mean_pool_views`) and decoded with the source image
(:class:`fmnet.fusion.FusionDecoder`). With N = 1 this is the two-view network.
"""

from __future__ import annotations

import torch
import torch.nn.functional as nnf
from torch import nn
from torch.profiler import record_function

import fmgeo
from fmnet.blocks import conv, resize_to, upsample_flow
from fmnet.config import FMDConfig
from fmnet.fusion import FusionDecoder, mean_pool_views

__all__ = ["DepthEncoder", "DepthNet", "depth_inputs_from_flow", "triangulation_anchor_inputs", "fuse_anchors"]

_NORM_EPS = 1e-8


def depth_inputs_from_flow(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                           tri: bool = True, max_tri_depth: float = 100.0) -> torch.Tensor:
    """Geometric inputs of the depth network for each pair: the normalised triangulation layer and flow.

    Args:
        flow: ``(M, 2, H, W)`` source -> target flow in pixels of ``(H, W)``.
        K: ``(M, 3, 3)`` intrinsics of ``(H, W)``.
        R: ``(M, 3, 3)`` rotation of ``T_tgt_src``.
        t: ``(M, 3)`` translation (already divided by the reference norm).
        tri: True = normalised triangulation layer (8 ch); False = clipped direct depth (1 ch).
        max_tri_depth: clip of the direct depth.

    Returns:
        ``(M, 10, H, W)`` (``tri``) or ``(M, 3, H, W)``: ``[geometry, normalised flow (2)]``.
    """
    M, _, H, W = flow.shape
    if tri:
        layer = fmgeo.triangulation_layer(flow, K, R, t)
        xw = fmgeo.normalize_pixels(layer[:, 0:2].permute(0, 2, 3, 1), H, W).permute(0, 3, 1, 2)
        a, b = layer[:, 2:5], layer[:, 5:8]
        inv = torch.rsqrt((a * a).sum(dim=1, keepdim=True).clamp(min=_NORM_EPS ** 2))  # = 1 / max(|a|, eps)
        geo = torch.cat([xw, a * inv, b * inv], dim=1)
    else:
        depth, valid = fmgeo.triangulate_depth(flow, K, R, t)
        geo = torch.where(valid, depth.clamp(0.0, max_tri_depth), torch.zeros_like(depth))
    scale = flow.new_tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)]).reshape(1, 2, 1, 1)
    return torch.cat([geo, flow * scale], dim=1)


def triangulation_anchor_inputs(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                                min_parallax_deg: float = 0.25,
                                max_log_depth: float = 10.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pair direct triangulation as depth-network inputs and anchor (no gradient: a fixed reference).

    Args:
        flow: ``(M, 2, H, W)`` flow in pixels of ``(H, W)``.
        K: ``(M, 3, 3)``.
        R: ``(M, 3, 3)``.
        t: ``(M, 3)`` (divided by the reference norm).
        min_parallax_deg: parallax below which a pixel does not triangulate.
        max_log_depth: clamp of the log-depth.

    Returns:
        ``inputs (M, 3, H, W)`` = ``[log-depth (0 where invalid), valid, log(1 + parallax deg) / 3]``,
        ``log_depth (M, 1, H, W)`` and the anchor weight ``(M, 1, H, W)`` (parallax in degrees, capped at 10,
        0 where invalid).
    """
    with torch.no_grad():
        d, valid, par = fmgeo.triangulate_depth(flow.detach().float(), K.float(), R.detach().float(),
                                                t.detach().float(), min_parallax_deg=min_parallax_deg,
                                                return_parallax=True)
        logd = torch.where(valid, d.clamp_min(1e-6).log().clamp(-max_log_depth, max_log_depth), torch.zeros_like(d))
        v = valid.float()
        inputs = torch.cat([logd, v, torch.log1p(par.clamp(0.0, 90.0)) / 3.0], dim=1)
        weight = v * par.clamp(0.0, 10.0)
    dtype = flow.dtype
    return inputs.to(dtype), logd.to(dtype), weight.to(dtype)


def fuse_anchors(log_depth: torch.Tensor, weight: torch.Tensor, view_mask: torch.Tensor | None) -> torch.Tensor:
    """Parallax-weighted mean over views of the triangulated log-depths, holes filled with the image median.

    Args:
        log_depth: ``(B, N, 1, H, W)``.
        weight: ``(B, N, 1, H, W)`` (0 = no triangulation).
        view_mask: ``(B, N)`` bool or None.

    Returns:
        ``(B, 1, H, W)`` anchor log-depth (0 for an element where nothing triangulates, e.g. pure rotation).
    """
    with torch.no_grad():
        if view_mask is not None:
            weight = weight * view_mask[:, :, None, None, None].to(weight.dtype)
        wsum = weight.sum(1)
        fused = (log_depth * weight).sum(1) / wsum.clamp_min(1e-6)
        ok = wsum > 1e-6
        B = fused.shape[0]
        # lower median of the covered pixels, the holes ranked last (1e30)
        flat = torch.where(ok, fused, torch.full_like(fused, 1e30)).reshape(B, -1)
        count = ok.reshape(B, -1).sum(dim=1, keepdim=True)
        k = (count - 1).clamp_min(0) // 2
        if torch.jit.is_tracing():  # a sort and a gather: plain ops, so it exports to ONNX
            med = flat.sort(dim=1).values.gather(1, k)[:, 0]
        else:  # the same element by selection, O(HW) instead of a sort (4.5 ms at 320x256 on one CPU thread)
            med = torch.stack([row.kthvalue(int(kb) + 1).values for row, kb in zip(flat, k[:, 0].tolist())])
        med = torch.where(count[:, 0] > 0, med, torch.zeros_like(med))
        return torch.where(ok, fused, med[:, None, None, None].expand_as(fused))


class DepthEncoder(nn.Module):
    """Two-view encoder: five stages of (3x3 stride-2 conv, 3x3 conv); their outputs are the depth codes.

    Args:
        in_channels: input channels.
        channels: channels of the stages (levels 1..5).
        slope: LeakyReLU negative slope.

    Shape:
        ``(M, in_channels, H, W)`` -> list of 5 codes ``(M, channels[l-1], H / 2**l, W / 2**l)``, level 1 first.
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...], slope: float = 0.1) -> None:
        super().__init__()
        self.stages = nn.ModuleList()
        ch = in_channels
        for c in channels:
            self.stages.append(nn.Sequential(conv(ch, c, 3, 2, slope), conv(c, c, 3, 1, slope)))
            ch = c

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        codes = []
        for stage in self.stages:
            x = stage(x)
            codes.append(x)
        return codes


class DepthNet(nn.Module):
    """Depth network with multi-view fusion (encoder per pair, mean-pooled codes, fusion decoder).

    Args:
        config: the full :class:`~fmnet.config.FMDConfig` (uses ``config.depth`` and ``config.tri``).
        flow_feature_channels: channels of the level-1 flow-estimator features.
    """

    def __init__(self, config: FMDConfig, flow_feature_channels: int) -> None:
        super().__init__()
        cfg = config.depth
        self.config = config
        self.tri = config.tri
        self.feature_proj = conv(flow_feature_channels, cfg.feature_channels, 1, 1, cfg.leaky_slope)
        self.geometry_channels = 8 if self.tri else 1
        self.anchor = cfg.anchor
        self.anchor_channels = 3 if self.anchor == "triangulation" else 0
        self.in_channels = self.geometry_channels + 2 + 3 + cfg.feature_channels + self.anchor_channels
        self.encoder = DepthEncoder(self.in_channels, cfg.encoder_channels, cfg.leaky_slope)
        self.decoder = FusionDecoder(cfg.encoder_channels, cfg.decoder_channels, cfg.image_channels,
                                     cfg.max_log_depth, cfg.leaky_slope)

    def forward(self, source: torch.Tensor, flow: torch.Tensor, features: torch.Tensor, K: torch.Tensor,
                R: torch.Tensor, t: torch.Tensor, view_mask: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Log-depth of the source at levels 3, 2, 1 from N pairs.

        Args:
            source: ``(B, 3, H, W)``.
            flow: ``(B*N, 2, H / 2, W / 2)`` level-1 flow in level-1 pixels.
            features: ``(B*N, C, H / 2, W / 2)`` level-1 flow-estimator features.
            K: ``(B, 3, 3)`` intrinsics of ``(H, W)``.
            R: ``(B, N, 3, 3)`` rotations used for the triangulation layer.
            t: ``(B, N, 3)`` translations, divided by the reference norm.
            view_mask: ``(B, N)`` bool or None (all valid).

        Returns:
            list of 3 log-depths ``(B, 1, H / 2**l, W / 2**l)`` for levels 3, 2, 1, in units of ``|t|`` = 1.
        """
        B, N = R.shape[:2]
        M = B * N
        H, W = source.shape[-2:]
        with record_function("fmd.depth.inputs"):
            flow_full = upsample_flow(flow)
            K_m = K.unsqueeze(1).expand(B, N, 3, 3).reshape(M, 3, 3)
            geo = depth_inputs_from_flow(flow_full, K_m, R.reshape(M, 3, 3), t.reshape(M, 3), self.tri,
                                         self.config.depth.max_tri_depth)
            feats = resize_to(self.feature_proj(features), (H, W))
            src = (source - 0.5).unsqueeze(1).expand(B, N, 3, H, W).reshape(M, 3, H, W)
            parts = [geo, src, feats]
            anchors = None
            if self.anchor == "triangulation":
                cfg = self.config.depth
                extra, logd, weight = triangulation_anchor_inputs(flow_full, K_m, R.reshape(M, 3, 3),
                                                                  t.reshape(M, 3), cfg.anchor_min_parallax_deg,
                                                                  cfg.max_log_depth)
                parts.append(extra)
                anchor = fuse_anchors(logd.reshape(B, N, 1, H, W), weight.reshape(B, N, 1, H, W), view_mask)
                anchors = [nnf.avg_pool2d(anchor, 2 ** lv) for lv in (3, 2, 1)]
            x = torch.cat(parts, dim=1)
        with record_function("fmd.depth.encoder"):
            codes = self.encoder(x)
        with record_function("fmd.depth.fusion"):
            pooled = [mean_pool_views(c.reshape(B, N, *c.shape[1:]), view_mask) for c in codes]
            return self.decoder(pooled, source, anchors)
