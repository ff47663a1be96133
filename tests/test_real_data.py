"""Identification on real robots measured by others (../shared/datasets); skipped when absent.

Every asserted figure is labelled: **published** (the source's own figure, with where it is stated; asserted to
the precision it was published with) or **regression pin** (our own number, to a few micrometres of numerical
slack, so that a change in the model or the solver shows up as a changed number). Figures are over every row
of the file (validation included) unless the test says otherwise; the defaults (model selection on) are used
unless ``select="none"`` is named.
"""

import csv

import numpy as np
import pytest

from calib.errors import InputError
from calib.measurements import load_set
from calib.result import INCONSISTENT, MODEL_WORD
from calib.robots.predict import predict_positions
from calib.workflows.identify import calibrate
from real_sets import irb120_set, tiago_set, ur5_set

SLACK = 0.005  # mm, for regression pins


def _rms_of(model, meas, target=None):
    keep = np.ones(len(meas), bool) if target is None else meas.target == target
    p = predict_positions(model, meas.q[keep], meas.target[keep])
    return float(np.sqrt(np.mean(np.sum((p - meas.xyz[keep]) ** 2, axis=1)))) * 1e3


@pytest.fixture(scope="module")
def irb120(tmp_path_factory):
    return load_set(irb120_set(tmp_path_factory.mktemp("irb") / "set"))


def test_irb120_registration_matches_published_nominal_error(irb120):
    r = calibrate(irb120, level="registration", keep_outliers=True)
    # no calibration, the nominal model's 5.3 mm at 0.05 mm: a warning saying so (sweep 8: "ok, the fit explains
    # the data")
    assert r.status == "warning" and any("registration only" in x for x in r.reasons)
    # published (Wu 2015's repository): nominal + best rigid registration, RMS 5.33 mm, max 11.85 mm, 108 points
    assert r.calibration.after.rms_mm == pytest.approx(5.33, abs=0.005)  # published
    assert r.calibration.after.max_mm == pytest.approx(11.85, abs=0.005)  # published


@pytest.mark.parametrize("select, val_after, estimated", [("auto", 0.2405, 32), ("none", 0.2394, 33)])
def test_irb120_geometric_on_test_set_1(irb120, select, val_after, estimated):
    # the source's redundant kinematic fit: 0.36 mm RMS on test set 1 (published, Wu 2015's repository)
    r = calibrate(irb120, level="geometric", select=select)
    assert r.validation.after.rms_mm < 0.36  # published figure, beaten
    assert r.validation.after.rms_mm == pytest.approx(val_after, abs=SLACK)  # regression pin
    assert r.validation.before.rms_mm == pytest.approx(3.927, abs=SLACK)  # regression pin
    assert r.calibration.after.rms_mm == pytest.approx(0.213, abs=SLACK)  # regression pin
    assert any("P4" in n for n in r.notes)  # test set 1's own point, fitted alone
    assert r.validation_registration["fitted_targets"] == ["P4"]  # and said where the registration is stated
    # and kept in the calibrated model: predict re-predicts test set 1 to the validation figure (sweep 9)
    v = irb120.validation
    got = predict_positions(r.model, v.q, list(v.target))
    assert np.sqrt(np.mean(np.sum((got - v.xyz) ** 2, axis=1))) * 1e3 == pytest.approx(r.validation.after.rms_mm,
                                                                                       abs=1e-6)
    assert r.identifiability.rank == 33  # regression pin: 33 identifiable, whatever the selection then fixes
    assert sum(p.status == "estimated" for p in r.parameters) == estimated  # regression pin: selection fixes one
    assert dict(r.identifiability.unidentifiable)["j1.theta"] == "not separable from base.rz"


