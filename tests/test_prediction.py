"""Predicted accuracy: the covariance of the estimates propagated to the predicted positions
(identification.uncertainty, calib.workflows.predict), against the actual error of virtual cells' noiseless
hidden poses, against a finite-difference propagation, and through `calib predict`."""

import contextlib
import csv
import io
import json
import re
import shutil
from dataclasses import replace

import numpy as np
import pytest

from calib.cli import main
from calib.measurements import load_set
from calib.robots.model_file import load_model
from calib.robots.predict import predict_positions
from calib.virtual_cell import random_poses, simulate_set
from calib.workflows.identify import calibrate
from calib.workflows.predict import Covariance, prediction_covariances
from identification.uncertainty import sigma_of, within_bound


@pytest.fixture(scope="module", params=["aubo_i5", "ur5", "abb_irb120"])
def calibrated(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param) / "set"
    cell = simulate_set(request.param, out, 60, 20, seed=8)
    return cell, calibrate(load_set(out), select="none")


def _cov(result):
    return Covariance(tuple(result.correlation_names), np.array(result.covariance["matrix"]))


def test_predicted_uncertainty_matches_the_actual_error_of_hidden_poses(calibrated):
    cell, r = calibrated
    rng = np.random.default_rng(1)
    q = random_poses(cell, 400, rng)
    names = list(cell.truth.targets)
    rows, tv = np.repeat(q, len(names), axis=0), np.tile(names, len(q))
    actual = predict_positions(r.model, rows, tv) - predict_positions(cell.truth, rows, tv)  # noiseless
    sigma = sigma_of(prediction_covariances(r.model, _cov(r), rows, tv))
    ratio = np.sqrt(np.mean(np.sum(actual ** 2, axis=1))) / np.sqrt(np.mean(sigma ** 2))
    assert 0.8 <= ratio <= 1.25, ratio


def test_covariance_propagation_matches_finite_differences(calibrated):
    """J Cov J^T of a few rows against the covariance of positions predicted by models drawn from N(x, Cov)."""
    cell, r = calibrated
    q = random_poses(cell, 3, np.random.default_rng(2))
    tv = np.array(["T1"] * 3)
    C = prediction_covariances(r.model, _cov(r), q, tv)
    # linear propagation by central differences along the eigenvectors of Cov
    from calib.workflows.predict import _problem

    pb, st = _problem(r.model, q, tv)
    cov = _cov(r)
    keep = [i for i, n in enumerate(cov.names) if n in pb.ps.names]  # T2, T3 do not move T1
    idx = [pb.ps.index(cov.names[i]) for i in keep]
    w, V = np.linalg.eigh(cov.matrix[np.ix_(keep, keep)])
    C_fd = np.zeros((3, 3, 3))
    for lam, v in zip(w, V.T):
        h = np.sqrt(max(lam, 0.0))
        if h == 0:
            continue
        x_plus, x_minus = st.x.copy(), st.x.copy()
        x_plus[idx] += h * v
        x_minus[idx] -= h * v
        d = (pb.predict(type(st)(x_plus, st.R0))[0] - pb.predict(type(st)(x_minus, st.R0))[0]) / 2
        C_fd += np.einsum("mi,mj->mij", d, d)
    np.testing.assert_allclose(C, C_fd, rtol=1e-3, atol=1e-15)


def test_bound_counts_inside_and_outside():
    C = np.tile(np.eye(3) * 1e-8, (2, 1, 1))  # 0.1 mm per coordinate
    e = np.array([[1e-4, 0, 0], [1e-3, 0, 0]])
    assert within_bound(e, C, 0.0).tolist() == [True, False]


def test_identify_checks_its_prediction_on_the_validation_rows(calibrated):
    _, r = calibrated
    p = r.prediction
    assert p["validation_rows"] == r.validation.after.n and 0.8 <= p["validation_within_95"] <= 1.0
    assert p["validation_actual_rms_mm"] == pytest.approx(r.validation.after.rms_mm)


