import pytest

from fmnet.data import DATASET_FORMATS, make_dataset


class TestMakeDataset:
    def test_formats(self):
        assert set(DATASET_FORMATS) == {"gta", "demon", "tum", "7scenes", "scannet", "kitti", "colmap", "nerf",
                                        "synthetic", "teacher"}

    def test_bad(self, tmp_path):
        with pytest.raises(ValueError, match="format must be one of"):
            make_dataset("kitty", tmp_path)
        with pytest.raises(ValueError, match="path is required"):
            make_dataset("tum")
        for fmt in ("gta", "demon", "tum", "7scenes", "scannet", "colmap", "nerf"):
            with pytest.raises(FileNotFoundError):
                make_dataset(fmt, tmp_path / "missing")
