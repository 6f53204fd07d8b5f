"""Global refinement: SIFT tracks over the keyframes and a bundle adjustment of poses and points in pycolmap.

:class:`TrackBuilder` matches each new keyframe with up to ``window`` previous keyframes while they overlap (ratio
test, mutual check, an essential-matrix RANSAC with the known camera) and joins the matches into tracks (union-find), keeping only the
descriptors of the window (memory bounded on long sequences). :func:`bundle_adjust` triangulates the tracks with
the chained poses, builds a ``pycolmap.Reconstruction`` (pinhole camera with fixed intrinsics), runs pycolmap's
bundle adjuster (Cauchy loss) with the gauge of the two first cameras fixed, drops the observations that stay off
by more than ``max_error`` px, and adjusts again. Given the keyframes' depth at their keypoints, a first round
starts from points back-projected from that depth instead (:func:`points_from_depth`): the chained translations of
a rotation-dominant sequence are too poor to triangulate with.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

__all__ = ["TrackBuilder", "BundleAdjustmentResult", "triangulate_track", "points_from_depth", "bundle_adjust"]

log = logging.getLogger("fmnet.reconstruct")


@dataclass
class TrackBuilder:
    """Tracks of SIFT keypoints over the keyframes.

    Args:
        K: ``(3, 3)`` intrinsics of the keyframes' pixels.
        window: each keyframe is matched with up to this many previous keyframes, the newest first, until one
            has fewer than ``min_inliers`` verified matches (the older ones overlap it less still).
        ransac_px: inlier threshold of the essential-matrix RANSAC (pixels).
        min_inliers: a keyframe pair with fewer RANSAC inliers adds no matches.

    Attributes:
        newest_matches: ``(K, 2)`` the verified matches (keypoint of the previous keyframe, keypoint of the newest)
            of the last :meth:`add` (empty when they did not verify or for the first keyframe).
    """

    K: np.ndarray
    window: int = 6
    ransac_px: float = 1.5
    min_inliers: int = 20
    keypoints: list = field(default_factory=list)
    colors: list = field(default_factory=list)
    pair_inliers: dict = field(default_factory=dict)
    newest_matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    _desc: deque = field(default_factory=deque)
    _parent: list = field(default_factory=list)
    _offset: list = field(default_factory=list)

    def _find(self, a: int) -> int:
        p = self._parent
        root = a
        while p[root] != root:
            root = p[root]
        while p[a] != root:
            p[a], a = root, p[a]
        return root

    def _verified(self, kp_a: np.ndarray, kp_b: np.ndarray, m: np.ndarray) -> np.ndarray:
        import cv2

        if len(m) < max(8, self.min_inliers):
            return m[:0]
        K = np.ascontiguousarray(self.K, dtype=np.float64)
        try:
            E, mask = cv2.findEssentialMat(np.ascontiguousarray(kp_a[m[:, 0]]), np.ascontiguousarray(kp_b[m[:, 1]]),
                                           K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=self.ransac_px)
        except cv2.error:
            return m[:0]
        if E is None or mask is None:
            return m[:0]
        keep = m[mask.ravel().astype(bool)]
        return keep if len(keep) >= self.min_inliers else m[:0]

    def add(self, keypoints: np.ndarray, descriptors: np.ndarray, image: np.ndarray | None = None) -> int:
        """Add the next keyframe's features; returns its id (0, 1, ...)."""
        from baselines.classic import match_descriptors

        kf = len(self.keypoints)
        kp = np.asarray(keypoints, dtype=np.float64)
        self.keypoints.append(kp)
        if image is not None and len(kp):
            h, w = image.shape[:2]
            uv = np.clip(np.round(kp).astype(int), 0, [w - 1, h - 1])
            self.colors.append(image[uv[:, 1], uv[:, 0]].astype(np.uint8))
        else:
            self.colors.append(np.full((len(kp), 3), 200, np.uint8))
        start = len(self._parent)
        self._offset.append(start)
        self._parent.extend(range(start, start + len(kp)))
        self.newest_matches = np.zeros((0, 2), np.int64)
        for prev, desc_prev in reversed(self._desc):  # newest first; the first that no longer overlaps ends it
            m = match_descriptors(desc_prev, descriptors, 0.8, True)
            m = self._verified(self.keypoints[prev], kp, m)
            self.pair_inliers[(prev, kf)] = int(len(m))
            if prev == kf - 1:
                self.newest_matches = np.asarray(m, np.int64).reshape(-1, 2)
            if len(m) == 0:
                break
            for a, b in m:
                ra, rb = self._find(self._offset[prev] + int(a)), self._find(start + int(b))
                if ra != rb:
                    self._parent[max(ra, rb)] = min(ra, rb)
        self._desc.append((kf, descriptors))
        while len(self._desc) > self.window:
            self._desc.popleft()
        return kf

    def tracks(self, min_length: int = 2) -> list[np.ndarray]:
        """The tracks: each an ``(L, 2)`` int array of ``(keyframe, keypoint)``, one keypoint per keyframe at most
        (a track that holds two keypoints of one keyframe keeps its first)."""
        if not self._parent:
            return []
        n_kf = len(self.keypoints)
        owner = np.repeat(np.arange(n_kf), [len(k) for k in self.keypoints])
        local = np.concatenate([np.arange(len(k)) for k in self.keypoints]) if n_kf else np.zeros(0, int)
        roots = np.array([self._find(i) for i in range(len(self._parent))])
        order = np.lexsort((owner, roots))
        r, o, lo = roots[order], owner[order], local[order]
        splits = np.flatnonzero(np.diff(r)) + 1
        out = []
        for g_o, g_l in zip(np.split(o, splits), np.split(lo, splits)):
            if len(g_o) < min_length:
                continue
            first = np.concatenate([[True], np.diff(g_o) != 0])
            if first.sum() >= min_length:
                out.append(np.stack([g_o[first], g_l[first]], 1))
        return out


