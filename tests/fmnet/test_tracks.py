"""fmnet.tracks: Shi-Tomasi corners, pyramidal Lucas-Kanade from a flow, the pose of tracks; predict(pose_refine)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import fmgeo
import fmnet
from fmnet.tracks import corners_from_image, pose_from_tracks, tracks_from_flow

from ._pair import make_K, render_pair, tiny_config


def _texture(H: int, W: int, seed: int = 0) -> torch.Tensor:
    """A smooth random texture ``(3, H, W)`` in [0, 1] (blurred noise, several scales)."""
    g = torch.Generator().manual_seed(seed)
    img = torch.zeros(1, 3, H, W)
    for s in (4, 8, 16):
        n = torch.rand(1, 3, H // s + 2, W // s + 2, generator=g)
        img += F.interpolate(n, size=(H, W), mode="bicubic", align_corners=False)
    return (img[0] / 3.0).clamp(0, 1)


def _shift(img: torch.Tensor, dx: float, dy: float) -> torch.Tensor:
    """``img`` moved by ``(dx, dy)`` pixels: ``out(x + d) = img(x)`` (bilinear, borders repeated)."""
    C, H, W = img.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=img.dtype), torch.arange(W, dtype=img.dtype), indexing="ij")
    grid = torch.stack([(xs - dx) * 2 / (W - 1) - 1, (ys - dy) * 2 / (H - 1) - 1], -1)[None]
    return F.grid_sample(img[None], grid, mode="bilinear", padding_mode="border", align_corners=True)[0]


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    c = (a @ b / (a.norm() * b.norm())).clamp(-1, 1)
    return math.degrees(math.acos(float(c)))


def _rot_err_deg(R1: torch.Tensor, R2: torch.Tensor) -> float:
    c = ((torch.trace(R1.double().T @ R2.double()) - 1) / 2).clamp(-1, 1)
    return math.degrees(math.acos(float(c)))


class TestCorners:
    def test_checkerboard_corners_on_the_grid(self):
        H = W = 96
        ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        board = (((xs // 16) + (ys // 16)) % 2).float()[None]
        xy, resp = corners_from_image(board, max_corners=100, border=4)
        assert xy.shape[1] == 2 and len(xy) == len(resp) > 0
        # every corner within the 7x7 block's radius of a square's corner (the edges between pixels 16 k - 1 and 16 k)
        d = ((xy + 0.5) / 16 - ((xy + 0.5) / 16).round()).abs() * 16
        assert float(d.max()) <= 3.0
        assert bool((resp[:-1] >= resp[1:]).all())  # strongest first

    def test_limits(self):
        img = _texture(64, 80)[:1]
        xy, _ = corners_from_image(img, max_corners=7, border=10)
        assert len(xy) <= 7
        assert bool(((xy[:, 0] >= 10) & (xy[:, 0] < 70) & (xy[:, 1] >= 10) & (xy[:, 1] < 54)).all())
        flat, _ = corners_from_image(torch.full((1, 32, 32), 0.5))
        assert len(flat) == 0


_BACKENDS = ["torch", pytest.param("opencv", marks=pytest.mark.skipif(
    __import__("importlib.util").util.find_spec("cv2") is None, reason="OpenCV is not installed"))]


@pytest.mark.parametrize("backend", _BACKENDS)
class TestTracksFromFlow:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_subpixel_shift_from_a_wrong_flow(self, dtype, backend):
        src = _texture(96, 128).to(dtype)
        dx, dy = 3.3, -1.7
        tgt = _shift(src, dx, dy)
        flow = torch.zeros(2, 96, 128, dtype=dtype)
        flow[0], flow[1] = dx + 1.6, dy - 1.2  # the flow's guess is off by 2 px
        tr = tracks_from_flow(src, tgt, flow, backend=backend)
        assert len(tr.src) > 30 and tr.src.dtype == dtype
        err = (tr.tgt - tr.src - torch.tensor([dx, dy], dtype=dtype)).norm(dim=1)
        assert float(err.median()) < 0.05
        assert float(tr.fb_px.max()) < 0.5

    def test_flow_at_a_smaller_size_is_scaled(self, backend):
        src = _texture(96, 128)
        dx, dy = 4.0, 2.0
        tgt = _shift(src, dx, dy)
        small = torch.zeros(2, 48, 64)
        small[0], small[1] = dx / 2, dy / 2  # the same motion in pixels of a half-size image
        tr = tracks_from_flow(src, tgt, small, backend=backend)
        err = (tr.tgt - tr.src - torch.tensor([dx, dy])).norm(dim=1)
        assert len(tr.src) > 30 and float(err.median()) < 0.05

    def test_large_image_from_a_coarse_flow(self, backend):
        # > CORNER_PIXELS: corners on the first pyramid level; a flow at a quarter of the size: two pyramid levels
        # and a wider reach, so its 8 px (full-size) error is still tracked
        src = _texture(1024, 1152, seed=4)
        dx, dy = 13.2, -6.4
        tgt = _shift(src, dx, dy)
        coarse = torch.zeros(2, 256, 288)
        coarse[0], coarse[1] = (dx + 6.0) / 4, (dy - 5.0) / 4
        tr = tracks_from_flow(src, tgt, coarse, backend=backend)
        err = (tr.tgt - tr.src - torch.tensor([dx, dy])).norm(dim=1)
        assert len(tr.src) > 100 and float(err.median()) < 0.05
        assert bool((tr.src.round() == tr.src).all())  # corner positions: pixels of the full-size image
        one = tracks_from_flow(src, tgt, coarse, levels=0, max_dev_px=4.0, backend=backend)  # no pyramid, a tight reach: lost
        assert len(one.src) < len(tr.src) / 4

    def test_far_guess_is_dropped_not_trusted(self, backend):
        src = _texture(96, 128)
        tgt = _shift(src, 2.0, 0.0)
        flow = torch.zeros(2, 96, 128)
        flow[0] = 40.0  # far outside the window's reach
        tr = tracks_from_flow(src, tgt, flow, backend=backend)
        if len(tr.src):  # whatever survives must have passed the round trip and stay near the guess
            assert float(tr.fb_px.max()) < 0.5
            assert float((tr.tgt - tr.src - torch.tensor([40.0, 0.0])).norm(dim=1).max()) < 8.0

    def test_bad_shapes(self, backend):
        src = _texture(32, 32)
        with pytest.raises(ValueError, match="source and target"):
            tracks_from_flow(src, src[:, :16], torch.zeros(2, 32, 32))
        with pytest.raises(ValueError, match="flow must be"):
            tracks_from_flow(src, src, torch.zeros(3, 32, 32))
        with pytest.raises(ValueError, match="win"):
            tracks_from_flow(src, src, torch.zeros(2, 32, 32), win=4, backend=backend)
        with pytest.raises(ValueError, match="backend"):
            tracks_from_flow(src, src, torch.zeros(2, 32, 32), backend="cuda")


@pytest.mark.parametrize("backend", _BACKENDS)
def test_several_targets_equal_one_at_a_time(backend):
    from fmnet.tracks import tracks_from_flows

    src = _texture(96, 128, seed=6)
    tgts = torch.stack([_shift(src, 2.0, 1.0), _shift(src, -3.5, 0.5)])
    flows = torch.zeros(2, 2, 48, 64)  # at half the size
    flows[0, 0], flows[1, 0] = 1.5, -1.0
    many = tracks_from_flows(src, tgts, flows, backend=backend)
    for tr, tg, fl in zip(many, tgts, flows):
        one = tracks_from_flow(src, tg, fl, backend=backend)
        assert torch.equal(tr.src, one.src) and torch.equal(tr.tgt, one.tgt) and tr.corners == one.corners
    with pytest.raises(ValueError, match="per target"):
        tracks_from_flows(src, tgts, flows[:1], backend=backend)


@pytest.mark.skipif(__import__("importlib.util").util.find_spec("cv2") is None, reason="OpenCV is not installed")
def test_backends_agree():
    """The same corners tracked by the torch steps and by OpenCV's end within hundredths of a pixel."""
    src = _texture(120, 160, seed=5)
    tgt = _shift(src, 2.6, 1.3)
    flow = torch.zeros(2, 120, 160)
    flow[0], flow[1] = 1.0, 2.5
    a = tracks_from_flow(src, tgt, flow, backend="torch")
    b = tracks_from_flow(src, tgt, flow, backend="opencv")
    assert a.corners == b.corners > 30
    common = {tuple(x) for x in a.src.tolist()} & {tuple(x) for x in b.src.tolist()}
    assert len(common) > 0.9 * min(len(a.src), len(b.src))
    ia = {tuple(x): i for i, x in enumerate(a.src.tolist())}
    ib = {tuple(x): i for i, x in enumerate(b.src.tolist())}
    d = torch.stack([(a.tgt[ia[k]] - b.tgt[ib[k]]).norm() for k in common])
    assert float(d.median()) < 0.02


