"""calib.workflows.identify: priors and bounds from cell.toml, before/after models, the typed result."""

import shutil
from dataclasses import replace

import numpy as np
import pytest

from calib.workflows.identify import calibrate
from calib.errors import InputError
from calib.measurements import load_set
from calib.robots.model_file import model_to_toml
from calib.robots.predict import predict_positions
from calib.virtual_cell import simulate_set
from models import SCARA


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "set"
    simulate_set("aubo_i5", path, 30, 10, seed=11)
    return path


def _with_cell(base, tmp_path, extra: str):
    d = tmp_path / "set"
    shutil.copytree(base, d)
    with open(d / "cell.toml", "a") as fh:
        fh.write(extra)
    return load_set(d)


def _param(result, name):
    return result.parameter(name)


def test_tight_prior_pins_a_parameter(base, tmp_path):
    free = calibrate(load_set(base))
    pinned = calibrate(_with_cell(base, tmp_path, '\n[priors]\n"j3.a" = { mean = -408.0, sigma = 1e-5 }\n'))
    assert abs(_param(free, "j3.a").estimate + 408.0) > 0.01  # the data move it ...
    assert _param(pinned, "j3.a").estimate == pytest.approx(-408.0, abs=1e-4)  # ... the prior holds it
    assert _param(pinned, "j3.a").std < 1.1e-5


def test_bounds_are_respected(base, tmp_path):
    r = calibrate(_with_cell(base, tmp_path, '\n[bounds]\n"j2.a" = [-0.01, 0.01]\n'))
    assert -0.01 - 1e-12 <= _param(r, "j2.a").estimate <= 0.01 + 1e-12


def test_a_frame_bound_the_data_push_against_is_named_in_the_verdict(base, tmp_path):
    # the frame's start is the registration's, hundreds of mm away: held in [0, 1] mm, the fit fails, and says
    # which bound it was held by
    r = calibrate(_with_cell(base, tmp_path, '\n[bounds]\n"base.tx" = [0.0, 1.0]\n'))
    assert 0.0 <= _param(r, "base.tx").estimate <= 1.0
    assert r.status == "failed" and r.reasons[0].startswith("base.tx sits at a bound")  # first (sweep 6)
    assert not any("none of the usual mistakes" in x for x in r.reasons)


@pytest.mark.parametrize("extra, words", [
    ('\n[priors]\n"j9.a" = { sigma = 0.1 }\n', ["[priors] j9.a", "not a parameter"]),
    ('\n[priors]\n"j2.a" = 0.1\n', ["[priors] j2.a", "sigma"]),
    ('\n[bounds]\n"j2.a" = [1.0, -1.0]\n', ["[bounds] j2.a", "lower < upper"]),
    ('\n[bounds]\n"j3.a" = [100.0, 101.0]\n', ["[bounds] j3.a", "excludes its nominal value -408"]),
    # the frame has no nominal: a prior without a mean was centred on 0 (sweep 6)
    ('\n[priors]\n"base.tx" = { sigma = 0.01 }\n', ["[priors] base.tx", "no nominal value: give the prior's mean"]),
])
def test_bad_priors_and_bounds_name_the_key(base, tmp_path, extra, words):
    with pytest.raises(InputError) as info:
        _with_cell(base, tmp_path, extra)  # the reader checks them
    assert all(w in str(info.value) for w in words) and "cell.toml" in str(info.value)


def test_before_model_is_the_registration_fit(base):
    s = load_set(base)
    cal = calibrate(s)
    v = s.validation
    for model, when in ((cal.before_model, "before"), (cal.model, "after")):
        e = np.linalg.norm(predict_positions(model, v.q, v.target) - v.xyz, axis=1)
        assert np.sqrt(np.mean(e ** 2)) * 1e3 == pytest.approx(getattr(cal.validation, when).rms_mm, rel=1e-9)


