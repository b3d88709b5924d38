"""The sensor catalogue: one module per sensor, each registered at import (:mod:`.base`).

``range_bearing`` (the paper's), ``range`` (UWB), ``bearing``, ``relative_pose``. A sensor defined
elsewhere (a plugin, a test) registers itself the same way with :func:`register`, and is imported
when an entry point or ``$SWARMCAL_SENSORS`` names it (:func:`load_plugins`, on the catalogue's first
read). :mod:`.clock` is no sensor of the catalogue but range-bearing seen through two robots' clocks
(the planar model's).
"""

from swarmcal.sensors.base import (Observations, PluginError, Sensor, StepGrid, Topic, get, load_plugins, names,
                                   register, with_topic)
from swarmcal.sensors import range_bearing, range, bearing, relative_pose  # noqa: E402,F401  (they register)

__all__ = ["Observations", "PluginError", "Sensor", "StepGrid", "Topic", "get", "names", "register", "with_topic"]
