"""Honest validation figures: every row counted, flagged rows classified by a model-free test
(calib.rigid_body), the [validation] section of cell.toml, orientation errors of 6-DoF rows."""

import shutil

import numpy as np
import pytest

from calib import rigid_body
from calib.errors import InputError
from calib.frames import so3_exp
from calib.measurements import load_set
from calib.result import INCONSISTENT, MODEL_ERRS, MODEL_WORD, read_result, residuals_csv, result_json
from calib.virtual_cell import simulate_set
from calib.workflows.identify import calibrate


def _rigid_rows(n_poses=12, targets=3, seed=0):
    rng = np.random.default_rng(seed)
    local = rng.normal(0, 0.05, (targets, 3))
    pose, target, xyz = [], [], []
    for k in range(n_poses):
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        t = rng.normal(0, 1, 3)
        for j in range(targets):
            pose.append(str(k))
            target.append(f"T{j}")
            xyz.append(R @ local[j] + t + rng.normal(0, 1e-5, 3))
    return np.array(pose), np.array(target), np.array(xyz), np.full(len(pose), 1e-5)


def test_rigid_body_check_condemns_the_moved_row_only():
    pose, target, xyz, sigma = _rigid_rows()
    xyz[7] += [0.004, 0, 0]  # pose 2, T1: 4 mm off its body
    rb = rigid_body.check(pose, target, xyz, sigma)
    assert rb.checked.all() and list(np.flatnonzero(rb.inconsistent)) == [7]
    assert rb.pairs == (("T0", "T1"), ("T0", "T2"), ("T1", "T2"))


def test_rigid_body_check_with_two_targets_condemns_both_and_one_target_none():
    pose, target, xyz, sigma = _rigid_rows(targets=2)
    xyz[5] += [0, 0.003, 0]  # pose 2, T1
    rb = rigid_body.check(pose, target, xyz, sigma)
    assert list(np.flatnonzero(rb.inconsistent)) == [4, 5]  # nothing tells which of the two moved
    pose, target, xyz, sigma = _rigid_rows(targets=1)
    rb = rigid_body.check(pose, target, xyz, sigma)
    assert not rb.checked.any() and not rb.inconsistent.any() and rb.pairs == ()


def test_a_target_that_reads_wrongly_at_every_pose_is_condemned_by_its_pairs():
    # sweep 21B: every row of T1 off by 1-3 mm (a faulty reflector): its pairs' scatter grew with it, no row of
    # them stood out, and the rows the fit excluded were called "the model errs here"
    pose, target, xyz, sigma = _rigid_rows(n_poses=20, targets=3)
    rng = np.random.default_rng(1)
    mine = target == "T1"
    v = rng.normal(size=(mine.sum(), 3))
    xyz[mine] += v / np.linalg.norm(v, axis=1)[:, None] * rng.uniform(1e-3, 3e-3, mine.sum())[:, None]
    rb = rigid_body.check(pose, target, xyz, sigma)
    assert list(np.flatnonzero(rb.inconsistent)) == list(np.flatnonzero(mine))
    # an instrument noisier than declared scatters every pair alike: no target is singled out
    pose, target, xyz, sigma = _rigid_rows(n_poses=20, targets=3)
    xyz += rng.normal(0, 1e-4, xyz.shape)  # 10 times the declared 1e-5 m
    assert not rigid_body.check(pose, target, xyz, sigma).inconsistent.any()


def test_points_of_one_tracked_body_are_not_a_rigid_body_test():
    # virtual points of one tracked body (a mocap rigid body's markers): their distances are fixed by
    # construction, so the test cannot fail and must not clear a row (sweep 8, TIAGo's four markers)
    pose, target, xyz, sigma = _rigid_rows()
    assert rigid_body.check(pose, target, xyz, sigma).checked.all()  # points read one by one: a test
    rng = np.random.default_rng(4)
    local = rng.normal(0, 0.05, (3, 3))
    bodies = []
    for _ in range(12):  # each body's pose read with its error; its points placed exactly on it
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        bodies += list(local @ R.T + rng.normal(0, 1, 3))
    rb = rigid_body.check(pose, target, np.array(bodies), sigma)
    assert not rb.checked.any() and rb.pairs == ()


