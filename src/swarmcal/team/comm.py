"""The communication model: which inter-robot messages arrive in an iteration."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarmcal.gbp.storage import FactorBatch


@dataclass
class CommunicationModel:
    """Which inter-robot messages arrive: each is lost with probability ``failure``, and none
    travels between robots further apart than ``radius`` metres (``positions (N, d)``)."""

    failure: float = 0.0
    radius: float = float("inf")
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    positions: np.ndarray | None = None
    delivered: int = 0
    sent: int = 0

    def in_range(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether robots ``a (k,)`` and ``b (k,)`` can talk now."""
        if not np.isfinite(self.radius) or self.positions is None:
            return np.ones(len(a), dtype=bool)
        return np.linalg.norm(self.positions[a] - self.positions[b], axis=-1) <= self.radius

    def arrives(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether each message between robots ``a (k,)`` and ``b (k,)`` arrives now (in range, not lost)."""
        ok = self.in_range(a, b)
        if self.failure > 0.0:
            ok &= self.rng.random(len(ok)) >= self.failure
        return ok

    def __call__(self, batch: FactorBatch, slot: int, direction: str) -> np.ndarray | None:
        edge = batch.edges[slot]
        n = batch.n
        external = edge.external[:n]
        if not external.any():
            return None
        self.sent += int(np.count_nonzero(external))
        if self.failure <= 0.0 and (self.positions is None or not np.isfinite(self.radius)):
            self.delivered += int(np.count_nonzero(external))   # a perfect network: every message arrives
            return None
        ok = self.arrives(batch.owner[:n], edge.store.owner[edge.var[:n]])
        self.delivered += int((ok & external).sum())
        return ok

    def links(self, batch: FactorBatch, slot: int) -> np.ndarray | None:
        """Whether each factor's robots can talk now over the edges of ``slot`` ``(n,)`` (lost messages aside:
        a link that drops some still carries the rest); None where every link is up. Perturb-and-MAP takes a
        factor across a link that is down as each side holds it (:func:`swarmcal.marginals.local_system`)."""
        if self.positions is None or not np.isfinite(self.radius):
            return None
        n, e = batch.n, batch.edges[slot]
        return self.in_range(batch.owner[:n], e.store.owner[e.var[:n]])

    def pairs_in_range(self) -> float:
        """Fraction of robot pairs within ``radius`` at the current positions."""
        if self.positions is None or not np.isfinite(self.radius):
            return 1.0
        n = len(self.positions)
        i, j = np.triu_indices(n, 1)
        return float(self.in_range(i, j).mean()) if len(i) else 1.0