def _synthetic_tracks(M: int, outliers: float, noise_px: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]], dtype=torch.float64)
    X = torch.stack([torch.rand(M, generator=g, dtype=torch.float64) * 4 - 2,
                     torch.rand(M, generator=g, dtype=torch.float64) * 3 - 1.5,
                     torch.rand(M, generator=g, dtype=torch.float64) * 6 + 3], 1)
    R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.02, -0.05, 0.01]], dtype=torch.float64))[0]
    t = torch.tensor([0.3, 0.05, 0.1], dtype=torch.float64)
    p1 = (X / X[:, 2:]) @ K.T
    Xt = X @ R.T + t
    p2 = (Xt / Xt[:, 2:]) @ K.T
    p1, p2 = p1[:, :2], p2[:, :2] + noise_px * torch.randn(M, 2, generator=g, dtype=torch.float64)
    bad = torch.rand(M, generator=g) < outliers
    p2[bad] = p2[bad] + 30 * (torch.rand(int(bad.sum()), 2, generator=g, dtype=torch.float64) - 0.5)
    return p1, p2, K, R, t / t.norm(), bad


class TestPoseFromTracks:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_outliers_and_noise(self, dtype):
        p1, p2, K, R, t, bad = _synthetic_tracks(400, 0.25, 0.3)
        tp = pose_from_tracks(p1.to(dtype), p2.to(dtype), K.to(dtype))
        assert _rot_err_deg(tp.R, R) < 0.1
        assert _angle_deg(tp.t, t) < 1.5
        assert tp.inliers == int(tp.mask.sum())
        # the outliers (moved by up to 15 px) are mostly out, the inliers mostly in
        assert float(tp.mask[bad].float().mean()) < 0.2 and float(tp.mask[~bad].float().mean()) > 0.9

    def test_a_wrong_init_does_not_win_and_a_right_one_is_kept(self):
        p1, p2, K, R, t, _ = _synthetic_tracks(300, 0.2, 0.3, seed=1)
        wrong = (fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.3, 0.0]], dtype=torch.float64))[0],
                 torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
        tp = pose_from_tracks(p1, p2, K, init=wrong)
        assert _rot_err_deg(tp.R, R) < 0.1 and _angle_deg(tp.t, t) < 1.5
        tp0 = pose_from_tracks(p1, p2, K, init=(R, t), hypotheses=1)  # one random subset: init is the candidate
        assert _rot_err_deg(tp0.R, R) < 0.1 and _angle_deg(tp0.t, t) < 1.5

    def test_deterministic(self):
        p1, p2, K, *_ = _synthetic_tracks(200, 0.3, 0.5, seed=2)
        a, b = pose_from_tracks(p1, p2, K, seed=3), pose_from_tracks(p1, p2, K, seed=3)
        assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t)

    def test_errors(self):
        K = torch.eye(3, dtype=torch.float64)
        with pytest.raises(ValueError, match="at least 8"):
            pose_from_tracks(torch.zeros(5, 2), torch.zeros(5, 2), K)
        with pytest.raises(ValueError, match="one shape"):
            pose_from_tracks(torch.zeros(10, 2), torch.zeros(9, 2), K)

    def test_degenerate_tracks_give_finite_values(self):
        p = torch.rand(50, 2, dtype=torch.float64) * 100
        tp = pose_from_tracks(p, p.clone(), torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]],
                                                         dtype=torch.float64))
        assert bool(torch.isfinite(tp.R).all() and torch.isfinite(tp.t).all())


