"""Packaging: the distribution name, the core/extras split (a missing extra is named), floors, the Pythons they
support, the sdist, version, typing."""

import importlib
import importlib.metadata
import logging
import re
import shutil
import subprocess
import sys
import tarfile
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

import fmgeo
import fmnet
from fmnet.extras import EXTRAS

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
BLOCK = ("cv2", "PIL", "pycolmap", "h5py", "lz4", "skimage", "scipy", "tensorboard", "onnx", "onnxruntime")

# Runs a snippet with the optional dependencies made unimportable, as in an environment with the core only.
BLOCKER = f"""
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {BLOCK!r} or name.startswith("torch.utils.tensorboard"):
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, _Block())
"""


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER + code], capture_output=True, text=True, cwd=REPO,
                          timeout=300, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def _name(req: str) -> str:
    return re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0].lower()


def test_distribution_name_and_metadata():
    project = PYPROJECT["project"]
    assert project["name"] == "fmd-sfm", "the PyPI name 'fmd' belongs to an unrelated project"
    assert project["scripts"]["fmd"] == "fmnet.cli:main"
    assert (REPO / "LICENSE").is_file() and project["classifiers"]
    for pkg in ("fmgeo", "fmnet", "baselines"):
        assert (REPO / pkg / "py.typed").is_file(), f"{pkg} has no py.typed marker"
    assert fmgeo.__version__ == fmnet.__version__
    assert fmgeo.__version__ in (project["version"], "0+unknown")


def test_core_is_torch_kornia_numpy():
    core = {_name(r) for r in PYPROJECT["project"]["dependencies"]}
    assert core == {"torch", "kornia", "numpy", "tqdm"}, core


# Requires-Python of the core's declared floors, from their wheels' METADATA (`pip download --no-deps kornia==0.9.2`);
# read from the installed distribution instead when it is the floor. A new floor must be recorded here.
FLOOR_REQUIRES_PYTHON = {
    ("torch", Version("2.13")): ">=3.10",
    ("kornia", Version("0.9.2")): ">=3.11",  # 0.8.3 too; 0.8.2 (>=3.9) is the last for 3.10 and fails fmgeo's tests
    ("numpy", Version("1.24")): ">=3.8",
    ("tqdm", Version("4.60")): "!=3.0.*,!=3.1.*,!=3.2.*,!=3.3.*,>=2.7",
}


def _floor_requires_python(name: str, floor: Version) -> str:
    recorded = FLOOR_REQUIRES_PYTHON.get((name, floor))
    try:
        installed = importlib.metadata.metadata(name)
    except importlib.metadata.PackageNotFoundError:
        installed = None
    if installed is not None and Version(Version(installed["Version"]).base_version) == floor:
        actual = installed["Requires-Python"] or ""
        assert recorded is None or SpecifierSet(recorded) == SpecifierSet(actual), \
            f"{name} {floor}: recorded Requires-Python {recorded!r}, its metadata says {actual!r}"
        return actual
    assert recorded is not None, f"{name}: record the Requires-Python of the declared floor {floor} " \
                                 "(pip download --no-deps, its METADATA) in FLOOR_REQUIRES_PYTHON"
    return recorded


def test_requires_python_is_supported_by_every_core_floor():
    """Every Python that requires-python admits (up to the newest classifier) installs the declared floors, and the
    classifiers list exactly those Pythons (kornia 0.9.2 needs 3.11 while the package once admitted 3.10)."""
    project = PYPROJECT["project"]
    admitted = SpecifierSet(project["requires-python"])
    classified = sorted(Version(c.rsplit(" :: ", 1)[1]) for c in project["classifiers"]
                        if re.fullmatch(r"Programming Language :: Python :: 3\.\d+", c))
    assert classified, "no 'Programming Language :: Python :: 3.X' classifier"
    pythons = [Version(f"3.{minor}") for minor in range(classified[-1].minor + 1) if f"3.{minor}" in admitted]
    assert classified == pythons, f"requires-python {admitted} admits {pythons}; the classifiers say {classified}"
    for req in map(Requirement, project["dependencies"]):
        floors = [Version(s.version) for s in req.specifier if s.operator == ">="]
        if not floors or (req.marker is not None and not req.marker.evaluate({"python_version": str(pythons[0])})):
            continue
        floor_rp = SpecifierSet(_floor_requires_python(req.name.lower(), max(floors)))
        for py in pythons:
            assert floor_rp.contains(py), (f"requires-python {admitted} admits Python {py}, which {req.name} "
                                           f"{max(floors)} (the declared floor) does not support ({floor_rp})")


