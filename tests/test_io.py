"""Tests of swarmcal.io: exact round trips and every Validity case of the dataset spec."""

from __future__ import annotations

import gzip
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import swarmcal

from swarmcal.io import (
    Dataset,
    DatasetError,
    Estimate,
    GroundTruth,
    read_dataset,
    read_estimate,
    write_dataset,
    write_estimate,
    write_tum,
)
from swarmcal.lie import SE3, SO3

N, T = 3, 4
ROBOTS = ["a", "b.1", "C_2-x"]


def make_dataset(seed: int = 0, outliers: bool = True) -> Dataset:
    """A small random, valid dataset (3 robots, 4 steps) with ground truth."""
    rng = np.random.default_rng(seed)
    pairs = np.array([(t, o, g) for t in range(T + 1) for o in range(N) for g in range(N) if o != g])
    events = pairs[np.sort(rng.choice(len(pairs), 10, replace=False))]
    return Dataset(
        robots=list(ROBOTS),
        steps=T,
        description="a test, with \"quotes\" and ünïcode",
        prior=SE3.random(rng, N),
        prior_sigma=rng.uniform(0.01, 0.1, (N, 2)),
        T_BS=SE3.random(rng, N),
        bs_sigma=rng.uniform(0.01, 0.1, (N, 2)),
        t_BM=rng.standard_normal((N, 3)),
        bm_sigma=rng.uniform(0.01, 0.1, N),
        odometry=SE3.random(rng, (N, T)),
        odometry_sigma=rng.uniform(1e-6, 0.1, (N, T, 2)),
        meas_t=events[:, 0],
        meas_observer=events[:, 1],
        meas_target=events[:, 2],
        meas_z=rng.standard_normal((10, 3)) / 3,
        meas_sigma=rng.uniform(0.01, 0.1, (10, 3)),
        groundtruth=GroundTruth(
            poses=SE3.random(rng, (N, T + 1)),
            T_BS=SE3.random(rng, N),
            t_BM=rng.standard_normal((N, 3)),
            outliers=events[[1, 4]] if outliers else None,
        ),
    )