class TestPredictPoseRefine:
    def _model(self):
        torch.manual_seed(0)
        return fmnet.FMD(tiny_config()).eval()

    @pytest.mark.parametrize("seed", [1, 2, 3])
    def test_tracks_correct_the_shipped_networks_pose(self, seed):
        # rendered pairs the network was not trained on (a finer texture than the generator's); its own pose is
        # 0.4-16 deg / 8-32 deg off on these three, the tracks started from its flow bring it under 0.3 / 3 deg
        p = render_pair(H=256, W=320, seed=seed, texture_freq=4.0)
        m = fmnet.load()
        a = m.predict(p.source, p.targets, p.K, pose_refine="none", precision="fp32")
        b = m.predict(p.source, p.targets, p.K, pose_refine="tracks", precision="fp32")
        assert a.track_inliers is None
        assert b.track_inliers.shape == (1, 1) and b.track_inliers.dtype == torch.int64
        assert int(b.track_inliers[0, 0]) >= fmnet.model.MIN_TRACK_INLIERS
        R_gt, t_gt = p.T_tgt_src[0, 0, :3, :3], p.T_tgt_src[0, 0, :3, 3]
        assert _rot_err_deg(b.R[0, 0], R_gt) < 0.3 < _rot_err_deg(a.R[0, 0], R_gt)
        assert _angle_deg(b.t[0, 0], t_gt) < 3.0 < _angle_deg(a.t[0, 0], t_gt)
        assert torch.equal(a.flows, b.flows)  # the flows stay the network's
        assert torch.allclose(b.T_tgt_src[0, 0, :3, :3], b.R[0, 0]) and torch.allclose(b.T_tgt_src[0, 0, :3, 3],
                                                                                          b.t[0, 0])
        for name in ("R", "t", "T_tgt_src", "depth"):
            assert bool(torch.isfinite(getattr(b, name)).all())

    def test_low_texture_keeps_the_networks_pose(self):
        p = render_pair(H=256, W=320, seed=0)  # the smooth texture: too few corners agree
        m = fmnet.load()
        a = m.predict(p.source, p.targets, p.K, pose_refine="none", precision="fp32")
        b = m.predict(p.source, p.targets, p.K, pose_refine="tracks", precision="fp32")
        assert int(b.track_inliers[0, 0]) == 0
        assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t)

    def test_degenerate_targets_stay_flagged(self):
        # an identical target (the tracks agree on zero motion), a pure rotation, unrelated noise: the tracked pose
        # must not turn them into confident depth
        import fmgeo
        from ._pair import _render

        p = render_pair(H=256, W=320, seed=2, texture_freq=4.0)
        m = fmnet.load()
        R = fmgeo.axis_angle_to_matrix(torch.tensor([[0.0, 0.05, 0.02]], dtype=torch.float64))[0]
        turned, _ = _render(p.K[0].double(), R, torch.zeros(3, dtype=torch.float64), 256, 320, 2, 4.0)
        for name, tg in (("identical", p.source[:, None]), ("rotation", turned[None, None].float()),
                         ("noise", torch.rand(p.targets.shape, generator=torch.Generator().manual_seed(0)))):
            r = m.predict(p.source, tg, p.K, pose_refine="tracks")
            assert not bool(r.valid.any()), name
            assert bool(torch.isfinite(r.depth).all() and torch.isfinite(r.T_tgt_src).all()), name
            if name == "noise":
                assert int(r.track_inliers[0, 0]) == 0  # nothing agrees: the network's pose is kept
            else:
                assert not bool(r.translation_observable[0, 0]), name

    def test_known_poses_and_masked_targets_are_untouched(self):
        p = render_pair(H=64, W=96, num_targets=2, seed=1)
        m = self._model()
        known = torch.tensor([[True, False]])
        r = m.predict(p.source, p.targets, p.K, T_tgt_src=p.T_tgt_src, pose_known=known, pose_refine="tracks",
                      view_mask=torch.tensor([[True, False]]), precision="fp32")
        assert r.track_inliers.tolist() == [[0, 0]]
        assert torch.allclose(r.T_tgt_src[0, 0], p.T_tgt_src[0, 0])

    def test_resized_inputs_track_at_the_input_size(self):
        p = render_pair(H=128, W=160, seed=3)
        m = self._model()
        m.working_pixels = 64 * 96  # the networks run at a smaller size; the tracks at 128x160
        r = m.predict(p.source, p.targets, p.K, pose_refine="tracks", precision="fp32")
        assert r.track_inliers.shape == (1, 1) and r.depth.shape[-2:] == (128, 160)

    def test_default_and_errors(self):
        m = self._model()
        assert m.default_pose_refine in fmnet.model.POSE_REFINES
        x = torch.rand(1, 3, 64, 64)
        with pytest.raises(ValueError, match="pose_refine"):
            m.predict(x, x[:, None], make_K(1, 64, 64), pose_refine="klt")


