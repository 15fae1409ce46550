"""csweep_mj: a MuJoCo physics-based testbed for continual area sweeping."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("csweep_mj")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