def test_result_files_round_trip(base, tmp_path):
    """result.json and residuals.csv, written and read back, give the same result (the report's input)."""
    from calib.result import read_result, residuals_csv, result_json

    cal = calibrate(load_set(base))
    (tmp_path / "result.json").write_text(result_json(cal))
    (tmp_path / "residuals.csv").write_text(residuals_csv(cal))
    back = read_result(tmp_path)
    assert back.to_json() == cal.to_json()
    for name in ("calibration", "validation"):
        a, b = cal.rows[name], back.rows[name]
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.outlier, b.outlier)
        np.testing.assert_allclose(b.after, a.after, atol=1e-9)  # mm to 6 decimals in the file
        np.testing.assert_allclose(b.base, a.base, atol=1e-9)
    assert back.model is None and cal.model is not None


def test_the_same_call_twice_gives_the_same_result(base):
    s = load_set(base)
    a, b = calibrate(s), calibrate(s)
    ja, jb = a.to_json(), b.to_json()
    for j in (ja, jb):
        j.pop("timing")
        j["provenance"].pop("date")
    assert ja == jb


def test_unexplained_residuals_with_a_mass_model_point_to_the_compliance_level(tmp_path):
    # a robot that bends (joint compliance in the virtual truth) calibrated at the geometric level: the residuals
    # exceed the noise and the verdict names the level that models it; the compliance level explains the data
    simulate_set("aubo_i5", tmp_path / "soft", 40, 0, seed=2, compliance=True)
    s = load_set(tmp_path / "soft")
    geometric = calibrate(s, level="geometric")
    assert geometric.statistics["sigma_hat"] > 3
    assert any("--level compliance" in r for r in geometric.reasons)
    compliance = calibrate(s, level="compliance")
    assert compliance.statistics["sigma_hat"] < 1.5
    assert not any("--level compliance" in r for r in compliance.reasons)


def test_a_given_frame_is_the_start_and_the_notes_say_how_far_it_moved(base, tmp_path):
    d = tmp_path / "set"
    shutil.copytree(base, d)
    text = (d / "cell.toml").read_text()
    assert 'measurement_to_base = "estimate"' in text
    (d / "cell.toml").write_text(text.replace('measurement_to_base = "estimate"',
                                              'measurement_to_base = { xyz = [0, 0, 0], rpy = [0, 0, 0] }'))
    r = calibrate(load_set(d))
    T = r.model.measurement_to_base
    note = [n for n in r.notes if n.startswith("[frames] measurement_to_base")]
    assert len(note) == 1 and f"{np.linalg.norm(T[:3, 3]) * 1e3:.4g} mm" in note[0]
    assert "measurement_to_base of cell.toml was the start" in note[0]
    assert r.status == "ok"  # a start far from the frame still converges (closed-form registration)
    # sweep 16B: a calibrated model.toml as the nominal, cell.toml's frame left to be estimated: the model's frame
    # was the start, and the note said cell.toml's
    (d / "nominal.toml").write_text(model_to_toml(r.model))
    (d / "cell.toml").write_text(text.replace('model = "aubo_i5"', 'model = "nominal.toml"'))
    note = [n for n in calibrate(load_set(d)).notes if n.startswith("[frames] measurement_to_base")]
    assert len(note) == 1 and "measurement_to_base of the robot model 'nominal.toml' was the start" in note[0]


def test_before_and_after_count_the_same_calibration_rows(base, monkeypatch):
    # a row the registration fit alone rejects (on the nominal model's word) and the calibrated fit keeps is
    # counted before and after: the pair is over the same rows, those the calibrated fit kept (sweep 3)
    import calib.workflows.identify as workflow

    fits = []

    def identify(*args, **kwargs):
        fit = real(*args, **kwargs)
        if not fits:  # the registration fit: as if it had rejected row 0
            fit = replace(fit, outliers=np.union1d(fit.outliers, [0]))
        fits.append(fit)
        return fit

    real = workflow.identify
    monkeypatch.setattr(workflow, "identify", identify)
    r = calibrate(load_set(base))
    assert 0 in fits[0].outliers and 0 not in fits[-1].outliers
    assert r.calibration.before.n == r.calibration.after.n == r.counts["calibration_rows"] - len(r.outliers)


