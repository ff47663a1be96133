"""Identification on real robots measured by others (../shared/datasets); skipped when absent.

Each test asserts the figure the toolkit reaches (to a few micrometres of numerical slack), next to the
published reference, so that a change in the model or the solver shows up as a changed number.
"""

import numpy as np
import pytest

from calib.errors import InputError

from calib.workflows.identify import calibrate
from calib.measurements import load_set
from calib.robots.predict import predict_positions
from real_sets import irb120_set, tiago_set, ur5_set

SLACK = 0.005  # mm


def _rms_of(model, meas, target=None):
    keep = np.ones(len(meas), bool) if target is None else meas.target == target
    p = predict_positions(model, meas.q[keep], meas.target[keep])
    return float(np.sqrt(np.mean(np.sum((p - meas.xyz[keep]) ** 2, axis=1)))) * 1e3


@pytest.fixture(scope="module")
def irb120(tmp_path_factory):
    return load_set(irb120_set(tmp_path_factory.mktemp("irb") / "set"))


def test_irb120_registration_matches_published_nominal_error(irb120):
    r = calibrate(irb120, level="registration", keep_outliers=True)
    # published: nominal + best rigid registration, RMS 5.33 mm, max 11.85 mm on the 108 points
    assert r.calibration.after.rms_mm == pytest.approx(5.330, abs=SLACK)
    assert r.calibration.after.max_mm == pytest.approx(11.845, abs=SLACK)


def test_irb120_geometric_beats_published_kinematic_fit_on_test_set_1(irb120):
    cal = calibrate(irb120, level="geometric")
    r = cal
    # published: a redundant kinematic fit on 26 configurations, 0.36 mm RMS on the other 10
    assert r.validation.after.rms_mm == pytest.approx(0.239, abs=SLACK)
    assert r.validation.before.rms_mm == pytest.approx(3.927, abs=SLACK)
    assert r.calibration.after.rms_mm == pytest.approx(0.213, abs=SLACK)
    assert any("P4" in n for n in r.notes)  # test set 1's own point, fitted alone
    assert r.identifiability.rank == 33
    reasons = dict(r.identifiability.unidentifiable)
    assert reasons["j1.theta"] == "not separable from base.rz"


def test_ur5_pose_18_is_flagged_without_being_named(tmp_path):
    # all 27 poses (no hold-out), positions and 6-DoF orientations
    s = load_set(ur5_set(tmp_path / "all", every=None))
    r = calibrate(s, level="geometric")
    assert {o.pose for o in r.outliers} == {"18"}
    assert len(r.outliers) == int(np.sum(s.calibration.pose == "18"))
    # published: nominal DH + 9-parameter registration, RMS 1.40 mm, mean 1.28 mm over 26 poses
    assert r.calibration.before.rms_mm == pytest.approx(1.404, abs=SLACK)
    assert r.calibration.before.mean_mm == pytest.approx(1.281, abs=SLACK)
    assert r.calibration.after.rms_mm == pytest.approx(0.193, abs=SLACK)
    assert r.identifiability.rank == 30  # the orientations make 30 parameters identifiable (27 with positions)


def test_ur5_held_out_poses(tmp_path):
    # every third pose held out; pose 18 falls in the validation file and is flagged there
    s = load_set(ur5_set(tmp_path / "split"))
    r = calibrate(s, level="geometric")
    assert {o.pose for o in r.validation_outliers} == {"18"}
    assert r.validation.before.rms_mm == pytest.approx(1.448, abs=SLACK)
    assert r.validation.after.rms_mm == pytest.approx(0.359, abs=SLACK)


@pytest.fixture(scope="module")
def tiago(tmp_path_factory):
    return load_set(tiago_set(tmp_path_factory.mktemp("tiago") / "set"))


@pytest.mark.parametrize("level, cal_m1, val_m1, val_all", [
    ("registration", 3.528, 4.970, 6.239),   # published (point 1): 3.37 / 4.87
    ("offsets", 2.916, 4.116, 4.613),        # published: 2.88 / 4.23
    ("geometric", 1.842, 3.609, 3.767),      # published (31 parameters): 1.64 / 3.07
])
def test_tiago_other_day_validation(tiago, level, cal_m1, val_m1, val_all):
    # val_m1: every validation row of point 1; val_all: the result.json figure (all points, outliers excluded)
    cal = calibrate(tiago, level=level)
    assert _rms_of(cal.model, tiago.calibration, "M1") == pytest.approx(cal_m1, abs=SLACK)
    assert _rms_of(cal.model, tiago.validation, "M1") == pytest.approx(val_m1, abs=SLACK)
    assert cal.validation.after.rms_mm == pytest.approx(val_all, abs=SLACK)


