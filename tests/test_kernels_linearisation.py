"""The factors' compiled linearisations and the engine's compiled moves and shifts (swarmcal.gbp.compiled) against the numpy factors
and groups, 3D and planar, on every branch of the Lie code: rotation angles from 0 through the
series thresholds (1e-7, 1e-4, 0.5, 2 pi / 3) to within 1e-8 of pi. Without numba the kernels run
as plain Python."""

from __future__ import annotations

import numpy as np
import pytest

from swarmcal.gbp import compiled as kernels
from swarmcal.factors import (
    Between,
    CalibratedBetween,
    Marginal,
    MarkerCalibration,
    Prior,
    RangeBearing,
    RangeBearingFourVariable,
    Remote,
    SensorCalibration,
)
from swarmcal.gbp import VariableStore
from swarmcal.gbp.linalg import _Scratch
from swarmcal.lie import compiled as lie_compiled
from swarmcal.lie import SE2, SE3, SO3, Rn, wrap_angle
from swarmcal.team import SolverConfig, Team
from swarmcal.sim import SimConfig, simulate

#: rotation angles of the residuals, moves and steps under test (not pi itself, where Log is two-valued)
ANGLES = np.array([0.0, 1e-9, 1e-8, 1e-7, 3e-7, 1e-6, 1e-5, 1e-4, 1e-3, 0.1, 0.49, 0.51, 1.0, 2.0, 2.09, 2.1,
                   3.0, np.pi - 1e-3, np.pi - 1e-4, np.pi - 1e-6, np.pi - 1e-8])
B = 3 * len(ANGLES)


