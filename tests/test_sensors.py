"""The sensor catalogue: every new factor's Jacobians against finite differences (near their singular
points too), the dataset format's version-2 files, and GBP against the centralised LM per sensor."""

from __future__ import annotations

import numpy as np
import pytest

from test_factors import numerical_jacobians

from swarmcal import sensors
from swarmcal.baselines import solve_with
from swarmcal.evaluation import evaluate
from swarmcal.factors import TagCalibration
from swarmcal.io import DatasetError, read_dataset, read_estimate, write_dataset, write_estimate
from swarmcal.lie import SE2, SE3, Rn
from swarmcal.sensors.bearing import Bearing, bearing
from swarmcal.sensors.range import LandmarkRange, Range
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig, solve

POSES = {2: SE2, 3: SE3}


def _check(factor, values, z, rtol=1e-5, atol=1e-6, eps=1e-6) -> None:
    r, J = factor.linearize(values, z)
    np.testing.assert_array_equal(r, factor.residual(values, z))
    for Ji, Ji_fd in zip(J, numerical_jacobians(factor, values, z, eps)):
        np.testing.assert_allclose(Ji, Ji_fd, rtol=rtol, atol=atol)


@pytest.mark.parametrize("dim", [2, 3])
def test_range_jacobians(dim: int) -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, dim + 1)), rng.normal(size=(5, dim + 1))
    _check(Range(dim), (a, b), rng.normal(size=(5, 1 + dim)))
    _check(LandmarkRange(dim), (a, b[:, :dim]), rng.normal(size=(5, 1 + dim)))


@pytest.mark.parametrize("dim", [2, 3])
def test_range_near_and_at_zero_range(dim: int) -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, dim + 1))
    b = a.copy()
    b[:, :dim] += 1e-4 * rng.normal(size=(4, dim))   # 0.1 mm apart: differentiable, steep
    _check(Range(dim), (a, b), np.zeros((4, 1 + dim)), rtol=1e-4, atol=1e-6, eps=1e-9)
    r, J = Range(dim).linearize((a, a.copy()), np.zeros((4, 1 + dim)))   # coincident: no derivative exists
    assert np.isfinite(r).all() and all(np.isfinite(j).all() for j in J)
    np.testing.assert_allclose(r[:, 0], 2 * a[:, dim])


@pytest.mark.parametrize("dim", [2, 3])
def test_bearing_jacobians(dim: int) -> None:
    rng = np.random.default_rng(2)
    G = POSES[dim]
    T = G.exp(rng.normal(size=(5, G.tangent_dim)))
    p = G.act(T, rng.normal(size=(5, dim)) + 2.0)
    z = bearing(G.act(G.inverse(T), p)) + 0.01
    _check(Bearing(dim), (T, p), z)


def test_bearing_near_and_at_the_poles() -> None:
    rng = np.random.default_rng(3)
    T = SE3.identity((4,))
    p = np.column_stack([1e-3 * rng.normal(size=(4, 2)), [2.0, -1.0, 3.0, -2.0]])   # almost straight up / down
    _check(Bearing(3), (T, p), bearing(p), rtol=1e-4, atol=1e-5, eps=1e-8)
    p[:, :2] = 0.0   # at the poles: the azimuth has no derivative
    r, J = Bearing(3).linearize((T, p), np.zeros((4, 2)))
    assert np.isfinite(r).all() and all(np.isfinite(j).all() for j in J)


@pytest.mark.parametrize("dim", [2, 3])
def test_tag_calibration_jacobians(dim: int) -> None:
    rng = np.random.default_rng(4)
    G = POSES[dim]
    values = (rng.normal(size=(5, dim + 1)), G.exp(rng.normal(size=(5, G.tangent_dim))), rng.normal(size=(5, dim + 1)))
    _check(TagCalibration(dim), values, None)
    f = TagCalibration(dim)
    a_B = values[2]
    a_W = np.concatenate([G.act(values[1], a_B[:, :dim]), a_B[:, dim:]], axis=1)
    np.testing.assert_allclose(f.residual((a_W, values[1], a_B)), 0.0, atol=1e-12)


