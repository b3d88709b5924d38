"""swarmcal: distributed multi-robot localisation and extrinsic auto-calibration with GBP on Lie groups."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("swarmcal")
except PackageNotFoundError:   # a source tree that was never installed
    __version__ = "unknown"
