"""Factor types: batched residuals with analytic Jacobians, one module per factor type (or family),
each with its compiled linearisation.

| module | what it owns |
| --- | --- |
| :mod:`~swarmcal.factors.base` | the contract (:class:`Factor`), shared geometry of points in pose frames, :class:`Remote`, the compiled linearisation's writers |
| :mod:`~swarmcal.factors.prior` | :class:`Prior` |
| :mod:`~swarmcal.factors.between` | :class:`Between`, :class:`CalibratedBetween` (odometry) |
| :mod:`~swarmcal.factors.calibration` | :class:`SensorCalibration`, :class:`MarkerCalibration`, :class:`TagCalibration` |
| :mod:`~swarmcal.factors.range_bearing` | the range-bearing geometry (:func:`range_bearing`, :func:`range_bearing_point`), :class:`RangeBearing`, :class:`RangeBearingFourVariable` |
| :mod:`~swarmcal.factors.marginal` | :class:`Marginal`, the dense factor a window's elimination leaves |

The contract, the residual convention and the frames are in :mod:`swarmcal.factors.base`.
"""

from swarmcal.factors.base import SINGULAR, Factor, Remote
from swarmcal.factors.base import _pose_group, _to_local, _to_world  # noqa: F401 (for swarmcal.sensors)
from swarmcal.factors.between import Between, CalibratedBetween
from swarmcal.factors.calibration import MarkerCalibration, SensorCalibration, TagCalibration
from swarmcal.factors.marginal import Marginal
from swarmcal.factors.prior import Prior
from swarmcal.factors.range_bearing import (
    RangeBearing,
    RangeBearing2D,
    RangeBearing3D,
    RangeBearingFourVariable,
    RangeBearingFourVariable2D,
    RangeBearingFourVariable3D,
    _range_bearing,  # noqa: F401 (for swarmcal.sensors)
    range_bearing,
    range_bearing_point,
)

__all__ = [
    "Factor",
    "Prior",
    "Between",
    "CalibratedBetween",
    "SensorCalibration",
    "MarkerCalibration",
    "TagCalibration",
    "RangeBearing",
    "RangeBearingFourVariable",
    "Marginal",
    "Remote",
    "RangeBearing2D",
    "RangeBearing3D",
    "RangeBearingFourVariable2D",
    "RangeBearingFourVariable3D",
    "SINGULAR",
    "range_bearing",
    "range_bearing_point",
]