def test_ur5_pose_18_is_flagged_without_being_named(tmp_path):
    # all 27 poses (no hold-out), positions and 6-DoF orientations; SOURCE.md: pose 18 is a gross outlier
    s = load_set(ur5_set(tmp_path / "all", every=None))
    r = calibrate(s, level="geometric")
    assert {o.pose for o in r.outliers} == {"18"}
    assert len(r.outliers) == int(np.sum(s.calibration.pose == "18"))
    assert {o.kind for o in r.outliers} == {INCONSISTENT}  # 590 mm and 76 deg: no robot model errs so far
    # published (the course's repository): nominal DH + 9-parameter registration, RMS 1.40, mean 1.28 mm, 26 poses
    assert r.calibration.before.rms_mm == pytest.approx(1.40, abs=0.005)  # published
    assert r.calibration.before.mean_mm == pytest.approx(1.28, abs=0.005)  # published
    assert r.calibration.after.rms_mm == pytest.approx(0.193, abs=SLACK)  # regression pin
    assert r.identifiability.rank == 30  # regression pin: the orientations make 30 identifiable (27 with positions)
    assert r.orientation["calibration"].after.rms_deg < r.orientation["calibration"].before.rms_deg
    # the probe's rotation as the calibrated model holds it (sweep 8: the table gave its increments, 0 +- 0.02 deg)
    rows = {p.name: p.estimate for p in r.parameters}
    np.testing.assert_allclose([rows[f"T.r{c}"] for c in "xyz"], r.model.targets["T"][3:], atol=1e-9)


@pytest.mark.parametrize("section", ['frame = "refit"', 'targets = "refit"'])
def test_ur5_validation_refit_keeps_the_gross_error_out(tmp_path, section):
    """sweep 16A: re-registered on the validation rows by plain least squares, the frame (or the probe's offset)
    followed pose 18, 591 mm off: 143 / 209 mm RMS, failed, and pose 18 no longer flagged. Robustly: flagged,
    measurement inconsistent, and the other rows judged."""
    folder = ur5_set(tmp_path / "split")
    with open(folder / "cell.toml", "a") as f:
        f.write(f"[validation]\n{section}\n")
    r = calibrate(load_set(folder), level="geometric")
    assert {o.pose for o in r.validation_outliers} == {"18"} and {o.kind for o in r.validation_outliers} == {
        INCONSISTENT}
    assert r.status == "warning", r.reasons
    assert r.validation_without_flagged.after.rms_mm < 0.5  # re-registered: no larger than in the same frame
    assert r.validation_without_flagged.after.rms_mm == pytest.approx(
        0.2989 if "frame" in section else 0.3269, abs=SLACK)  # regression pins


