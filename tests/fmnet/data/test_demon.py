import h5py
import numpy as np
import pytest
import torch

from fmnet.data import (DeMoNDataset, camera_from_demon, check_sample, make_dataset,
                        read_lz4half_depth, write_demon_view)
from fmnet.data.generator import scene_seed

from .conftest import warp_to_source


@pytest.fixture(scope="module")
def demon_file(tmp_path_factory, small_generator):
    path = tmp_path_factory.mktemp("demon") / "tiny.h5"
    fr = small_generator.frames(scene_seed(9, 0))
    with h5py.File(path, "w") as f:
        for v in range(2):
            g = f.create_group(f"seq0/frames/t0/v{v}")
            write_demon_view(g, fr.images[v].permute(1, 2, 0).numpy(), fr.depths[v, 0].numpy(), fr.K.numpy(),
                             fr.cam2world[v].numpy())
    return path, fr


class TestReadLz4HalfDepth:
    def test_round_trip(self):
        import lz4.block

        d = np.random.default_rng(0).uniform(0.5, 20, (6, 5)).astype(np.float32)
        d[0, 0] = np.inf
        comp = np.frombuffer(lz4.block.compress(d.astype(np.float16).tobytes(), store_size=False), np.int8)
        out = read_lz4half_depth(comp, (6, 5))
        assert out[0, 0] == 0, "inf (DeMoN's invalid) must become 0"
        np.testing.assert_allclose(out[1:], d[1:], rtol=1e-3)

    def test_bad(self):
        with pytest.raises(ValueError, match="LZ4"):
            read_lz4half_depth(np.zeros(10, np.int8) + 77, (6, 5))


class TestCameraFromDemon:
    def test_pixel_centres(self):
        cam = np.array([0.891, 1.188, 0, 0.5, 0.5] + list(np.eye(3).reshape(-1)) + [0, 0, 1.0])
        K, c2w = camera_from_demon(cam, 256, 192)
        assert K[0, 2] == 127.5 and K[1, 2] == 95.5 and abs(K[0, 0] - 0.891 * 256) < 1e-9
        np.testing.assert_allclose(c2w[:3, 3], [0, 0, -1])

    def test_bad(self):
        with pytest.raises(ValueError, match="17"):
            camera_from_demon(np.zeros(12), 4, 4)


class TestDeMoNDataset:
    def test_load_and_consistency(self, demon_file):
        path, fr = demon_file
        ds = make_dataset("demon", path, num_views=2, size=(96, 80))
        assert isinstance(ds, DeMoNDataset) and len(ds) == 1
        s = ds[0]
        check_sample(s)
        T_ref = torch.linalg.inv(fr.cam2world[1]) @ fr.cam2world[0]
        assert torch.allclose(s["T_tgt_src"][0].double(), T_ref, atol=1e-5)
        assert torch.allclose(s["K"].double(), fr.K, atol=1e-4)
        rel = ((s["depth"] - fr.depths[0]).abs() / fr.depths[0].clamp_min(1e-3))[fr.depths[0] > 0]
        assert rel.max() < 2e-3, f"float16 depth round trip error {rel.max():.2e}"
        v = s["flow_valid"] > 0
        err = (warp_to_source(s["targets"], s["flow"]) - s["source"][None]).abs().mean(1, keepdim=True)[v].mean()
        assert err < 0.03, f"warp error {err:.4f} after the DeMoN round trip"

    def test_bad(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            DeMoNDataset(tmp_path / "none.h5")
        with h5py.File(tmp_path / "x.h5", "w") as f:
            f.create_group("seq/other")
        with pytest.raises(ValueError, match="frames/t0"):
            DeMoNDataset(tmp_path / "x.h5")
