"""The installed distribution's version (``fmd-sfm``), read without importing torch (``fmd --version``)."""

from importlib.metadata import PackageNotFoundError, version

__all__ = ["__version__"]

try:
    __version__ = version("fmd-sfm")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"