def test_rigid_body_check_keeps_a_rigidly_moved_pose():
    pose, target, xyz, sigma = _rigid_rows()
    xyz[pose == "4"] += [0.01, -0.02, 0.005]  # the whole body elsewhere: the robot's error, not the instrument's
    assert not rigid_body.check(pose, target, xyz, sigma).inconsistent.any()


def _sampled(rows, n, noise, rng):
    """Each row of ``rows`` (pose, target, xyz, sigma) read ``n`` times, with ``noise`` (m) per coordinate."""
    pose, target, xyz, sigma = (np.repeat(a, n, axis=0) for a in rows)
    return pose, target, xyz + rng.normal(0, noise, xyz.shape), sigma


def test_every_reading_of_a_pose_is_checked_and_a_stray_one_condemned():
    """Repeated readings: every one of them is checked against the other targets of its pose, and one that
    disagrees with its own repeats is condemned alone, even with a single target (which distances cannot
    check)."""
    rng = np.random.default_rng(1)
    pose, target, xyz, sigma = _sampled(_rigid_rows(), 3, 1e-5, rng)
    rb = rigid_body.check(pose, target, xyz, sigma)
    assert rb.checked.all() and not rb.inconsistent.any()
    xyz[22] += [0, 0, 0.002]  # pose 2, T1, its second reading: 2 mm off
    assert list(np.flatnonzero(rigid_body.check(pose, target, xyz, sigma).inconsistent)) == [22]
    pose, target, xyz, sigma = _sampled(_rigid_rows(targets=1), 3, 1e-5, rng)
    xyz[4] += [0.001, 0, 0]
    rb = rigid_body.check(pose, target, xyz, sigma)
    assert not rb.checked.any() and list(np.flatnonzero(rb.inconsistent)) == [4]
    pose, target, xyz, sigma = _sampled(_rigid_rows(targets=1), 2, 1e-5, rng)
    xyz[4] += [0.001, 0, 0]  # two readings that disagree: nothing tells which
    assert list(np.flatnonzero(rigid_body.check(pose, target, xyz, sigma).inconsistent)) == [4, 5]


def test_repeated_readings_judged_on_their_own_scatter_and_orientations():
    """Readings scattering 3x the declared sigma condemn none of them (the file's robust scale); a 6-DoF
    reading turned 0.5 deg from its repeats is condemned alone."""
    rng = np.random.default_rng(2)
    pose, target, xyz, sigma = _sampled(_rigid_rows(targets=1, n_poses=30), 4, 3e-5, rng)
    assert not rigid_body.check(pose, target, xyz, sigma).inconsistent.any()
    R0 = np.repeat(np.array([so3_exp(v) for v in rng.normal(0, 1, (30, 3))]), 4, axis=0)
    R = R0 @ np.array([so3_exp(v) for v in rng.normal(0, 1e-4, (120, 3))])
    assert not rigid_body.check(pose, target, xyz, sigma, R, 1e-4).inconsistent.any()
    R[9] = R[9] @ so3_exp([0, np.radians(0.5), 0])
    assert list(np.flatnonzero(rigid_body.check(pose, target, xyz, sigma, R, 1e-4).inconsistent)) == [9]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = tmp_path_factory.mktemp("val") / "set"
    simulate_set("aubo_i5", path, 30, 10, seed=5)
    return path


def _edited(base, tmp_path, edit_rows=None, cell_extra=""):
    d = tmp_path / "set"
    shutil.copytree(base, d)
    if edit_rows:
        lines = (d / "validation.csv").read_text().splitlines()
        header = lines[0].split(",")
        for i, delta in edit_rows.items():
            cells = lines[i - 1].split(",")
            for c, dv in zip("xyz", delta):
                k = header.index(c)
                cells[k] = f"{float(cells[k]) + dv:.6f}"
            lines[i - 1] = ",".join(cells)
        (d / "validation.csv").write_text("\n".join(lines) + "\n")
    if cell_extra:
        with open(d / "cell.toml", "a") as f:
            f.write(cell_extra)
    return load_set(d)


