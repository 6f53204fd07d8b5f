"""Loaders on the shared real sample data (skipped with a reason when absent) and on tiny files written here."""

import cv2
import numpy as np
import pytest
import torch

import fmgeo
from fmnet.data import (ColmapDataset, ScanNetDataset, SevenScenesDataset, TUMDataset, associate, check_sample,
                        flow_from_depth, make_dataset, pose_from_tum)
from fmnet.data.generator import scene_seed

from .conftest import warp_to_source

# Real-data warp check: median |warped target - source| over valid pixels must be below RATIO x the median error
# of the identity warp (no motion compensation). Measured at 320x240: TUM case_1/case_2 0.013/0.016 vs
# identity 0.041/0.067 (inverted pose 0.075/0.12); 7-Scenes pairs 0.015 - 0.033 vs 0.047 - 0.086. The margin
# covers Kinect noise, JPEG, exposure changes and 7-Scenes' unregistered RGB/depth.
RATIO = 0.6


def _warp_medians(s, flow, valid):
    v = valid > 0
    err = (warp_to_source(s["targets"], flow) - s["source"][None]).abs().mean(1, keepdim=True)[v]
    ident = (s["targets"] - s["source"][None]).abs().mean(1, keepdim=True)[v]
    return float(err.median()), float(ident.median()), float(v.float().mean())