def _tangents(rng: np.random.Generator) -> np.ndarray:
    """``(B, 6)`` SE(3) tangents: N(0, 1) translations, random axes, rotation angles ``ANGLES``."""
    axis = rng.standard_normal((B, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return np.concatenate([rng.standard_normal((B, 3)), np.resize(ANGLES, B)[:, None] * axis], axis=1)


def _poses(rng: np.random.Generator) -> np.ndarray:
    """``(B, 4, 4)`` poses with rotation angles ``ANGLES`` in shuffled order."""
    return SE3.exp(rng.permutation(_tangents(rng)))


def _prior_se3(rng):
    X = _poses(rng)
    return Prior(SE3), (X,), SE3.plus(X, -_tangents(rng))  # r = Log(z^-1 X) = tau


def _prior_r3(rng):
    return Prior(Rn(3)), (rng.standard_normal((B, 3)),), rng.standard_normal((B, 3))


def _between_se3(rng):
    Xa = _poses(rng)
    Xb = SE3.plus(Xa, rng.permutation(_tangents(rng)))  # D = Xa^-1 Xb near identity and pi too
    return Between(SE3), (Xa, Xb), SE3.plus(SE3.compose(SE3.inverse(Xa), Xb), -_tangents(rng))


def _sensor_calibration_se3(rng):
    T_WB, T_BS = _poses(rng), _poses(rng)
    return SensorCalibration(SE3), (SE3.plus(SE3.compose(T_WB, T_BS), -_tangents(rng)), T_WB, T_BS), None


def _marker_calibration_3(rng):
    return MarkerCalibration(3), (rng.standard_normal((B, 3)), _poses(rng), rng.standard_normal((B, 3))), None


def _range_bearing_3(rng):
    T_WS = _poses(rng)
    t_WM = SE3.act(T_WS, 5.0 * rng.standard_normal((B, 3)))
    h = RangeBearing(3).residual((T_WS, t_WM), np.zeros((B, 3)))
    z = h + 0.1 * rng.standard_normal((B, 3))
    z[:, 1:] = wrap_angle(z[:, 1:])  # azimuth differences across the +-pi cut included
    return RangeBearing(3), (T_WS, t_WM), z


def _tangents_se2(rng: np.random.Generator) -> np.ndarray:
    """``(B, 3)`` SE(2) tangents: N(0, 1) translations, headings ``+-ANGLES``."""
    sign = np.where(rng.random(B) < 0.5, -1.0, 1.0)
    return np.concatenate([rng.standard_normal((B, 2)), (sign * np.resize(ANGLES, B))[:, None]], axis=1)


def _poses_se2(rng: np.random.Generator) -> np.ndarray:
    return SE2.exp(rng.permutation(_tangents_se2(rng)))


def _prior_se2(rng):
    X = _poses_se2(rng)
    return Prior(SE2), (X,), SE2.plus(X, -_tangents_se2(rng))


def _between_se2(rng):
    Xa = _poses_se2(rng)
    Xb = SE2.plus(Xa, rng.permutation(_tangents_se2(rng)))
    return Between(SE2), (Xa, Xb), SE2.plus(SE2.compose(SE2.inverse(Xa), Xb), -_tangents_se2(rng))


def _calibrated_between_se2(rng):
    factor = CalibratedBetween(SE2, 2)
    Xa = _poses_se2(rng)
    Xb = SE2.plus(Xa, rng.permutation(_tangents_se2(rng)))
    c, G = 0.3 * rng.standard_normal((B, 2)), rng.standard_normal((B, 3, 2))
    z0 = SE2.plus(SE2.compose(SE2.inverse(Xa), Xb), -_tangents_se2(rng))
    return factor, (Xa, Xb, c), factor.pack(z0, G)


def _sensor_calibration_se2(rng):
    T_WB, T_BS = _poses_se2(rng), _poses_se2(rng)
    return SensorCalibration(SE2), (SE2.plus(SE2.compose(T_WB, T_BS), -_tangents_se2(rng)), T_WB, T_BS), None


def _marker_calibration_2(rng):
    return MarkerCalibration(2), (rng.standard_normal((B, 2)), _poses_se2(rng), rng.standard_normal((B, 2))), None


def _range_bearing_2(rng):
    T_WS = _poses_se2(rng)
    t_WM = SE2.act(T_WS, 5.0 * rng.standard_normal((B, 2)))
    h = RangeBearing(2).residual((T_WS, t_WM), np.zeros((B, 2)))
    z = h + 0.1 * rng.standard_normal((B, 2))
    z[:, 1] = wrap_angle(z[:, 1])
    return RangeBearing(2), (T_WS, t_WM), z


def _marginal(groups):
    """A ``Marginal`` on ``groups`` at points moved from its linearisation points by ``ANGLES`` rotations."""
    def case(rng):
        factor = Marginal(groups)
        points, x0 = [], []
        for g in groups:
            if g is SE3:
                x, tau = _poses(rng), _tangents(rng)
            elif g is SE2:
                x, tau = _poses_se2(rng), _tangents_se2(rng)
            else:
                x, tau = rng.standard_normal((B, g.tangent_dim)), rng.standard_normal((B, g.tangent_dim))
            points.append(x)
            x0.append(g.plus(x, -tau))
        m = factor.residual_dim
        return factor, tuple(points), factor.pack(x0, rng.standard_normal((B, m, m)), rng.standard_normal((B, m)))
    return case


CASES = {
    "prior_SE3": _prior_se3,
    "prior_R3": _prior_r3,
    "between_SE3": _between_se3,
    "sensor_calibration_SE3": _sensor_calibration_se3,
    "marker_calibration_3d": _marker_calibration_3,
    "range_bearing_3d": _range_bearing_3,
    "prior_SE2": _prior_se2,
    "between_SE2": _between_se2,
    "calibrated_between_SE2": _calibrated_between_se2,
    "sensor_calibration_SE2": _sensor_calibration_se2,
    "marker_calibration_2d": _marker_calibration_2,
    "range_bearing_2d": _range_bearing_2,
    "marginal_SE2_SE2_R2": _marginal((SE2, SE2, Rn(2))),
    "marginal_SE3_R3_SE2": _marginal((SE3, Rn(3), SE2)),
}


def _assert_rows_close(got: np.ndarray, want: np.ndarray, rtol: float = 1e-12) -> None:
    """``got == want`` to ``rtol`` relative to the largest entry of each row (first axis)."""
    scale = np.abs(want).reshape(len(want), -1).max(axis=1)
    err = np.abs(got - want).reshape(len(want), -1).max(axis=1) / np.maximum(scale, 1e-300)
    assert np.all(err <= rtol), f"rows {np.flatnonzero(err > rtol)}: relative errors {err[err > rtol]}"


@pytest.mark.parametrize("case", CASES)
def test_compiled_linearisation_equals_whitened_linearize(case: str) -> None:
    rng = np.random.default_rng(0)
    factor, points, meas = CASES[case](rng)
    sigma = rng.uniform(0.05, 2.0, (B, factor.residual_dim))
    r, J = factor.linearize(points, meas)
    want = np.concatenate(J + [r[..., None]], axis=-1) / sigma[..., None]
    got = np.full_like(want, np.nan)
    kernels.linearisation(factor)(points, meas, sigma, got)
    _assert_rows_close(got, want)


def test_engine_linearises_by_the_compiled_kernel_where_one_exists() -> None:
    team = Team(simulate(SimConfig(robots=3, steps=3, seed=1)), SolverConfig())
    for t in range(4):
        team.add_step(t)
    team.iterate(2)
    for batch in team.graph.batches.values():
        if batch.remote or batch.n < 4:
            continue
        assert (batch.compiled_linearisation is None) == (kernels.linearisation(batch.factor) is None)
        rows = slice(2, batch.n)  # a chunk not at the start of the batch
        want = batch._linearise_into(_Scratch(), rows, compiled=False)
        got = batch._linearise_into(_Scratch(), rows, compiled=True)
        _assert_rows_close(got, want)


def test_types_without_compiled_code_fall_back_to_numpy() -> None:
    for factor in (Prior(SO3), Between(SO3), CalibratedBetween(SE3, 2), Marginal((SE2, SO3)),
                   RangeBearingFourVariable(3), RangeBearingFourVariable(2), Remote(SE3)):
        assert kernels.linearisation(factor) is None
    assert lie_compiled.group_kind(SO3) is None
    assert lie_compiled.group_kind(SE3) == lie_compiled.GROUP_SE3
    assert lie_compiled.group_kind(Rn(2)) == lie_compiled.GROUP_RN
    assert lie_compiled.group_kind(SE2) == lie_compiled.GROUP_SE2


def _elements(group, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``B`` elements of ``group`` (SE3, SE2 or R^3) and tangents ``(B, d)`` (rotation angles ``ANGLES``)."""
    if group is SE3:
        return _poses(rng), _tangents(rng)
    if group is SE2:
        return _poses_se2(rng), _tangents_se2(rng)
    return rng.standard_normal((B, 3)), rng.standard_normal((B, 3))


@pytest.mark.parametrize("group", [SE3, SE2, Rn(3)], ids=repr)
def test_compiled_moves_equal_group_minus(group) -> None:
    """Edges ``lo + f`` of a batch: moved, unmoved and undelivered ones."""
    rng = np.random.default_rng(1)
    x_f, tau = _elements(group, rng)
    x_v = group.plus(x_f, tau)
    unmoved = np.arange(B) % 4 == 0
    x_v[unmoved] = x_f[unmoved]
    lo = 5  # the edge arrays hold the batch's earlier rows too
    var = np.concatenate([np.zeros(lo, dtype=np.int64), rng.permutation(B)])  # edge -> variable
    values = np.empty_like(x_v)
    values[var[lo:]] = x_v
    v2f_x = np.concatenate([np.zeros((lo,) + x_f.shape[1:]), x_f])
    upd = np.concatenate([np.ones(lo, dtype=bool), np.arange(B) % 3 != 1])
    step = np.full((B, group.tangent_dim), np.nan)
    kernels.moves(lie_compiled.group_kind(group), values.reshape(B, -1), var, v2f_x.reshape(len(v2f_x), -1), lo, upd,
                  step)
    moved = upd[lo:] & ~unmoved
    assert np.all(step[~moved] == 0.0)
    _assert_rows_close(step[moved], group.minus(x_v, x_f)[moved])


@pytest.mark.parametrize("group", [SE3, SE2, Rn(3)], ids=repr)
def test_compiled_shift_equals_numpy_shift(group) -> None:
    rng = np.random.default_rng(2)
    stores = [VariableStore("x", group), VariableStore("x", group)]
    values, tau = _elements(group, rng)
    d = group.tangent_dim
    prior_eta, prior_lam = rng.standard_normal((B, d)), rng.standard_normal((B, d, d))
    prior_lam[::2] = 0.0  # variables without a prior too
    belief_eta, belief_lam = rng.standard_normal((B, d)), rng.standard_normal((B, d, d))
    idx = rng.permutation(B)[: B // 2]
    for store, compiled in zip(stores, (False, True)):
        store.add(values)
        for name, a in (("prior_eta", prior_eta), ("prior_lam", prior_lam), ("belief_eta", belief_eta),
                        ("belief_lam", belief_lam)):
            getattr(store, name)[:B] = a
        store.shift(idx, tau[idx], compiled=compiled)
    want, got = stores
    _assert_rows_close(got.values[:B], want.values[:B], rtol=1e-14)
    for name in ("prior_eta", "belief_eta"):
        _assert_rows_close(getattr(got, name)[:B], getattr(want, name)[:B], rtol=1e-14)
