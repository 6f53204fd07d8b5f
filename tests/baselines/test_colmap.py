import numpy as np
import pytest
import torch

import fmgeo
from tests.baselines.conftest import textureless, to_tensor

pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is not installed")

from baselines.colmap import ColmapConfig, ColmapMethod, sparse_depth_accuracy  # noqa: E402
from baselines.classic import PlaneSweepConfig  # noqa: E402


@pytest.fixture(scope="module")
def colmap_result(room):
    method = ColmapMethod(ColmapConfig(num_threads=1, sweep=PlaneSweepConfig(num_planes=32)))
    try:
        return method(to_tensor(room.source), torch.stack([to_tensor(x) for x in room.targets]),
                      torch.tensor(room.K), gt_depth=torch.from_numpy(room.depth))
    except OSError as e:  # pragma: no cover - environment without a working COLMAP
        pytest.skip(f"pycolmap cannot run here: {e}")


class TestColmapMethod:
    def test_registers_and_poses(self, room, colmap_result):
        out = colmap_result
        assert out["failed"] is False, out["info"].get("failure")
        assert out["info"]["registered"] == [True, True]
        T = torch.tensor(np.stack(room.T_tgt_src), dtype=torch.float32)
        r_err = fmgeo.rotation_error_deg(out["R"], T[:, :3, :3])
        t_err = fmgeo.translation_error_deg(out["t"], T[:, :3, 3])
        assert (r_err < 1.0).all() and (t_err < 3.0).all(), f"rotation {r_err.tolist()}, translation {t_err.tolist()}"
        assert abs(float(out["t"][0].norm()) - 1.0) < 1e-5
        gt_ratio = np.linalg.norm(room.T_tgt_src[1][:3, 3]) / np.linalg.norm(room.T_tgt_src[0][:3, 3])
        assert abs(float(out["t"][1].norm()) / gt_ratio - 1) < 0.05, "targets do not share one scale"

    def test_sparse_and_dense_depth(self, room, colmap_result):
        info = colmap_result["info"]
        sd = info["sparse_depth"]
        assert sd["num_points"] > 100 and sd["l1_rel"] < 0.02, f"sparse depth {sd}"
        pts = colmap_result["sparse_points"]
        assert pts.ndim == 2 and pts.shape[1] == 3 and pts.dtype == torch.float32
        d = colmap_result["depth"]
        m = fmgeo.depth_metrics(d[None, None].double(), torch.from_numpy(room.depth)[None, None].double())
        assert float(m["l1_rel"].reshape(-1)[0]) < 0.15, f"dense L1-rel {float(m['l1_rel'].reshape(-1)[0]):.4f}"

    def test_single_target(self, room):
        """Two images only: every track is a two-view track, which COLMAP's triangulator must not ignore."""
        out = ColmapMethod(ColmapConfig(num_threads=1, depth=False))(
            to_tensor(room.source), to_tensor(room.targets[1])[None], torch.tensor(room.K))
        assert out["failed"] is False, out["info"].get("failure")
        T = torch.tensor(room.T_tgt_src[1], dtype=torch.float32)
        r_err = float(fmgeo.rotation_error_deg(out["R"][0], T[:3, :3]))
        t_err = float(fmgeo.translation_error_deg(out["t"][0], T[:3, 3]))
        assert r_err < 1.0 and t_err < 3.0, f"rotation {r_err:.3f}, translation {t_err:.3f} deg"
        assert (out["depth"] == 0).all() and len(out["sparse_points"]) > 100

    def test_failure_is_a_result(self, room):
        flat = to_tensor(textureless(128, 160))
        K = torch.tensor(room.K) * torch.tensor([[0.5], [0.5], [1.0]])
        out = ColmapMethod(ColmapConfig(num_threads=1))(flat, flat[None], K)
        assert out["failed"] is True and "failure" in out["info"]
        assert (out["depth"] == 0).all() and (out["t"] == 0).all()

    def test_bad_input(self, room):
        with pytest.raises(ValueError, match="targets"):
            ColmapMethod()(to_tensor(room.source), to_tensor(room.targets[0]), torch.tensor(room.K))


class TestSparseDepthAccuracy:
    def test_exact_points(self, room):
        K = torch.tensor(room.K)
        gt = torch.from_numpy(room.depth).double()
        v, u = torch.meshgrid(torch.arange(0, 256, 16), torch.arange(0, 320, 16), indexing="ij")
        z = gt[v, u].reshape(-1)
        keep = z > 0
        z = z[keep]
        uv1 = torch.stack([u.reshape(-1)[keep], v.reshape(-1)[keep], torch.ones_like(z)], 1).double()
        pts = uv1 @ torch.linalg.inv(K).T * z[:, None] * 0.5  # any scale: metrics scale optimally
        m = sparse_depth_accuracy(pts, K, gt)
        assert m["num_points"] == len(z) and m["l1_rel"] < 1e-6 and m["sc_inv"] < 1e-6, m

    def test_no_points(self, room):
        m = sparse_depth_accuracy(torch.zeros(0, 3), torch.tensor(room.K), torch.from_numpy(room.depth))
        assert m["num_points"] == 0 and np.isnan(m["l1_rel"])

    def test_bad_shapes(self, room):
        with pytest.raises(ValueError, match="points_src"):
            sparse_depth_accuracy(torch.zeros(5, 2), torch.tensor(room.K), torch.from_numpy(room.depth))
        with pytest.raises(ValueError, match="gt_depth"):
            sparse_depth_accuracy(torch.zeros(5, 3), torch.tensor(room.K), torch.zeros(2, 3, 4))
