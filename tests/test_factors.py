"""Tests of swarmcal.factors: analytic Jacobians vs finite differences, zero residual at
consistent configurations, angle wrapping, and the four-variable factor vs its composition."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pytest

from swarmcal.factors import (
    Between,
    CalibratedBetween,
    Factor,
    MarkerCalibration,
    Marginal,
    Prior,
    RangeBearing,
    RangeBearing2D,
    RangeBearing3D,
    RangeBearingFourVariable,
    RangeBearingFourVariable3D,
    SensorCalibration,
)
from swarmcal.lie import SE2, SE3, SO2, SO3, Product, Rn, wrap_angle

B = 20
POSE = {2: SE2, 3: SE3}
# Number of rotation components at the end of each group's tangent.
ROTATION_DIM = {SE3: 3, SO3: 3, SE2: 1, SO2: 1}
# Tangent norms of the residual noise: tiny (small-angle branches) up to large angles.
NOISE_NORMS = np.array([1e-8, 1e-3, 0.1, 1.0, 2.5])


def _states(G, rng: np.random.Generator):
    """B random elements, including rotation angles ~1e-8, 0 and near pi."""
    X = G.random(rng, (B,))
    k = ROTATION_DIM.get(G, 0)
    if k == 0:
        return X
    tau = rng.standard_normal((5, G.tangent_dim))
    axis = tau[:, -k:] / np.linalg.norm(tau[:, -k:], axis=-1, keepdims=True)
    tau[:, -k:] = axis * np.array([np.pi - 1e-7, np.pi - 1e-3, 1e-8, 0.0, -(np.pi - 1e-6)])[:, None]
    X[:5] = G.exp(tau)
    return X


def _noise(G, rng: np.random.Generator, scale: float):
    """B tangent vectors whose norms cycle through NOISE_NORMS (times scale)."""
    tau = rng.standard_normal((B, G.tangent_dim))
    norms = np.resize(NOISE_NORMS, B) * scale
    return tau / np.linalg.norm(tau, axis=-1, keepdims=True) * norms[:, None]


def _points_in_front(dim: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Marker positions p_S (B, dim) at range 1..10 away from the singular z axis, and h(p)."""
    rng_ = rng.uniform(1.0, 10.0, B)
    az = rng.uniform(-np.pi, np.pi, B)
    az[:4] = [np.pi - 1e-9, -np.pi + 1e-9, np.pi - 1e-3, -np.pi + 1e-3]
    if dim == 2:
        h = np.stack([rng_, az], -1)
        return rng_[:, None] * np.stack([np.cos(az), np.sin(az)], -1), h
    el = rng.uniform(-1.2, 1.2, B)
    h = np.stack([rng_, az, el], -1)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    return rng_[:, None] * d, h


