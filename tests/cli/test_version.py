"""``fmd --version`` answers without importing torch (the subcommands and the networks load on first use)."""

import subprocess
import sys
from pathlib import Path

import fmnet

REPO = Path(__file__).resolve().parents[2]


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120,
                          env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def test_version_does_not_import_torch():
    r = _run("import sys\nfrom fmnet.cli import main\nrc = main(['--version'])\n"
             "print('RC', rc, 'TORCH', 'torch' in sys.modules)")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"fmd {fmnet.__version__}" in r.stdout and "RC 0 TORCH False" in r.stdout, r.stdout


def test_import_fmnet_is_lazy_and_names_still_resolve():
    r = _run("import sys, fmnet\nprint('BEFORE', 'torch' in sys.modules)\n"
             "from fmnet import FMD, FMDConfig, load\nprint('AFTER', 'torch' in sys.modules, FMD.__name__, "
             "FMDConfig.__module__, load.__module__)")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "BEFORE False" in r.stdout and "AFTER True FMD fmnet.config fmnet.model" in r.stdout, r.stdout


def test_version_after_a_subcommand_is_not_the_global_flag():
    """``--version`` only short-cuts before a subcommand; after one it is that subcommand's (unknown) option."""
    from fmnet.cli import _wants_version

    assert _wants_version(["--version"]) and not _wants_version(["export", "--version"]) and not _wants_version([])
