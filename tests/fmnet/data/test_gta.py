import h5py
import numpy as np
import pytest
import torch

from fmnet.data import GTASfMDataset, SceneGenerator, check_sample, make_dataset, read_gta_frame_count, write_gta_file
from fmnet.data.generator import scene_seed

from .conftest import SMALL


@pytest.fixture(scope="module")
def gta_dir(tmp_path_factory, small_generator):
    d = tmp_path_factory.mktemp("gta")
    frames = []
    for k in range(2):
        fr = small_generator.frames(scene_seed(5, k))
        write_gta_file(d / f"scene_{k}.hdf5", fr.images, fr.K, fr.cam2world, fr.depths)
        frames.append(fr)
    return d, frames


class TestWriteGtaFile:
    def test_layout(self, gta_dir):
        d, frames = gta_dir
        with h5py.File(d / "scene_0.hdf5", "r") as f:
            assert f["image_0"].dtype == np.uint8 and f["image_0"].ndim == 1
            assert f["K_0"].shape == (3, 3) and f["pose_0"].shape == (4, 4)
            assert f["depth_0"].shape == (80, 96) and f["depth_0"].dtype == np.float32
        assert read_gta_frame_count(d / "scene_0.hdf5") == SMALL.num_views

    def test_bad(self, tmp_path):
        with pytest.raises(ValueError, match="same V views"):
            write_gta_file(tmp_path / "x.hdf5", torch.zeros(2, 3, 8, 8), torch.eye(3), torch.eye(4)[None],
                           torch.zeros(2, 1, 8, 8))


class TestGTASfMDataset:
    def test_round_trip(self, gta_dir):
        d, frames = gta_dir
        ds = make_dataset("gta", d, num_views=3, size=(96, 80))
        assert isinstance(ds, GTASfMDataset) and len(ds) == 2
        s = ds[0]
        check_sample(s)
        ref = SceneGenerator(SMALL).sample(scene_seed(5, 0))
        diff = (s["source"] - ref["source"]).abs().max()
        assert diff <= 1 / 255 + 1e-6, f"PNG round trip changed the source by {diff:.4f}"
        assert torch.allclose(s["T_tgt_src"], ref["T_tgt_src"], atol=1e-6)
        assert torch.equal(s["depth"], ref["depth"]) and torch.equal(s["flow_valid"], ref["flow_valid"])
        assert torch.allclose(s["flow"], ref["flow"], atol=1e-4)

    def test_resize_keeps_geometry(self, gta_dir):
        d, _ = gta_dir
        s = make_dataset("gta", d / "scene_0.hdf5", num_views=2, size=(48, 40), grouping="gap")[0]
        check_sample(s)
        assert s["source"].shape == (3, 40, 48) and s["has_flow"]
        assert abs(float(s["K"][0, 0]) - 0.5 * float(SceneGenerator(SMALL).frames(scene_seed(5, 0)).K[0, 0])) < 1e-4

    def test_missing(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="not found"):
            GTASfMDataset(tmp_path / "nope.hdf5")
        with pytest.raises(FileNotFoundError, match="no .hdf5"):
            GTASfMDataset(tmp_path)

    def test_not_gta(self, tmp_path):
        with h5py.File(tmp_path / "x.hdf5", "w") as f:
            f["foo"] = 1
        with pytest.raises(ValueError, match="no GTA-SfM frames"):
            GTASfMDataset(tmp_path / "x.hdf5")
        (tmp_path / "y.hdf5").write_bytes(b"not hdf5")
        with pytest.raises(ValueError, match="cannot be read"):
            read_gta_frame_count(tmp_path / "y.hdf5")

    def test_non_finite_depth_and_bad_rotation(self, tmp_path):
        imgs = torch.rand(2, 3, 16, 16)
        depth = torch.ones(2, 1, 16, 16)
        depth[0, 0, 3, 3] = float("nan")
        write_gta_file(tmp_path / "nan.hdf5", imgs, torch.tensor([[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]),
                       torch.eye(4).expand(2, 4, 4).double(), depth)
        with pytest.raises(ValueError, match="non-finite"):
            GTASfMDataset(tmp_path / "nan.hdf5", size=(16, 16))[0]
        s = GTASfMDataset(tmp_path / "nan.hdf5", size=(16, 16), nonfinite_depth="zero")[0]
        assert s["depth"][0, 3, 3] == 0 and s["depth"][0, 0, 0] == 1
        pose = torch.eye(4).expand(2, 4, 4).clone().double()
        pose[1, 0, 0] = 1.5
        write_gta_file(tmp_path / "rot.hdf5", imgs, torch.tensor([[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]), pose,
                       torch.ones(2, 1, 16, 16))
        with pytest.raises(ValueError, match=r"not a rotation matrix: max \|R\^T R - I\| = 1.25"):
            GTASfMDataset(tmp_path / "rot.hdf5", size=(16, 16))[0]