def assert_same_pose(a: np.ndarray, b: np.ndarray) -> None:
    """Translations bitwise equal; rotations equal up to the quaternion -> matrix rounding."""
    np.testing.assert_array_equal(SE3.translation(a), SE3.translation(b))
    np.testing.assert_allclose(SE3.rotation(a), SE3.rotation(b), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(a[..., 3, :], b[..., 3, :])


def assert_same_dataset(a: Dataset, b: Dataset) -> None:
    assert (a.robots, a.steps, a.description) == (b.robots, b.steps, b.description)
    for name in ("prior", "T_BS", "odometry"):
        assert_same_pose(getattr(a, name), getattr(b, name))
    for name in ("prior_sigma", "bs_sigma", "t_BM", "bm_sigma", "odometry_sigma",
                 "meas_t", "meas_observer", "meas_target", "meas_z", "meas_sigma"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).shape == getattr(b, name).shape
    assert (a.groundtruth is None) == (b.groundtruth is None)
    if a.groundtruth is not None:
        assert_same_pose(a.groundtruth.poses, b.groundtruth.poses)
        assert_same_pose(a.groundtruth.T_BS, b.groundtruth.T_BS)
        np.testing.assert_array_equal(a.groundtruth.t_BM, b.groundtruth.t_BM)
        if a.groundtruth.outliers is None:
            assert b.groundtruth.outliers is None
        else:
            np.testing.assert_array_equal(a.groundtruth.outliers, b.groundtruth.outliers)


@pytest.fixture
def written(tmp_path: Path) -> tuple[Dataset, Path]:
    ds = make_dataset()
    write_dataset(ds, tmp_path / "ds")
    return ds, tmp_path / "ds"


def rows_of(path: Path) -> list[list[str]]:
    return [line.split(",") for line in path.read_text().splitlines()]


def edit(root: Path, name: str, change) -> None:
    """Apply ``change(rows)`` to the CSV rows of ``root/name`` (rows[0] is the header, line 1)."""
    rows = rows_of(root / name)
    change(rows)
    (root / name).write_text("".join(",".join(r) + "\n" for r in rows))


def set_cell(line: int, column: str, value: str):
    def change(rows):
        rows[line - 1][rows[0].index(column)] = value
    return change


def edit_meta(root: Path, **changes) -> None:
    meta = json.loads((root / "meta.json").read_text())
    meta.update(changes)
    (root / "meta.json").write_text(json.dumps(meta))


def raises(*fragments: str):
    return pytest.raises(DatasetError, match="(?s)" + "".join(f"(?=.*{re.escape(f)})" for f in fragments))


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("compress", [False, True])
def test_round_trip_is_exact(tmp_path: Path, compress: bool) -> None:
    ds = make_dataset()
    write_dataset(ds, tmp_path, compress=compress)
    suffix = ".csv.gz" if compress else ".csv"
    assert (tmp_path / f"odometry{suffix}").exists() and (tmp_path / f"groundtruth/outliers{suffix}").exists()
    assert_same_dataset(read_dataset(tmp_path), ds)


def test_round_trip_without_groundtruth_or_outliers(tmp_path: Path) -> None:
    ds = make_dataset(outliers=False)
    write_dataset(ds, tmp_path)
    assert read_dataset(tmp_path).groundtruth.outliers is None
    ds.groundtruth = None
    write_dataset(ds, tmp_path)  # over the old one: the stale groundtruth/ goes away
    assert not (tmp_path / "groundtruth").exists()
    assert read_dataset(tmp_path).groundtruth is None


def test_rewriting_in_the_other_form_leaves_one_file(tmp_path: Path) -> None:
    ds = make_dataset()
    write_dataset(ds, tmp_path, compress=True)
    write_dataset(ds, tmp_path)
    assert not list(tmp_path.rglob("*.gz"))
    assert_same_dataset(read_dataset(tmp_path), ds)


def test_gzip_output_is_byte_reproducible(tmp_path: Path) -> None:
    write_dataset(make_dataset(), tmp_path / "a", compress=True)
    write_dataset(make_dataset(), tmp_path / "b", compress=True)
    assert (tmp_path / "a/odometry.csv.gz").read_bytes() == (tmp_path / "b/odometry.csv.gz").read_bytes()


def test_writer_uses_spec_column_order_and_normalised_quaternions(written) -> None:
    ds, root = written
    assert rows_of(root / "odometry.csv")[0] == "robot,t,x,y,z,qx,qy,qz,qw,sigma_t,sigma_r".split(",")
    assert rows_of(root / "measurements.csv")[0] == (
        "t,observer,target,range,azimuth,elevation,sigma_range,sigma_azimuth,sigma_elevation".split(","))
    assert rows_of(root / "calibration_prior.csv")[0] == (
        "robot,bs_x,bs_y,bs_z,bs_qx,bs_qy,bs_qz,bs_qw,bs_sigma_t,bs_sigma_r,bm_x,bm_y,bm_z,bm_sigma_t".split(","))
    assert rows_of(root / "groundtruth/calibration.csv")[0] == (
        "robot,bs_x,bs_y,bs_z,bs_qx,bs_qy,bs_qz,bs_qw,bm_x,bm_y,bm_z".split(","))
    q = np.array([r[5:9] for r in rows_of(root / "odometry.csv")[1:]], dtype=float)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    assert (q[:, 3] >= 0).all()
    meta = json.loads((root / "meta.json").read_text())
    assert meta == {"format": "swarmcal-dataset", "version": 1, "dim": 3, "robots": ROBOTS, "steps": T,
                    "description": ds.description}


def test_reader_is_lenient_where_the_spec_allows(written) -> None:
    ds, root = written

    def shuffle_and_extend(rows):  # reversed columns and rows, an extra column, a blank line
        for k, row in enumerate(rows):
            row.reverse()
            row.append("extra" if k == 0 else "whatever")
        rows[1:] = rows[:0:-1] + [[""]]

    edit(root, "odometry.csv", shuffle_and_extend)
    edit(root, "measurements.csv", shuffle_and_extend)
    edit_meta(root, unknown_key={"x": 1})
    (root / "notes.txt").write_text("unknown file")
    with gzip.open(root / "prior.csv.gz", "wb") as f:
        f.write((root / "prior.csv").read_bytes())
    (root / "prior.csv").unlink()
    assert_same_dataset(read_dataset(root), ds)


def test_quaternion_within_tolerance_is_normalised(written) -> None:
    _, root = written

    def scale(rows):
        for j in range(5, 9):
            rows[2][j] = repr(float(rows[2][j]) * 1.0009)

    edit(root, "odometry.csv", scale)
    R = SE3.rotation(read_dataset(root).odometry)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)


