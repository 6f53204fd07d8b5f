"""``fmnet.model.load_any_model``: every checkpoint kind as an FMD, with the core install only (no fmnet.train)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fmnet.checkpoint import TRAINING_KIND, TRAINING_VERSION
from fmnet.config import FMDConfig
from fmnet.model import FMD, load_any_model

REPO = Path(__file__).resolve().parents[2]
# the optional dependencies made unimportable, as in an environment with the core install only
BLOCKER = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in ("cv2", "PIL", "pycolmap", "h5py", "lz4", "skimage", "tensorboard", "onnx",
                                  "onnxruntime"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, _Block())
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder holding only a training checkpoint (``checkpoints/last.pt``) of a small FMD."""
    torch.manual_seed(0)
    model = FMD(FMDConfig.small())
    out = tmp_path_factory.mktemp("run")
    (out / "checkpoints").mkdir()
    torch.save({"kind": TRAINING_KIND, "version": TRAINING_VERSION, "model": model.state_dict(),
                "model_config": model.config.to_dict()}, out / "checkpoints" / "last.pt")
    model.save(out / "saved.pt")
    return out, next(iter(model.state_dict().values()))


def test_every_kind(run_dir):
    out, ref = run_dir
    for path in (out / "saved.pt", out / "checkpoints" / "last.pt", out):
        m = load_any_model(path)
        assert isinstance(m, FMD) and not m.training and torch.equal(next(iter(m.state_dict().values())), ref)


def test_missing_and_not_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_any_model(tmp_path / "none.pt")
    torch.save({"kind": "something else"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not an FMD checkpoint"):
        load_any_model(tmp_path / "x.pt")


def test_train_export_reexports_it():
    import fmnet.train.export

    assert fmnet.train.export.load_any_model is load_any_model


def test_core_install_loads_a_training_checkpoint_without_fmnet_train(run_dir):
    """Model loading lives with the model: a run folder loads with no optional dependency installed (fmnet.train
    needs the cli extra) and without importing fmnet.train."""
    out, _ = run_dir
    code = BLOCKER + f"""
from fmnet.model import load_any_model
m = load_any_model({str(out)!r})
print("LOADED", type(m).__name__, "fmnet.train" in sys.modules)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300,
                       env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "LOADED FMD False" in r.stdout, r.stdout
