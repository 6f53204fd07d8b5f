import numpy as np
import pytest
import torch

import fmgeo
from baselines.classic import ClassicFailure, estimate_pose, estimate_two_view
from tests.baselines.conftest import textureless, to_tensor


def _errors(R, t, T):
    T = torch.as_tensor(T)
    return (float(fmgeo.rotation_error_deg(R.double(), T[:3, :3])),
            float(fmgeo.translation_error_deg(t.double(), T[:3, 3])))


class TestEstimatePose:
    @pytest.mark.parametrize("target", [0, 1])
    def test_quality_bar_rendered(self, room, target):
        R, t, info = estimate_pose(room.source, room.targets[target], room.K)
        r_err, t_err = _errors(R, t, room.T_tgt_src[target])
        assert r_err < 1.0, f"rotation error {r_err:.3f} deg (bar: 1 deg)"
        assert t_err < 3.0, f"translation direction error {t_err:.3f} deg (bar: 3 deg)"
        assert R.shape == (3, 3) and t.shape == (3,) and R.dtype == torch.float32
        assert abs(float(t.norm()) - 1.0) < 1e-5
        assert info["num_inliers"] <= info["num_matches"] and info["num_inliers"] >= 100
        # the bundle adjustment minimises the sum of squared (Huber) residuals, the info reports the mean residual
        # norm: when the RANSAC model (OpenCV's 5-point E on rendered views) is already at ~0.07 px the mean may
        # move by a fraction of a percent either way
        assert info["reproj_error_after"] <= 1.02 * info["reproj_error_before"] + 1e-9

    def test_tensor_input_and_K_tensor(self, room):
        R, t, _ = estimate_pose(to_tensor(room.source), to_tensor(room.targets[0]), torch.tensor(room.K))
        r_err, t_err = _errors(R, t, room.T_tgt_src[0])
        assert r_err < 1.0 and t_err < 3.0, f"errors {r_err:.3f} / {t_err:.3f} deg with tensor inputs"

    def test_direction_is_tgt_from_src(self, room):
        """Swapping the images gives the inverse motion."""
        R, t, _ = estimate_pose(room.targets[0], room.source, room.K)
        T_inv = np.linalg.inv(room.T_tgt_src[0])
        r_err, t_err = _errors(R, t, T_inv)
        assert r_err < 1.0 and t_err < 3.0, f"inverse motion errors {r_err:.3f} / {t_err:.3f} deg"

    def test_two_view_geometry_depths(self, room):
        geo = estimate_two_view(room.source, room.targets[0], room.K)
        T = room.T_tgt_src[0]
        scale = np.linalg.norm(T[:3, 3])  # unit translation -> metric
        u, v = geo.pts_src[:, 0].round().long(), geo.pts_src[:, 1].round().long()
        gt = torch.from_numpy(room.depth)[v, u].double()
        ok = (geo.depth > 0) & (gt > 0)
        rel = ((geo.depth[ok] * scale - gt[ok]).abs() / gt[ok]).median()
        assert rel < 0.02, f"median relative error of the sparse depths {rel:.4f}"

    @pytest.mark.parametrize("axis, deg", [((0, 1, 0), 4.0), ((1, 0, 0.2), 3.0), ((0, 0, 1), 5.0)])
    def test_pure_rotation_is_translation_unobservable(self, room, axis, deg):
        """A target that is the source turned about the camera centre (an exact homography K R K^-1)."""
        import cv2

        R = fmgeo.axis_angle_to_matrix(torch.tensor(axis, dtype=torch.float64) / np.linalg.norm(axis)
                                       * np.radians(deg)).numpy()
        H = room.K @ R @ np.linalg.inv(room.K)
        target = cv2.warpPerspective(room.source, H, room.source.shape[1::-1], flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT)
        with pytest.raises(ClassicFailure, match="translation unobservable") as e:
            estimate_pose(room.source, target, room.K)
        assert e.value.reason == "rotation" and e.value.info["rotation_inlier_ratio"] >= 0.8

    def test_copy_is_translation_unobservable(self, room):
        with pytest.raises(ClassicFailure, match="translation unobservable") as e:
            estimate_pose(room.source, room.source.copy(), room.K)
        assert e.value.reason == "rotation"

    def test_real_translation_passes_model_selection(self, room):
        _, _, info = estimate_pose(room.source, room.targets[0], room.K)
        assert info["rotation_inlier_ratio"] < 0.5, info["rotation_inlier_ratio"]

    def test_textureless_fails(self):
        img = textureless()
        with pytest.raises(ClassicFailure, match="too few matches") as e:
            estimate_pose(img, img, np.array([[300.0, 0, 160], [0, 300.0, 128], [0, 0, 1]]))
        assert e.value.reason == "matches" and e.value.info["num_matches"] == 0

    def test_unrelated_images_fail(self, room):
        rng = np.random.default_rng(0)
        noise = (rng.random(room.source.shape) * 255).astype(np.uint8)
        with pytest.raises(ClassicFailure):
            estimate_pose(room.source, noise, room.K)

    def test_size_mismatch(self, room):
        with pytest.raises(ValueError, match="sizes differ"):
            estimate_pose(room.source, room.targets[0][:200], room.K)

    @pytest.mark.parametrize("K", [np.eye(2), np.zeros((3, 3)), np.array([[300.0, 0, 160], [0, 300.0, 128], [0, 0, np.nan]])])
    def test_bad_K(self, room, K):
        with pytest.raises(ValueError, match="K"):
            estimate_pose(room.source, room.targets[0], K)

    def test_bad_image(self, room):
        with pytest.raises(ValueError, match="img_tgt"):
            estimate_pose(room.source, np.zeros((256, 320, 2), np.uint8), room.K)


class TestEstimatePoseRealData:
    def test_tum_pair(self, real_data):
        """A real TUM fr1 pair (mocap ground truth): the rotation is recovered within 1.5 deg."""
        import cv2

        case = real_data / "tum_fr1_xyz_pairs" / "case_2"
        if not case.is_dir():
            pytest.skip(f"{case} not found")

        def c2w(name):
            v = torch.tensor(np.loadtxt(case / name).reshape(-1), dtype=torch.float64)
            T = torch.eye(4, dtype=torch.float64)
            T[:3, :3] = fmgeo.quaternion_to_matrix(v[[6, 3, 4, 5]][None])[0]  # file: xyzw; fmgeo: wxyz
            T[:3, 3] = v[:3]
            return T

        T = fmgeo.relative_pose(c2w("pose_prev.txt")[None], c2w("pose_curr.txt")[None])[0]
        imgs = [cv2.cvtColor(cv2.imread(str(case / f)), cv2.COLOR_BGR2RGB) for f in ("img_prev.png", "img_curr.png")]
        K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
        R, t, info = estimate_pose(imgs[0], imgs[1], K)
        r_err = float(fmgeo.rotation_error_deg(R.double(), T[:3, :3]))
        assert r_err < 1.5, f"rotation error {r_err:.3f} deg on TUM case_2 (2.7 deg true rotation)"
        assert info["num_inliers"] > 300