def test_validation_counts_every_row_and_classifies_the_flagged(base, tmp_path):
    # validation.csv rows 2-4 are pose 1's three targets (mm): one of them 30 mm off its body
    r = calibrate(_edited(base, tmp_path, {2: (30.0, 0, 0)}))
    assert [(o.row, o.kind) for o in r.validation_outliers] == [(2, INCONSISTENT)]
    v = r.rows["validation"]
    every = np.sqrt(np.mean(np.sum(v.after ** 2, axis=1))) * 1e3
    assert r.validation.after.rms_mm == pytest.approx(every) and r.validation.after.n == len(v)
    wo = r.validation_without_flagged
    assert wo.after.n == len(v) - 1 and wo.after.rms_mm < r.validation.after.rms_mm / 10
    # the verdict judges the model on the consistent rows, and says why
    assert r.status == "warning" and any("inconsistent measurements" in x for x in r.reasons)


def test_a_stray_repeated_reading_is_a_measurement_inconsistency(tmp_path):
    """With 3 readings of each target per pose, a stray first reading (8 mm off) is flagged and classified
    "measurement inconsistent"; its pose's other readings are not flagged."""
    simulate_set("aubo_i5", tmp_path / "s", 30, 10, seed=5, samples=3)
    path = tmp_path / "s" / "validation.csv"
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    assert lines[1].split(",")[header.index("sample")] == "1"
    cells = lines[1].split(",")
    cells[header.index("y")] = f"{float(cells[header.index('y')]) + 8.0:.6f}"
    lines[1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    r = calibrate(load_set(tmp_path / "s"))
    assert [(o.row, o.kind) for o in r.validation_outliers] == [(2, INCONSISTENT)]


def test_a_pose_off_as_a_rigid_body_is_the_models_error(base, tmp_path):
    # pose 2 (rows 5-7) moved 11 mm as a whole: the instrument saw a rigid body; the model errs there
    r = calibrate(_edited(base, tmp_path, {i: (8.0, 8.0, 0) for i in (5, 6, 7)}))
    assert {(o.row, o.kind) for o in r.validation_outliers} == {(i, MODEL_ERRS) for i in (5, 6, 7)}
    assert r.status == "failed"  # the every-row validation error is 10x the calibration's: not predicted


def test_flagged_rows_of_one_target_sets_rest_on_the_models_word(tmp_path):
    simulate_set("ur5", tmp_path / "s", 30, 10, seed=2)
    toml = (tmp_path / "s" / "cell.toml").read_text()
    rows = (tmp_path / "s" / "validation.csv").read_text().splitlines()
    keep = [rows[0]] + [r for r in rows[1:] if ",T1," in r]
    (tmp_path / "s" / "validation.csv").write_text("\n".join(keep) + "\n")
    cells = keep[1].split(",")
    k = keep[0].split(",").index("x")
    cells[k] = f"{float(cells[k]) + 20:.6f}"
    keep[1] = ",".join(cells)
    (tmp_path / "s" / "validation.csv").write_text("\n".join(keep) + "\n")
    assert "[targets]" in toml
    r = calibrate(load_set(tmp_path / "s"))
    assert [o.kind for o in r.validation_outliers] == [MODEL_WORD]


@pytest.mark.parametrize("extra, words", [
    ('\n[validation]\nframe = "refitted"\n', ["[validation] frame", "'same', 'refit'"]),
    ('\n[validation]\nframes = "refit"\n', ["[validation]", "frames", "frame"]),
])
def test_validation_section_is_strict(base, tmp_path, extra, words):
    with pytest.raises(InputError) as info:
        _edited(base, tmp_path, cell_extra=extra)
    assert all(w in str(info.value) for w in words) and "cell.toml" in str(info.value)


def test_validation_in_another_frame_is_refitted(base, tmp_path):
    """A validation file recorded in another instrument frame (0.5 m, 30 deg away): with frame = "refit" the
    figure measures the robot, as a same-frame validation does."""
    same = calibrate(load_set(base))
    d = tmp_path / "set"
    shutil.copytree(base, d)
    lines = (d / "validation.csv").read_text().splitlines()
    header = lines[0].split(",")
    ix = [header.index(c) for c in "xyz"]
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    for i in range(1, len(lines)):
        cells = lines[i].split(",")
        p = R @ np.array([float(cells[k]) for k in ix]) + [500.0, -200.0, 50.0]
        for k, v in zip(ix, p):
            cells[k] = f"{v:.6f}"
        lines[i] = ",".join(cells)
    (d / "validation.csv").write_text("\n".join(lines) + "\n")
    moved = calibrate(load_set(d))
    assert moved.validation.after.rms_mm > 100
    # sweep 14A: the failure said only "does not improve: 250 mm before, 250 after": now where to look
    assert moved.status == "failed" and any('[validation] frame = "refit" re-registers them' in x
                                            for x in moved.reasons), moved.reasons
    with open(d / "cell.toml", "a") as f:
        f.write('\n[validation]\nframe = "refit"\n')
    refit = calibrate(load_set(d))
    assert refit.validation_registration == {"frame": "refit", "targets": "same", "fitted_targets": []}
    assert refit.validation.after.rms_mm == pytest.approx(same.validation.after.rms_mm, rel=0.25)
    assert refit.validation.before.rms_mm < 10 * same.validation.before.rms_mm


def test_new_fields_round_trip(base, tmp_path):
    mset = _edited(base, tmp_path, {2: (30.0, 0, 0)}, '\n[validation]\nframe = "same"\ntargets = "same"\n')
    cal = calibrate(mset)
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text(result_json(cal))
    (out / "residuals.csv").write_text(residuals_csv(cal))
    back = read_result(out)
    assert back.to_json() == cal.to_json()
    assert back.validation_outliers[0].kind == INCONSISTENT and back.validation_without_flagged is not None


@pytest.mark.parametrize("rows, outcome", [(1, "refused"), (3, "warning"), (9, "ok")])
def test_a_validation_refit_on_few_rows_is_warned_or_refused(base, tmp_path, rows, outcome):
    # the frame re-registered on the validation rows absorbs their error when they are few (sweep 3: one pose,
    # 9 coordinates for 6 parameters, 0.013 mm "before" and "after", status ok)
    d = tmp_path / "set"
    shutil.copytree(base, d)
    lines = (d / "validation.csv").read_text().splitlines()
    (d / "validation.csv").write_text("\n".join(lines[:1 + rows]) + "\n")
    with open(d / "cell.toml", "a") as f:
        f.write('\n[validation]\nframe = "refit"\n')
    if outcome == "refused":
        with pytest.raises(InputError, match="1 rows \\(3 coordinates\\) cannot re-register the 6 parameters"):
            calibrate(load_set(d))
        return
    r = calibrate(load_set(d))
    warned = [x for x in r.reasons if "re-registered with 6 parameters" in x]
    assert bool(warned) == (outcome == "warning") and (r.status == "warning") == (outcome == "warning")


@pytest.mark.parametrize("rows, outcome", [(1, "refused"), (2, "warning"), (3, "ok")])
def test_a_new_validation_target_is_refitted_on_enough_of_its_own_rows(base, tmp_path, rows, outcome):
    # a validation target not in the calibration set gets its offset from its own rows: on one row it is fitted
    # exactly and that row's error is 0 (the refit rule counted every validation row)
    d = tmp_path / "set"
    shutil.copytree(base, d)
    text = (d / "cell.toml").read_text().replace("[targets]\n", "[targets]\nT9 = [0.0, 0.0, 60.0]\n")
    (d / "cell.toml").write_text(text)
    lines = (d / "validation.csv").read_text().splitlines()
    moved = [k for k, line in enumerate(lines) if ",T1," in line][:rows]
    for k in moved:
        lines[k] = lines[k].replace(",T1,", ",T9,")
    (d / "validation.csv").write_text("\n".join(lines) + "\n")
    if outcome == "refused":
        with pytest.raises(InputError, match="target 'T9''s 1 rows \\(3 coordinates\\) cannot re-register the 3"):
            calibrate(load_set(d))
        return
    r = calibrate(load_set(d))
    assert any("re-registered with 3 parameters on 6 coordinates" in x for x in r.reasons) == (outcome == "warning")


def test_targets_refit_on_a_validation_measuring_some_of_them(base, tmp_path):
    # targets = "refit" where validation.csv measures T1 and T2 only: T3 keeps the calibration's offset (it was
    # "refitted" on its 0 rows and refused, sweep 6)
    d = tmp_path / "set"
    shutil.copytree(base, d)
    lines = (d / "validation.csv").read_text().splitlines()
    (d / "validation.csv").write_text("\n".join(line for line in lines if ",T3," not in line) + "\n")
    with open(d / "cell.toml", "a") as f:
        f.write('\n[validation]\nframe = "refit"\ntargets = "refit"\n')
    r = calibrate(load_set(d))
    assert r.status == "ok" and r.validation.after.n == len(lines) - 1 - sum(",T3," in line for line in lines)


def test_the_coverage_test_is_the_binomial_distribution():
    from scipy.stats import binom

    from calib.workflows.verdict import _binomial_cdf

    for k, n in ((5, 10), (9, 10), (49, 62), (18, 41), (0, 3), (950, 1000), (3, 3)):
        assert _binomial_cdf(k, n, 0.95) == pytest.approx(binom.cdf(k, n, 0.95), rel=1e-9, abs=1e-300)


def test_the_coverage_test_counts_poses_not_rows():
    # sweep 9: 5 readings of 3 targets at 20 poses (300 rows sharing 20 poses' errors): 85-90 % inside warned in
    # a sixth of clean cells, the rows taken for 300 independent trials
    from calib.workflows.verdict import coverage_warning

    assert coverage_warning(0.88, 300, 20) is None
    assert coverage_warning(0.88, 300, 300) is not None
    assert "only 44% of the 41 validation errors" in coverage_warning(0.44, 41, 14)
    # the rows judged without those flagged as inconsistent measurements say so (sweep 24B)
    assert "of the 35 validation errors (the 6 flagged as inconsistent measurements left out)" in \
        coverage_warning(18 / 35, 35, 8, 6)


def test_a_validation_recorded_anew_is_failed_with_the_way_to_say_so(base, tmp_path):
    """sweep 16A: targets re-mounted 0.6-0.8 mm for the validation failed "does not predict" with no word of the
    re-registration that would have judged the robot (the hint came only for a frame 10 times farther off); with
    [validation] frame and targets "refit" the same rows judge the calibrated model."""
    n = len((base / "validation.csv").read_text().splitlines())
    moved = {i: (0.5, -0.4, 0.3) for i in range(2, n + 1)}  # every row: the instrument moved 0.7 mm
    r = calibrate(_edited(base, tmp_path, moved))
    assert r.status == "failed"
    assert 'if the validation rows were recorded anew (the instrument moved, the targets re-mounted), [validation] ' \
           'frame = "refit"' in r.reasons[0], r.reasons
    shutil.rmtree(tmp_path / "set")
    refit = calibrate(_edited(base, tmp_path, moved, '\n[validation]\nframe = "refit"\ntargets = "refit"\n'))
    assert refit.status != "failed" and refit.validation.after.rms_mm < 0.1, refit.reasons


def test_validation_rows_are_flagged_with_a_configuration_counted_once(tmp_path):
    """The validation rule scales by a median over configurations, as the fit's: 30 readings of one posture
    with errors of 0.001 sigma among 10 postures of unit-sigma errors and one of 8 sigma. Counted by rows, the
    repeats set the scale, 10 of 41 rows exceed 5 of its 'sigmas', more than outliers can be, and nothing was
    flagged; counted by configurations, the 8-sigma row alone."""
    from calib.measurements import Measurements
    from calib.workflows.identify import validation_outliers

    rng = np.random.default_rng(2)
    q = np.vstack([np.repeat(rng.uniform(-2, 2, (1, 6)), 30, axis=0), rng.uniform(-2, 2, (11, 6))])
    err = np.vstack([1e-3 * rng.normal(size=(30, 3)), np.clip(rng.normal(size=(10, 3)), -2, 2), [[8.0, 0, 0]]])
    m = len(q)
    meas = Measurements(tmp_path / "validation.csv", np.array([f"V{i}" for i in range(m)]), np.array(["T1"] * m), q,
                        np.zeros((m, 3)), np.full(m, 1e-5), np.arange(2, m + 2))
    flagged, note = validation_outliers(meas, 1e-5 * err, 5.0, np.ones(6, bool))
    assert np.flatnonzero(flagged).tolist() == [m - 1] and note is None


def _gross_validation(tmp_path, share, seed=11):
    """A 60-pose AUBO-i5 set whose validation.csv has ``share`` of its 150 rows moved 10-30 mm along x, y, z."""
    import csv

    simulate_set("aubo_i5", tmp_path / "s", 60, 50, seed=1)
    rows = list(csv.reader((tmp_path / "s" / "validation.csv").open()))
    head, body = rows[0], rows[1:]
    rng = np.random.default_rng(seed)
    for i in rng.choice(len(body), int(round(share * len(body))), replace=False):
        for c in "xyz":
            j = head.index(c)
            body[i][j] = f"{float(body[i][j]) + rng.choice([-1, 1]) * rng.uniform(10, 30):.6f}"
    with (tmp_path / "s" / "validation.csv").open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows([head] + body)
    return load_set(tmp_path / "s")


def test_the_predicted_bound_is_judged_without_the_rows_condemned_as_measurements(tmp_path):
    """sweep 24B: 27 of 150 validation rows 10-30 mm off, condemned as inconsistent measurements, counted
    against the predicted uncertainty: 'only 77 % inside, the predicted accuracy is optimistic'. Every row's
    share is still given; the verdict judges the others'."""
    r = calibrate(_gross_validation(tmp_path, 0.18))
    p = r.prediction
    condemned = [o for o in r.validation_outliers if o.kind == INCONSISTENT]
    assert len(condemned) == 27 and p["consistent_rows"] == 123 == p["validation_rows"] - 27
    assert p["validation_within_95"] < 0.85 < p["consistent_within_95"]
    assert p["consistent_actual_rms_mm"] < 0.05 < 1 < p["validation_actual_rms_mm"]
    assert not any("inside the predicted 95 % bound" in x for x in r.reasons), r.reasons
    from calib.report.page import prediction_text

    assert (f"without the 27 rows flagged as inconsistent measurements: {p['consistent_actual_rms_mm']:.4g} mm RMS"
            in prediction_text(r))


def test_validation_flags_given_up_are_said(tmp_path):
    """sweep 24B: 38 of 150 validation rows off, more than the outlier rule's share: none flagged and nothing
    said of why (the validation failed as if the model did not predict the robot)."""
    r = calibrate(_gross_validation(tmp_path, 0.25))
    assert r.validation_outliers == ()
    assert any("validation.csv: 38 of 150 rows lie beyond 5 robust sigmas of the validation errors, more than "
               "outliers can be (20%): none is flagged" in n for n in r.notes), r.notes


def test_a_validation_configuration_read_wrongly_many_times_is_flagged():
    """sweep 24D: one validation posture of 11 read 30 times 2 mm off (30 of 41 rows): the outlier share was
    counted by rows, 'more than outliers can be', none flagged; counted by configurations it is 1 of 11."""
    from pathlib import Path

    from calib.measurements import Measurements
    from calib.workflows.identify import validation_outliers

    rng = np.random.default_rng(3)
    q = np.vstack([np.repeat(rng.uniform(-2, 2, (1, 6)), 30, axis=0), rng.uniform(-2, 2, (10, 6))])
    err = np.vstack([np.tile([200.0, 200.0, 0.0], (30, 1)) + rng.normal(size=(30, 3)),
                     np.clip(rng.normal(size=(10, 3)), -2, 2)])
    m = len(q)
    meas = Measurements(Path("validation.csv"), np.array([f"V{i}" for i in range(m)]), np.array(["T1"] * m), q,
                        np.zeros((m, 3)), np.full(m, 1e-5), np.arange(2, m + 2))
    flagged, note = validation_outliers(meas, 1e-5 * err, 5.0, np.ones(6, bool))
    assert np.flatnonzero(flagged).tolist() == list(range(30)) and note is None


@pytest.mark.parametrize("samples", [1, 3])
def test_the_readings_own_noise_without_a_model(samples):
    # three targets on a tool at 200 random poses read with noise 5 times the declared sigma: the distances
    # between them (one reading each) or a target's repeated readings (three) say 5; one target read once per
    # pose holds neither: None
    from scipy.spatial.transform import Rotation

    from calib.rigid_body import noise_ratio

    rng = np.random.default_rng(3)
    tool = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.08], [0.0, 0.06, 0.07]])
    R, p = Rotation.random(200, random_state=4).as_matrix(), rng.uniform(-1, 1, (200, 3))
    exact = np.einsum("kab,tb->kta", R, tool) + p[:, None]  # (poses, targets, 3)
    xyz = np.repeat(exact.reshape(-1, 3), samples, axis=0)
    pose = np.repeat(np.arange(200), 3 * samples).astype(str)
    target = np.tile(np.repeat(["T1", "T2", "T3"], samples), 200)
    sigma = np.full(len(xyz), 1e-5)
    assert noise_ratio(pose, target, xyz + 5e-5 * rng.standard_normal(xyz.shape), sigma) == pytest.approx(5, rel=0.15)
    assert noise_ratio(pose[::3 * samples], target[::3 * samples], xyz[::3 * samples], sigma[::3 * samples]) is None