def test_few_poses_give_a_poorly_determined_model_not_a_failed_one(tmp_path):
    # 7 poses of a clean cell: 63 coordinates for 33 parameters; the fit follows its rows (0.01 mm) and predicts
    # others as well as its uncertainty says (0.15 mm; 0.11 predicted): a warning naming the redundancy, not a
    # failure blaming the data (sweep 3)
    simulate_set("aubo_i5", tmp_path / "s", 7, 10, seed=1)
    r = calibrate(load_set(tmp_path / "s"), select="none")
    assert r.validation.after.rms_mm > 10 * r.calibration.after.rms_mm
    assert r.status == "warning" and any("fewer than 3 per parameter" in x for x in r.reasons), r.reasons


def test_an_offsets_fit_left_above_the_noise_names_the_geometric_level_first(tmp_path):
    # sweep 31B: an AUBO-i5 (a mass model) fitted at the offsets level to 24 times its sigma was pointed to the
    # compliance level, two levels on, past the link errors that are there
    simulate_set("aubo_i5", tmp_path / "s", 40, 10, seed=1)
    r = calibrate(load_set(tmp_path / "s"), level="offsets")
    assert r.status == "warning" and 3 < r.statistics["sigma_hat"] < 30
    assert any("link lengths and twists (--level geometric) may be the unmodelled error" in x for x in r.reasons)
    assert not any("--level compliance" in x for x in r.reasons), r.reasons


def test_an_offsets_fit_of_a_robot_with_link_errors_names_the_level(tmp_path):
    # the default cell's link errors (0.3 mm) are beyond joint zeros: the offsets fit fails, and the first reason
    # is what a geometric fit of the same rows shows, not "is this the robot's data?" (sweep 3)
    simulate_set("ur5", tmp_path / "s", 30, 10, seed=3, samples=3)
    r = calibrate(load_set(tmp_path / "s"), level="offsets")
    assert r.status == "failed"
    assert r.reasons[0].startswith("the offsets level estimates the joint zeros only"), r.reasons


def test_identical_poses_fail_on_what_they_identify_not_on_a_misreading(base, tmp_path):
    # every row a copy of the first pose's: the nominal model registers to the noise, so no misreading (swapped
    # columns "registering to 0 mm") is offered; the first reason is that the poses identify nothing (sweep 3)
    d = tmp_path / "set"
    shutil.copytree(base, d)
    lines = (d / "poses.csv").read_text().splitlines()
    first = lines[1:4]  # P001's three targets
    (d / "poses.csv").write_text("\n".join([lines[0]] + [row.replace("P001", f"P{k:03d}") for k in range(1, 31)
                                                          for row in first]) + "\n")
    r = calibrate(load_set(d))
    assert r.status == "failed"
    assert r.reasons[0].startswith("these poses identify none"), r.reasons
    assert not any("look swapped" in x or "none of the usual mistakes" in x for x in r.reasons), r.reasons


def test_priors_and_bounds_of_parameters_not_estimated_are_noted(base, tmp_path):
    # a prior on j1.d (not identifiable: the frame takes it) and a bound on a compliance at the geometric level
    # had no effect and said nothing (sweep 6)
    r = calibrate(_with_cell(base, tmp_path, '\n[priors]\n"j1.d" = { sigma = 0.001, mean = 130 }\n'
                                              '\n[bounds]\n"j2.k" = [0.0, 1.0]\n'))
    assert any(n.startswith("cell.toml [priors] j1.d: not estimated") for n in r.notes), r.notes
    assert any(n.startswith("cell.toml [bounds] j2.k: not estimated") for n in r.notes), r.notes


def test_a_fit_whose_kept_rows_lose_a_target_fails_on_its_cause_not_on_a_singular_matrix(tmp_path):
    # sweep 9: a UR5 set with joint 6's sign flipped ended in LinAlgError from the pose-noise split of the
    # covariance (only the inverse after it was guarded), later in a one-line "singular" FitError: the outlier
    # rounds had excluded every row of a target, whose position was still estimated. Now the parameters the kept
    # rows do not identify are not estimated, said, and the verdict names the cause (the covariance's own guard:
    # tests/test_solver.py)
    import csv

    simulate_set("ur5", tmp_path / "s", 30, 20, seed=14)
    for name in ("poses.csv", "validation.csv"):
        path = tmp_path / "s" / name
        rows = list(csv.reader(path.read_text().splitlines()))
        k = rows[0].index("q6")
        for r in rows[1:]:
            r[k] = f"{-float(r[k]):.8f}"
        path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    r = calibrate(load_set(tmp_path / "s"))
    assert r.status == "failed" and r.reasons[0].startswith("poses.csv: joint q6 looks reversed")
    assert any(n.startswith("every row of target T2 was excluded: its position is not estimated") for n in r.notes)


