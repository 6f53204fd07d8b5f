"""The default pose of the pipeline (``--poses auto``): the best source the toolkit has, per target, said which.

For each target, in order, the first source that passes its checks gives the pose:

1. ``"classic"``: the classic pipeline (SIFT, MAGSAC++ consensus, 8-point LO, pycolmap's relative-pose refinement,
   two-view bundle adjustment: :func:`baselines.classic.estimate_two_view`) on the images at their **own**
   resolution. Its checks: enough matches and inliers, cheirality, and a translation that a pure rotation does not
   explain (COLMAP's model selection).
2. ``"joint"``: one robust solve over the SIFT matches **and** the network's dense flow (a grid of flow
   correspondences): OpenCV's MAGSAC++ essential matrix, the cheirality check, pycolmap's refinement on the
   inliers. For pairs with too little texture for SIFT alone. Its checks: enough inliers, a share of inliers, the
   decomposition in front of both cameras, an observable translation.
3. ``"network"``: the network's own pose (:meth:`fmnet.FMD.predict`), always available.

A target whose translation is unobservable (the classic model selection says a pure rotation explains the
matches) keeps the network's pose with ``observable = False``: its depth is not determined, and the pipeline says
so (``valid`` is False there); it is never silently guessed.

Every target's record says where its pose came from (``source``), how many correspondences support it
(``inliers`` of ``matches``) and a ``confidence`` in [0, 1]: the share of the correspondences the pose explains
within the inlier threshold (for the network's pose: the share of its own dense flow within 1 px of its epipolar
lines, at the network's resolution).

The network then estimates flow and depth along the epipolar lines of the chosen poses
(:func:`fmnet.pipeline.predict_views` with them as known poses).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

import fmgeo

__all__ = ["AutoConfig", "TargetPose", "AutoMethod", "auto_poses", "auto_job", "network_pass", "relative_scales",
           "network_pose_confidence", "joint_pose", "sweep_fused_depth", "sweep_validity", "POSE_SOURCES",
           "DEPTH_SOURCES"]

log = logging.getLogger("fmnet.pipeline")

POSE_SOURCES = ("classic", "joint", "network")
DEPTH_SOURCES = ("network", "triangulation", "sweep")


@dataclass(frozen=True)
class AutoConfig:
    """Options of :func:`auto_poses`.

    Attributes:
        sources: the pose sources to try, in order (a subset of :data:`POSE_SOURCES`; ``"network"`` last).
        joint_points: flow correspondences (a regular grid over the source) in the joint solve.
        joint_threshold_px: inlier threshold of the joint solve (Sampson distance, pixels of the images the solve
            runs on); the network's flow is off by a few pixels, so this is looser than the classic 3 px.
        joint_min_inliers: fewest inliers for a joint pose.
        joint_min_inlier_ratio: fewest share of inliers among the joint correspondences.
        network_threshold_px: the Sampson distance (network pixels) within which the network's flow counts as
            explained by its own pose (its ``confidence``).
        seed: OpenCV's RNG seed for the joint solve (reproducible results).
        depth: ``"sweep"`` (default): see below; ``"network"``: the depth network's output along the chosen
            poses; ``"triangulation"``: where
            the flow along the chosen poses triangulates (:func:`fmgeo.triangulate_depth` of the first target,
            parallax at least ``min_parallax_deg``) that depth, elsewhere the network's.
            ``"sweep"``: the classic plane sweep + SGM (:func:`baselines.classic.plane_sweep_sgm`, at the
            network size, along the chosen poses) where it is confident (textured, unique, photo-consistent),
            elsewhere the network's, put on the sweep's scale by the median ratio over the pixels both cover.
        min_parallax_deg: the parallax a triangulated pixel needs with ``depth = "triangulation"``.
        sweep_agree: with ``depth = "sweep"``, take the sweep's depth only where it is within this relative
            difference of the network's (None: wherever the sweep is confident).
    """

    sources: tuple[str, ...] = POSE_SOURCES
    joint_points: int = 2000
    joint_threshold_px: float = 4.0
    joint_min_inliers: int = 50
    joint_min_inlier_ratio: float = 0.3
    network_threshold_px: float = 1.0
    seed: int = 0
    depth: str = "sweep"
    min_parallax_deg: float = 1.0
    sweep_agree: float | None = None

    def __post_init__(self) -> None:
        if self.depth not in DEPTH_SOURCES:
            raise ValueError(f"AutoConfig.depth: expected one of {DEPTH_SOURCES}, got {self.depth!r}")
        bad = [s for s in self.sources if s not in POSE_SOURCES]
        if bad or not self.sources:
            raise ValueError(f"AutoConfig.sources: expected a non-empty subset of {POSE_SOURCES}, got {self.sources}")


@dataclass
class TargetPose:
    """The pose of one target and where it came from.

    Attributes:
        T: ``(4, 4)`` float64 ``T_tgt_src`` with a unit translation.
        source: ``"classic"``, ``"joint"`` or ``"network"``.
        inliers: correspondences the pose explains (SIFT inliers for classic; SIFT + flow for joint; flow pixels
            within ``network_threshold_px`` for the network).
        matches: correspondences it was chosen from.
        confidence: ``inliers / matches`` in [0, 1].
        observable: False where the translation is unobservable (a pure rotation explains the matches).
        rejected: per source tried before this one, why it was not used.
        geometry: the classic pipeline's ``TwoViewGeometry`` where it gave the pose.
        observability: the classic model selection's verdict on these images, as
            :func:`baselines.classic.translation_observability` returns it, where the classic pipeline ran (its
            first half is that check), else None; :func:`fmnet.pipeline.source_validity` reuses it instead of
            matching the images again.
    """

    T: torch.Tensor
    source: str
    inliers: int = 0
    matches: int = 0
    confidence: float = 0.0
    observable: bool = True
    rejected: dict[str, str] = field(default_factory=dict)
    geometry: Any = field(default=None, repr=False, compare=False)
    observability: dict[str, Any] | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly record (without the matrix)."""
        d = {k: v for k, v in asdict(self).items() if k not in ("T", "geometry", "observability")}
        d["pose_source"] = d.pop("source")
        return d