class TestTrackImages:
    def test_tracks_at_the_full_size_of_shrunk_inputs(self):
        import torch.nn.functional as F

        p = render_pair(H=256, W=320, seed=3, texture_freq=4.0)
        small = lambda x: F.interpolate(x, size=(128, 160), mode="bilinear", align_corners=False,  # noqa: E731
                                        antialias=True).clamp(0, 1)
        s_src, s_tgt = small(p.source), small(p.targets[:, 0])[:, None]
        K_small = fmgeo.scale_intrinsics(p.K, 0.5, 0.5)
        m = fmnet.load()
        plain = m.predict(s_src, s_tgt, K_small, pose_refine="tracks", precision="fp32")
        full = m.predict(s_src, s_tgt, K_small, pose_refine="tracks", precision="fp32",
                         track_images=(p.source, p.targets, p.K))
        assert full.depth.shape[-2:] == (128, 160) and full.flows.shape[-2:] == (128, 160)
        assert int(full.track_inliers[0, 0]) > int(plain.track_inliers[0, 0])  # more pixels, more corners
        R_gt = p.T_tgt_src[0, 0, :3, :3]
        assert _rot_err_deg(full.R[0, 0], R_gt) < 0.3
        assert torch.equal(plain.flows, full.flows)  # the networks saw the same inputs

    def test_errors(self):
        p = render_pair(H=64, W=96, num_targets=2, seed=1)
        m = fmnet.load()
        with pytest.raises(ValueError, match="track_images must be a"):
            m.predict(p.source, p.targets, p.K, track_images=(p.source, p.targets))
        with pytest.raises(ValueError, match=r"track_images: targets must be \(B, N"):
            m.predict(p.source, p.targets, p.K, track_images=(p.source, p.targets[:, :1], p.K))
        with pytest.raises(ValueError, match="track_images: K"):
            m.predict(p.source, p.targets, p.K, track_images=(p.source, p.targets, p.K[0]))
        with pytest.raises(ValueError, match="derotate"):
            m.predict(p.source, p.targets, p.K, derotate=1, track_images=(p.source, p.targets, p.K))

    def test_pipeline_tracks_at_the_images_own_size(self, monkeypatch):
        import fmnet.tracks
        from fmnet.pipeline import predict_views

        seen = []
        orig = fmnet.tracks.tracks_from_flows

        def spy(source, targets, flows, **kw):
            seen.append(tuple(source.shape[-2:]))
            return orig(source, targets, flows, **kw)

        monkeypatch.setattr(fmnet.tracks, "tracks_from_flows", spy)
        p = render_pair(H=256, W=320, seed=3, texture_freq=4.0)
        import torch.nn.functional as F

        src = F.interpolate(p.source, size=(128, 160), mode="bilinear", antialias=True).clamp(0, 1)[0]
        tgt = F.interpolate(p.targets[:, 0], size=(128, 160), mode="bilinear", antialias=True).clamp(0, 1)
        K = fmgeo.scale_intrinsics(p.K, 0.5, 0.5)[0]
        predict_views(fmnet.load(), src, tgt, K, full=(p.source[0], p.targets[0], p.K[0]))
        predict_views(fmnet.load(), src, tgt, K)
        assert seen == [(256, 320), (128, 160)]
