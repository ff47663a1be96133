"""Residuals that drift or jump with the recording's order, a target re-seated, a joint re-homed, rows from a
second instrument station: the statistics, and the verdict's warnings on virtual cells with those faults."""

import csv
from dataclasses import replace

import numpy as np
import pytest

from calib.measurements import load_set
from calib.virtual_cell import simulate_set
from calib.workflows.identify import calibrate
from identification.drift import MIN_PART, MIN_POSES, order_step, order_trend


def test_a_line_through_independent_noise_is_recovered_with_its_standard_error():
    """60 poses, a drift of 0.05 along x over the recording, unit noise: the slope and its z as ordinary least
    squares gives them (independent scatter: rho near 0, no inflation)."""
    rng = np.random.default_rng(1)
    n = 60
    t = np.sort(rng.uniform(0, 3600, n))
    noise = 0.01 * rng.standard_normal((n, 3))
    e = noise + np.outer((t - t[0]) / (t[-1] - t[0]), [0.05, 0.0, 0.0])
    tr = order_trend(e, t, np.arange(n))
    tau = (t - t.mean()) / (t[-1] - t[0])
    X = np.column_stack([np.ones(n), tau])
    coef, res, *_ = np.linalg.lstsq(X, e, rcond=None)
    se = np.sqrt(res / (n - 2) / np.sum(tau ** 2))
    inflation = (1 + tr.rho) / (1 - tr.rho) if tr.rho > 0 else 1.0
    assert tr.drift == pytest.approx(coef[1], rel=1e-10)
    assert tr.z == pytest.approx(np.abs(coef[1]) / (se * np.sqrt(inflation)), rel=1e-10)
    assert abs(tr.rho) < 0.3 and tr.z[0] > 10 and tr.poses == n


def test_a_pose_counts_once_however_many_rows_it_has():
    rng = np.random.default_rng(2)
    n, k = 30, 3
    e = rng.standard_normal((n, 3))
    one = order_trend(e, np.arange(n, dtype=float), np.arange(n))
    rows = order_trend(np.repeat(e, k, axis=0), np.repeat(np.arange(n), k) + np.tile([0.0, 0.1, 0.2], n),
                       np.repeat(np.arange(n), k))
    assert rows.poses == n and rows.z == pytest.approx(one.z, rel=1e-9)


def test_a_smooth_error_correlated_from_pose_to_pose_is_no_trend():
    """An error that varies slowly along the poses (an unmodelled error along a travel-ordered set): strongly
    correlated from one pose to the next, its apparent slope is judged against the inflated standard error."""
    n = 80
    s = np.linspace(0, 1, n)
    e = np.column_stack([np.sin(2 * np.pi * 1.3 * s), np.cos(2 * np.pi * 0.8 * s), s * (1 - s)]) * 0.05
    tr = order_trend(e, np.arange(n, dtype=float), np.arange(n))
    assert tr.rho > 0.8 and tr.z.max() < 5


def test_a_coordinate_without_scatter_has_a_defined_z_when_the_series_is_fully_correlated():
    # stop 27: differences all equal (their robust spread 0) read rho = 1, an infinite variance factor, and
    # the coordinate that does not move formed inf x 0 (a RuntimeWarning in a user's terminal) on its way to z = 0
    import warnings

    from identification.drift import series_trend

    t = np.arange(20.0)
    E = np.zeros((20, 3))
    E[:, 0] = 1e-3 * t
    E[10:, 0] += 5e-3  # one step among equal differences: scatter about the line, no robust spread of the steps
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trend = series_trend(E, t)
    assert trend.rho == 1.0
    assert np.all(np.isfinite(trend.z)) and trend.z[1] == 0.0 and trend.z[2] == 0.0


def test_an_exact_step_in_a_fully_correlated_series_keeps_its_infinite_z():
    # sweep 21A: as series_trend's: rho = 1 (an infinite variance factor) made the exact step's z inf / inf = NaN,
    # the clearest step the one missed
    import warnings

    from identification.drift import order_step

    E = np.zeros((20, 3))
    E[10:, 0] = 1e-3  # an exact step in x
    E[:, 1] = 1e-4 * np.arange(20.0)
    E[15:, 1] += 5e-4  # y: scatter about any step, its differences all equal but one (rho = 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        step = order_step(E, np.arange(20.0))
    assert step.rho == 1.0 and step.z[0] == np.inf and not np.isnan(step.z).any()


def test_too_few_poses_or_no_time_span_judge_nothing():
    e = np.zeros((MIN_POSES - 1, 3))
    assert order_trend(e, np.arange(len(e), dtype=float), np.arange(len(e))) is None
    assert order_trend(np.zeros((20, 3)), np.zeros(20), np.arange(20)) is None
    exact = order_trend(np.outer(np.arange(20.0), [1.0, 0, 0]), np.arange(20.0), np.arange(20))
    assert exact.z[0] == np.inf and exact.z[1] == 0