def test_catalogue_lists_the_sensors() -> None:
    assert {"range_bearing", "range", "bearing", "relative_pose"} <= set(sensors.names())
    with pytest.raises(ValueError, match="unknown sensor 'sonar'.*range"):
        sensors.get("sonar")


ALL = ("range_bearing", "range", "bearing", "relative_pose")


@pytest.fixture(scope="module", params=[3, 2], ids=["3D", "2D"])
def every_sensor(request):
    return simulate(SimConfig(robots=5, steps=4, seed=3, sensors=ALL, dim=request.param))


def test_version_2_round_trip(tmp_path, every_sensor) -> None:
    ds = every_sensor
    write_dataset(ds, tmp_path / "ds")
    back = read_dataset(tmp_path / "ds")
    assert back.version == 2 and back.dim == ds.dim and set(back.observations) == set(ALL) - {"range_bearing"}
    for name, obs in ds.observations.items():
        got = back.observations[name]
        for field in ("t", "observer", "target", "landmark", "observer_tag", "target_tag", "sigma"):
            np.testing.assert_array_equal(getattr(got, field), getattr(obs, field), err_msg=f"{name}.{field}")
        np.testing.assert_allclose(got.z, obs.z, atol=1e-12)
    np.testing.assert_array_equal(back.tags.position, ds.tags.position)
    np.testing.assert_array_equal(back.groundtruth.tags, ds.groundtruth.tags)
    est = ds.initial_guess()
    write_estimate(est, tmp_path / "est", tags=ds.tags)
    np.testing.assert_array_equal(read_estimate(tmp_path / "est", back).tags, est.tags)


def _edit(path, old: str, new: str) -> None:
    path.write_text(path.read_text().replace(old, new, 1))


@pytest.mark.parametrize("case", ["tag of an unknown robot", "range to an unknown tag", "negative sigma",
                                  "duplicate range", "landmark named as a robot"])
def test_version_2_bad_input(tmp_path, every_sensor, case: str) -> None:
    root = tmp_path / "ds"
    write_dataset(every_sensor, root)
    ranges = (root / "ranges.csv").read_text().splitlines()
    if case == "tag of an unknown robot":
        _edit(root / "tags.csv", "\nr001,", "\nr999,")
        expected = ["tags.csv, line 3", "column 'robot' is 'r999'"]
    elif case == "range to an unknown tag":
        fields = ranges[1].split(",")
        fields[4] = "nosuchtag"
        (root / "ranges.csv").write_text("\n".join([ranges[0], ",".join(fields)] + ranges[2:]) + "\n")
        expected = ["ranges.csv, line 2", "'nosuchtag'", "expected a tag of robot"]
    elif case == "negative sigma":
        (root / "ranges.csv").write_text("\n".join([ranges[0], ranges[1].rsplit(",", 1)[0] + ",-0.1"] + ranges[2:]) + "\n")
        expected = ["ranges.csv, line 2", "sigma_range", "expected a finite number > 0"]
    elif case == "duplicate range":
        (root / "ranges.csv").write_text("\n".join(ranges[:2] + ranges[1:]) + "\n")
        expected = ["ranges.csv, line 3", "duplicate row", "first on line 2"]
    else:
        (root / "landmarks.csv").write_text("id,x,y,z,sigma_t\nr000,0,0,0,0.1\n")
        expected = ["landmarks.csv, line 2", "a robot id"]
    with pytest.raises(DatasetError) as info:
        read_dataset(root)
    for fragment in expected:
        assert fragment in str(info.value)


@pytest.mark.parametrize("dim, name, window", [(3, name, None) for name in ALL[1:]]
                         + [(2, name, window) for name in ALL for window in (None, 4)])
