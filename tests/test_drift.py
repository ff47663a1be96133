"""Residuals that drift with the recording's order: the trend statistics, and the verdict's warning on virtual
cells whose tracker moves during the recording."""

import csv

import numpy as np
import pytest

from calib.measurements import load_set
from calib.virtual_cell import simulate_set
from calib.workflows.identify import calibrate
from identification.drift import MIN_POSES, order_trend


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
