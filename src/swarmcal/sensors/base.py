"""The sensor contract and its registry (fuse's sensor models, as a registry filled at import).

A sensor is one module that holds everything about it: its factor types, the batches it adds to a
team graph, its file in the dataset format (version 2), its simulator, its TOPICS.toml key and ROS
message types. The team graph, the solve, the baselines, io, the bag reader and writer and the
simulator handle every registered sensor the same way and name none.

Sensors defined outside swarmcal (plugins) join the catalogue when it is first read, from the entry
points of the group ``swarmcal.sensors`` of installed packages and from the modules named in the
environment variable ``SWARMCAL_SENSORS`` (comma-separated, importable from ``sys.path``; robot
processes inherit it from ``swarmcal swarm``).
"""

from __future__ import annotations

import abc
import importlib
import importlib.metadata
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from swarmcal.team.graph import TeamGraph


@dataclass
class Observations:
    """One sensor's measurements over a log, sorted by step ``t``.

    ``t (M,)`` step; ``observer (M,)`` robot index; ``target (M,)`` robot index, -1 for a landmark;
    ``landmark (M,)`` landmark index, -1 for a robot; ``observer_tag``, ``target_tag (M,)`` the
    index of the tag among its robot's tags, -1 where none; ``z (M, k)`` the measurements;
    ``sigma (M, m)`` the residual's standard deviations; ``shift (M, d)``, for measurements taken
    between steps, the motion of the measured relation from the step time to the measurement's
    (world frame; None: taken at the step time).
    """

    t: np.ndarray
    observer: np.ndarray
    target: np.ndarray
    z: np.ndarray
    sigma: np.ndarray
    landmark: np.ndarray = field(default=None)
    observer_tag: np.ndarray = field(default=None)
    target_tag: np.ndarray = field(default=None)
    shift: np.ndarray | None = None

    _FIELDS = ("t", "observer", "target", "z", "sigma", "landmark", "observer_tag", "target_tag", "shift")

    def __post_init__(self) -> None:
        M = len(self.t)
        for name in ("landmark", "observer_tag", "target_tag"):
            if getattr(self, name) is None:
                setattr(self, name, np.full(M, -1, dtype=np.int64))
        order = np.argsort(self.t, kind="stable")
        for name in self._FIELDS:
            if getattr(self, name) is not None:
                setattr(self, name, np.asarray(getattr(self, name))[order])

    def __len__(self) -> int:
        return len(self.t)

    def at(self, rows: slice | np.ndarray) -> "Observations":
        """The rows ``rows`` (e.g. one step's)."""
        return Observations(*(None if getattr(self, n) is None else getattr(self, n)[rows] for n in self._FIELDS))

    def step_bounds(self, steps: int) -> np.ndarray:
        """``(steps + 1,)`` row bounds: step ``k``'s rows are ``bounds[k]:bounds[k + 1]``."""
        return np.searchsorted(self.t, np.arange(steps + 1))

    @classmethod
    def concat(cls, parts: "list[Observations]") -> "Observations":
        """The rows of ``parts`` (a non-empty list) as one table, sorted by step."""
        return cls(*(None if getattr(parts[0], n) is None else np.concatenate([getattr(p, n) for p in parts])
                     for n in cls._FIELDS))


@dataclass(frozen=True)
class Topic:
    """A sensor's topic in TOPICS.toml: ``[[robot]] <key> = "/topic"``, one per robot that carries it,
    of one of the ROS 2 message ``types`` (as rosbags spells them, e.g. ``sensor_msgs/msg/Range``)."""

    key: str
    types: tuple[str, ...]


@dataclass(frozen=True)
class StepGrid:
    """A bag's graph steps: ``times (T+1,)`` s, ``step`` s apart."""

    times: np.ndarray
    step: float

    def step_at(self, t: np.ndarray) -> np.ndarray:
        """``(n,)`` the step at or before each stamp ``t (n,)`` s (the last step's stretch is ``step`` s
        long, as the others'); -1 before the grid, after it or not finite."""
        k = np.floor((np.asarray(t, dtype=float) - self.times[0]) / self.step + 1e-9)
        ok = np.isfinite(k) & (k >= 0) & (k <= len(self.times) - 1)
        return np.where(ok, np.nan_to_num(k), -1).astype(np.int64)