def _drifted(folder, drift_mm, column="x"):
    """The set's poses.csv with a drift of ``drift_mm`` along ``column`` over its rows, in order."""
    path = folder / "poses.csv"
    rows = list(csv.DictReader(path.open()))
    for i, r in enumerate(rows):
        r[column] = f"{float(r[column]) + drift_mm * i / (len(rows) - 1):.6f}"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_tracker_drifting_during_the_recording_is_named_and_a_still_one_is_not(tmp_path, seed):
    """Virtual AUBO-i5, 60 poses, sigma about 10 um: a tracker creeping 0.05 mm along x over the recording is
    warned of with its size and direction (the fit absorbs little of it); the same set without it is not."""
    for name, drift in (("still", 0.0), ("drift", 0.05)):
        simulate_set("aubo_i5", tmp_path / name, 60, 0, seed=seed)
        if drift:
            _drifted(tmp_path / name, drift)
        r = calibrate(load_set(tmp_path / name))
        said = [x for x in r.reasons if "drift from the model" in x]
        if not drift:
            assert not said, said
            continue
        assert len(said) == 1 and "row number" in said[0] and "first of 60 poses" in said[0]
        size = float(said[0].split("): ")[1].split(" mm")[0])
        assert 0.03 < size < 0.06
        assert "x +0.0" in said[0] and r.status == "warning"


def test_the_rows_timestamps_order_the_recording_when_the_file_has_them(tmp_path):
    """The drifted rows written pose by pose in a shuffled order, with a column t (s) of when each was measured:
    the trend is taken along t (in file order the drift is scattered and no trend shows)."""
    simulate_set("aubo_i5", tmp_path / "s", 60, 0, seed=3)
    _drifted(tmp_path / "s", 0.05)
    path = tmp_path / "s" / "poses.csv"
    rows = list(csv.DictReader(path.open()))
    for i, r in enumerate(rows):
        r["t"] = f"{10.0 * i:.1f}"
    poses = sorted({r["pose"] for r in rows})
    order = {p: k for k, p in enumerate(np.random.default_rng(0).permutation(poses))}
    rows.sort(key=lambda r: order[r["pose"]])
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    said = [x for x in calibrate(load_set(tmp_path / "s")).reasons if "drift from the model" in x]
    assert len(said) == 1 and "recording (t)" in said[0]


def test_a_step_is_found_where_it_is_with_its_size():
    """A shift of 0.05 from pose 42 of 60 in unit-0.01 noise: the split, the shift and its z as a two-sample
    comparison of the means gives them (independent scatter: no inflation); pure noise stays far below 5."""
    rng = np.random.default_rng(7)
    E = 0.01 * rng.standard_normal((60, 3))
    E[42:, 1] += 0.05
    step = order_step(E, np.arange(60.0))
    assert step.at == 42 and step.poses == 60
    a, b = E[:42], E[42:]
    assert step.shift == pytest.approx(b.mean(axis=0) - a.mean(axis=0), rel=1e-12)
    sse = np.sum((a - a.mean(axis=0)) ** 2, axis=0) + np.sum((b - b.mean(axis=0)) ** 2, axis=0)
    se = np.sqrt(sse / 58 * (1 / 42 + 1 / 18))
    inflation = (1 + step.rho) / (1 - step.rho) if step.rho > 0 else 1.0
    assert step.z == pytest.approx(np.abs(step.shift) / se / np.sqrt(inflation), rel=1e-10)
    assert step.z[1] > 10
    assert max(order_step(0.01 * rng.standard_normal((60, 3)), np.arange(60.0)).z.max() for _ in range(20)) < 5
    assert order_step(E[:2 * MIN_PART - 1], np.arange(2 * MIN_PART - 1.0)) is None