def test_gbp_equals_centralised_lm(dim: int, name: str, window: int | None) -> None:
    """Each sensor alone, in 3D and in 2D, incremental and in a window of 4 steps (its smoothed output):
    the distributed GBP solve ends at the centralised LM's solution, and the calibration is better than
    the factory guess. Without the robust kernel, whose non-convex cost can hold GBP (with dropout) and
    LM in different modes (docs/sensors.md). A window freezes the linearisation of the steps that leave
    it: UWB's, the least linear (the lever arm and offset act through the rotation, still poorly known
    after two steps), lands 1-11% from LM (either side; 2D and 3D alike), the others within 2%."""
    ds = simulate(SimConfig(robots=6, steps=5, seed=1, sensors=(name,), nlos_fraction=0.0, dim=dim))
    config = SolverConfig(robust="none", window=window)
    gbp = evaluate(solve(ds, config).estimate, ds.groundtruth)
    lm = evaluate(solve_with(ds, "lm", config).estimate, ds.groundtruth)
    initial = evaluate(ds.initial_guess(), ds.groundtruth)
    rel = 0.15 if window and name == "range" else 0.02
    for key, value in lm.items():
        assert gbp[key] == pytest.approx(value, rel=rel, abs=1e-3), key
    calibrated = {"range_bearing": ["T_BS_ate_m", "T_BS_are_deg", "t_BM_ate_m"],
                  "range": ["t_BA_ate_m", "tag_offset_rmse_m"], "bearing": ["T_BS_are_deg"],
                  "relative_pose": ["T_BS_ate_m", "T_BS_are_deg"]}[name]
    for key in calibrated:
        assert gbp[key] < initial[key], key


def test_robust_kernel_holds_off_nlos_ranges() -> None:
    """Non-line-of-sight ranges (20%, 0.3-3 m too long) are the outliers of UWB: DCS keeps them from
    pulling the poses and lever arms, where the plain Gaussian is pulled."""
    ds = simulate(SimConfig(robots=6, steps=5, seed=1, sensors=("range",), nlos_fraction=0.2))
    robust = evaluate(solve(ds, SolverConfig()).estimate, ds.groundtruth)
    plain = evaluate(solve(ds, SolverConfig(robust="none")).estimate, ds.groundtruth)
    assert robust["T_WB_ate_m"] < 0.8 * plain["T_WB_ate_m"]
    assert robust["t_BA_ate_m"] < plain["t_BA_ate_m"]


def test_landmark_ranges(tmp_path) -> None:
    """Ranges to surveyed anchors (landmarks.csv) pull the poses toward the truth."""
    ds = simulate(SimConfig(robots=3, steps=6, seed=2, sensors=("range",)))
    from swarmcal.io import Landmarks
    from swarmcal.sensors import Observations

    anchors = np.array([[10.0, 0.0, 0.0], [-10.0, 5.0, 2.0], [0.0, -10.0, -3.0]])
    ds.landmarks = Landmarks(["A0", "A1", "A2"], anchors, np.full(3, 1e-3))
    gt = ds.groundtruth
    t, o, lm = (a.ravel() for a in np.meshgrid(np.arange(ds.steps + 1), np.arange(3), np.arange(3), indexing="ij"))
    p = SE3.act(gt.poses[o, t], gt.tags[o, :3])
    z = np.linalg.norm(p - anchors[lm], axis=1) + gt.tags[o, 3] + np.random.default_rng(0).normal(0, 0.02, len(t))
    ds.observations["range"] = Observations(t, o, np.full(len(t), -1), z[:, None], np.full((len(t), 1), 0.02), lm,
                                            np.zeros(len(t), int), np.full(len(t), -1))
    write_dataset(ds, tmp_path / "ds")
    back = read_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(back.observations["range"].landmark, ds.observations["range"].landmark)
    est = solve(back, SolverConfig()).estimate
    assert evaluate(est, gt)["T_WB_ate_m"] < evaluate(back.initial_guess(), gt)["T_WB_ate_m"]


