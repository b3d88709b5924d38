"""Vectorised Gaussian Belief Propagation on Lie groups: the engine.

Storage is by type (one store per manifold, one batch per factor type, messages on their edges), an
iteration is one batched call per factor batch and one per store (no Python loop over factors,
variables or edges), in numpy or in compiled kernels (numba, optional). It knows nothing of robots,
and nothing of the factor catalogue: a factor type carries its own residual and compiled
linearisation (:mod:`swarmcal.factors`).

| module | what it owns |
| --- | --- |
| :mod:`~swarmcal.gbp.storage` | :class:`VariableStore`, :class:`FactorBatch`, :class:`Edge`: values, beliefs, factors and their messages; the message conventions |
| :mod:`~swarmcal.gbp.graph` | :class:`FactorGraph` and :class:`GBPConfig`: the iteration, its numpy passes and the message algebra, marginalisation |
| :mod:`~swarmcal.gbp.elimination` | a window's exact joint marginalisation: :class:`JointMarginal`, :class:`Conditional`, the Perturb-and-MAP lanes through it (:func:`message_lanes`) |
| :mod:`~swarmcal.gbp.plan` | the compiled iteration's plan (kernel arguments, dropout draws) and its threads (:data:`~swarmcal.gbp.plan.PARALLEL_ROWS`) |
| :mod:`~swarmcal.gbp.compiled` | the compiled passes (numba): factor messages, variable updates, variable-to-factor messages, moves and shifts; ``AVAILABLE`` |
| :mod:`~swarmcal.gbp.robust` | the adaptive regulariser and the robust kernels' weights |
| :mod:`~swarmcal.gbp.linalg` | batched small SPD inverses and quadratic forms in reused scratch buffers |

This package re-exports the public names of those modules.
"""

from swarmcal.gbp.elimination import Conditional, JointMarginal, Links, links_down, message_lanes
from swarmcal.gbp.graph import Backend, FactorGraph, GBPConfig, default_threads
from swarmcal.gbp.linalg import spd_inverse
from swarmcal.gbp.plan import EdgeMask
from swarmcal.gbp.robust import Regulariser, RobustKernel, dcs_threshold, robust_weight
from swarmcal.gbp.storage import FIXED_INFORMATION, Edge, FactorBatch, VariableStore

__all__ = [
    "Backend",
    "Conditional",
    "Edge",
    "EdgeMask",
    "FIXED_INFORMATION",
    "FactorBatch",
    "FactorGraph",
    "GBPConfig",
    "JointMarginal",
    "Links",
    "Regulariser",
    "RobustKernel",
    "VariableStore",
    "default_threads",
    "links_down",
    "message_lanes",
    "dcs_threshold",
    "robust_weight",
    "spd_inverse",
]