def triangulate_track(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point seen by several cameras.

    Args:
        P: ``(L, 3, 4)`` projection matrices ``K [R | t]`` (world to pixels).
        uv: ``(L, 2)`` pixels.

    Returns:
        ``(3,)`` world point (non-finite when degenerate).
    """
    A = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:] * P[:, 2] - P[:, 1]], 0)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[-1]
    return X[:3] / X[3] if abs(X[3]) > 1e-12 else np.full(3, np.nan)


@dataclass
class BundleAdjustmentResult:
    """The refined keyframes and points.

    Attributes:
        cam2world: ``(N, 4, 4)`` refined camera-to-world poses of the keyframes.
        points: ``(M, 3)`` world points; ``colors``: ``(M, 3)`` uint8; ``tracks``: their ``(L, 2)`` observations.
        reconstruction: the ``pycolmap.Reconstruction`` (image ids = keyframe + 1, pixel centres at +0.5).
        mean_reprojection_error: COLMAP's mean reprojection error after the refinement (pixels).
        initial_reprojection_error: the same before it (with the chained poses).
        num_observations: observations kept; ``num_tracks``: tracks before the filters.
        ok: False when too few points were left to refine (the poses are then the chained ones).
        K: ``(3, 3)`` the intrinsics after the refinement: the given ones, or with ``refine_intrinsics`` the focal
            lengths and principal point the adjustment estimated (pixel centres at integers, like the input).
        intrinsics_rejected: why refined intrinsics were not kept (they moved further than the motion can fix:
            the adjustment then ran with the given ones), else None.
    """

    cam2world: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    tracks: list
    reconstruction: object
    mean_reprojection_error: float
    initial_reprojection_error: float
    num_observations: int
    num_tracks: int
    ok: bool
    K: np.ndarray | None = None
    intrinsics_rejected: str | None = None


def _build(K, size, names, cam2world, keypoints, tracks, points, colors):
    import pycolmap

    rec = pycolmap.Reconstruction()
    w, h = int(size[0]), int(size[1])
    params = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, params=params, camera_id=1))
    # every keyframe lists the keypoints its tracks use, in track order
    per_image = [[] for _ in names]
    for j, tr in enumerate(tracks):
        for kf, kp in tr:
            per_image[kf].append((j, int(kp)))
    index = {}
    for i, (name, T) in enumerate(zip(names, cam2world)):
        image = pycolmap.Image(name=name, camera_id=1, image_id=i + 1)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(keypoints[i][kp] + 0.5) for _, kp in per_image[i]])
        for p2d, (j, _) in enumerate(per_image[i]):
            index[(j, i)] = p2d
        w2c = np.linalg.inv(T)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(w2c[:3, :4]))
    ids = []
    for j, tr in enumerate(tracks):
        track = pycolmap.Track([pycolmap.TrackElement(int(kf) + 1, index[(j, int(kf))]) for kf, _ in tr])
        ids.append(rec.add_point3D(points[j], track, colors[j]))
    rec.update_point_3d_errors()
    return rec, ids


def _adjust(rec, n_images: int, iterations: int, loss_scale: float, intrinsics: bool = False) -> None:
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = bool(intrinsics)
    opts.refine_principal_point = bool(intrinsics)
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = float(loss_scale)
    opts.ceres.solver_options.max_num_iterations = int(iterations)
    opts.ceres.solver_options.num_threads = 2
    config = pycolmap.BundleAdjustmentConfig()
    for i in range(1, n_images + 1):
        if rec.image(i).num_points3D > 0:
            config.add_image(i)
    if not intrinsics:
        config.set_constant_cam_intrinsics(1)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    rec.update_point_3d_errors()


def _intrinsics(rec) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in rec.camera(1).params)
    return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


def _intrinsics_change(K: np.ndarray, K_new: np.ndarray, size: tuple[int, int], limit: float) -> str | None:
    """Why ``K_new`` is too far from ``K`` to keep (None where it is not)."""
    if not np.isfinite(K_new).all():
        return "not finite"
    for i, name in ((0, "fx"), (1, "fy")):
        if not K_new[i, i] > 0 or abs(K_new[i, i] / K[i, i] - 1.0) > limit:
            return f"{name} {K[i, i]:.1f} -> {K_new[i, i]:.1f}, more than {limit:.0%}"
    for i, name, side in ((0, "cx", size[0]), (1, "cy", size[1])):
        if abs(K_new[i, 2] - K[i, 2]) > limit * side:
            return f"{name} {K[i, 2]:.1f} -> {K_new[i, 2]:.1f}, more than {limit:.0%} of the image"
    return None


def _poses(rec, n: int, fallback: np.ndarray) -> np.ndarray:
    out = fallback.copy()
    for i in range(n):
        img = rec.image(i + 1)
        M = np.eye(4)
        M[:3, :4] = img.cam_from_world().matrix()
        out[i] = np.linalg.inv(M)
    return out


def _smallest_angle_ok(X: np.ndarray, centres: np.ndarray, cos_min: float) -> bool:
    rays = X - centres
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    return bool((rays @ rays.T).min() <= cos_min)


def points_from_depth(K: np.ndarray, cam2world: np.ndarray, keypoints: list[np.ndarray],
                      keypoint_depths: list[np.ndarray | None], tracks: list[np.ndarray]
                      ) -> tuple[list[np.ndarray], np.ndarray]:
    """Initial track points from the keyframes' depth: the first observation that has a depth, back-projected.

    Args:
        K: ``(3, 3)``; cam2world: ``(N, 4, 4)``; keypoints: per keyframe ``(n_i, 2)`` pixels.
        keypoint_depths: per keyframe ``(n_i,)`` z-depth at its keypoints in ``cam2world``'s units (0 or
            non-finite = none), or None for a keyframe without depth.
        tracks: ``(L, 2)`` ``(keyframe, keypoint)`` observations each.

    Returns:
        ``(tracks that have a depth, (M, 3) their world points)``.

    Raises:
        ValueError: ``keypoint_depths`` of another count or length than ``keypoints``.
    """
    if len(keypoint_depths) != len(keypoints):
        raise ValueError(f"points_from_depth: {len(keypoint_depths)} depth arrays for {len(keypoints)} keyframes")
    for i, (z, kp) in enumerate(zip(keypoint_depths, keypoints)):
        if z is not None and np.shape(z) != (len(kp),):
            raise ValueError(f"points_from_depth: keyframe {i} has {len(kp)} keypoints and {np.shape(z)} depths")
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    good, pts = [], []
    for tr in tracks:
        for kf, kp in tr:
            z = keypoint_depths[kf]
            if z is None or not (np.isfinite(z[kp]) and z[kp] > 0):
                continue
            Xc = Kinv @ np.array([*keypoints[kf][kp], 1.0]) * float(z[kp])
            pts.append(cam2world[kf, :3, :3] @ Xc + cam2world[kf, :3, 3])
            good.append(tr)
            break
    return good, np.array(pts, dtype=np.float64).reshape(-1, 3)


def _adjust_from_depth(K, size, names, cam2world, keypoints, keypoint_depths, tracks, max_error, min_angle_deg,
                       iterations, min_points) -> tuple[np.ndarray, float] | None:
    """The first round of :func:`bundle_adjust` with ``keypoint_depths``: poses adjusted from depth-initialised
    points (``(cam2world, initial error)``; None with fewer than ``min_points`` tracks that have a depth)."""
    good, pts = points_from_depth(K, cam2world, keypoints, keypoint_depths, tracks)
    if len(good) < min_points:
        return None
    cols = np.full((len(good), 3), 200, np.uint8)
    rec, _ = _build(K, size, names, cam2world, keypoints, good, pts, cols)
    init_err = float(rec.compute_mean_reprojection_error())
    n = len(names)
    _adjust(rec, n, iterations, loss_scale=1.0)
    # the rays' angles are judged with the adjusted poses (the chained ones are what is being corrected)
    adjusted = _poses(rec, n, cam2world)
    centres, cos_min = adjusted[:, :3, 3], np.cos(np.radians(min_angle_deg))
    for pid in list(rec.point3D_ids()):
        p = rec.point3D(pid)
        kfs = [el.image_id - 1 for el in p.track.elements]
        if p.error > max_error or not _smallest_angle_ok(p.xyz, centres[kfs], cos_min):
            rec.delete_point3D(pid)
    if rec.num_points3D() < min_points:
        return None
    _adjust(rec, n, iterations, loss_scale=1.0)
    return _poses(rec, n, cam2world), init_err


def bundle_adjust(K: np.ndarray, size: tuple[int, int], names: list[str], cam2world: np.ndarray,
                  keypoints: list[np.ndarray], tracks: list[np.ndarray], colors: list[np.ndarray] | None = None,
                  max_error: float = 3.0, init_max_error: float = 20.0, min_angle_deg: float = 1.0,
                  iterations: int = 50, min_points: int = 30,
                  keypoint_depths: list[np.ndarray | None] | None = None,
                  refine_intrinsics: bool = False, max_intrinsics_change: float = 0.2) -> BundleAdjustmentResult:
    """Triangulate the tracks with the chained poses and refine poses and points together (pycolmap).

    With ``keypoint_depths`` (the keyframes' depth at their keypoints) a first round starts from points
    back-projected from that depth rather than triangulated with the chained poses (:func:`points_from_depth`):
    where a pair's translation is barely observable (a camera turning about a point, 1 cm of translation at 1 m)
    the chained translations are noise, the rays triangulated with them are too, and the adjustment stays near
    them; the depth holds the structure, so the first round moves the cameras to it. Its points off by more than
    ``max_error`` or with rays that meet at less than ``min_angle_deg`` (judged with the adjusted poses) are
    dropped and it adjusts again; then the tracks are triangulated with its poses and adjusted as without
    ``keypoint_depths``. Measured in docs/reconstruct.md.

    Args:
        K: ``(3, 3)`` intrinsics; size: ``(W, H)`` of the keyframes.
        names: the ``N`` keyframes' image names.
        cam2world: ``(N, 4, 4)`` initial poses (the chained trajectory).
        keypoints: per keyframe ``(n_i, 2)`` pixels; tracks: from :meth:`TrackBuilder.tracks`.
        colors: per keyframe ``(n_i, 3)`` uint8 colours of the keypoints.
        max_error: observations off by more than this after the first adjustment are dropped (pixels).
        init_max_error: tracks whose initial triangulation is off by more than this are not used (pixels).
        min_angle_deg: tracks whose rays meet at a smaller angle are not used (too far to fix the poses).
        iterations: Ceres iterations per adjustment.
        min_points: with fewer usable tracks, nothing is refined (``ok = False``).
        keypoint_depths: per keyframe ``(n_i,)`` z-depth at its keypoints in ``cam2world``'s units (0 or
            non-finite = none), or None for a keyframe without; None = the tracks are triangulated with
            ``cam2world`` only.
        refine_intrinsics: also refine the focal lengths and the principal point (one camera for all keyframes)
            in the adjustments after the first round, for intrinsics that are not known well. Measured in
            docs/reconstruct.md ("KITTI's drift is the sample's camera"): better where the given camera is off
            (KITTI's sample, ATE 0.396 -> 0.058 m), worse where it is not (7-Scenes 0.054 -> 0.062).
        max_intrinsics_change: refined intrinsics whose focal lengths move by more than this share of the given
            ones, or whose principal point moves by more than this share of the image size, are not kept (a
            motion that does not fix them, e.g. a camera translating without turning: the focal length then
            trades against the depth); the adjustment runs again with the given camera and the result says why.

    Returns:
        :class:`BundleAdjustmentResult`.

    Raises:
        ValueError: mismatched counts or shapes.
    """
    cam2world = np.asarray(cam2world, dtype=np.float64)
    n = len(names)
    if cam2world.shape != (n, 4, 4) or len(keypoints) != n:
        raise ValueError(f"bundle_adjust: {n} names, {cam2world.shape} poses, {len(keypoints)} keypoint sets")
    K = np.asarray(K, dtype=np.float64)
    depth_round = None
    if keypoint_depths is not None and len(tracks) >= min_points:
        depth_round = _adjust_from_depth(K, size, names, cam2world, keypoints, keypoint_depths, tracks, max_error,
                                         min_angle_deg, iterations, min_points)
        if depth_round is None:
            log.info("bundle adjustment: too few tracks with a depth; triangulating with the chained poses")
        else:
            cam2world = depth_round[0]
    w2c = np.linalg.inv(cam2world)
    P = K @ w2c[:, :3, :4]
    centres = cam2world[:, :3, 3]
    good, pts, cols, errs = [], [], [], []
    cos_min = np.cos(np.radians(min_angle_deg))
    for tr in tracks:
        kf, kp = tr[:, 0], tr[:, 1]
        uv = np.stack([keypoints[f][k] for f, k in zip(kf, kp)])
        X = triangulate_track(P[kf], uv)
        if not np.isfinite(X).all():
            continue
        Xc = np.einsum("lij,j->li", w2c[kf, :3, :3], X) + w2c[kf, :3, 3]
        if (Xc[:, 2] <= 0).any():
            continue
        proj = Xc @ K.T
        e = np.linalg.norm(proj[:, :2] / proj[:, 2:] - uv, axis=1)
        if e.max() > init_max_error:
            continue
        rays = X - centres[kf]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        if (rays @ rays.T).min() > cos_min:
            continue
        good.append(tr)
        pts.append(X)
        cols.append(colors[kf[0]][kp[0]] if colors is not None else np.array([200, 200, 200], np.uint8))
        errs.append(e.mean())
    init_err = float(np.mean(errs)) if errs else float("nan")
    if depth_round is not None:  # the error before any adjustment: of the depth's points with the chained poses
        init_err = depth_round[1]
    if len(good) < min_points:
        log.warning("bundle adjustment skipped: %d usable tracks (< %d); the chained poses are kept",
                    len(good), min_points)
        rec, _ = _build(K, size, names, cam2world, keypoints, good, np.array(pts).reshape(-1, 3),
                        np.array(cols, np.uint8).reshape(-1, 3))
        return BundleAdjustmentResult(cam2world, np.array(pts).reshape(-1, 3), np.array(cols, np.uint8).reshape(-1, 3),
                                      good, rec, float(rec.compute_mean_reprojection_error()) if good else init_err,
                                      init_err, int(sum(len(t) for t in good)), len(tracks), False, K.copy())
    def rounds(intrinsics: bool):
        rec, ids = _build(K, size, names, cam2world, keypoints, good, np.array(pts), np.array(cols, np.uint8))
        _adjust(rec, n, iterations, loss_scale=1.0, intrinsics=intrinsics)
        # drop the observations still off by more than max_error, the points left with fewer than 2, refine again
        for pid in list(rec.point3D_ids()):
            if rec.point3D(pid).error > max_error:
                rec.delete_point3D(pid)
        _adjust(rec, n, iterations, loss_scale=1.0, intrinsics=intrinsics)
        for pid in list(rec.point3D_ids()):  # a point that diverged in the last round (far away, few rays) goes
            p = rec.point3D(pid)
            if not np.isfinite(p.error) or p.error > max_error or not np.isfinite(p.xyz).all():
                rec.delete_point3D(pid)
        return rec, ids

    note = None
    if refine_intrinsics:
        rec, ids = rounds(True)
        note = _intrinsics_change(K, _intrinsics(rec), size, max_intrinsics_change)
        if note is not None:
            log.warning("bundle adjustment: the refined intrinsics are not kept (%s: the motion does not fix "
                        "them); adjusting with the given ones", note)
            rec, ids = rounds(False)
    else:
        rec, ids = rounds(False)
    refined = _poses(rec, n, cam2world)
    kept = set(rec.point3D_ids())
    sel = [j for j, pid in enumerate(ids) if pid in kept]
    points = np.array([rec.point3D(ids[j]).xyz for j in sel]).reshape(-1, 3)
    return BundleAdjustmentResult(refined, points, np.array(cols, np.uint8)[sel].reshape(-1, 3), [good[j] for j in sel],
                                  rec, float(rec.compute_mean_reprojection_error()), init_err,
                                  int(rec.compute_num_observations()), len(tracks), True, _intrinsics(rec), note)
