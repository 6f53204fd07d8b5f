"""The installed distribution's version (``fmd-sfm``), shared by fmgeo, fmnet and baselines."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("fmd-sfm")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"