def test_extras_match_the_runtime_table():
    """Every distribution that fmnet.extras names for an extra is declared in that extra of pyproject.toml."""
    declared = PYPROJECT["project"]["optional-dependencies"]

    def expand(extra):
        out = set()
        for r in declared[extra]:
            m = re.match(r"fmd-sfm\[(.*)\]", r)
            out |= set().union(*(expand(e) for e in m.group(1).split(","))) if m else {_name(r)}
        return out

    for extra, modules in EXTRAS.items():
        assert {dist for _, dist in modules} <= expand(extra), extra
    assert {d for e in EXTRAS for _, d in EXTRAS[e]} <= expand("all")


def test_floors_file_pins_every_declared_floor():
    pins = {}
    for line in (REPO / ".ci" / "floors.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pins[name.strip().lower()] = version.strip()
    reqs = PYPROJECT["project"]["dependencies"] + PYPROJECT["project"]["optional-dependencies"]["cli"] + \
        PYPROJECT["project"]["optional-dependencies"]["train"]
    for r in reqs:
        m = re.match(r"([A-Za-z0-9_.-]+)>=([0-9.]+)", r)
        if m and not r.startswith("fmd-sfm") and ";" not in r:  # markers: other Pythons
            name, floor = m.group(1).lower(), m.group(2)
            assert name in pins, f"{name}: declared floor {floor} is not in .ci/floors.txt"
            assert pins[name].startswith(floor) or pins[name].split(".")[:len(floor.split("."))] == floor.split("."), \
                f"{name}: pyproject floor {floor}, floors.txt tests {pins[name]}"


def test_sdist_carries_docs_tests_and_make_targets(tmp_path):
    """The sdist (setuptools' build_sdist, as `python -m build --sdist --no-isolation` runs it) holds the docs,
    tests, benchmarks, experiment configs (tests read them), Makefile and .ci/floors.txt beside the packages, and
    PEP 639 license metadata."""
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv*", ".hypothesis", ".pytest_cache", ".mypy_cache", "__pycache__", "*.py[cod]", "*.egg-info",
        "build", "dist", "runs", "out", "demo_out"))
    r = subprocess.run([sys.executable, "-W", "always", "-c",
                        f"from setuptools import build_meta; print(build_meta.build_sdist({str(tmp_path)!r}))"],
                       capture_output=True, text=True, cwd=src, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "SetuptoolsDeprecationWarning" not in r.stderr, r.stderr[-3000:]
    with tarfile.open(tmp_path / r.stdout.split()[-1]) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
        root = tar.getnames()[0].split("/")[0]
        pkg_info = tar.extractfile(f"{root}/PKG-INFO").read().decode()
    wanted = {str(f.relative_to(src)) for d in ("docs", "tests", "bench", "experiments") for f in (src / d).rglob("*")
              if f.is_file()}
    wanted |= {"Makefile", ".ci/floors.txt", "LICENSE", "README.md", "pyproject.toml", "tests/conftest.py",
               "fmnet/weights/fmd_default.pt", "fmnet/weights/fmd_default.json", "fmgeo/py.typed"}
    assert not wanted - names, sorted(wanted - names)
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    assert "License-Expression: MIT" in pkg_info and "License-File: LICENSE" in pkg_info, pkg_info[:1500]
    assert f"Requires-Python: {PYPROJECT['project']['requires-python']}" in pkg_info
    assert "Project-URL: " in pkg_info


def test_core_only_environment_runs_the_network():
    r = _run("""
import torch, fmgeo, fmnet
m = fmnet.load()
K = torch.tensor([[[100., 0, 80], [0, 100, 64], [0, 0, 1]]])
res = m.predict(torch.rand(1, 3, 128, 160), torch.rand(1, 1, 3, 128, 160), K)
print("depth", tuple(res.depth.shape))
""")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "depth (1, 1, 128, 160)" in r.stdout


@pytest.mark.parametrize("module, extra", [("fmnet.data", "cli"), ("fmnet.io", "cli"), ("baselines", "baselines"),
                                           ("fmnet.train", "cli")])
def test_missing_extra_is_named(module, extra):
    r = _run(f"""
from fmnet.extras import MissingExtraError
try:
    import {module}
except MissingExtraError as exc:
    print("MISSING", exc)
""")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "MISSING" in r.stdout and f"pip install 'fmd-sfm[{extra}]'" in r.stdout, r.stdout


def test_cli_without_extras_is_one_line():
    r = _run("""
import sys
from fmnet.cli import main
print("HELP-RC", main.__module__)
rc = main(["infer", "a.png", "b.png", "--out", "x"])
print("RC", rc)
""")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "RC 2" in r.stdout
    assert "pip install 'fmd-sfm[cli]'" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1, r.stderr


@pytest.mark.parametrize("missing, extra", [("h5py", "cli"), ("onnx", "export")])
@pytest.mark.parametrize("args", [[], ["--help"], ["-h"], ["--out", "DIR"], ["--out=DIR", "a.png"],
                                  ["a.png", "--bogus", "1", "--", "-x"]], ids=" ".join)
@pytest.mark.parametrize("where", ["import", "add_parser"])
def test_cli_stand_in_names_the_extra_for_any_arguments(monkeypatch, caplog, capsys, missing, extra, args, where):
    """Every subcommand whose module cannot import, or whose add_parser imports what is missing (simulated), names
    the extra, whatever options follow it (the stand-in parser once ended 'fmd demo --out DIR' with 'unrecognized
    arguments: --out'; fmd reconstruct's add_parser once stopped every subcommand with a traceback)."""
    import_module = importlib.import_module

    class _NeedsExtra:
        @staticmethod
        def add_parser(sub, name, help):
            raise ModuleNotFoundError(f"No module named {missing!r}", name=missing)

    def without_extra(name, package=None):
        if name.startswith("fmnet.cli."):
            if where == "add_parser":
                return _NeedsExtra
            raise ModuleNotFoundError(f"No module named {missing!r}", name=missing)
        return import_module(name, package)

    monkeypatch.setattr(importlib, "import_module", without_extra)
    from fmnet.cli import SUBCOMMANDS, main

    for command in SUBCOMMANDS:
        caplog.clear()
        with caplog.at_level(logging.ERROR, logger="fmd"):
            rc = main([command, *args])  # an argparse error would raise SystemExit instead
        assert rc == 2, command
        assert f"fmd {command}: " in caplog.text and f"pip install 'fmd-sfm[{extra}]'" in caplog.text, caplog.text
    err = capsys.readouterr().err
    assert "unrecognized" not in err and "usage:" not in err, err


def test_cli_without_extras_reported_cases():
    """The cases of issue 23 in a real core-only environment (the optional modules unimportable)."""
    r = _run("""
from fmnet.cli import main
for argv in (["demo", "--out", "DIR"], ["demo", "--help"], ["eval", "--help"], ["compare", "--option", "a=1"]):
    print("RC", argv[0], main(argv))
""")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split("\n").count("RC demo 2") == 2 and "RC eval 2" in r.stdout and "RC compare 2" in r.stdout
    assert "unrecognized" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.count("pip install 'fmd-sfm[cli]'") == 4, r.stderr


def test_cli_extra_without_tensorboard_runs_infer_code_paths():
    """With the cli extra but no TensorBoard: fmnet.train (checkpoint reading for infer/eval) imports; only
    TensorBoard logging asks for the train extra."""
    code = BLOCKER.replace(repr(BLOCK), repr(("tensorboard",)))
    r = subprocess.run([sys.executable, "-c", code + """
import tempfile
import fmnet.train
from fmnet.train.export import load_any_model
from fmnet.extras import MissingExtraError
from fmnet.train.logger import TrainLogger
try:
    TrainLogger(tempfile.mkdtemp(), tensorboard=True)
except MissingExtraError as exc:
    print("MISSING", exc)
TrainLogger(tempfile.mkdtemp(), tensorboard=False)
print("CSV-ONLY-OK")
"""], capture_output=True, text=True, cwd=REPO, timeout=300, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "MISSING" in r.stdout and "fmd-sfm[train]" in r.stdout and "CSV-ONLY-OK" in r.stdout, r.stdout