def _moved_target(folder, target, delta, first_pose):
    """poses.csv with ``target``'s offset in the flange frame moved by delta (m) from pose ``first_pose`` on
    (the true robot's positions of the moved offset, the noise kept): a reflector re-seated in its nest."""
    from calib.robots.model_file import load_model
    from calib.robots.predict import predict_positions

    truth = load_model(folder / "truth.toml")
    moved = replace(truth, targets={**truth.targets, target: truth.targets[target] + np.r_[delta, np.zeros(
        len(truth.targets[target]) - 3)]})
    path = folder / "poses.csv"
    rows = list(csv.DictReader(path.open()))
    for r in rows:
        if r["target"] == target and int(r["pose"][1:]) >= first_pose:
            q = np.radians([[float(r[f"q{k}"]) for k in range(1, 7)]])
            d = (predict_positions(moved, q, [target]) - predict_positions(truth, q, [target]))[0] * 1e3
            for c, v in zip("xyz", d):
                r[c] = f"{float(r[c]) + v:.6f}"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_a_reflector_re_seated_during_the_recording_is_named_without_the_model(tmp_path):
    """sweep 16A: T2 re-seated 0.2 mm from pose 31 of 60 was blamed on the robot's repeatability, or its first
    30 rows (the seat the validation also used) excluded as "the model errs here"; now its distances to T1 and
    T3 name it, and where."""
    simulate_set("aubo_i5", tmp_path / "s", 60, 0, seed=1)
    _moved_target(tmp_path / "s", "T2", [0.15e-3, 0.1e-3, -0.1e-3], 31)
    said = [x for x in calibrate(load_set(tmp_path / "s")).reasons if "distances to the other targets" in x]
    assert len(said) == 1 and "target T2's" in said[0] and "from pose P031 on" in said[0], said


def test_a_tracker_bumped_during_the_recording_is_a_jump_at_its_pose(tmp_path):
    """sweep 16A: 0.3 mm from pose 43 of 60 read as the robot's repeatability (8 sigma), no step named."""
    simulate_set("aubo_i5", tmp_path / "s", 60, 0, seed=1)
    path = tmp_path / "s" / "poses.csv"
    rows = list(csv.DictReader(path.open()))
    for r in rows:
        if int(r["pose"][1:]) >= 43:
            r["x"] = f"{float(r['x']) + 0.3:.6f}"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    said = [x for x in calibrate(load_set(tmp_path / "s")).reasons if "jump from the model" in x]
    assert len(said) == 1 and "at pose P043" in said[0] and "the 18 poses from it on" in said[0], said


def _shifted_joint(folder, column: str, delta: float, first_pose: int):
    """poses.csv with ``column`` (a joint, deg) moved by delta from pose ``first_pose`` on: the joint re-homed."""
    path = folder / "poses.csv"
    rows = list(csv.DictReader(path.open()))
    for r in rows:
        if int(r["pose"][1:]) >= first_pose:
            r[column] = f"{float(r[column]) + delta:.8f}"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


@pytest.mark.parametrize("poses, samples, delta", [(60, 1, 0.05), (200, 10, 0.0015)])
def test_a_joint_re_homed_during_the_recording_is_named_with_its_pose(tmp_path, poses, samples, delta):
    """sweep 16A: q2's zero 0.05 deg off from pose 31 of 60 read as the robot's repeatability (12-14 sigma),
    nothing named (the residuals' mean does not move: their direction changes with the pose). With 30 rows a
    pose (3 targets, 10 samples) a step of 0.0015 deg is seen (review: one pose's sigma of the zero was taken as
    one row's, sqrt 30 too large, and smaller steps beyond 5 standard errors passed)."""
    simulate_set("aubo_i5", tmp_path / "s", poses, 0, seed=1, samples=samples)
    _shifted_joint(tmp_path / "s", "q2", delta, poses // 2 + 1)
    said = [x for x in calibrate(load_set(tmp_path / "s")).reasons if "zero (" in x]
    assert len(said) == 1 and ("zero (j2.theta)" in said[0] or "zero (j3.theta)" in said[0]), said  # parallel axes
    assert poses != 60 or "joint j2's zero (j2.theta) steps at pose P031" in said[0]
    size = float(said[0].split("order): ")[1].split(" deg")[0])
    assert 0.6 * delta < abs(size) < 1.4 * delta


def test_rows_from_a_second_instrument_station_are_said_to_be_one(tmp_path):
    """sweep 16A: the last 40 % of the poses measured from another tracker position (turned 40 deg about z,
    moved 1.2 m), not said: excluded as gross errors, "mis-tracked markers, a swapped reflector"; now the
    excluded rows are shown to fit one other frame."""
    from calib.frames import apply_transform, transform_from_xyz_rpy

    simulate_set("aubo_i5", tmp_path / "s", 60, 0, seed=1)
    T = transform_from_xyz_rpy(np.array([1.2, 0.3, 0.0]), np.radians([0.0, 0.0, 40.0]))
    path = tmp_path / "s" / "poses.csv"
    rows = list(csv.DictReader(path.open()))
    for r in rows:
        if int(r["pose"][1:]) >= 37:
            p = apply_transform(T, np.array([[float(r[c]) * 1e-3 for c in "xyz"]]))[0] * 1e3
            r.update({c: f"{v:.6f}" for c, v in zip("xyz", p)})
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    said = [x for x in calibrate(load_set(tmp_path / "s")).reasons if "excluded as gross errors" in x]
    assert len(said) == 1 and "the 72 excluded rows (24 poses, P037 to P060) agree with the model among " \
                               "themselves in another instrument frame" in said[0] and "40 deg" in said[0], said