def test_a_negative_compliance_is_named(tmp_path, monkeypatch):
    # sweep 12C: TIAGo's arm_5_joint.k came out negative (a joint stiffer than rigid) without a word; here a
    # virtual AUBO-i5 whose j2 really bends the wrong way, -1e-4 rad/(N m), as an error the compliance absorbs
    import calib.virtual_cell as vc

    make = vc.make_cell

    def negative(*args, **kwargs):
        cell = make(*args, **kwargs)
        return replace(cell, truth=replace(cell.truth, compliance={**cell.truth.compliance, "j2": -1e-4}))

    monkeypatch.setattr(vc, "make_cell", negative)
    simulate_set("aubo_i5", tmp_path / "s", 40, 0, seed=2, compliance=True)
    r = calibrate(load_set(tmp_path / "s"), level="compliance")
    assert r.status == "warning"
    assert [x for x in r.reasons if "negative by" in x] == [next(x for x in r.reasons if x.startswith("j2.k = -"))]


def _six_dof_set(tmp_path, angle_sigma: str, seed: int = 4):
    """A virtual UR5 set with a 6-DoF probe's orientations (0.005 deg noise per axis) and cell.toml's
    [instrument] angle_sigma as written (in [units] angle, deg)."""
    import csv
    import io

    from calib.frames import matrix_to_quat, so3_exp
    from calib.robots.model_file import load_model
    from calib.robots.predict import predict_poses

    d = tmp_path / "six"
    simulate_set("ur5", d, 30, 0, seed=seed)
    truth = load_model(d / "truth.toml")
    rows = list(csv.reader(io.StringIO((d / "poses.csv").read_text())))
    header, body = rows[0], rows[1:]
    q = np.radians([[float(r[header.index(f"q{k}")]) for k in range(1, 7)] for r in body])
    truth_poses = predict_poses(truth, q, [r[header.index("target")] for r in body])
    rng = np.random.default_rng(seed)
    R = np.array([T[:3, :3] @ so3_exp(np.radians(0.005) * rng.standard_normal(3)) for T in truth_poses])
    quat = matrix_to_quat(R)
    out = [header + ["qw", "qx", "qy", "qz"]] + [r + [f"{v:.12f}" for v in qt] for r, qt in zip(body, quat)]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(out)
    (d / "poses.csv").write_text(buf.getvalue())
    text = (d / "cell.toml").read_text()
    (d / "cell.toml").write_text(text.replace("[instrument]\n", f"[instrument]\nangle_sigma = {angle_sigma}\n", 1))
    return load_set(d)


@pytest.mark.parametrize("written, status, words", [
    ("0.005", "ok", None),  # as declared: orientations at their noise
    ("0.5", "warning", "the residuals of the orientations are only"),  # declared 100x too large (sweep 12A)
    ("8.72665e-05", "failed", "is it written in rad?"),  # 0.005 deg written in rad under deg (sweep 12A)
])
def test_the_orientations_are_judged_against_their_own_sigma(tmp_path, written, status, words):
    # sweep 12A: an angle_sigma 100 times too large (orientations 0.1 sigma, worse after than before) passed as
    # ok, the positions' sigma_hat hiding it; one written in the other unit failed with a hint to the quaternions
    r = calibrate(_six_dof_set(tmp_path, written), select="none")
    assert r.status == status, r.reasons
    if words:
        assert words in r.reasons[0], r.reasons


def test_a_scara_is_not_warned_of_a_rank_its_structure_cannot_give(tmp_path):
    # sweep 13B: every SCARA was warned "these poses identify 23 parameters where varied poses identify 24"
    # (T3.z): the data's rank taken at the start (axes parallel), the generic one at the fit (tilts of 3e-4 rad)
    model = tmp_path / "scara.toml"
    model.write_text(SCARA)
    simulate_set(str(model), tmp_path / "s", 60, 20, seed=1)
    r = calibrate(load_set(tmp_path / "s"), select="none")
    assert not any("these poses identify" in x for x in r.reasons), r.reasons
    assert r.validation.after.rms_mm < 0.05