class Sensor(abc.ABC):
    """A sensor of the catalogue. Subclasses set :attr:`name` and :attr:`file` and are registered by
    :func:`register`."""

    #: catalogue key (``--sensors``), e.g. ``"range"``
    name: ClassVar[str]
    #: its dataset file (version 2), e.g. ``"ranges.csv"``
    file: ClassVar[str]
    #: whether it measures tags (point sensors on the robots, ``tags.csv``)
    uses_tags: ClassVar[bool] = False

    @abc.abstractmethod
    def declare(self, team: "TeamGraph") -> None:
        """Add this sensor's factor batches to ``team.graph`` (once, when the team is built)."""

    @abc.abstractmethod
    def add(self, team: "TeamGraph", k: int, obs: Observations) -> None:
        """Add the factors of step ``k``'s observations ``obs`` made by the team's local robots."""

    #: its per-robot topic in TOPICS.toml (None: not read from a bag's robot topics)
    topic: ClassVar[Topic | None] = None

    def from_messages(self, robot: int, msgtype: str, raws: list, grid: StepGrid) -> tuple[Observations, dict[str, int]]:
        """Robot ``robot``'s observations from the raw CDR payloads ``raws`` of its :attr:`topic` (type
        ``msgtype``) on the bag's step grid, and the count of messages left out, by reason."""
        raise NotImplementedError(f"sensor {self.name!r} has no topic")

    def to_messages(self, obs: Observations, robot: str, times: np.ndarray) -> list[tuple[float, str, bytes]]:
        """Robot ``robot``'s rows of ``obs`` (already selected) as ``(stamp s, msgtype, CDR payload)``
        messages of its :attr:`topic`, ``times (T+1,)`` the steps' stamps (what :meth:`from_messages`
        reads back)."""
        raise NotImplementedError(f"sensor {self.name!r} has no topic")


_REGISTRY: dict[str, Sensor] = {}


def register(sensor: type[Sensor]) -> type[Sensor]:
    """Class decorator: add one instance of ``sensor`` to the catalogue under ``sensor.name``."""
    if sensor.name in _REGISTRY and type(_REGISTRY[sensor.name]) is not sensor:
        raise ValueError(f"a sensor named {sensor.name!r} is already registered")
    _REGISTRY[sensor.name] = sensor()
    return sensor


def get(name: str) -> Sensor:
    """The registered sensor ``name`` (a plugin's once they are loaded); ValueError listing the catalogue
    otherwise."""
    if name not in _REGISTRY:
        load_plugins()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; the catalogue has {', '.join(names())}") from None


def names() -> list[str]:
    """The catalogue's sensor names, in registration order."""
    load_plugins()
    return list(_REGISTRY)


def with_topic() -> dict[str, Sensor]:
    """TOPICS.toml key -> the sensor read from that per-robot topic."""
    load_plugins()
    return {s.topic.key: s for s in _REGISTRY.values() if s.topic is not None}


#: The entry-point group and the environment variable that name sensor plugins.
PLUGIN_GROUP, PLUGIN_ENV = "swarmcal.sensors", "SWARMCAL_SENSORS"


class PluginError(ImportError):
    """A sensor plugin that cannot be imported; the message names it and where it was named."""


_plugins_loaded = False


def load_plugins() -> None:
    """Import the sensor plugins (the module docstring) once: each registers itself. PluginError
    names one that cannot be imported."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    named = [(ep.value, f"entry point {ep.name!r} of group {PLUGIN_GROUP}", ep.load)
             for ep in importlib.metadata.entry_points(group=PLUGIN_GROUP)]
    named += [(m.strip(), f"${PLUGIN_ENV}", lambda m=m.strip(): importlib.import_module(m))
              for m in os.environ.get(PLUGIN_ENV, "").split(",") if m.strip()]
    for module, where, load in named:
        try:
            load()
        except Exception as exc:  # noqa: BLE001 - a plugin may fail in any way; say which and why
            raise PluginError(f"sensor plugin {module!r} ({where}) cannot be imported: "
                              f"{type(exc).__name__}: {exc}") from None