@pytest.mark.parametrize("level, cal_m1, val_m1", [
    ("registration", 3.368, 4.875),  # published: 3.37 / 4.87 (base + marker, 9 parameters)
    ("offsets", 2.876, 4.229),       # published: 2.88 / 4.23 (joint offsets + base + marker, 14)
    ("geometric", 1.591, 4.172),     # published: 1.64 / 3.07 with 31 of the 33 identifiable parameters
])
def test_tiago_point_1_alone_reproduces_the_published_protocol(tmp_path, level, cal_m1, val_m1):
    # the source fits point 1 alone: its registration and offsets figures are matched to 0.01 mm. At the
    # geometric level point 1 identifies 33 parameters (with the placements' rotations as local turns; as
    # increments of the URDF rpy, three placements at pitch = -90 deg lost 2 of them); the source keeps 31,
    # leaving out the tilt of arm 7's axis that 37 poses barely see, which happens to validate better
    s = load_set(tiago_set(tmp_path / "m1", points=(1,)))
    cal = calibrate(s, level=level)
    assert _rms_of(cal.model, s.calibration, "M1") == pytest.approx(cal_m1, abs=SLACK)
    assert _rms_of(cal.model, s.validation, "M1") == pytest.approx(val_m1, abs=SLACK)
    if level == "geometric":
        assert cal.identifiability.rank == 33


def test_tiago_point_1_with_arm_7_axis_tilt_held_gives_the_published_figure(tmp_path):
    # the source's 31-parameter model leaves out arm 7's axis tilt (here arm_7_joint.roll, the turn of its
    # placement about its own x axis): held at nominal by a tight [priors] entry, the fit gives its 1.64 / 3.07
    folder = tiago_set(tmp_path / "m1", points=(1,))
    with open(folder / "cell.toml", "a") as f:
        f.write('[priors]\n"arm_7_joint.roll" = { sigma = 1e-9 }\n')
    s = load_set(folder)
    cal = calibrate(s, level="geometric")
    assert _rms_of(cal.model, s.calibration, "M1") == pytest.approx(1.640, abs=SLACK)
    assert _rms_of(cal.model, s.validation, "M1") == pytest.approx(3.079, abs=SLACK)


# ---------------------------------------------------------------- verdicts on real data, valid and broken

import catalogue  # noqa: E402


@pytest.mark.parametrize("build, status, words", [
    (irb120_set, "warning", "poorly determined"),  # j5's twist and zero: +-1.4 mrad from 36 poses
    (lambda out: ur5_set(out, every=None), "warning", "times the instrument's declared sigma"),  # 4.8: repeatability
    (lambda out: tiago_set(out, points=(1,)), "warning", "poorly determined"),  # arm 7's tilt, barely seen
])
def test_valid_real_sets_are_not_failed(tmp_path, build, status, words):
    r = calibrate(load_set(build(tmp_path / "set")), level="geometric")
    assert r.status == status and any(words in reason for reason in r.reasons), r.reasons


@pytest.mark.parametrize("name, edit, diagnosis", [
    ("radians under deg", catalogue._map_q(lambda q: [np.radians(v) for v in q]), "look like radians"),
    ("inches under mm", catalogue._map_xyz(lambda x: x / 25.4), "look like inches"),
    ("q2 and q3 swapped", catalogue._swap_q(2, 3), "q2 and q3 look swapped"),
    ("shuffled", catalogue._shuffle_poses, "none of the usual mistakes"),
])
def test_broken_irb120_sets_fail_with_the_right_diagnosis(tmp_path, name, edit, diagnosis):
    folder = irb120_set(tmp_path / "set")
    catalogue._rows("poses.csv", edit)(folder, tmp_path)
    r = calibrate(load_set(folder), level="geometric")
    assert r.status == "failed" and diagnosis in r.reasons[0], r.reasons


def test_ur5_joints_in_degrees_under_rad_are_named_by_the_reader(tmp_path):
    # 90 "rad" is beyond the UR5's +-2 turns: the reader stops there, and says what the values look like
    folder = ur5_set(tmp_path / "set", six_dof=False, every=None)
    catalogue._rows("poses.csv", catalogue._map_q(lambda q: [np.degrees(v) for v in q]))(folder, tmp_path)
    with pytest.raises(InputError, match="look like degrees"):
        load_set(folder)