def test_repeated_readings_do_not_count_as_redundancy(tmp_path):
    # sweep 14A: 6 poses read 5 times each (30 rows of 3 targets) lost the "fewer than 3 coordinates per parameter"
    # warning that the same poses read once give, and ran the model selection on them
    simulate_set("aubo_i5", tmp_path / "s", 6, 10, seed=2, samples=5)
    s = load_set(tmp_path / "s")
    assert len(s.calibration) == 6 * 3 * 5
    r = calibrate(s)
    assert any("54 measured coordinates (a target's repeated readings at a pose counted once)" in x
               for x in r.reasons), r.reasons
    assert r.selection is None and any("model selection skipped" in n for n in r.notes)


def test_positions_25_4_times_too_large_are_named(tmp_path):
    # sweep 14A: "the positions look like mm, not inches, cell.toml [units] length says mm": nothing to change
    import csv
    import io

    simulate_set("ur5", tmp_path / "s", 30, 0, seed=1)
    rows = list(csv.reader(io.StringIO((tmp_path / "s" / "poses.csv").read_text())))
    k = [rows[0].index(c) for c in "xyz"]
    for r in rows[1:]:
        for i in k:
            r[i] = f"{float(r[i]) * 25.4:.6f}"
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    (tmp_path / "s" / "poses.csv").write_text(buf.getvalue())
    r = calibrate(load_set(tmp_path / "s"))
    assert r.status == "failed" and "positions look 25.4 times too large" in r.reasons[0], r.reasons


def test_the_noise_floor_counts_the_distance_term(tmp_path):
    # sweep 17B: a robot already at its model (nothing to improve), the tracker's noise declared as 0.002 mm +
    # 0.00212 mm/m instead of 0.008 + 0.0004 (the same noise per row at the robot): "does not improve and is
    # above twice the noise floor" failed it, the floor taken from the 0.002 mm alone
    d = tmp_path / "s"
    simulate_set("ur5", d, 15, 30, seed=7)
    text = (d / "cell.toml").read_text().replace('model = "ur5"', 'model = "truth.toml"')
    text = text.replace("sigma = 0.008000", "sigma = 0.002").replace("sigma_per_m = 0.0004000", "sigma_per_m = 0.00212")
    (d / "cell.toml").write_text(text)
    r = calibrate(load_set(d), select="none")
    assert r.status != "failed", r.reasons
    assert 0.0095 < r.statistics["instrument_sigma_mm"] < 0.011
    assert 0.0095 < r.statistics["validation_sigma_mm"] < 0.011
    from calib.report.page import build

    floor = np.sqrt(3) * r.statistics["validation_sigma_mm"]  # the report's verdict line: the same floor
    assert f"the instrument's noise floor ({floor:.3f} mm RMS per point)" in build(r)["report.md"]


def test_a_held_target_height_stays_at_nominal_and_its_influence_is_said(tmp_path):
    # sweep 17B: a SCARA's target height along its parallel axes (T3.z, which base.tz takes up) was listed
    # "unidentifiable (fixed at nominal)" but left where the start's registration put it (40 -> 39.07 mm), and the
    # link lengths moved with it unsaid (nominal heights 0, as an import writes them: j2.a 40 sigma off)
    model = tmp_path / "scara.toml"
    model.write_text(SCARA)
    simulate_set(str(model), tmp_path / "s", 60, 20, seed=5)
    cell = tmp_path / "s" / "cell.toml"
    cell.write_text(cell.read_text().replace("40.000]", "0.000]").replace("60.000]", "0.000]"))
    r = calibrate(load_set(tmp_path / "s"), select="none")
    held = _param(r, "T3.z")
    assert held.status == "unidentifiable" and held.estimate == 0.0
    note = [n for n in r.notes if n.startswith("T3.z is not identified")]
    assert note and "j2.a by" in note[0], r.notes
    assert r.validation.after.rms_mm < 0.05  # predictions with these targets are as good
