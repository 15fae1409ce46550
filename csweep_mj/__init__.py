"""csweep_mj: a MuJoCo physics-based testbed for continual area sweeping.

Importing it registers the Gymnasium ids ``csweep/Grid-v0`` and ``csweep/House-v0``
(``csweep_mj.envs``).
"""

from importlib.metadata import PackageNotFoundError, version

from csweep_mj.envs import register_envs

try:
    __version__ = version("csweep_mj")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

register_envs()