def test_dcs_threshold_is_the_same_quantile_at_every_dimension() -> None:
    from scipy.stats import chi2

    from swarmcal.gbp import dcs_threshold, robust_weight

    assert dcs_threshold(10.0, 3) == 10.0
    for dim in (1, 2, 6):
        assert chi2.sf(dcs_threshold(10.0, dim), dim) == pytest.approx(chi2.sf(10.0, 3), rel=1e-9)
    phi6 = dcs_threshold(10.0, 6)
    assert robust_weight(np.array([phi6]), "dcs", 10.0, dim=6)[0] == 1.0


def test_gbp_equals_lm_with_dcs_on_six_dof_relative_poses() -> None:
    """The case that met the 6-dof residuals with the 3-dof threshold: GBP (with dropout) and LM settled in
    different modes of the robust cost (1.09x); at the same chi-square quantile they agree."""
    ds = simulate(SimConfig(robots=6, steps=5, seed=1, sensors=("relative_pose",)))
    gbp = evaluate(solve(ds, SolverConfig()).estimate, ds.groundtruth)
    lm = evaluate(solve_with(ds, "lm", SolverConfig()).estimate, ds.groundtruth)
    assert gbp["T_WB_ate_m"] == pytest.approx(lm["T_WB_ate_m"], rel=1e-3)


def test_estimate_mcap_has_a_frame_per_antenna(tmp_path) -> None:
    """``swarmcal solve`` on a UWB dataset: every antenna is a ``/tf_static`` frame ``<id>/<tag>`` at its
    estimated lever arm, and ``tags.csv`` holds the same."""
    pytest.importorskip("rosbags")
    from rosbags.highlevel import AnyReader

    from swarmcal.cli import main

    write_dataset(simulate(SimConfig(robots=3, steps=3, seed=0, sensors=("range",))), tmp_path / "ds")
    assert main(["solve", str(tmp_path / "ds"), "--out", str(tmp_path / "est"), "--quiet"]) == 0
    ds = read_dataset(tmp_path / "ds")
    est = read_estimate(tmp_path / "est", ds)
    frames = {}
    with AnyReader([tmp_path / "est" / "estimate.mcap"]) as reader:
        for conn, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic == "/tf_static"]):
            for tf in reader.deserialize(raw, conn.msgtype).transforms:
                frames[(tf.header.frame_id, tf.child_frame_id)] = tf.transform.translation
    for k, (robot, tag) in enumerate(zip(ds.tags.robot, ds.tags.ids)):
        p = frames[(f"{ds.robots[robot]}/base_link", f"{ds.robots[robot]}/{tag}")]
        np.testing.assert_allclose([p.x, p.y, p.z], est.tags[k, :3], atol=1e-12)


def test_step_grid_and_concat():
    """``StepGrid.step_at``: the step at or before a stamp (the last one covers a step's length after it),
    -1 outside the grid or not finite;
    ``Observations.concat``: the rows of several tables as one, sorted by step."""
    from swarmcal.sensors import Observations, StepGrid

    grid = StepGrid(np.array([10.0, 10.5, 11.0]), 0.5)
    assert grid.step_at(np.array([9.99, 10.0, 10.49, 10.5, 11.0, 11.2, 11.6, np.nan])).tolist() == [
        -1, 0, 0, 1, 2, 2, -1, -1]
    a = Observations(np.array([2, 0]), np.array([0, 0]), np.array([-1, -1]), np.array([[1.0], [2.0]]),
                     np.ones((2, 1)))
    b = Observations(np.array([1]), np.array([1]), np.array([-1]), np.array([[3.0]]), np.ones((1, 1)))
    both = Observations.concat([a, b])
    assert both.t.tolist() == [0, 1, 2] and both.observer.tolist() == [0, 1, 0]
    assert both.z[:, 0].tolist() == [2.0, 3.0, 1.0] and both.shift is None and both.landmark.tolist() == [-1] * 3