def test_calib_predict_writes_sigma_from_result_json(tmp_path, capsys):
    s = tmp_path / "set"
    assert main(["simulate", "ur5", "--out", str(s), "--poses", "30", "--validation", "5"]) == 0
    assert main(["identify", str(s), "--out", str(tmp_path / "cal"), "--quiet"]) == 0
    joints = tmp_path / "q.csv"
    joints.write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,-30,60,0,45,0\nB,10,-60,90,10,-45,20\n")
    capsys.readouterr()
    out = tmp_path / "pred.csv"
    assert main(["predict", str(tmp_path / "cal" / "model.toml"), str(joints), "--target", "T1", "--out",
                 str(out)]) == 0
    said = capsys.readouterr()
    assert "predicted 1-sigma" in said.out and "times the declared sigma" not in said.err
    # a fit whose residuals are beyond the noise (sweep 15A: an unmodelled error, the sigma 2.4-3.2 times too
    # small at hidden poses, with a warning status and nothing said): predict says what its sigma leaves out
    loud = tmp_path / "loud"
    shutil.copytree(tmp_path / "cal", loud)
    r = json.loads((loud / "result.json").read_text())
    r["statistics"]["sigma_hat"] = 7.5
    (loud / "result.json").write_text(json.dumps(r))
    assert main(["predict", str(loud / "model.toml"), str(joints), "--target", "T1", "--out",
                 str(tmp_path / "p7.csv")]) == 0
    err = capsys.readouterr().err
    assert "the fit's residuals are 7.5 times the declared sigma" in err and "an error the model lacks" in err
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["pose", "target", "x", "y", "z", "sigma"]
    assert all(0 < float(r["sigma"]) < 0.1 for r in rows)  # mm: tens of micrometres
    # --result naming a file without covariance: an error
    assert main(["predict", str(tmp_path / "cal" / "model.toml"), str(joints), "--target", "T1", "--out",
                 str(tmp_path / "p3.csv"), "--result", str(tmp_path / "none.json")]) == 2
    assert "no covariance" in capsys.readouterr().err
    # the identification's folder for its result.json (sweep 12B: "no covariance")
    assert main(["predict", str(tmp_path / "cal" / "model.toml"), str(joints), "--target", "T1", "--out",
                 str(tmp_path / "p6.csv"), "--result", str(tmp_path / "cal")]) == 0
    assert (tmp_path / "p6.csv").read_text() == out.read_text()
    # a reading just past a joint limit: refused, accepted within --limit-margin (the set's limit_margin)
    upper = np.degrees(load_model("ur5").chain.upper[1])
    (tmp_path / "edge.csv").write_text(f"pose,q1,q2,q3,q4,q5,q6\nA,0,{upper + 0.01},60,0,45,0\n")
    edge = ["predict", str(tmp_path / "cal" / "model.toml"), str(tmp_path / "edge.csv"), "--target", "T1"]
    assert main(edge + ["--out", str(tmp_path / "e1.csv")]) == 2
    assert "outside the joint limits" in capsys.readouterr().err
    assert main(edge + ["--out", str(tmp_path / "e2.csv"), "--limit-margin", "0.02"]) == 0
    # another identification's result.json (same set and robot, registration only): its covariance is not this
    # model's (sweep 3: it was taken, 20x the sigma)
    assert main(["identify", str(s), "--out", str(tmp_path / "reg"), "--level", "registration", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["predict", str(tmp_path / "cal" / "model.toml"), str(joints), "--target", "T1", "--out",
                 str(tmp_path / "p4.csv"), "--result", str(tmp_path / "reg" / "result.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not this model's" in err[0] and re.search(r"(base\.t[xyz]|j\d\.\w+) \(", err[0]), err
    # a model.toml whose kinematics were edited after the identification (sweep 12B: j2's a by 5 mm, the
    # identification's sigma given for it)
    edited = tmp_path / "edited"
    shutil.copytree(tmp_path / "cal", edited)
    text = (edited / "model.toml").read_text()
    a2 = re.findall(r"(?m)^a = (-4[0-9.]+)$", text)[0]
    (edited / "model.toml").write_text(text.replace(f"a = {a2}\n", f"a = {float(a2) - 5}\n", 1))
    assert main(["predict", str(edited / "model.toml"), str(joints), "--target", "T1", "--out",
                 str(tmp_path / "p5.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not this model's" in err[0] and "j2.a" in err[0], err


@pytest.mark.parametrize("with_sigma", [False, True])
def test_predictions_csv_is_what_the_csv_module_writes(with_sigma):
    # the fast writer (one format per line, labels quoted once) against the csv module, value by value
    import io

    from calib.pose_lists import predictions_csv
    from calib.robots.model_file import load_model

    model = load_model("ur5")
    rng = np.random.default_rng(2)
    poses = ["P1", "P,2", 'P "3"', "P1", "two\nlines", " s "]
    targets = ["T1", "T1", "T,2", "T1", "T1", ""]
    xyz, sigma = rng.normal(size=(6, 3)), rng.uniform(1e-5, 1e-4, 6)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["pose", "target", "x", "y", "z"] + (["sigma"] if with_sigma else []))
    f = 1e-3 if model.length_unit == "mm" else 1.0
    for p, t, v, s in zip(poses, targets, xyz, sigma):
        w.writerow([p, t] + [f"{c / f:.6f}" for c in v] + ([f"{s / f:.6f}"] if with_sigma else []))
    assert predictions_csv(poses, targets, xyz, model, sigma if with_sigma else None) == buf.getvalue()


def test_predictions_are_written_to_a_nanometre_in_either_unit():
    # sweep 9: a model in metres had its predictions rounded to 1 um (sigma 9.678e-6 m written 0.000010)
    from dataclasses import replace

    from calib.pose_lists import predictions_csv
    from calib.robots.model_file import load_model

    model = load_model("ur5")
    xyz, sigma = np.array([[0.1234567891, -0.5, 0.25]]), np.array([9.678e-6])
    mm = predictions_csv(["P"], ["T"], xyz, replace(model, length_unit="mm"), sigma).splitlines()[1]
    m = predictions_csv(["P"], ["T"], xyz, replace(model, length_unit="m"), sigma).splitlines()[1]
    assert mm == "P,T,123.456789,-500.000000,250.000000,0.009678"
    assert m == "P,T,0.123456789,-0.500000000,0.250000000,0.000009678"


def test_a_failed_identifications_model_is_used_with_a_warning(tmp_path, capsys):
    # sweep 9: predict and compensate took a failed fit's model.toml without a word (its sigmas 3.6x optimistic)
    import json

    from calib.cli import main
    from calib.robots.model_file import load_model, save_model

    save_model(replace(load_model("ur5"), targets={"T1": np.array([0.0, 0.0, 0.1])}), tmp_path / "model.toml")
    (tmp_path / "result.json").write_text(json.dumps({"status": "failed", "reasons": ["the fit does not explain"]}))
    (tmp_path / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,-90,90,0,90,0\n")
    assert main(["predict", str(tmp_path / "model.toml"), str(tmp_path / "j.csv"), "--target", "T1",
                 "--out", str(tmp_path / "p.csv")]) == 0
    err = capsys.readouterr().err
    assert "result.json: the identification that wrote this model failed (the fit does not explain)" in err, err


def test_joints_at_an_end_stop_point_to_the_limit_margin(tmp_path, capsys):
    # sweep 9: TIAGo's validation rows (read with a [robot] limit_margin) were refused by predict, no hint given
    from calib.cli import main
    from calib.robots.model_file import save_model

    model = replace(load_model("ur5"), targets={"T1": np.array([0.0, 0.0, 0.1])})
    save_model(model, tmp_path / "model.toml")
    beyond = np.degrees(model.chain.upper[0]) + 0.01
    (tmp_path / "j.csv").write_text(f"pose,q1,q2,q3,q4,q5,q6\nA,{beyond},-90,90,0,90,0\n")
    argv = ["predict", str(tmp_path / "model.toml"), str(tmp_path / "j.csv"), "--target", "T1", "--out",
            str(tmp_path / "p.csv")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "outside the joint limits" in err and "--limit-margin M accepts joints up to M beyond" in err, err
    assert main(argv + ["--limit-margin", "0.1"]) == 0


def test_joint_distances_count_a_prismatic_joints_travel_as_a_turn_at_the_reach():
    # sweep 11: TIAGo's torso metres were added to radians (1 mm as 0.057 deg) in the repeat-pose test's distances
    from calib.robots.chain import PRISMATIC, Chain, Joint
    from calib.robots.model import RobotModel
    from calib.workflows.predict import Covariance, accuracy_map

    joints = (Joint("lift", kind=PRISMATIC, lower=0.0, upper=0.5), Joint("turn", a=0.4, lower=-3.0, upper=3.0))
    model = RobotModel(Chain("slide", "dh", joints), targets={"T": np.zeros(3)})
    q_cal = np.array([[0.1, 0.0], [0.2, 1.0]])
    out = accuracy_map(model, Covariance((), np.zeros((0, 0))), q_cal, "T", q_val=np.array([[0.1 + 0.004, 0.0]]))
    # 4 mm of lift at a reach of 0.9 m (the 0.4 m link and the 0.5 m stroke): 0.004 / 0.9 rad, RMS over 2 joints
    assert model.chain.reach == pytest.approx(0.9)
    assert out["validation_distance_deg"][0] == pytest.approx(np.degrees(0.004 / 0.9 / np.sqrt(2)), rel=1e-9)


def test_a_pose_label_with_two_configurations_is_refused(tmp_path, capsys):
    # sweep 12B: predict wrote two rows of pose A at different joints (poses.csv refuses the same)
    model = tmp_path / "ur5.toml"
    (tmp_path / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,-90,60,0,45,0\nB,0,-80,60,0,45,0\nA,0,-80,60,0,45,0\n")
    from calib.robots.model_file import save_model
    from dataclasses import replace as with_

    save_model(with_(load_model("ur5"), targets={"T1": np.array([0.0, 0.0, 0.1])}), model)
    assert main(["predict", str(model), str(tmp_path / "j.csv"), "--target", "T1",
                 "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "row 4: pose 'A' has joint values that disagree with row 2" in err[0], err


def test_a_misnamed_joint_list_column_is_refused(tmp_path, capsys):
    # sweep 12B: predict ignored columns without a word (poses.csv warns, compensate refuses)
    from calib.robots.model_file import save_model
    from dataclasses import replace as with_

    model = tmp_path / "ur5.toml"
    save_model(with_(load_model("ur5"), targets={"T1": np.array([0.0, 0.0, 0.1])}), model)
    (tmp_path / "j.csv").write_text("pose,targt,q1,q2,q3,q4,q5,q6\nA,T1,0,-90,60,0,45,0\n")
    assert main(["predict", str(model), str(tmp_path / "j.csv"), "--target", "T1",
                 "--out", str(tmp_path / "p.csv")]) == 2
    assert "column 'targt' is not read (did you mean 'target'?)" in capsys.readouterr().err
    (tmp_path / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6,x,y,z\nA,0,-90,60,0,45,0,1,2,3\n")  # a poses.csv's
    assert main(["predict", str(model), str(tmp_path / "j.csv"), "--target", "T1",
                 "--out", str(tmp_path / "p.csv")]) == 0


def test_a_model_without_the_compliances_its_result_estimated_is_refused(tmp_path, capsys):
    # review: the identification's sigma was given for a model.toml whose [compliance] had been deleted
    s = tmp_path / "set"
    assert main(["simulate", "aubo_i5", "--out", str(s), "--poses", "30", "--validation", "0", "--compliance"]) == 0
    assert main(["identify", str(s), "--out", str(tmp_path / "cal"), "--level", "compliance", "--quiet"]) in (0, 3)
    text = (tmp_path / "cal" / "model.toml").read_text()
    start = text.index("[compliance]")
    end = text.find("\n[", start + 1)
    (tmp_path / "cal" / "model.toml").write_text(text[:start] + (text[end + 1:] if end >= 0 else ""))
    (tmp_path / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,-30,60,0,45,0\n")
    capsys.readouterr()
    assert main(["predict", str(tmp_path / "cal" / "model.toml"), str(tmp_path / "j.csv"), "--target", "T1",
                 "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "is not this model's" in err and "the model has no [compliance] for it" in err, err


def test_designed_joints_are_written_to_a_robot_programs_precision_in_either_unit():
    """sweep 16B: a model in rad had its designed joints written to 6 decimals of rad (3e-5 deg off the RAPID
    program of the same poses, written in deg from the unrounded joints): 2e-8 rad and 1 nm in any unit."""
    from calib.pose_lists import poses_csv

    model = load_model("ur5")
    q = np.array([[-1.2898765432109, 0.1, 0.2, 0.3, 0.4, 0.5]])
    deg = poses_csv(q, model).splitlines()[1].split(",")
    rad = poses_csv(q, replace(model, angle_unit="rad")).splitlines()[1].split(",")
    assert deg[1] == f"{np.degrees(q[0, 0]):.6f}" and rad[1] == "-1.28987654"
    assert abs(float(rad[1]) - q[0, 0]) < 1e-8


def test_compensates_output_is_a_joint_list_for_predict(tmp_path, capsys):
    """sweep 16B: compensate names its rows in a 'name' column; predict (and design's --task-poses) read 'pose'
    only and refused it: the commands' lists are each other's inputs."""
    from calib.pose_lists import read_joint_list, read_task_poses

    model = load_model("ur5")
    path = tmp_path / "joints.csv"
    path.write_text("name,q1,q2,q3,q4,q5,q6,x_f,y_f,z_f\nA,10,-80,90,-90,-90,0,1,2,3\nB,20,-70,80,-90,-90,0,1,2,3\n")
    poses, targets, q = read_joint_list(path, replace(model, targets={"T1": np.zeros(3)}), "T1")
    assert poses == ["A", "B"] and targets == ["T1", "T1"]
    np.testing.assert_allclose(q[1, :3], np.radians([20, -70, 80]))
    np.testing.assert_allclose(read_task_poses(path, model), q)
    path.write_text("label,q1,q2,q3,q4,q5,q6\nA,10,-80,90,-90,-90,0\n")
    with pytest.raises(Exception, match="missing column 'pose'"):
        read_task_poses(path, model)


@pytest.mark.parametrize("edit, said", [
    (lambda t: t.replace("sign = -1", "sign = 1", 1), "model_check"),  # a joint's direction
    (lambda t: re.sub(r"(?m)^(\[flange\]\nxyz = )\[[^]]*\]", r"\1[0.0, 0.0, 100.0]", t), "model_check"),
    (lambda t: re.sub(r"(rpy = \[[^,]+, [^,]+, )([^]]+)\]", lambda m: f"{m[1]}{float(m[2]) + 5.0}]", t, count=1),
     "model_check"),  # the frame's yaw, the rotation the parameter check does not compare
    (lambda t: re.sub(r'(?m)^convention = "mdh"', 'convention = "dh"', t), "convention"),
    (lambda t: t.replace("\nd = 0.0\n", "\nd = 25.0\n", 1), "is not this model's"),  # a parameter held fixed
])
def test_a_model_edited_where_the_parameter_rows_do_not_look_is_refused_its_sigma(tmp_path_factory, capsys, edit,
                                                                                   said):
    """sweep 23B: a joint's sign, the flange, the frame's rotation, the convention or a parameter not estimated,
    edited in model.toml after the identification, got the identification's sigma for predictions 44-658 mm
    off; result.json's model_check (what the written model predicts at fixed joints) tells them apart, and an
    unedited copy (a comment changed) is still accepted."""
    root = tmp_path_factory.getbasetemp() / "edited_models"
    if not (root / "cal").exists():
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(["simulate", "aubo_i5", "--out", str(root / "set"), "--poses", "30", "--validation", "0"]) == 0
            assert main(["identify", str(root / "set"), "--out", str(root / "cal"), "--quiet"]) == 0
        (root / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,-30,60,0,45,0\n")
    tmp_path = tmp_path_factory.mktemp("edit")
    shutil.copytree(root / "cal", tmp_path / "cal")
    model = tmp_path / "cal" / "model.toml"
    text = model.read_text()
    model.write_text("# a comment\n" + text)
    args = ["predict", str(model), str(root / "j.csv"), "--target", "T1", "--out"]
    assert main(args + [str(tmp_path / "p0.csv")]) == 0
    assert edit(text) != text
    model.write_text(edit(text))
    capsys.readouterr()
    assert main(args + [str(tmp_path / "p1.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0] and "another" in err[0], err
    assert not (tmp_path / "p1.csv").exists()


def test_a_target_option_the_model_lacks_is_named_as_the_option(tmp_path, capsys):
    """sweep 23B: --target T9 was reported as "j.csv: row 2: target 'T9' ...", a file without a target column."""
    (tmp_path / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,-30,60,0,45,0\n")
    assert main(["predict", "aubo_i5", str(tmp_path / "j.csv"), "--target", "T9", "--out",
                 str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--target 'T9': not in the model's [targets]" in err and "j.csv" not in err, err