class TestTUMDataset:
    def test_pairs(self, real_data):
        path = real_data / "tum_fr1_xyz_pairs"
        if not path.is_dir():
            pytest.skip(f"{path} absent")
        ds = make_dataset("tum", path, num_views=2, size=(320, 240))
        assert isinstance(ds, TUMDataset) and len(ds) == 2
        for i in range(2):
            s = ds[i]
            check_sample(s)
            assert s["has_depth"] and s["has_pose"] and not s["has_flow"], "pairs: source depth only (dep_prev)"
            flow, valid = flow_from_depth(s["depth"][None].double(), s["K"][None].double(), s["T_tgt_src"].double())
            e, ident, frac = _warp_medians(s, flow.float(), valid)
            assert frac > 0.5 and e < RATIO * ident, f"{s['name']}: warp median {e:.4f} vs identity {ident:.4f}"

    def test_standard_layout(self, tmp_path, small_generator):
        fr = small_generator.frames(scene_seed(4, 0))
        (tmp_path / "rgb").mkdir()
        (tmp_path / "depth").mkdir()
        rgb, dep, gt = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
        for i in range(3):
            t = 100.0 + i * 0.1
            img = (fr.images[i].permute(1, 2, 0).numpy()[..., ::-1] * 255 + 0.5).astype(np.uint8)
            cv2.imwrite(str(tmp_path / f"rgb/{t:.6f}.png"), img)
            cv2.imwrite(str(tmp_path / f"depth/{t:.6f}.png"), (fr.depths[i, 0].numpy() * 5000).clip(0, 65535)
                        .astype(np.uint16))
            rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
            dep.append(f"{t + 0.005:.6f} depth/{t:.6f}.png")
            q = fmgeo.matrix_to_quaternion(fr.cam2world[i, :3, :3][None])[0].numpy()  # w x y z
            p = fr.cam2world[i, :3, 3].numpy()
            gt.append(f"{t - 0.004:.6f} " + " ".join(f"{x:.9f}" for x in [*p, q[1], q[2], q[3], q[0]]))
        for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
            (tmp_path / name).write_text("\n".join(lines) + "\n")
        ds = TUMDataset(tmp_path, num_views=3, size=(96, 80), K=fr.K.numpy())
        assert len(ds) == 1
        s = ds[0]
        check_sample(s)
        assert s["has_flow"], "standard layout has depth for every frame -> GT flow"
        T_ref = fmgeo.relative_pose(fr.cam2world[:1].expand(2, 4, 4), fr.cam2world[1:])
        assert torch.allclose(s["T_tgt_src"].double(), T_ref, atol=1e-5)
        valid = s["flow_valid"] > 0
        err = (warp_to_source(s["targets"], s["flow"]) - s["source"][None]).abs().mean(1, keepdim=True)[valid]
        assert float(err.mean()) < 0.04, f"warp error {float(err.mean()):.4f} on a TUM-layout synthetic sequence"

    def test_pose_from_tum(self):
        T = pose_from_tum([1, 2, 3, 0, 0, 0, 1])
        np.testing.assert_allclose(T, np.array([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]]))
        T = pose_from_tum([0, 0, 0, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
        np.testing.assert_allclose(T[:3, 0], [0, 1, 0], atol=1e-12)
        with pytest.raises(ValueError, match="7 finite"):
            pose_from_tum([0, 0, 0, 1])

    def test_associate(self):
        assert associate([1.0, 2.0, 3.0], [2.01, 0.99, 5.0], 0.02) == [1, 0, None]

    def test_bad(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="neither a TUM sequence"):
            TUMDataset(tmp_path)
        (tmp_path / "case_1").mkdir()
        (tmp_path / "case_1" / "img_prev.png").write_bytes(b"")
        with pytest.raises(FileNotFoundError, match="lacks img_curr.png"):
            TUMDataset(tmp_path)


class TestSevenScenesDataset:
    def test_real(self, real_data):
        path = real_data / "7scenes_redkitchen"
        if not path.is_dir():
            pytest.skip(f"{path} absent")
        ds = make_dataset("7scenes", path, num_views=2, size=(320, 240), gap=2)
        assert isinstance(ds, SevenScenesDataset) and len(ds) == 98  # 100 frames, gap 2
        for i in (0, 49, 97):
            s = ds[i]
            check_sample(s)
            assert s["has_depth"] and s["has_flow"] and s["has_pose"]
            e, ident, frac = _warp_medians(s, s["flow"], s["flow_valid"])
            assert frac > 0.4 and e < RATIO * ident, f"{s['name']}: warp median {e:.4f} vs identity {ident:.4f}"
        s = make_dataset("7scenes", path, num_views=4, size=(160, 120), grouping="baseline", min_baseline=0.05,
                         max_baseline=0.5)[0]
        assert s["targets"].shape == (3, 3, 120, 160)
        t = s["T_tgt_src"][:, :3, 3].norm(dim=1)
        assert (t >= 0.05 - 1e-4).all() and (t <= 0.5 + 1e-4).all(), f"baselines {t.tolist()} outside [0.05, 0.5]"

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no 7-Scenes frames"):
            SevenScenesDataset(tmp_path)
        (tmp_path / "frame-000000.pose.txt").write_text(" ".join(["1"] * 16))
        with pytest.raises(FileNotFoundError, match="no colour image"):
            SevenScenesDataset(tmp_path)

    def test_size_mismatch_and_bad_pose(self, tmp_path):
        for i in range(2):
            cv2.imwrite(str(tmp_path / f"frame-00000{i}.color.png"), np.zeros((48, 64, 3), np.uint8))
            cv2.imwrite(str(tmp_path / f"frame-00000{i}.depth.png"), np.full((40, 64), 1000, np.uint16))
            np.savetxt(tmp_path / f"frame-00000{i}.pose.txt", np.eye(4))
        with pytest.raises(ValueError, match="depth size 64x40 differs from the image size 64x48"):
            SevenScenesDataset(tmp_path, size=(32, 24))[0]
        for i in range(2):
            cv2.imwrite(str(tmp_path / f"frame-00000{i}.depth.png"), np.full((48, 64), 1000, np.uint16))
        bad = np.eye(4)
        bad[:3, :3] *= 1.1
        np.savetxt(tmp_path / "frame-000001.pose.txt", bad)
        with pytest.raises(ValueError, match=r"not a rotation matrix: max \|R\^T R - I\| = 0.21"):
            SevenScenesDataset(tmp_path, size=(32, 24))[0]


class TestScanNetDataset:
    def test_real(self, real_data):
        path = real_data / "scannet_demo"
        if not path.is_dir():
            pytest.skip(f"{path} absent")
        ds = make_dataset("scannet", path, num_views=2, size=(320, 240))
        assert isinstance(ds, ScanNetDataset) and len(ds) == 3
        for i in range(3):
            s = ds[i]
            check_sample(s)
            assert s["has_pose"] and not s["has_depth"] and not s["has_flow"], "the demo has no depth"
            t = float(s["T_tgt_src"][0, :3, 3].norm())
            assert 0.01 < t < 1.0, f"{s['name']}: implausible baseline {t:.3f} m between frames 6 apart"
        assert abs(float(ds[0]["K"][0, 0]) - 577.590698 / 2) < 1e-3  # intrinsic_depth fits 640x480 colour

    def test_missing_pose(self, tmp_path):
        (tmp_path / "color").mkdir()
        (tmp_path / "intrinsic").mkdir()
        cv2.imwrite(str(tmp_path / "color" / "0.png"), np.zeros((48, 64, 3), np.uint8))
        np.savetxt(tmp_path / "intrinsic" / "intrinsic_depth.txt", np.array([[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]]))
        with pytest.raises(FileNotFoundError, match="pose file not found"):
            ScanNetDataset(tmp_path)


class TestColmapDataset:
    def test_synthetic_model(self, tmp_path, small_generator):
        import pycolmap

        fr = small_generator.frames(scene_seed(6, 0))
        (tmp_path / "images").mkdir()
        model = tmp_path / "sparse" / "0"
        model.mkdir(parents=True)
        K = fr.K.numpy()
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="PINHOLE", width=96, height=80, camera_id=1,
                              params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        rec.add_camera_with_trivial_rig(cam)
        for i in range(fr.images.shape[0]):
            name = f"{i:03d}.png"
            cv2.imwrite(str(tmp_path / "images" / name),
                        (fr.images[i].permute(1, 2, 0).numpy()[..., ::-1] * 255 + 0.5).astype(np.uint8))
            w2c = np.linalg.inv(fr.cam2world[i].numpy())
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                             pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3]))
        rec.write(str(model))
        ds = make_dataset("colmap", tmp_path, num_views=3, size=(96, 80))
        assert isinstance(ds, ColmapDataset) and len(ds) == 1
        s = ds[0]
        check_sample(s)
        assert s["has_pose"] and not s["has_depth"]
        T_ref = fmgeo.relative_pose(fr.cam2world[:1].expand(2, 4, 4), fr.cam2world[1:])
        assert torch.allclose(s["T_tgt_src"].double(), T_ref, atol=1e-5)
        assert torch.allclose(s["K"].double(), fr.K, atol=1e-4), "COLMAP half-pixel convention not converted"

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no COLMAP model"):
            ColmapDataset(tmp_path)
