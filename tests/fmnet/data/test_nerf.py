"""NeRF / instant-ngp ``transforms.json`` loader: axes, poses, intrinsics, undistortion and errors on small sets
written here, and the conventions on the shared fox capture (SIFT matches against the poses' epipolar geometry)."""

import json
import logging
import math

import cv2
import numpy as np
import pytest
import torch

import fmgeo
from fmnet.data import NERF_TO_OPENCV, NerfDataset, cam2world_from_nerf, check_sample, make_dataset
from fmnet.data.nerf import find_transforms, frames_from_nerf, nerf_camera


def _gl_look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL/NeRF camera-to-world of a camera at ``eye`` looking at ``target`` (x right, y up, z backwards)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, u, -f, eye
    return T


def _random_gl_pose(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def _write_set(folder, frames, meta=None, name="transforms.json", size=(64, 48), seed=0, ext=".png"):
    """Write images (random, unless a frame gives ``image``) and a transforms json; ``frames`` are dicts with
    ``file_path`` and ``transform_matrix`` (4x4 arrays) and optional extra keys; ``write=False`` leaves the
    image out."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    entries = []
    for fr in frames:
        fr = dict(fr)
        img = fr.pop("image", None)
        if fr.pop("write", True):
            path = folder / fr["file_path"]
            if not path.suffix:
                path = path.with_name(path.name + ext)
            path.parent.mkdir(parents=True, exist_ok=True)
            if img is None:
                img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
            cv2.imwrite(str(path), img)
        fr["transform_matrix"] = np.asarray(fr["transform_matrix"]).tolist()
        entries.append(fr)
    m = {"fl_x": 50.0, "fl_y": 52.0, "cx": 32.0, "cy": 24.5, "w": size[0], "h": size[1]} if meta is None else meta
    (folder / name).write_text(json.dumps({**m, "frames": entries}))
    return folder / name


def _blob_image(points, size, sigma=1.5) -> np.ndarray:
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for x, y in points:
        img += np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    return np.clip(img, 0, 1)


def _centroids(gray, points, r=4) -> np.ndarray:
    out = []
    for x, y in points:
        x0, y0 = int(round(x)), int(round(y))
        win = gray[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1].astype(np.float64)
        win = np.clip(win - 0.05, 0, None)
        yy, xx = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
        out.append([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])
    return np.array(out)


class TestAxesAndPoses:
    def test_look_at_projects_in_front_at_the_expected_pixel(self, tmp_path):
        eye, target = np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.5])
        T_gl = _gl_look_at(eye, target)
        meta = {"fl_x": 100.0, "w": 64, "h": 48}  # cx, cy default: the image centre (31.5, 23.5)
        _write_set(tmp_path, [{"file_path": "a.png", "transform_matrix": T_gl},
                              {"file_path": "b.png", "transform_matrix": T_gl}], meta)
        frame = frames_from_nerf(tmp_path / "transforms.json")[0]
        np.testing.assert_allclose(frame.cam2world, T_gl @ np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-12)
        K, w2c, d = frame.K, np.linalg.inv(frame.cam2world), np.linalg.norm(target - eye)
        r, u = T_gl[:3, 0], T_gl[:3, 1]  # world directions of the camera's right and up

        def project(p):
            x = w2c[:3, :3] @ p + w2c[:3, 3]
            return x, (K @ x)[:2] / x[2]

        x, px = project(target)
        assert x[2] == pytest.approx(d) and x[2] > 0, "the looked-at point must be in front (z > 0, OpenCV)"
        np.testing.assert_allclose(px, [31.5, 23.5], atol=1e-9)
        _, px = project(target + 0.25 * r)  # to the right: larger u
        np.testing.assert_allclose(px, [31.5 + 100 * 0.25 / d, 23.5], atol=1e-9)
        _, px = project(target + 0.25 * u)  # up in the world: smaller v (image rows go down)
        np.testing.assert_allclose(px, [31.5, 23.5 - 100 * 0.25 / d], atol=1e-9)

    def test_relative_pose_from_opencv_poses_and_natural_order(self, tmp_path):
        rng = np.random.default_rng(3)
        poses = {name: _random_gl_pose(rng) for name in ("f_10", "f_2", "f_1")}  # listed out of order
        _write_set(tmp_path, [{"file_path": f"images/{n}.png", "transform_matrix": T} for n, T in poses.items()])
        ds = NerfDataset(tmp_path, num_views=3, size=(32, 24))
        frames = ds.sequences[tmp_path.name]
        assert [f.name for f in frames] == ["f_1", "f_2", "f_10"], "frames sorted by file name, naturally"
        s = ds[0]
        check_sample(s)
        assert s["has_pose"] and not s["has_depth"] and not s["has_flow"] and s["name"] == f"{tmp_path.name}/f_1"
        c2w = [poses[n] @ NERF_TO_OPENCV for n in ("f_1", "f_2", "f_10")]
        for i, tgt in enumerate(c2w[1:]):
            np.testing.assert_allclose(s["T_tgt_src"][i].double().numpy(), np.linalg.inv(tgt) @ c2w[0], atol=1e-5)
        T_ref = fmgeo.relative_pose(torch.tensor(np.stack(c2w[:1] * 2)), torch.tensor(np.stack(c2w[1:])))
        assert torch.allclose(s["T_tgt_src"].double(), T_ref, atol=1e-5)

    def test_cam2world_from_nerf_accepts_3x4(self):
        T = _random_gl_pose(np.random.default_rng(1))
        np.testing.assert_allclose(cam2world_from_nerf(T[:3]), T @ NERF_TO_OPENCV, atol=1e-12)


class TestFilesAndIntrinsics:
    def test_missing_images_are_skipped_with_one_warning(self, tmp_path, caplog):
        T = np.eye(4)
        frames = [{"file_path": f"im/{i:04d}.jpg", "transform_matrix": T, "write": i not in (1, 3)}
                  for i in range(5)]
        _write_set(tmp_path, frames, ext=".jpg")
        with caplog.at_level(logging.WARNING, logger="fmnet.data.nerf"):
            ds = NerfDataset(tmp_path, size=(32, 24))
        assert [f.name for f in ds.sequences[tmp_path.name]] == ["0000", "0002", "0004"]
        msgs = [r.getMessage() for r in caplog.records if "no image file" in r.getMessage()]
        assert len(msgs) == 1 and "2 of 5 frames have no image file and are skipped (first: im/0001.jpg)" in msgs[0]
        for fr in frames:
            fr["write"] = False
        _write_set(tmp_path / "none", frames)
        with pytest.raises(FileNotFoundError, match="none of the 5 frames' images exists"):
            NerfDataset(tmp_path / "none")

    def test_blender_layout_camera_angle_extensionless_rgba(self, tmp_path):
        angle = 0.6911112070083618  # the Blender sets' camera_angle_x
        rgba = np.zeros((40, 60, 4), np.uint8)
        rgba[..., :3] = (0, 0, 200)  # BGR: red
        rgba[:20, :, 3] = 255  # top half opaque, bottom half transparent
        rgba[20:, :30, 3] = 128  # bottom-left half transparent
        frames = [{"file_path": f"./train/r_{i}", "transform_matrix": np.eye(4), "image": rgba} for i in range(2)]
        _write_set(tmp_path, frames, {"camera_angle_x": angle}, name="transforms_train.json")
        ds = NerfDataset(tmp_path, split="train", size=None)
        frame = ds.sequences[f"{tmp_path.name}_train"][0]
        f = 0.5 * 60 / math.tan(0.5 * angle)
        np.testing.assert_allclose(frame.K, [[f, 0, 29.5], [0, f, 19.5], [0, 0, 1]], atol=1e-9)
        img = frame.image()
        np.testing.assert_allclose(img[5, 5], [200 / 255, 0, 0], atol=1e-6)  # opaque: its colour
        np.testing.assert_allclose(img[30, 50], [1, 1, 1], atol=1e-6)  # transparent: white
        a = 128 / 255
        np.testing.assert_allclose(img[30, 5], [a * 200 / 255 + 1 - a, 1 - a, 1 - a], atol=1e-6)
        black = NerfDataset(tmp_path, split="train", size=None, background="black").sequences[
            f"{tmp_path.name}_train"][0].image()
        np.testing.assert_allclose(black[30, 50], [0, 0, 0], atol=1e-6)
        np.testing.assert_allclose(black[30, 5], [a * 200 / 255, 0, 0], atol=1e-6)

    def test_per_frame_intrinsics_override(self, tmp_path):
        frames = [{"file_path": "a.png", "transform_matrix": np.eye(4)},
                  {"file_path": "b.png", "transform_matrix": np.eye(4), "fl_x": 70.0, "cx": 30.0, "k1": 0.01},
                  {"file_path": "c.png", "transform_matrix": np.eye(4), "camera_angle_y": math.pi / 2}]
        path = _write_set(tmp_path, frames)
        fa, fb, fc = frames_from_nerf(path, undistort=False)
        np.testing.assert_allclose(fa.K, [[50, 0, 31.5], [0, 52, 24.0], [0, 0, 1]])
        # a frame's focal key replaces the top-level pair (instant-ngp: fl_x alone sets both), cx per key
        np.testing.assert_allclose(fb.K, [[70, 0, 29.5], [0, 70, 24.0], [0, 0, 1]])
        np.testing.assert_allclose(fc.K, [[24, 0, 31.5], [0, 24, 24.0], [0, 0, 1]])  # 0.5 * 48 / tan(45 deg)
        _, dist, size = nerf_camera(json.loads(path.read_text()), frames[1], (64, 48), "b")
        assert dist.tolist() == [0.01, 0, 0, 0, 0] and size == (64, 48)
        with pytest.raises(ValueError, match="intrinsics differ from the source's"):
            NerfDataset(path, size=None, undistort=False)[0]


class TestUndistortion:
    K = np.array([[100.0, 0.0, 79.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]])
    DIST = np.array([-0.25, 0.0, 0.0, 0.0, 0.0])
    POINTS = np.array([(x, y) for x in range(20, 141, 30) for y in range(20, 101, 40)], np.float64)

    def _distorted_set(self, tmp_path):
        size = (160, 120)
        ideal = _blob_image(self.POINTS, size)
        # the distorted image D(x_d) = ideal(undistort(x_d)): remap the ideal image through undistortPoints
        yy, xx = np.mgrid[0:size[1], 0:size[0]].astype(np.float64)
        xd = np.stack([xx.ravel(), yy.ravel()], 1)[:, None]
        xu = cv2.undistortPoints(xd, self.K, self.DIST, P=self.K,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9))[:, 0]
        mx, my = (xu[:, i].reshape(size[1], size[0]).astype(np.float32) for i in (0, 1))
        dist_img = cv2.remap(ideal.astype(np.float32), mx, my, cv2.INTER_LINEAR)
        img = (np.repeat(dist_img[..., None], 3, 2) * 255 + 0.5).astype(np.uint8)
        meta = {"fl_x": 100.0, "fl_y": 100.0, "cx": 80.0, "cy": 60.0, "w": 160, "h": 120, "k1": -0.25,
                "k2": 0.0, "p1": 0.0, "p2": 0.0}
        _write_set(tmp_path, [{"file_path": f"{i}.png", "transform_matrix": np.eye(4), "image": img}
                              for i in range(2)], meta)
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) / 255.0

    def test_grid_points_return_and_k_after_resizing(self, tmp_path, caplog):
        distorted = self._distorted_set(tmp_path)
        xn = (self.POINTS - self.K[:2, 2]) / self.K[0, 0]
        where = self.K[:2, 2] + self.K[0, 0] * xn * (1 + self.DIST[0] * (xn**2).sum(1, keepdims=True))
        assert np.abs(_centroids(distorted, where) - where).max() < 0.5, "the synthetic distortion is not k1's"
        moved = np.abs(where - self.POINTS).max()
        assert moved > 3, f"the synthetic distortion moves the corner points by {moved:.2f} px only"
        s = NerfDataset(tmp_path, size=None)[0]
        np.testing.assert_allclose(s["K"].double().numpy(), self.K, atol=1e-5)  # same K, cx = 80 - 0.5
        err = np.abs(_centroids(s["source"].mean(0).numpy(), self.POINTS) - self.POINTS).max()
        assert err < 0.5, f"undistorted grid points off by {err:.2f} px"
        s = NerfDataset(tmp_path, size=(80, 60), mode="resize")[0]
        K_half = fmgeo.scale_intrinsics(torch.tensor(self.K), 0.5, 0.5).numpy()
        np.testing.assert_allclose(s["K"].double().numpy(), K_half, atol=1e-5)
        half = (self.POINTS + 0.5) * 0.5 - 0.5  # the points in the half-size pixels, pixel centres at integers
        err = np.abs(_centroids(s["source"].mean(0).numpy(), half, r=3) - half).max()
        assert err < 0.5, f"undistorted grid points at half size off by {err:.2f} px"
        with caplog.at_level(logging.WARNING, logger="fmnet.data.nerf"):
            s = NerfDataset(tmp_path, size=None, undistort=False)[0]
        assert sum("is ignored (undistort=False)" in r.getMessage() for r in caplog.records) == 1
        err = np.abs(_centroids(s["source"].mean(0).numpy(), where) - where).max()
        assert err < 0.5, "undistort=False must leave the image as it is"


class TestErrors:
    def _set(self, folder, meta=None, T=np.eye(4), **frame):
        return _write_set(folder, [{"file_path": "a.png", "transform_matrix": T, **frame},
                                   {"file_path": "b.png", "transform_matrix": np.eye(4)}], meta)

    def test_missing_and_bad_json(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="NeRF transforms file or folder not found"):
            NerfDataset(tmp_path / "missing")
        with pytest.raises(FileNotFoundError, match=r"no transforms.json \(nor transforms_<split>.json\) found"):
            NerfDataset(tmp_path)
        (tmp_path / "transforms.json").write_text('{"frames": [')
        with pytest.raises(ValueError, match="not valid JSON"):
            NerfDataset(tmp_path)
        (tmp_path / "transforms.json").write_text('{"fl_x": 50}')
        with pytest.raises(ValueError, match="no 'frames' list"):
            NerfDataset(tmp_path / "transforms.json")
        (tmp_path / "transforms.json").write_text('{"frames": [{"file_path": "a.png"}]}')
        with pytest.raises(ValueError, match=r"frames\[0\] \(a.png\): no transform_matrix"):
            NerfDataset(tmp_path)

    def test_bad_matrices(self, tmp_path):
        bad = np.eye(4)
        bad[0, 3] = np.nan
        with pytest.raises(ValueError, match=r"frames\[0\] \(a.png\): transform_matrix has non-finite values"):
            NerfDataset(self._set(tmp_path / "nan", T=bad))
        bad = np.eye(4)
        bad[2, 2] = 0.0
        with pytest.raises(ValueError, match="transform_matrix is not invertible"):
            NerfDataset(self._set(tmp_path / "singular", T=bad))
        with pytest.raises(ValueError, match="must be 4x4 .or 3x4., got shape .2, 4."):
            NerfDataset(self._set(tmp_path / "shape", T=np.eye(4)[:2]))
        with pytest.raises(ValueError, match="not a rotation matrix"):
            NerfDataset(self._set(tmp_path / "scaled", T=np.diag([2.0, 2.0, 2.0, 1.0])))

    def test_intrinsics_and_camera_models(self, tmp_path):
        with pytest.raises(ValueError, match=r"missing intrinsics: no focal length \(fl_x / fl_y, camera_angle_x"):
            NerfDataset(self._set(tmp_path / "nofocal", {"cx": 32.0, "w": 64, "h": 48}))
        meta = {"fl_x": 50.0, "w": 64, "h": 48}
        with pytest.raises(ValueError, match="unsupported camera_model 'OPENCV_FISHEYE'"):
            NerfDataset(self._set(tmp_path / "fisheye", {**meta, "camera_model": "OPENCV_FISHEYE", "k4": 0.1}))
        with pytest.raises(ValueError, match="unsupported fisheye camera"):
            NerfDataset(self._set(tmp_path / "isfisheye", {**meta, "is_fisheye": True}))
        with pytest.raises(ValueError, match="k4 = 0.1 is not part of the radial-tangential model"):
            NerfDataset(self._set(tmp_path / "k4", {**meta, "k4": 0.1}))
        with pytest.raises(ValueError, match="the json says w x h = 64x48 but the image is 32x24"):
            _write_set(tmp_path / "size", [{"file_path": f"{i}.png", "transform_matrix": np.eye(4)} for i in range(2)],
                       meta, size=(32, 24))
            NerfDataset(tmp_path / "size")
        with pytest.raises(ValueError, match="fl_x must be a number, got 'wide'"):
            NerfDataset(self._set(tmp_path / "text", {**meta, "fl_x": "wide"}))
        with pytest.raises(ValueError, match="background must be 'white' or 'black'"):
            NerfDataset(self._set(tmp_path / "bg", meta), background="grey")


class TestSplitsAndFactory:
    def test_split_files(self, tmp_path):
        for split, n in (("train", 4), ("val", 2), ("test", 3)):
            _write_set(tmp_path, [{"file_path": f"{split}/r_{i}", "transform_matrix": np.eye(4)} for i in range(n)],
                       name=f"transforms_{split}.json")
        for split, n in (("train", 4), ("val", 2), ("test", 3)):
            ds = make_dataset("nerf", tmp_path, num_views=2, size=(32, 24), split=split)
            assert isinstance(ds, NerfDataset) and ds.json_path.name == f"transforms_{split}.json"
            assert len(ds) == n - 1 and list(ds.sequences) == [f"{tmp_path.name}_{split}"]
        with pytest.raises(FileNotFoundError, match="no transforms.json; pass split= one of test, train, val"):
            NerfDataset(tmp_path)
        with pytest.raises(FileNotFoundError, match=r"no transforms_extra.json \(split files here: test, train, val\)"):
            NerfDataset(tmp_path, split="extra")
        with pytest.raises(ValueError, match="is already a file"):
            NerfDataset(tmp_path / "transforms_val.json", split="val")
        assert NerfDataset(tmp_path / "transforms_val.json", size=(32, 24)).json_path.name == "transforms_val.json"
        single = tmp_path / "single"
        _write_set(single, [{"file_path": f"{i}.png", "transform_matrix": np.eye(4)} for i in range(3)])
        assert find_transforms(single, "train") == single / "transforms.json", "no split files: the whole set"

    def test_factory_and_cli_options(self):
        from fmnet.cli._evalcommon import dataset_options
        from fmnet.data import DATASET_FORMATS

        assert "nerf" in DATASET_FORMATS
        opts = dataset_options("nerf")
        assert {"split", "undistort", "background", "gap", "stride", "grouping", "mode"} <= set(opts)


def test_shared_fox_capture(real_data):
    """The fox capture: 50 of 67 listed images exist; the relative pose 0001 -> 0002 must agree with SIFT matches
    on the undistorted images (median Sampson distance; SOURCE.txt: 0.30 px at 1080x1920 with the OpenGL->OpenCV
    flip, 5.4 px without). Read at half size (540x960): the bound 1.5 px scales to 0.75 px (measured 0.17 px;
    0.10 px at quarter size; 2.6 px without the flip)."""
    path = real_data / "nerf_fox_instant_ngp"
    if not path.is_dir():
        pytest.skip(f"{path} absent")
    ds = make_dataset("nerf", path, num_views=2, size=(540, 960), mode="resize")
    frames = ds.sequences["nerf_fox_instant_ngp"]
    assert len(frames) == 50 and len(ds) == 49 and [f.name for f in frames[:3]] == ["0001", "0002", "0003"]
    s = ds[0]
    check_sample(s)
    assert s["source"].shape == (3, 960, 540) and s["targets"].shape == (1, 3, 960, 540)
    K_half = [[1375.52 / 2, 0, 554.558 / 2 - 0.5], [0, 1374.49 / 2, 965.268 / 2 - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(s["K"].numpy(), K_half, rtol=1e-6, atol=1e-3)  # json cx - 0.5, then scaled
    gray = [cv2.cvtColor((im.permute(1, 2, 0).numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            for im in (s["source"], s["targets"][0])]
    sift = cv2.SIFT_create()
    (k1, d1), (k2, d2) = (sift.detectAndCompute(g, None) for g in gray)
    good = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.75 * b.distance]
    assert len(good) > 200, f"only {len(good)} SIFT matches on 0001 -> 0002"
    x1 = np.array([k1[m.queryIdx].pt for m in good])
    x2 = np.array([k2[m.trainIdx].pt for m in good])

    def median_sampson(T):
        K = s["K"].double().numpy()
        t = T[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(K).T @ tx @ T[:3, :3] @ np.linalg.inv(K)
        h1, h2 = np.c_[x1, np.ones(len(x1))], np.c_[x2, np.ones(len(x2))]
        Fx1, Ftx2 = h1 @ F.T, h2 @ F
        num = np.sum(h2 * Fx1, 1) ** 2
        return float(np.median(np.sqrt(num / (Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2))))

    bound = 1.5 * 960 / 1920
    e = median_sampson(s["T_tgt_src"][0].double().numpy())
    assert e < bound, f"0001 -> 0002: median Sampson distance {e:.2f} px >= {bound:.2f} px: conventions wrong?"
    A, B = (f.cam2world @ NERF_TO_OPENCV for f in frames[:2])  # back to the stored (OpenGL) axes: no flip
    e_noflip = median_sampson(np.linalg.inv(B) @ A)
    assert e_noflip > 2 * bound, f"the check cannot tell the flip apart ({e_noflip:.2f} px without it)"