def _pose_matrix(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``(4, 4)`` float64 ``T_tgt_src`` of ``R`` and the direction of ``t``."""
    t = t.detach().double().reshape(1, 3)
    return fmgeo.pose_from_rt(R.detach().double().reshape(1, 3, 3), t / t.norm().clamp_min(1e-12))[0]


def network_pose_confidence(flow: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                            threshold_px: float = 1.0, max_points: int = 4000) -> tuple[int, int]:
    """How much of a dense flow a pose explains: pixels within ``threshold_px`` (Sampson) of its epipolar lines.

    Args:
        flow: ``(2, H, W)`` source -> target flow in pixels of ``K``.
        K: ``(3, 3)`` intrinsics.
        R: ``(3, 3)``, ``t``: ``(3,)`` the pose ``T_tgt_src``.
        threshold_px: inlier threshold, pixels.
        max_points: a regular subsample of the pixels.

    Returns:
        ``(inliers, points)``.
    """
    p1, p2 = _flow_correspondences(flow, K, K, max_points)
    if len(p1) == 0:
        return 0, 0
    x1, x2 = torch.from_numpy(p1), torch.from_numpy(p2)
    Kd = K.detach().double().cpu().reshape(1, 3, 3)
    F = fmgeo.fundamental_from_pose(Kd, Kd, R.detach().double().cpu().reshape(1, 3, 3),
                                    t.detach().double().cpu().reshape(1, 3))
    err = fmgeo.sampson_distance(x1[None], x2[None], F)[0]
    return int((err < threshold_px ** 2).sum()), int(len(x1))


def _flow_correspondences(flow: torch.Tensor, K_flow: torch.Tensor, K: torch.Tensor,
                          points: int) -> tuple[np.ndarray, np.ndarray]:
    """A regular grid of flow correspondences, moved from the flow's pixels (``K_flow``) into those of ``K``."""
    h, w = flow.shape[-2:]
    step = max(1, int(math.sqrt(h * w / max(points, 1))))
    grid = fmgeo.pixel_grid(h, w, dtype=torch.float64)[0][:, step // 2::step, step // 2::step].reshape(2, -1)
    f = flow.detach().double().cpu()[:, step // 2::step, step // 2::step].reshape(2, -1)
    x1, x2 = grid, grid + f
    ok = (x2[0] >= 0) & (x2[0] <= w - 1) & (x2[1] >= 0) & (x2[1] <= h - 1) & torch.isfinite(x2).all(0)
    # pixels of the flow -> normalised camera coordinates -> pixels of K (same camera, another resolution)
    Kf, Kt = K_flow.detach().double().cpu(), K.detach().double().cpu()
    M = Kt @ torch.linalg.inv(Kf)

    def move(x: torch.Tensor) -> np.ndarray:
        hx = torch.cat([x, torch.ones(1, x.shape[1], dtype=torch.float64)], 0)
        y = M @ hx
        return (y[:2] / y[2:]).T.numpy()

    return move(x1[:, ok]), move(x2[:, ok])


def joint_pose(pts_src: np.ndarray, pts_tgt: np.ndarray, K: torch.Tensor, threshold_px: float,
               min_inliers: int, min_inlier_ratio: float, seed: int = 0
               ) -> tuple[torch.Tensor, torch.Tensor, int, np.ndarray]:
    """One robust relative-pose solve over correspondences of any origin (SIFT matches and flow).

    OpenCV's MAGSAC++ essential matrix (``cv2.USAC_MAGSAC``), the decomposition with most inliers in front of both
    cameras (``cv2.recoverPose``), then pycolmap's ``refine_relative_pose`` (tangent Sampson error) on the inliers.

    Args:
        pts_src: ``(M, 2)`` source pixels; ``pts_tgt``: ``(M, 2)`` target pixels.
        K: ``(3, 3)`` intrinsics of both.
        threshold_px: inlier threshold, pixels.
        min_inliers: fewest inliers; ``min_inlier_ratio``: fewest share of inliers.
        seed: OpenCV's RNG seed.

    Returns:
        ``(R (3, 3) float64, t (3,) float64 unit, inliers, mask (M,) bool)``.

    Raises:
        baselines.classic.ClassicFailure: too few correspondences or inliers, no decomposition in front of both
            cameras, or a translation a pure rotation explains (reasons ``"matches"``, ``"inliers"``,
            ``"cheirality"``, ``"rotation"``).
    """
    import cv2

    from baselines.classic import ClassicFailure, rotation_inlier_ratio
    from baselines.classic.bundle_adjustment import refine_relative_pose_colmap

    m = len(pts_src)
    info = {"num_matches": m}
    if m < max(8, min_inliers):
        raise ClassicFailure(f"too few correspondences: {m}", "matches", info)
    Kn = np.ascontiguousarray(K.detach().double().cpu().numpy())
    p1 = np.ascontiguousarray(pts_src, dtype=np.float64)
    p2 = np.ascontiguousarray(pts_tgt, dtype=np.float64)
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(p1, p2, Kn, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=float(threshold_px))
    if E is None or mask is None or E.shape != (3, 3):
        raise ClassicFailure("no essential matrix has a consensus", "inliers", info)
    inl = mask.ravel().astype(bool)
    n_in = int(inl.sum())
    info["num_inliers"] = n_in
    if n_in < min_inliers or n_in < min_inlier_ratio * m:
        raise ClassicFailure(f"too few inliers: {n_in} of {m}", "inliers", info)
    ratio, _ = rotation_inlier_ratio(torch.from_numpy(p1[inl]), torch.from_numpy(p2[inl]), K.double(), 1.0)
    if ratio >= 0.8:
        raise ClassicFailure(f"translation unobservable: a pure rotation explains {ratio:.0%} of the inliers",
                             "rotation", info)
    n_front, R, t, mask2 = cv2.recoverPose(E, p1[inl], p2[inl], Kn)
    if n_front < 0.6 * n_in:
        raise ClassicFailure(f"no motion puts enough inliers in front of both cameras: {n_front} of {n_in}",
                             "cheirality", info)
    R_t, t_t = torch.from_numpy(R).double(), torch.from_numpy(t.ravel()).double()
    R_r, t_r = refine_relative_pose_colmap(R_t, t_t, torch.from_numpy(p1[inl]), torch.from_numpy(p2[inl]),
                                           K.double())
    if torch.isfinite(R_r).all() and torch.isfinite(t_r).all():
        R_t, t_t = R_r, t_r
    return R_t, t_t / t_t.norm().clamp_min(1e-12), n_in, inl


def auto_poses(source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor, network: Any = None,
               config: AutoConfig | None = None) -> list[TargetPose]:
    """The pose of every target from the best source that passes its checks (module docstring).

    Args:
        source: ``(3, H, W)`` source image in [0, 1] at the resolution the classic solve should use (the images'
            own); ``targets``: ``(N, 3, H, W)``; ``K``: ``(3, 3)`` of those pixels.
        network: the network's first pass, or a callable returning it (called only when a target needs it, so a
            pair the classic pipeline poses costs no extra network run): a dict with ``flows (N, 2, h, w)`` in
            pixels of ``K_net (3, 3)``, ``R (N, 3, 3)``, ``t (N, 3)``. None: no network (then a target the other
            sources cannot pose gets ``source = "none"`` and an identity pose).
        config: the sources to try and their thresholds.

    Returns:
        One :class:`TargetPose` per target, translations of unit length (their relative scale is the caller's:
        :func:`fmnet.pipeline.translation_scales`).
    """
    config = config or AutoConfig()
    n = targets.shape[0]
    have_classic = True
    try:
        from baselines.classic import ClassicFailure, PoseConfig, estimate_two_view, match_descriptors, sift_features
    except ImportError as exc:  # the core install: no OpenCV / pycolmap
        have_classic = False
        log.warning("--poses auto: the classic pipeline is not installed (%s); using the network's poses "
                    "(pip install 'fmd-sfm[baselines]')", exc)
    net_cache: dict[str, Any] = {}

    def net() -> dict | None:
        if "v" not in net_cache:
            net_cache["v"] = network() if callable(network) else network
        return net_cache["v"]

    pose_cfg = PoseConfig() if have_classic else None
    feats = sift_features(source, pose_cfg.sift) if have_classic and (
        "classic" in config.sources or "joint" in config.sources) else None
    out: list[TargetPose] = []
    for i in range(n):
        rejected: dict[str, str] = {}
        observable = True
        chosen: TargetPose | None = None
        sift_pair: tuple[np.ndarray, np.ndarray] | None = None
        if have_classic and "classic" in config.sources:
            try:
                g = estimate_two_view(source, targets[i], K, pose_cfg, features_src=feats)
                m = int(g.info.get("num_matches", len(g.pts_src)))
                k = int(g.info.get("num_inliers", len(g.pts_src)))
                chosen = TargetPose(_pose_matrix(g.R, g.t), "classic", k, m, k / max(m, 1), geometry=g)
                verdict = _observability_from(None, g.info, pose_cfg)
            except ClassicFailure as exc:
                rejected["classic"] = str(exc)
                observable = exc.reason != "rotation"
                verdict = _observability_from(exc.reason, exc.info, pose_cfg)
        if chosen is None and have_classic and "joint" in config.sources and observable and net() is not None:
            f_tgt = sift_features(targets[i], pose_cfg.sift)
            idx = match_descriptors(feats.descriptors, f_tgt.descriptors, pose_cfg.sift.ratio, pose_cfg.sift.mutual)
            sift_pair = (feats.keypoints[idx[:, 0]].astype(np.float64), f_tgt.keypoints[idx[:, 1]].astype(np.float64))
            nw = net()
            fs, ft = _flow_correspondences(nw["flows"][i], nw["K_net"], K, config.joint_points)
            p1 = np.concatenate([sift_pair[0], fs]) if len(idx) else fs
            p2 = np.concatenate([sift_pair[1], ft]) if len(idx) else ft
            try:
                R, t, k, _ = joint_pose(p1, p2, K, config.joint_threshold_px, config.joint_min_inliers,
                                        config.joint_min_inlier_ratio, config.seed)
                chosen = TargetPose(_pose_matrix(R, t), "joint", k, len(p1), k / max(len(p1), 1))
            except ClassicFailure as exc:
                rejected["joint"] = str(exc)
                observable = observable and exc.reason != "rotation"
        if chosen is None:
            nw = net() if "network" in config.sources else None
            if nw is None:
                chosen = TargetPose(torch.eye(4, dtype=torch.float64), "none", observable=False)
                rejected.setdefault("network", "no network pass")
            else:
                R, t = nw["R"][i].double(), nw["t"][i].double()
                k, m = network_pose_confidence(nw["flows"][i], nw["K_net"], R, t, config.network_threshold_px)
                chosen = TargetPose(_pose_matrix(R, t), "network", k, m, k / max(m, 1))
        chosen.observable = observable and chosen.source != "none"
        chosen.rejected = rejected
        if have_classic and "classic" in config.sources:
            chosen.observability = verdict
        out.append(chosen)
    return out


def _observability_from(reason: str | None, info: dict, config: Any) -> dict[str, Any]:
    """:func:`baselines.classic.translation_observability`'s answer from the outcome of ``estimate_two_view`` on
    the same images (``reason`` None: it succeeded, else its ``ClassicFailure.reason``): that check is the first
    half of the estimate (SIFT matches, the RANSAC consensus, the rotation model on its inliers)."""
    ratio = info.get("rotation_inlier_ratio")
    base = {"num_matches": info.get("num_matches", 0)}
    if reason == "rotation":  # (the check reports the matches as its inliers in this case)
        return {"observable": False, "rotation_inlier_ratio": ratio, **base, "num_inliers": base["num_matches"]}
    if reason in ("matches", "inliers") or ratio is None:  # no consensus: it cannot tell
        return {"observable": None, "rotation_inlier_ratio": None, **base, "num_inliers": info.get("num_inliers", 0)}
    return {"observable": ratio < config.max_rotation_inlier_ratio, "rotation_inlier_ratio": ratio, **base,
            "num_inliers": info.get("num_inliers", 0)}


def network_pass(model, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                 precision: str | None = None, motion_prior: str | None = None,
                 derotate: int = 0, full: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
                 ) -> dict[str, torch.Tensor]:
    """The network's poses and flow of one source (:meth:`fmnet.FMD.predict`, no known pose: its default pose, the
    corner tracks' on its flow).

    Args:
        model: an :class:`fmnet.FMD`.
        source: ``(3, h, w)``; ``targets``: ``(N, 3, h, w)``; ``K``: ``(3, 3)`` of these pixels.
        full: the same views at their own resolution ``(source (3, H, W), targets (N, 3, H, W), K (3, 3))`` for
            the tracks (``FMD.predict``'s ``track_images``; not with ``derotate``); None: the tracks run on the
            network-size images.

    Returns:
        ``{"flows": (N, 2, h, w), "R": (N, 3, 3), "t": (N, 3), "K_net": (3, 3)}`` on the CPU (the ``network``
        argument of :func:`auto_poses`).
    """
    from fmnet.pipeline.predict import track_images

    device = next(model.parameters()).device
    res = model.predict(source[None].to(device), targets[None].to(device), K[None].float().to(device),
                        precision=precision, working_size=None, motion_prior=motion_prior,
                        derotate=derotate, track_images=track_images(full, device, derotate)
                        )  # the pipeline chose the size
    return {"flows": res.flows[0].float().cpu(), "R": res.R[0].double().cpu(), "t": res.t[0].double().cpu(),
            "K_net": K.detach().double().cpu()}


def relative_scales(poses: torch.Tensor, flows: torch.Tensor, K: torch.Tensor,
                    records: list[TargetPose] | None = None, min_common: int = 8) -> torch.Tensor:
    """Lengths of the targets' translations on the first target's scale, from one shared source depth.

    Where the first target and another were both posed by the classic pipeline, the length is the median ratio of
    the depths their inliers give to the same source keypoints (as :class:`baselines.classic.ClassicMethod`),
    given ``min_common`` shared keypoints. Otherwise the depth is :func:`fmgeo.triangulate_depth` of the first
    target's flow with its pose, and the target's length is fitted to that depth and its own flow
    (:func:`fmnet.pipeline.translation_scales`).

    Args:
        poses: ``(N, 4, 4)`` ``T_tgt_src`` with unit translations; ``flows``: ``(N, 2, h, w)`` in pixels of ``K``.
        records: the :class:`TargetPose` of each target (their classic geometry), or None.
        min_common: shared keypoints needed for the classic ratio.

    Returns:
        ``(N,)`` float64, 1 for the first target (and for a target whose length cannot be fitted).
    """
    from fmnet.pipeline.predict import translation_scales

    n = poses.shape[0]
    scales = torch.ones(n, dtype=torch.float64)
    if n < 2:
        return scales
    todo = list(range(1, n))
    g0 = records[0].geometry if records else None
    if g0 is not None:
        d0 = dict(zip(g0.src_index.tolist(), g0.depth.tolist()))
        for i in list(todo):
            g = records[i].geometry
            if g is None:
                continue
            ratios = [d0[k] / d for k, d in zip(g.src_index.tolist(), g.depth.tolist())
                      if k in d0 and d0[k] > 0 and d > 0]
            if len(ratios) >= min_common:
                scales[i] = float(np.median(ratios))
                todo.remove(i)
    if not todo:
        return scales
    P = poses.double()
    d, ok = fmgeo.triangulate_depth(flows[:1].double(), K.double()[None], P[:1, :3, :3], P[:1, :3, 3])
    depth = torch.where(ok, d, torch.zeros_like(d))[0]
    if int((depth > 0).sum()) < 10:
        return scales
    idx = torch.tensor(todo)
    scales[idx] = translation_scales(depth, flows[idx].double(), K.double(), P[idx, :3, :3], P[idx, :3, 3])
    return scales


def auto_job(model, source_net: torch.Tensor, targets_net: torch.Tensor, K_net: torch.Tensor,
             source_full: torch.Tensor | None = None, targets_full: torch.Tensor | None = None,
             K_full: torch.Tensor | None = None, baseline: float | None = None, precision: str | None = None,
             config: AutoConfig | None = None, motion_prior: str | None = None, derotate: int = 0
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[TargetPose]]:
    """One source through the default pipeline (``--poses auto``): poses, then flow and depth along them.

    The poses come from :func:`auto_poses` (the images at their own resolution for the classic solve); the network
    then estimates flow and depth along their epipolar lines (:func:`fmnet.pipeline.predict_views` with them as
    known poses). With several targets, their translations' relative lengths are fitted to the first target's
    triangulated depth and each target's flow along its lines (:func:`relative_scales`), and the network runs once
    more with the scaled poses.

    Args:
        model: an :class:`fmnet.FMD` (its own first pass runs only when a target needs its pose or flow).
        source_net: ``(3, h, w)`` at the network size; ``targets_net``: ``(N, 3, h, w)``; ``K_net``: ``(3, 3)``.
        source_full, targets_full, K_full: the same at the images' own resolution, where the classic solve runs
            (default: the network-size images).
        baseline: the first target's translation length (metres), or None (unit length).
        precision: the network's precision (:meth:`fmnet.FMD.predict`).
        config: :class:`AutoConfig`.
        motion_prior: :meth:`fmnet.FMD.predict`'s, for the network's own first pass (None or ``"forward"``).
        derotate: :meth:`fmnet.FMD.predict`'s, for the network's own first pass (0 = off).

    Returns:
        ``(depth (1, h, w), flows (N, 2, h, w), T_tgt_src (N, 4, 4) float64, records)`` as
        :func:`fmnet.pipeline.predict_views` returns them, and one :class:`TargetPose` per target.
    """
    from fmnet.pipeline.predict import predict_views

    if source_full is None:
        source_full, targets_full, K_full = source_net, targets_net, K_net
    cache: dict[str, Any] = {}

    def first() -> dict:
        if "v" not in cache:
            full = None if source_full is source_net else (source_full, targets_full, K_full)
            cache["v"] = network_pass(model, source_net, targets_net, K_net, precision, motion_prior, derotate, full)
        return cache["v"]

    records = auto_poses(source_full, targets_full, K_full, network=first, config=config)
    T = torch.stack([r.T for r in records])
    depth, flows, T_out = predict_views(model, source_net, targets_net, K_net, T_known=T, precision=precision,
                                        motion_prior=motion_prior)
    if T.shape[0] > 1:
        scales = relative_scales(T, flows, K_net, records)
        if bool(((scales - 1).abs() > 1e-6).any()):
            T = T.clone()
            T[:, :3, 3] *= scales[:, None]
            depth, flows, T_out = predict_views(model, source_net, targets_net, K_net, T_known=T,
                                                precision=precision, motion_prior=motion_prior)
    config = config or AutoConfig()
    if config.depth == "sweep":
        depth = sweep_fused_depth(depth, source_net, targets_net, K_net, T_out, records, agree=config.sweep_agree)
    if config.depth == "triangulation":
        d, ok = fmgeo.triangulate_depth(flows[:1].double(), K_net.double()[None], T_out[:1, :3, :3],
                                        T_out[:1, :3, 3], min_parallax_deg=config.min_parallax_deg)
        depth = torch.where(ok[0], d[0].float(), depth)
    if baseline is not None:
        depth, T_out = depth * float(baseline), T_out.clone()
        T_out[:, :3, 3] *= float(baseline)
    return depth, flows, T_out, records


def sweep_fused_depth(depth: torch.Tensor, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor,
                      T: torch.Tensor, records: list[TargetPose] | None = None, max_ratio: float = 2.0,
                      return_mask: bool = False, agree: float | None = None
                      ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The classic plane sweep's depth where it is confident, the network's elsewhere, on one scale.

    Args:
        depth: ``(1, h, w)`` the network's depth along the poses ``T``.
        source: ``(3, h, w)``; ``targets``: ``(N, 3, h, w)``; ``K``: ``(3, 3)``; ``T``: ``(N, 4, 4)`` in the
            depth's units.
        records: the poses' records (the first target's classic inlier depths bound the sweep when present; else
            the network depth's 2nd-98th percentiles do).
        max_ratio: the network depth is rescaled to the sweep's only when their median ratio is within
            ``[1 / max_ratio, max_ratio]`` (else the sweep is distrusted and the network depth returned as is).
        return_mask: also return where the depth is the sweep's.
        agree: if given, the sweep's depth is taken only where it is within this relative difference of the
            (rescaled) network's, e.g. 0.25.

    Returns:
        ``(1, h, w)`` float32 (and the ``(1, h, w)`` bool mask of the sweep's pixels with ``return_mask``).
    """
    none = torch.zeros_like(depth, dtype=torch.bool)

    def out(d: torch.Tensor, mask: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        return (d, mask) if return_mask else d

    try:
        from baselines.classic import plane_sweep_sgm
    except ImportError:  # the core install
        return out(depth, none)
    d = depth[0].double()
    g = records[0].geometry if records else None
    z = g.depth[g.depth > 0].double() if g is not None else d[(d > 0) & torch.isfinite(d)]
    if z.numel() < 8 or not bool(torch.isfinite(z).all()):
        return out(depth, none)
    scale = float(T[0, :3, 3].norm()) if g is not None else 1.0  # classic inlier depths are per unit translation
    lo, hi = np.percentile(z.numpy() * scale, (2.0, 98.0))
    sweep = plane_sweep_sgm(source, targets, K.double(), T[:, :3, :3].double(), T[:, :3, 3].double(),
                            min_depth=float(lo) / 1.5, max_depth=float(hi) * 1.5).double()
    both = (sweep > 0) & (d > 0) & torch.isfinite(d)
    if int(both.sum()) < 50:
        return out(depth, none)
    ratio = float((sweep[both] / d[both]).median())
    if not (1.0 / max_ratio <= ratio <= max_ratio):
        log.warning("the plane sweep's depth disagrees with the network's by %.2fx; kept the network's", ratio)
        return out(depth, none)
    use = sweep > 0
    if agree is not None:
        use = use & ((sweep - d * ratio).abs() <= agree * d * ratio)
    return out(torch.where(use, sweep, d * ratio).float()[None], use[None])


def sweep_validity(valid: torch.Tensor, from_sweep: torch.Tensor, info: dict) -> torch.Tensor:
    """The validity of a fused depth: the network's (parallax, overlap) or the plane sweep's pixels.

    The sweep's pixels passed its own photometric checks (texture, uniqueness, matching cost) along the poses, so
    they are valid wherever one target's translation is observable (``info["per_target"]`` of
    :func:`fmnet.pipeline.source_validity`: ``translation_observable`` not False, not a copy of the source).

    Args:
        valid: ``(1, h, w)`` bool; ``from_sweep``: ``(1, h, w)`` bool.
        info: the validity's entries.

    Returns:
        ``(1, h, w)`` bool.
    """
    per_target = info.get("per_target") or []
    observable = any(t.get("translation_observable") is not False and not t.get("identical_to_source")
                     for t in per_target) if per_target else True
    if not observable:
        return valid
    out = valid | from_sweep.reshape(valid.shape)
    info["valid_fraction_network"] = float(out.float().mean())
    return out


class AutoMethod:
    """The default pipeline (``--poses auto``) as an evaluation method: ``fmd-auto`` of ``fmd eval / compare``.

    Poses from the sources of :func:`auto_job` on the sample's images, then the network's flow and depth along them
    (:func:`fmnet.pipeline.predict_views`). Never fails where the network runs (its pose is the last source); the
    sources used are in ``info["pose_sources"]``.

    Args:
        model: an :class:`fmnet.FMD`.
        config: :class:`AutoConfig`.
        precision: the network's precision.
    """

    name = "fmd-auto"

    def __init__(self, model, config: AutoConfig | None = None, precision: str | None = None) -> None:
        self.model = getattr(model, "module", model)
        self.config = config or AutoConfig()
        self.precision = precision

    def __call__(self, source: torch.Tensor, targets: torch.Tensor, K: torch.Tensor) -> dict:
        from fmnet.evaluate import check_sample_images

        check_sample_images(source, targets)
        was_training = self.model.training
        self.model.eval()
        try:
            src, tgts, Kc = source.detach().cpu().float(), targets.detach().cpu().float(), K.detach().cpu()
            depth, flows, T, records = auto_job(self.model, src, tgts, Kc, precision=self.precision,
                                                config=self.config)
        finally:
            self.model.train(was_training)
        return {"R": T[:, :3, :3].float(), "t": T[:, :3, 3].float(), "depth": depth[0].float(), "failed": False,
                "info": {"flow": flows, "pose_sources": [r.source for r in records],
                         "targets": [r.to_dict() for r in records]}}