def test_ur5_terminal_summary_gives_the_orientations_without_the_flagged_rows(tmp_path, capsys):
    from calib.cli import main

    folder = ur5_set(tmp_path / "split")
    capsys.readouterr()
    # calib info checks the validation rows on their own: their 10 poses register alone to 108 mm (the
    # calibration rows to 1.4), which is no misreading and says nothing
    assert main(["info", str(folder)]) == 0
    assert "warning" not in capsys.readouterr().out
    assert main(["identify", str(folder), "--out", str(tmp_path / "cal"), "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[:4] for line in out if line.startswith("  without flagged")] == [
        ["without", "flagged", "before", "1.4476"], ["without", "flagged", "after", "0.3588"],
        ["without", "flagged", "deg", "before"], ["without", "flagged", "deg", "after"]]  # regression pins
    assert out[0].startswith("level geometric: 30 parameters estimated (condition number")


def test_ur5_held_out_poses(tmp_path):
    # every third pose held out; pose 18 falls in the validation file: flagged there, and counted
    s = load_set(ur5_set(tmp_path / "split"))
    r = calibrate(s, level="geometric")
    assert {o.pose for o in r.validation_outliers} == {"18"}
    assert {o.kind for o in r.validation_outliers} == {INCONSISTENT}
    assert r.validation.after.rms_mm == pytest.approx(226.211, abs=SLACK)  # regression pin: every row
    assert r.validation_without_flagged.before.rms_mm == pytest.approx(1.448, abs=SLACK)  # regression pin
    assert r.validation_without_flagged.after.rms_mm == pytest.approx(0.359, abs=SLACK)  # regression pin
    assert r.status == "warning" and any("inconsistent measurements" in x for x in r.reasons)
    # the orientations too (sweep 12A: only the every-row 29.2 deg was given, pose 18's)
    angles = r.orientation["validation_without_flagged"]
    assert angles.after.n == r.validation_without_flagged.after.n == 35
    assert angles.after.rms_deg < 0.1 < 20 < r.orientation["validation"].after.rms_deg  # regression pin: 0.054
    from calib.report.page import improvement_text, verdict

    factor = verdict(r.headline, "validation", r.instrument["sigma_mm"], None, r.validation_without_flagged)[0]
    assert improvement_text(r, factor) == "1.00x better (validation, every row); 4.03x better without the flagged rows"
    # judged without pose 18's 6 rows, condemned as inconsistent measurements (sweep 24B: they counted)
    p = r.prediction
    assert p["consistent_rows"] == 35 and p["consistent_within_95"] > p["validation_within_95"]
    # regression pin: 24 of those 35 errors inside the predicted 95 % bound, the robot's joint jitter allowed for
    # (0.009 deg per joint; before, 18 of 35 and said: sweep 8); 5 of their 8 configurations, a share a correct
    # uncertainty gives with p = 0.006, above COVERAGE_P: not said
    assert p["consistent_within_95"] == pytest.approx(24 / 35)
    assert r.statistics["pose_noise"]["joints_deg"] == pytest.approx(0.00898, abs=5e-5)  # regression pin
    assert not any("inside the predicted 95 % bound" in x for x in r.reasons), r.reasons


@pytest.fixture(scope="module")
def tiago(tmp_path_factory):
    return load_set(tiago_set(tmp_path_factory.mktemp("tiago") / "set"))


@pytest.mark.parametrize("level, select, cal_m1, val_m1, val_all", [
    ("registration", "auto", 3.528, 4.970, 6.388),
    ("offsets", "auto", 2.916, 4.116, 4.845),
    ("geometric", "auto", 2.383, 5.178, 6.301),
    ("geometric", "none", 1.842, 3.609, 4.201),
    ("compliance", "auto", 1.367, 3.196, 3.550),
])
def test_tiago_four_markers_other_day(tiago, level, select, cal_m1, val_m1, val_all):
    # all four markers as four targets; FIGAROH runs this configuration too (4.35 mm on all points, issue 13)
    cal = calibrate(tiago, level=level, select=select)
    assert _rms_of(cal.model, tiago.calibration, "M1") == pytest.approx(cal_m1, abs=SLACK)  # regression pin
    assert _rms_of(cal.model, tiago.validation, "M1") == pytest.approx(val_m1, abs=SLACK)  # regression pin
    assert cal.validation.after.rms_mm == pytest.approx(val_all, abs=SLACK)  # regression pin: every row
    # the four markers are virtual points of one tracked body (their distances fixed to 0.002 mm): the
    # rigid-body test cannot fail on them and clears no row (sweep 8: "the model errs here")
    assert {o.kind for o in cal.outliers + cal.validation_outliers} <= {MODEL_WORD}


@pytest.mark.parametrize("level, select, cal_m1, val_m1, published", [
    ("registration", "auto", 3.368, 4.875, (3.37, 4.87)),  # base + marker, 9 parameters
    ("offsets", "auto", 2.876, 4.229, (2.88, 4.23)),  # joint offsets + base + marker, 14
    ("geometric", "auto", 1.974, 4.677, None),  # the source: 1.64 / 3.07 with 31 parameters
    ("geometric", "none", 1.591, 4.172, None),
    ("compliance", "none", 1.184, 3.623, None),
])
def test_tiago_point_1_alone_the_published_protocol(tmp_path, level, select, cal_m1, val_m1, published):
    # the source fits point 1 alone (train 2021-11-30, validate 2021-11-26, every row of point 1)
    s = load_set(tiago_set(tmp_path / "m1", points=(1,)))
    cal = calibrate(s, level=level, select=select)
    train, val = _rms_of(cal.model, s.calibration, "M1"), _rms_of(cal.model, s.validation, "M1")
    assert train == pytest.approx(cal_m1, abs=SLACK)  # regression pin
    assert val == pytest.approx(val_m1, abs=SLACK)  # regression pin
    assert cal.validation.after.rms_mm == pytest.approx(val, abs=1e-6)  # point 1 only: the headline is every row
    if published:
        assert (train, val) == pytest.approx(published, abs=0.01)  # published: TIAGo SOURCE.md (FIGAROH)
    if level == "geometric" and select == "none":
        assert cal.identifiability.rank == 33  # regression pin


def test_tiago_point_1_with_arm_7_axis_tilt_held_gives_the_published_figure(tmp_path):
    # the source's 31-parameter model leaves out arm 7's axis tilt (here arm_7_joint.roll, the turn of its
    # placement about its own x axis): held at nominal by a tight [priors] entry, without model selection, the
    # fit gives its 1.64 / 3.07. (A choice made by looking at the validation rows: a check of the model, no default.)
    folder = tiago_set(tmp_path / "m1", points=(1,))
    with open(folder / "cell.toml", "a") as f:
        f.write('[priors]\n"arm_7_joint.roll" = { sigma = 1e-9 }\n')
    s = load_set(folder)
    cal = calibrate(s, level="geometric", select="none")
    assert _rms_of(cal.model, s.calibration, "M1") == pytest.approx(1.64, abs=0.005)  # published: TIAGo SOURCE.md (FIGAROH)
    assert _rms_of(cal.model, s.validation, "M1") == pytest.approx(3.079, abs=SLACK)  # regression pin (3.07 published)


def test_tiago_validation_refit_frame_and_targets(tmp_path):
    # [validation] frame / targets = "refit": another day's world frame and marker placement re-registered on
    # the validation rows, kinematics held fixed (FIGAROH's re-registered metric)
    folder = tiago_set(tmp_path / "m1", points=(1,))
    figures = {}
    for frame, targets in (("same", "same"), ("refit", "same"), ("refit", "refit")):
        text = (folder / "cell.toml").read_text().split("[validation]")[0]
        (folder / "cell.toml").write_text(text + f'[validation]\nframe = "{frame}"\ntargets = "{targets}"\n')
        r = calibrate(load_set(folder), level="geometric", select="none")
        assert r.validation_registration == {"frame": frame, "targets": targets, "fitted_targets": []}
        figures[frame, targets] = r.validation.after.rms_mm
    # re-registering can only lower the validation rows' error (more parameters fitted to them)
    assert figures["refit", "refit"] <= figures["refit", "same"] <= figures["same", "same"] + 1e-9
    assert figures["same", "same"] == pytest.approx(4.172, abs=SLACK)  # regression pin
    # the re-registration robust (sweep 16A), the rows its own fit flags left out of it: 3.813 / 3.515 with every
    # row in a least-squares re-registration
    assert figures["refit", "same"] == pytest.approx(3.850, abs=SLACK)  # regression pin
    assert figures["refit", "refit"] == pytest.approx(3.635, abs=SLACK)  # regression pin


# ---------------------------------------------------------------- verdicts on real data, valid and broken

import catalogue  # noqa: E402


@pytest.mark.parametrize("build, select, status, words", [
    # j5's zero +-0.98 mrad from 36 poses once the error a pose's three points share is allowed for (1.29, a
    # warning, when every row counted as independent), sigma_hat 2.6: regression pin
    (irb120_set, "auto", "ok", None),
    (lambda out: ur5_set(out, every=None), "auto", "warning", "times the instrument's declared sigma"),  # 4.8
    (lambda out: tiago_set(out, points=(1,)), "none", "warning", "poorly determined"),  # arm 7's tilt, barely seen
])
def test_valid_real_sets_are_not_failed(tmp_path, build, select, status, words):
    r = calibrate(load_set(build(tmp_path / "set")), level="geometric", select=select)
    assert r.status == status and (words is None or any(words in reason for reason in r.reasons)), r.reasons


def test_tiago_default_calibration_fails_at_the_validation_poses_it_was_not_trained_on(tmp_path):
    # 37 of the 62 postures of 2021-11-26 repeat postures of 2021-11-30 (joints within 0.007 deg): there the
    # validation measures repeatability. The verdict judges the other 25: with the default model selection the
    # calibrated model is worse there than the nominal one (sweep 8; the every-row figure hid it)
    r = calibrate(load_set(tiago_set(tmp_path / "set", points=(1,))), level="geometric")
    assert r.status == "failed", r.reasons
    assert any("does not improve at the 25 validation poses that are not calibration poses: 6.011 mm RMS before, "
               "6.647 mm after" in x for x in r.reasons), r.reasons  # regression pin
    # sweep 22A: the failure rests on two rows the model flags (B001, B005, 21 and 19 mm): said beside it, and they
    # still count (they are flagged on the model's word only: one target per pose, no model-free test)
    assert "(without its 2 flagged rows, which count: 5.183 -> 3.584 mm)" in r.reasons[0]  # regression pin
    assert r.validation.after.rms_mm == pytest.approx(4.677, abs=SLACK)  # the headline counts every row
    # the failure first, then the warnings that help read it (sweep 14A: a failed status dropped them)
    assert "does not improve" in r.reasons[0] and any(x.startswith("poorly determined") for x in r.reasons[1:])


@pytest.mark.parametrize("name, edit, diagnosis", [
    ("radians under deg", catalogue._map_q(lambda q: [np.radians(v) for v in q]), "look like radians"),
    ("inches under mm", catalogue._map_xyz(lambda x: x / 25.4), "look like inches"),
    ("q2 and q3 swapped", catalogue._swap_q(2, 3), "q2 and q3 look swapped"),
    ("q2 reversed", catalogue._map_q(lambda q: [-v if k == 1 else v for k, v in enumerate(q)]), "q2 looks reversed"),
    ("q5 reversed", catalogue._map_q(lambda q: [-v if k == 4 else v for k, v in enumerate(q)]), "q5 looks reversed"),
    ("shuffled", catalogue._shuffle_poses, "none of the usual mistakes"),
])
def test_broken_irb120_sets_fail_with_the_right_diagnosis(tmp_path, name, edit, diagnosis):
    folder = irb120_set(tmp_path / "set")
    catalogue._rows("poses.csv", edit)(folder, tmp_path)
    r = calibrate(load_set(folder), level="geometric")
    assert r.status == "failed" and diagnosis in r.reasons[0], r.reasons
    # one misreading named: others that register ten times worse than it are no explanation (sweep 15B: radians
    # as degrees, 0.31 mm, was followed by "25.4 times too large", 23 mm)
    assert sum("read that way" in x for x in r.reasons) <= 1, r.reasons


def test_ur5_joints_in_degrees_under_rad_are_named_by_the_reader(tmp_path):
    # 90 "rad" is beyond the UR5's +-2 turns: the reader stops there, and says what the values look like
    folder = ur5_set(tmp_path / "set", six_dof=False, every=None)
    catalogue._rows("poses.csv", catalogue._map_q(lambda q: [np.degrees(v) for v in q]))(folder, tmp_path)
    with pytest.raises(InputError, match="look like degrees"):
        load_set(folder)


def _drop_orientations(path):
    rows = list(csv.reader(open(path, newline="")))
    keep = [i for i, c in enumerate(rows[0]) if c not in ("qw", "qx", "qy", "qz")]
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([[r[i] for i in keep] for r in rows])


@pytest.mark.parametrize("plain", ["validation.csv", "poses.csv"])
def test_ur5_six_dof_and_position_only_files_mixed(tmp_path, plain):
    # a 6-DoF calibration checked with a reflector's positions, and the reverse: positions compared where both
    # files have them, orientations only where the fit had them; residuals.csv says nan where a file has none
    from calib.result import read_residuals, residuals_csv

    folder = ur5_set(tmp_path / "set")
    _drop_orientations(folder / plain)
    r = calibrate(load_set(folder), level="geometric")
    six = plain == "validation.csv"
    assert set(r.orientation or {}) == ({"calibration"} if six else set())
    assert any("orientations were not used" in n for n in r.notes) == (not six)
    (tmp_path / "residuals.csv").write_text(residuals_csv(r))
    back = read_residuals(tmp_path / "residuals.csv")
    assert back["validation"].angle_after is None
    assert (back["calibration"].angle_after is not None) == six
    assert r.validation_without_flagged.after.rms_mm < 0.5  # the positions still compared: 0.36-0.43 mm


def test_design_from_a_six_dof_set_counts_its_positions(tmp_path):
    # a design is of position measurements: the 6-DoF probe's rows count by their positions, as the same
    # recording imported without orientations (it crashed on the orientations, sweep 3)
    from calib.workflows.design import design

    six = design(str(ur5_set(tmp_path / "six")), 10, n_candidates=300).result["measured"]
    plain = design(str(ur5_set(tmp_path / "plain", six_dof=False)), 10, n_candidates=300).result["measured"]
    assert six["n_rows"] == plain["n_rows"] > 0
    assert six["D"] == pytest.approx(plain["D"], rel=1e-9)


def test_design_from_a_real_set_registers_its_measured_targets(tmp_path):
    # sweep 13A: the UR5 probe (370 mm from its [0, 0, 0] placeholder) was registered by the closed-form start
    # alone, 55.6 mm RMS off (the dataset's nominal model: 1.40 mm, SOURCE.md); the IRB 120's validation-only P4
    # was designed for as a fourth target at the flange origin (D 3006 against 1670 without it)
    from calib.workflows.design import load_design_cell

    ur5 = load_design_cell(str(ur5_set(tmp_path / "ur5")))
    assert "(1.409 mm RMS with the nominal kinematics)" in ur5.frame  # regression pin (published: 1.40 mm)
    assert ur5.model.targets["T"][2] == pytest.approx(0.369, abs=0.005)  # m: the probe's offset, regression pin
    irb = load_design_cell(str(irb120_set(tmp_path / "irb")))
    assert list(irb.model.targets) == ["P1", "P2", "P3"] and set(irb.targets_from.values()) == {"registered"}


def test_ur5_quaternions_in_another_order_are_named_by_the_diagnosis(tmp_path):
    # x,y,z,w written under the qw,qx,qy,qz header: the positions still fit, the orientations do not; the
    # diagnosis names the orientations (sweep 3: "is this the robot's data and model?")
    folder = ur5_set(tmp_path / "set")
    for name in ("poses.csv", "validation.csv"):
        rows = list(csv.reader(open(folder / name, newline="")))
        k = [rows[0].index(c) for c in ("qw", "qx", "qy", "qz")]
        for r in rows[1:]:
            q = [r[i] for i in k]
            for i, v in zip(k, q[1:] + q[:1]):
                r[i] = v
        with open(folder / name, "w", newline="") as f:
            csv.writer(f).writerows(rows)
    r = calibrate(load_set(folder), level="geometric")
    assert r.status == "failed" and "the orientations do not" in r.reasons[0], r.reasons


@pytest.mark.parametrize("six_dof", [True, False])
def test_ur5_offsets_level_is_judged_on_its_positions_with_or_without_orientations(tmp_path, six_dof):
    # sweep 8: the same 0.95 mm position residual was a warning with the probe's orientations (which fit well and
    # diluted sigma_hat to 26.8) and failed without them (37.5)
    r = calibrate(load_set(ur5_set(tmp_path / "u", six_dof=six_dof)), level="offsets")
    assert r.status == "failed" and any("this robot's errors are more than its zeros" in x for x in r.reasons)


def test_ur5_offsets_level_diagnosis_leaves_out_the_rows_the_fit_excluded(tmp_path):
    # sweep 31B: with every fourth pose held out, pose 18's six gross rows are calibration rows, excluded by the
    # fit; the diagnosis fitted every row with them, found no geometric fit explaining the data (and said "as
    # given, the nominal model registers to 112 mm") where one leaves 6.76 times the sigma
    r = calibrate(load_set(ur5_set(tmp_path / "u", six_dof=False, every=4)), level="offsets")
    assert r.status == "failed" and len(r.outliers) == 6
    assert ("a geometric fit (link lengths and twists too; every row but the 6 the fit excluded, the positions "
            "only) leaves 6.76 times the declared sigma") in r.reasons[0], r.reasons  # regression pin


def test_predicting_a_validation_only_target_says_its_offset_is_not_in_the_covariance(tmp_path, capsys):
    # sweep 11: P4, fitted on test set 1 and now in model.toml, had a sigma leaving out its own offset's
    # uncertainty (0.096 mm, below P1's 0.103 at the same joints), without a word
    from calib.cli import main

    folder = irb120_set(tmp_path / "set")
    assert main(["identify", str(folder), "--out", str(tmp_path / "cal"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["predict", str(tmp_path / "cal" / "model.toml"), str(folder / "validation.csv"), "--out",
                 str(tmp_path / "p.csv")]) == 0
    assert "the covariance has no offset of target P4" in capsys.readouterr().err


def test_an_iso_program_for_tiagos_redundant_arm_is_found(tmp_path):
    # sweep 11: P5 of a 0.2 m cube was declared out of reach after 9 seeds; 25 of 300 random seeds reach it
    from calib.cli import main

    folder = tiago_set(tmp_path / "set")
    assert main(["identify", str(folder), "--out", str(tmp_path / "cal"), "--quiet"]) in (0, 3)
    assert main(["iso-program", str(tmp_path / "cal" / "model.toml"), "--cube-center", "0.6,0.0,0.8", "--cube-size",
                 "0.2", "--out", str(tmp_path / "prog")]) == 0