def test_header_only_measurements_and_no_groundtruth_are_valid(written) -> None:
    _, root = written
    edit(root, "measurements.csv", lambda rows: rows.__delitem__(slice(1, None)))
    shutil.rmtree(root / "groundtruth")
    ds = read_dataset(root)
    assert ds.meas_z.shape == (0, 3) and ds.meas_sigma.shape == (0, 3) and ds.meas_t.shape == (0,)
    assert ds.groundtruth is None


def test_measurements_sorted_on_read(written) -> None:
    ds, root = written
    edit(root, "measurements.csv", lambda rows: rows.__setitem__(slice(1, None), rows[:0:-1]))
    got = read_dataset(root)
    np.testing.assert_array_equal(got.meas_z, ds.meas_z)
    keys = np.column_stack([got.meas_t, got.meas_observer, got.meas_target])
    assert [tuple(k) for k in keys] == sorted(tuple(k) for k in keys)


def test_zero_steps(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    ds = Dataset(["a", "b"], 0, "", SE3.random(rng, 2), np.full((2, 2), 0.1), SE3.random(rng, 2),
                 np.full((2, 2), 0.1), np.zeros((2, 3)), np.full(2, 0.1), np.zeros((2, 0, 4, 4)),
                 np.zeros((2, 0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros(0, int),
                 np.zeros((0, 3)), np.zeros((0, 3)))
    write_dataset(ds, tmp_path)
    assert_same_dataset(read_dataset(tmp_path), ds)


# ---------------------------------------------------------- validity, per case

C_ROBOT = ROBOTS[2]
CASES = {
    "missing file": (lambda r: (r / "odometry.csv").unlink(), ["odometry.csv", "missing file"]),
    "missing groundtruth file": (lambda r: (r / "groundtruth/poses.csv").unlink(),
                                 ["groundtruth/poses.csv", "missing file"]),
    "missing meta.json": (lambda r: (r / "meta.json").unlink(), ["meta.json", "missing file"]),
    "missing column": (lambda r: edit(r, "odometry.csv", lambda rows: [row.pop(8) for row in rows]),
                       ["odometry.csv, line 1", "missing column 'qw'"]),
    "short row": (lambda r: edit(r, "odometry.csv", lambda rows: rows[2].pop()),
                  ["odometry.csv, line 3", "short row with 10 fields, expected 11"]),
    "not a number": (lambda r: edit(r, "odometry.csv", set_cell(7, "qw", "abc")),
                     ["odometry.csv, line 7: column 'qw' is 'abc', expected a finite number"]),
    "empty value": (lambda r: edit(r, "prior.csv", set_cell(3, "x", "")),
                    ["prior.csv, line 3: column 'x' is '', expected a finite number"]),
    "nan": (lambda r: edit(r, "measurements.csv", set_cell(4, "range", "nan")),
            ["measurements.csv, line 4: column 'range' is 'nan', expected a finite number"]),
    "inf": (lambda r: edit(r, "groundtruth/poses.csv", set_cell(9, "y", "-inf")),
            ["groundtruth/poses.csv, line 9: column 'y' is '-inf', expected a finite number"]),
    "sigma zero": (lambda r: edit(r, "prior.csv", set_cell(2, "sigma_t", "0")),
                   ["prior.csv, line 2: column 'sigma_t' is '0', expected a finite number > 0"]),
    "sigma negative": (lambda r: edit(r, "odometry.csv", set_cell(4, "sigma_r", "-0.1")),
                       ["odometry.csv, line 4: column 'sigma_r' is '-0.1', expected a finite number > 0"]),
    "measurement sigma": (lambda r: edit(r, "measurements.csv", set_cell(3, "sigma_elevation", "0.0")),
                          ["measurements.csv, line 3", "'sigma_elevation'", "> 0"]),
    "calibration sigma": (lambda r: edit(r, "calibration_prior.csv", set_cell(4, "bm_sigma_t", "-1")),
                          ["calibration_prior.csv, line 4", "'bm_sigma_t'", "> 0"]),
    "quaternion norm": (lambda r: edit(r, "odometry.csv", set_cell(5, "qw", "5")),
                        ["odometry.csv, line 5", "quaternion (qx,qy,qz,qw) has norm", "expected 1 within 0.001"]),
    "calibration quaternion norm": (lambda r: edit(r, "calibration_prior.csv", set_cell(2, "bs_qx", "0.9")),
                                    ["calibration_prior.csv, line 2", "quaternion (bs_qx,bs_qy,bs_qz,bs_qw)"]),
    "unknown robot in prior": (lambda r: edit(r, "prior.csv", set_cell(3, "robot", "zz")),
                               ["prior.csv, line 3: column 'robot' is 'zz', expected a robot id listed in meta.json"]),
    "unknown observer": (lambda r: edit(r, "measurements.csv", set_cell(6, "observer", "r999")),
                         ["measurements.csv, line 6", "'observer' is 'r999'", "robot id listed"]),
    "observer equals target": (lambda r: edit(r, "measurements.csv",
                                              lambda rows: rows[2].__setitem__(2, rows[2][1])),
                               ["measurements.csv, line 3", "observer equals target"]),
    "duplicate measurement": (lambda r: edit(r, "measurements.csv", lambda rows: rows.append(rows[3])),
                              ["measurements.csv, line 12", "duplicate row", "first on line 4"]),
    "duplicate outlier": (lambda r: edit(r, "groundtruth/outliers.csv", lambda rows: rows.insert(1, rows[2])),
                          ["groundtruth/outliers.csv, line 4", "duplicate row", "first on line 2"]),
    "measurement step after T": (lambda r: edit(r, "measurements.csv", set_cell(2, "t", str(T + 1))),
                                 ["measurements.csv, line 2: column 't' is '5', expected an integer step in 0..4"]),
    "measurement step negative": (lambda r: edit(r, "measurements.csv", set_cell(2, "t", "-1")),
                                  ["measurements.csv, line 2", "'t' is '-1'", "0..4"]),
    "huge step": (lambda r: edit(r, "measurements.csv", set_cell(2, "t", "9" * 30)),
                  ["measurements.csv, line 2", "expected an integer step in 0..4"]),
    "odometry step 0": (lambda r: edit(r, "odometry.csv", set_cell(2, "t", "0")),
                        ["odometry.csv, line 2: column 't' is '0', expected an integer step in 1..4"]),
    "non-integer step": (lambda r: edit(r, "groundtruth/poses.csv", set_cell(2, "t", "0.0")),
                         ["groundtruth/poses.csv, line 2", "'t' is '0.0'", "integer step in 0..4"]),
    "duplicate odometry row": (lambda r: edit(r, "odometry.csv", lambda rows: rows.__setitem__(3, rows[2])),
                               ["odometry.csv, line 4", "duplicate row for robot 'a', t = 2", "first on line 3"]),
    "missing odometry row": (lambda r: edit(r, "odometry.csv", lambda rows: rows.pop(7)),
                             ["odometry.csv", "missing row for robot 'b.1', t = 3",
                              "exactly one row per robot and t = 1..4"]),
    "duplicate prior row": (lambda r: edit(r, "prior.csv", set_cell(4, "robot", "a")),
                            ["prior.csv, line 4", "duplicate row for robot 'a'", "first on line 2"]),
    "missing prior row": (lambda r: edit(r, "prior.csv", lambda rows: rows.pop(3)),
                          ["prior.csv", f"missing row for robot '{C_ROBOT}'", "exactly one row per robot"]),
    "duplicate calibration row": (lambda r: edit(r, "calibration_prior.csv", set_cell(2, "robot", C_ROBOT)),
                                  ["calibration_prior.csv, line 4", f"duplicate row for robot '{C_ROBOT}'",
                                   "first on line 2"]),
    "missing calibration row": (lambda r: edit(r, "calibration_prior.csv", lambda rows: rows.pop(1)),
                                ["calibration_prior.csv", "missing row for robot 'a'"]),
    "missing groundtruth calibration row": (lambda r: edit(r, "groundtruth/calibration.csv", lambda rows: rows.pop()),
                                            ["groundtruth/calibration.csv", f"missing row for robot '{C_ROBOT}'"]),
    "unknown format": (lambda r: edit_meta(r, format="other"),
                       ["meta.json", "unknown format 'other'", "expected 'swarmcal-dataset'"]),
    "unsupported version": (lambda r: edit_meta(r, version=3), ["meta.json", "unsupported version 3", "expected one of 1, 2"]),
    "version not an integer": (lambda r: edit_meta(r, version="1"), ["meta.json", "unsupported version '1'"]),
    "unsupported dim": (lambda r: edit_meta(r, dim=2), ["meta.json", "unsupported dim 2"]),
    "bad robot id in meta": (lambda r: edit_meta(r, robots=["a", "b c", "d"]), ["meta.json", "'b c'"]),
    "duplicate robot id in meta": (lambda r: edit_meta(r, robots=["a", "a", "b"]), ["meta.json", "twice"]),
    "both csv and csv.gz": (lambda r: (r / "measurements.csv.gz").write_bytes(
        gzip.compress((r / "measurements.csv").read_bytes())), ["measurements.csv", "both", "only one"]),
    "empty file": (lambda r: (r / "prior.csv").write_text(""), ["prior.csv, line 1", "expected a header row"]),
    "broken json": (lambda r: (r / "meta.json").write_text("{"), ["meta.json", "not valid JSON"]),
}


@pytest.mark.parametrize("case", CASES)
def test_invalid_dataset_is_rejected(written, case: str) -> None:
    _, root = written
    change, fragments = CASES[case]
    change(root)
    with raises(*fragments) as info:
        read_dataset(root)
    assert isinstance(info.value, ValueError)


def test_row_numbers_are_file_lines_in_gzip_too(tmp_path: Path) -> None:
    write_dataset(make_dataset(), tmp_path, compress=True)
    path = tmp_path / "odometry.csv.gz"
    lines = gzip.decompress(path.read_bytes()).decode().splitlines()
    lines[6] = lines[6].replace(lines[6].split(",")[8], "abc")
    path.write_bytes(gzip.compress(("\n".join(lines) + "\n").encode()))
    with raises("odometry.csv.gz, line 7: column 'qw' is 'abc'"):
        read_dataset(tmp_path)


# ------------------------------------------------------------------ estimates


def make_estimate(sigmas: bool) -> Estimate:
    rng = np.random.default_rng(3)
    return Estimate(
        robots=list(ROBOTS), poses=SE3.random(rng, (N, T + 1)), T_BS=SE3.random(rng, N),
        t_BM=rng.standard_normal((N, 3)),
        pose_sigma=rng.uniform(0.01, 1, (N, T + 1, 6)) if sigmas else None,
        bs_sigma=rng.uniform(0.01, 1, (N, 6)) if sigmas else None,
        bm_sigma=rng.uniform(0.01, 1, (N, 3)) if sigmas else None,
    )


@pytest.mark.parametrize("sigmas", [False, True])
def test_estimate_round_trip(tmp_path: Path, sigmas: bool) -> None:
    est = make_estimate(sigmas)
    write_estimate(est, tmp_path, solver_stats={"iterations": np.int64(30), "energy": np.array([1.5, 0.5])})
    got = read_estimate(tmp_path, make_dataset())
    assert got.robots == est.robots
    assert_same_pose(got.poses, est.poses)
    assert_same_pose(got.T_BS, est.T_BS)
    np.testing.assert_array_equal(got.t_BM, est.t_BM)
    for name in ("pose_sigma", "bs_sigma", "bm_sigma"):
        if sigmas:
            np.testing.assert_array_equal(getattr(got, name), getattr(est, name))
        else:
            assert getattr(got, name) is None
    written = json.loads((tmp_path / "solver.json").read_text())
    assert written.pop("swarmcal_version") == swarmcal.__version__ and written == {"iterations": 30, "energy": [1.5, 0.5]}
    header = rows_of(tmp_path / "poses.csv")[0]
    assert header[:9] == "robot,t,x,y,z,qx,qy,qz,qw".split(",")
    assert header[9:] == ("sigma_x,sigma_y,sigma_z,sigma_rx,sigma_ry,sigma_rz".split(",") if sigmas else [])


def test_estimate_is_validated(tmp_path: Path) -> None:
    write_estimate(make_estimate(True), tmp_path)
    column = rows_of(tmp_path / "calibration.csv")[0].index("bm_sigma_y")
    edit(tmp_path, "calibration.csv", lambda rows: [row.pop(column) for row in rows])
    with raises("calibration.csv, line 1", "missing column 'bm_sigma_y'"):
        read_estimate(tmp_path, make_dataset())
    write_estimate(make_estimate(False), tmp_path)
    edit(tmp_path, "poses.csv", lambda rows: rows.pop())
    with raises("poses.csv", f"missing row for robot '{C_ROBOT}', t = 4", "t = 0..4"):
        read_estimate(tmp_path, make_dataset())


def test_initial_guess_is_dead_reckoning() -> None:
    ds = make_dataset()
    est = ds.initial_guess()
    assert est.poses.shape == (N, T + 1, 4, 4)
    np.testing.assert_allclose(est.poses[:, 0], ds.prior)
    np.testing.assert_allclose(est.poses[:, 3], ds.prior @ ds.odometry[:, 0] @ ds.odometry[:, 1] @ ds.odometry[:, 2])
    np.testing.assert_array_equal(est.T_BS, ds.T_BS)
    np.testing.assert_array_equal(est.t_BM, ds.t_BM)
    assert est.pose_sigma is None


def test_write_tum(tmp_path: Path) -> None:
    R = SO3.exp(np.array([[0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0]]))
    T_WB = SE3.from_rotation_translation(R, np.array([[1.0, 2.0, 3.0], [0.1, 0.2, 0.3]]))
    write_tum(tmp_path / "traj.txt", np.array([0.0, 1.5]), T_WB)
    rows = np.loadtxt(tmp_path / "traj.txt")
    np.testing.assert_allclose(rows, [[0, 1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)],
                                      [1.5, 0.1, 0.2, 0.3, 0, 0, 0, 1]], atol=1e-15)



# ------------------------------------------------------------------ 2D (dim 2)

PLANAR_SENSORS = ("range_bearing", "range", "bearing", "relative_pose")


@pytest.fixture
def planar(tmp_path: Path) -> tuple[Dataset, Path]:
    from swarmcal.sim import SimConfig, simulate

    ds = simulate(SimConfig(robots=3, steps=3, seed=2, dim=2, sensors=PLANAR_SENSORS))
    write_dataset(ds, tmp_path / "ds")
    return ds, tmp_path / "ds"


def test_planar_files_have_the_planar_columns(planar) -> None:
    ds, root = planar
    assert json.loads((root / "meta.json").read_text())["dim"] == 2 and ds.version == 2
    headers = {p.relative_to(root).as_posix(): rows_of(p)[0] for p in root.rglob("*.csv")}
    assert headers["prior.csv"] == "robot,x,y,theta,sigma_t,sigma_r".split(",")
    assert headers["odometry.csv"] == "robot,t,x,y,theta,sigma_t,sigma_r".split(",")
    assert headers["calibration_prior.csv"] == \
        "robot,bs_x,bs_y,bs_theta,bs_sigma_t,bs_sigma_r,bm_x,bm_y,bm_sigma_t".split(",")
    assert headers["measurements.csv"] == "t,observer,target,range,azimuth,sigma_range,sigma_azimuth".split(",")
    assert headers["bearings.csv"] == "t,observer,target,azimuth,sigma_azimuth".split(",")
    assert headers["relative_poses.csv"] == "t,observer,target,x,y,theta,sigma_t,sigma_r".split(",")
    assert headers["tags.csv"] == "robot,tag,x,y,sigma_t,sigma_offset".split(",")
    assert headers["groundtruth/poses.csv"] == "robot,t,x,y,theta".split(",")
    assert headers["groundtruth/calibration.csv"] == "robot,bs_x,bs_y,bs_theta,bm_x,bm_y".split(",")
    assert headers["groundtruth/tags.csv"] == "robot,tag,x,y,offset".split(",")


def test_planar_round_trip(planar, tmp_path: Path) -> None:
    ds, root = planar
    back = read_dataset(root)
    assert back.dim == 2 and back.prior.shape == (3, 3, 3) and back.meas_z.shape[1] == 2
    for name in ("prior", "T_BS", "odometry"):
        np.testing.assert_allclose(getattr(back, name), getattr(ds, name), rtol=0, atol=1e-15, err_msg=name)
    for name in ("prior_sigma", "bs_sigma", "t_BM", "bm_sigma", "odometry_sigma", "meas_t", "meas_z", "meas_sigma"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name), err_msg=name)
    np.testing.assert_allclose(back.groundtruth.poses, ds.groundtruth.poses, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(back.groundtruth.tags, ds.groundtruth.tags)
    assert back.groundtruth.tags.shape == (3, 3) and back.tags.position.shape == (3, 2)
    for name, obs in ds.observations.items():
        got = back.observations[name]
        assert got.z.shape == obs.z.shape and got.sigma.shape == obs.sigma.shape, name
        np.testing.assert_allclose(got.z, obs.z, rtol=0, atol=1e-15, err_msg=name)
        np.testing.assert_array_equal(got.sigma, obs.sigma, err_msg=name)
    rng = np.random.default_rng(0)
    est = ds.initial_guess()
    est.tag_sigma = rng.uniform(0.01, 1, (3, 3))
    A = rng.standard_normal((3, 4, 3, 3))
    est.pose_cov = A @ np.swapaxes(A, -1, -2)
    est.bs_cov, est.bm_cov = est.pose_cov[:, 0], est.pose_cov[:, 1, :2, :2]
    write_estimate(est, tmp_path / "est", tags=ds.tags)
    assert rows_of(tmp_path / "est" / "poses.csv")[0] == "robot,t,x,y,theta,sigma_x,sigma_y,sigma_rz".split(",")
    got = read_estimate(tmp_path / "est", back)
    np.testing.assert_allclose(got.poses, est.poses, rtol=0, atol=1e-15)
    assert rows_of(tmp_path / "est" / "tags.csv")[0] == "robot,tag,x,y,offset,sigma_x,sigma_y,sigma_offset".split(",")
    for name in ("tags", "tag_sigma", "pose_cov", "bs_cov", "bm_cov"):
        np.testing.assert_array_equal(getattr(got, name), getattr(est, name), err_msg=name)


def test_planar_reads_a_yaw_quaternion_and_zero_columns(planar) -> None:
    """The spec's "``z``, ``elevation``, ``qx``, ``qy`` absent or zero": a 2D file written with the 3D columns
    (z, qx, qy zero and a yaw quaternion qz, qw for the heading, with or without theta) reads the same."""
    ds, root = planar
    expected = read_dataset(root)

    def as_3d(rows, keep_theta: bool) -> None:
        j = rows[0].index("theta")
        for k, row in enumerate(rows):
            quaternion = ["z", "qx", "qy", "qz", "qw"] if k == 0 else \
                ["0", "0.0", "0", repr(float(np.sin(float(row[j]) / 2))), repr(float(np.cos(float(row[j]) / 2)))]
            row[j + 1:j + 1] = quaternion
            if not keep_theta:
                row.pop(j)

    edit(root, "odometry.csv", lambda rows: as_3d(rows, keep_theta=False))
    edit(root, "groundtruth/poses.csv", lambda rows: as_3d(rows, keep_theta=True))
    edit(root, "measurements.csv", lambda rows: [row.append("elevation" if k == 0 else "0") for k, row in enumerate(rows)])
    edit(root, "bearings.csv", lambda rows: rows[0].__setitem__(rows[0].index("azimuth"), "bearing"))
    back = read_dataset(root)
    np.testing.assert_allclose(back.odometry, expected.odometry, rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.groundtruth.poses, expected.groundtruth.poses, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(back.meas_z, expected.meas_z)
    np.testing.assert_array_equal(back.observations["bearing"].z, expected.observations["bearing"].z)


def _add_column(name: str, value: str, line: int = 2):
    def change(rows):
        for k, row in enumerate(rows):
            row.append(name if k == 0 else value if k == line - 1 else "0")
    return change


def _quaternion_for_theta(q: tuple[str, str, str, str], keep_theta: bool):
    def change(rows):
        j = rows[0].index("theta")
        for k, row in enumerate(rows):
            row[j:j + 1] = (["theta"] if keep_theta else []) + ["qx", "qy", "qz", "qw"] if k == 0 else \
                ([row[j]] if keep_theta else []) + (list(q) if k == 1 else ["0", "0", "0", "1"])
    return change


PLANAR_CASES = {
    "dim 2 in version 1": (lambda r: edit_meta(r, version=1), ["meta.json", "dim 2", "version 1 is 3D only"]),
    "unknown dim": (lambda r: edit_meta(r, dim=4), ["meta.json", "unsupported dim 4", "expected 2 or 3"]),
    "nonzero z": (lambda r: edit(r, "prior.csv", _add_column("z", "0.5", line=3)),
                  ["prior.csv, line 3", "column 'z' is '0.5'", "expected 0", "2D"]),
    "nonzero marker z": (lambda r: edit(r, "calibration_prior.csv", _add_column("bm_z", "-1e-3")),
                         ["calibration_prior.csv, line 2", "column 'bm_z'"]),
    "nonzero elevation": (lambda r: edit(r, "bearings.csv", _add_column("elevation", "0.1")),
                          ["bearings.csv, line 2", "column 'elevation' is '0.1'"]),
    "tilted quaternion": (lambda r: edit(r, "groundtruth/poses.csv", _quaternion_for_theta(("0.6", "0", "0", "0.8"), False)),
                          ["groundtruth/poses.csv, line 2", "column 'qx' is '0.6'", "expected 0"]),
    "non-unit yaw quaternion": (lambda r: edit(r, "odometry.csv", _quaternion_for_theta(("0", "0", "0.5", "0.5"), False)),
                                ["odometry.csv, line 2", "quaternion (qz,qw) has norm"]),
    "theta against its quaternion": (lambda r: edit(r, "relative_poses.csv",
                                                    _quaternion_for_theta(("0", "0", "1", "0"), True)),
                                     ["relative_poses.csv, line 2", "column 'theta'", "the quaternion (qz,qw) gives",
                                      "same heading"]),
    "no heading": (lambda r: edit(r, "prior.csv", lambda rows: [row.pop(rows[0].index("theta")) for row in rows[::-1]]),
                   ["prior.csv, line 1", "missing column 'theta' (or a quaternion qz, qw)"]),
}


@pytest.mark.parametrize("case", PLANAR_CASES)
def test_invalid_planar_dataset_is_rejected(planar, case: str) -> None:
    _, root = planar
    change, fragments = PLANAR_CASES[case]
    change(root)
    with raises(*fragments):
        read_dataset(root)


def test_lifted_estimate_is_the_3d_one(planar) -> None:
    from swarmcal.io import lift, lifted

    ds, _ = planar
    est = ds.initial_guess()
    est.pose_sigma = np.ones(est.poses.shape[:2] + (3,))
    up = lifted(est)
    assert up.poses.shape == (3, 4, 4, 4) and up.tags.shape == (3, 4)
    p = np.array([0.3, -0.2])
    np.testing.assert_allclose(SE3.act(up.poses, np.append(p, 0.0))[..., :2], est.poses[..., :2, :2] @ p + est.poses[..., :2, 2])
    np.testing.assert_array_equal(up.pose_sigma[0, 0], [1, 1, 0, 0, 0, 1])
    np.testing.assert_array_equal(up.tags[:, [0, 1, 3]], est.tags)
    assert lifted(up) is up and lift(up.poses) is up.poses