def _rb_measurement(h: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    z = h + scale * 0.05 * rng.standard_normal(h.shape)
    z[:, 1:] = wrap_angle(z[:, 1:])
    return z


# Each case builds (factor, values, measurement); `scale = 0` gives a consistent configuration.
Case = Callable[[np.random.Generator, float], tuple[Factor, tuple, np.ndarray | None]]


def _prior(G) -> Case:
    def build(rng, scale):
        X = _states(G, rng)
        return Prior(G), (X,), G.plus(X, _noise(G, rng, scale))

    return build


def _between(G) -> Case:
    def build(rng, scale):
        Xa, Xb = _states(G, rng), _states(G, rng)
        z = G.plus(G.compose(G.inverse(Xa), Xb), _noise(G, rng, scale))
        return Between(G), (Xa, Xb), z

    return build


def _calibrated_between(G) -> Case:
    def build(rng, scale):
        Xa, Xb, c = _states(G, rng), _states(G, rng), 0.3 * rng.standard_normal((B, 2))
        factor = CalibratedBetween(G, 2)
        grad = rng.standard_normal((B, G.tangent_dim, 2))
        z0 = G.compose(G.plus(G.compose(G.inverse(Xa), Xb), _noise(G, rng, scale)),
                       G.exp(-(grad @ c[..., None])[..., 0]))
        return factor, (Xa, Xb, c), factor.pack(z0, grad)

    return build


def _sensor_calibration(G) -> Case:
    def build(rng, scale):
        T_WB, T_BS = _states(G, rng), _states(G, rng)
        T_WS = G.plus(G.compose(T_WB, T_BS), _noise(G, rng, scale))
        return SensorCalibration(G), (T_WS, T_WB, T_BS), None

    return build


def _marker_calibration(dim: int) -> Case:
    def build(rng, scale):
        T_WB, t_BM = _states(POSE[dim], rng), rng.standard_normal((B, dim))
        t_WM = POSE[dim].act(T_WB, t_BM) + _noise(Rn(dim), rng, scale)
        return MarkerCalibration(dim), (t_WM, T_WB, t_BM), None

    return build


def _range_bearing(dim: int) -> Case:
    def build(rng, scale):
        T_WS = _states(POSE[dim], rng)
        p_S, h = _points_in_front(dim, rng)
        values = (T_WS, POSE[dim].act(T_WS, p_S))
        return RangeBearing(dim), values, _rb_measurement(h, rng, scale)

    return build


def _four_variable(dim: int) -> Case:
    def build(rng, scale):
        G = POSE[dim]
        T_WB_o, T_BS, T_WB_t = _states(G, rng), _states(G, rng), _states(G, rng)
        p_S, h = _points_in_front(dim, rng)
        t_WM = G.act(G.compose(T_WB_o, T_BS), p_S)
        t_BM = G.act(G.inverse(T_WB_t), t_WM)
        values = (T_WB_o, T_BS, T_WB_t, t_BM)
        return RangeBearingFourVariable(dim), values, _rb_measurement(h, rng, scale)

    return build


def _marginal(groups) -> Case:
    def build(rng, scale):
        factor = Marginal(tuple(groups))
        values = tuple(_states(G, rng) for G in groups)
        x0 = [G.plus(X, _noise(G, rng, scale)) for G, X in zip(groups, values)]
        m = factor.residual_dim
        R = rng.standard_normal((B, m, m)) + 3 * np.eye(m)
        return factor, values, factor.pack(x0, R, scale * rng.standard_normal((B, m)))

    return build


CASES: dict[str, Case] = {
    **{f"prior_{G!r}": _prior(G) for G in (SE3, SE2, SO3, SO2, Rn(3), Rn(2))},
    **{f"between_{G!r}": _between(G) for G in (SE3, SE2)},
    **{f"calibrated_between_{G!r}": _calibrated_between(G) for G in (SE3, SE2)},
    **{f"sensor_calibration_{G!r}": _sensor_calibration(G) for G in (SE3, SE2)},
    **{f"marker_calibration_{d}d": _marker_calibration(d) for d in (3, 2)},
    **{f"range_bearing_{d}d": _range_bearing(d) for d in (3, 2)},
    **{f"range_bearing_four_variable_{d}d": _four_variable(d) for d in (3, 2)},
    "marginal_se2_se2_r2": _marginal((SE2, SE2, Rn(2))),
    "marginal_se3_r3": _marginal((SE3, Rn(3))),
}


def numerical_jacobians(factor: Factor, values: tuple, z, eps: float = 1e-6) -> list[np.ndarray]:
    """Central differences of the residual w.r.t. right perturbations of each slot."""
    out = []
    for i, G in enumerate(factor.variable_groups):
        cols = []
        for k in range(G.tangent_dim):
            delta = np.zeros((len(values[i]), G.tangent_dim))
            delta[:, k] = eps
            plus, minus = list(values), list(values)
            plus[i], minus[i] = G.plus(values[i], delta), G.plus(values[i], -delta)
            cols.append((factor.residual(tuple(plus), z) - factor.residual(tuple(minus), z)) / (2 * eps))
        out.append(np.stack(cols, axis=-1))
    return out


@pytest.mark.parametrize("case", CASES)
def test_jacobians_match_finite_differences(case: str) -> None:
    factor, values, z = CASES[case](np.random.default_rng(0), 1.0)
    r, J = factor.linearize(values, z)
    assert len(values) == len(factor.variable_groups) == len(J)
    assert r.shape == (B, factor.residual_dim)
    np.testing.assert_array_equal(r, factor.residual(values, z))
    for Ji, Ji_fd, G in zip(J, numerical_jacobians(factor, values, z), factor.variable_groups):
        assert Ji.shape == (B, factor.residual_dim, G.tangent_dim)
        np.testing.assert_allclose(Ji, Ji_fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("case", CASES)
def test_residual_zero_at_consistent_configuration(case: str) -> None:
    factor, values, z = CASES[case](np.random.default_rng(1), 0.0)
    np.testing.assert_allclose(factor.residual(values, z), 0.0, atol=1e-9)


@pytest.mark.parametrize("case", CASES)
def test_extra_batch_axes(case: str) -> None:
    factor, values, z = CASES[case](np.random.default_rng(2), 1.0)
    r, J = factor.linearize(values, z)
    reshape = lambda a: a.reshape((4, 5) + a.shape[1:])  # noqa: E731
    r2, J2 = factor.linearize(tuple(map(reshape, values)), None if z is None else reshape(z))
    np.testing.assert_allclose(r2, reshape(r), atol=1e-12)
    for Ji, Ji2 in zip(J, J2):
        np.testing.assert_allclose(Ji2, reshape(Ji), atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_bearing_residual_wraps(dim: int) -> None:
    G = POSE[dim]
    T_WS = G.random(np.random.default_rng(3), (2,))
    az = np.array([np.pi - 1e-3, -np.pi + 1e-3])
    p_S = 4.0 * np.stack([np.cos(az), np.sin(az), np.zeros(2)][:dim], -1)
    z = np.zeros((2, dim))
    z[:, 0] = 4.0
    z[:, 1] = -az  # measured on the other side of the +-pi cut
    r = RangeBearing(dim).residual((T_WS, G.act(T_WS, p_S)), z)
    np.testing.assert_allclose(r[:, 1], [-2e-3, 2e-3], atol=1e-12)
    np.testing.assert_allclose(np.delete(r, 1, axis=1), 0.0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_range_bearing_residual_is_product_manifold_minus(dim: int) -> None:
    """r equals the <R, SO(2)[, SO(2)]> minus of prediction and measurement (large noise)."""
    G = POSE[dim]
    factor, (T_WS, t_WM), z = _range_bearing(dim)(np.random.default_rng(5), 20.0)
    p = G.act(G.inverse(T_WS), t_WM)
    h = [np.linalg.norm(p, axis=-1), np.arctan2(p[:, 1], p[:, 0])]
    if dim == 3:
        h.append(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    M = Product(Rn(1), *[SO2] * (dim - 1))
    h_M = (h[0][:, None], *map(SO2.from_angle, h[1:]))
    z_M = (z[:, :1], *(SO2.from_angle(z[:, k]) for k in range(1, dim)))
    np.testing.assert_allclose(factor.residual((T_WS, t_WM), z), M.minus(h_M, z_M), atol=1e-12)


def test_named_instances() -> None:
    assert RangeBearing3D == RangeBearing(3) and RangeBearing2D == RangeBearing(2)
    assert RangeBearingFourVariable3D.name == "RangeBearingFourVariable(3)"
    assert Between(SE3).name == "Between(SE3)"
    assert RangeBearing3D.measurement_shape == (3,)
    assert SensorCalibration(SE3).measurement_shape is None
    with pytest.raises(ValueError):
        MarkerCalibration(4)


@pytest.mark.parametrize("dim", [2, 3])
def test_four_variable_equals_composed_calibration(dim: int) -> None:
    """With T_WS = T_WB_o T_BS and t_WM = T_WB_t t_BM the two range-bearing factors agree."""
    G = POSE[dim]
    four, values, z = _four_variable(dim)(np.random.default_rng(4), 1.0)
    T_WB_o, T_BS, T_WB_t, t_BM = values
    T_WS = G.compose(T_WB_o, T_BS)
    t_WM = G.act(T_WB_t, t_BM)
    np.testing.assert_allclose(SensorCalibration(G).residual((T_WS, T_WB_o, T_BS)), 0.0, atol=1e-9)
    np.testing.assert_allclose(MarkerCalibration(dim).residual((t_WM, T_WB_t, t_BM)), 0.0, atol=1e-9)
    r4, J4 = four.linearize(values, z)
    r2, J2 = RangeBearing(dim).linearize((T_WS, t_WM), z)
    np.testing.assert_allclose(r4, r2, atol=1e-12)
    # Perturbing T_BS on the right is perturbing T_WS on the right.
    np.testing.assert_allclose(J4[1], J2[0], atol=1e-12)
