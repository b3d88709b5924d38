"""The sensor contract and its registry (fuse's sensor models, as a registry filled at import).

A sensor is one module that holds everything about it: its factor types, the batches it adds to a
team graph, its file in the dataset format (version 2), its simulator. The team graph, the solve,
the baselines, io and the simulator handle every registered sensor the same way and name none.
"""

from __future__ import annotations

import abc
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


_REGISTRY: dict[str, Sensor] = {}


def register(sensor: type[Sensor]) -> type[Sensor]:
    """Class decorator: add one instance of ``sensor`` to the catalogue under ``sensor.name``."""
    if sensor.name in _REGISTRY and type(_REGISTRY[sensor.name]) is not sensor:
        raise ValueError(f"a sensor named {sensor.name!r} is already registered")
    _REGISTRY[sensor.name] = sensor()
    return sensor


def get(name: str) -> Sensor:
    """The registered sensor ``name``; ValueError listing the catalogue otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; the catalogue has {', '.join(names())}") from None


def names() -> list[str]:
    """The catalogue's sensor names, in registration order."""
    return list(_REGISTRY)
