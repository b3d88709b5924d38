"""The sensor catalogue: one module per sensor, each registered at import (:mod:`.base`).

``range_bearing`` (the paper's), ``range`` (UWB), ``bearing``, ``relative_pose``. A sensor defined
elsewhere (a plugin, a test) registers itself the same way with :func:`register`. :mod:`.clock` is no
sensor of the catalogue but range-bearing seen through two robots' clocks (the planar model's).
"""

from swarmcal.sensors.base import Observations, Sensor, get, names, register
from swarmcal.sensors import range_bearing, range, bearing, relative_pose  # noqa: E402,F401  (they register)

__all__ = ["Observations", "Sensor", "get", "names", "register"]
