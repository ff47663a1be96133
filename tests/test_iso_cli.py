"""`calib iso` end to end on a small simulated set: tables, iso.json layout and units, --model, bad input."""

import csv
import json
import math
import shutil
from dataclasses import replace

import numpy as np
import pytest

from calib.cli import main
from calib.frames import apply_transform, invert_transform, register_points
from calib.robots.model_file import load_model, model_to_toml

POSE_KEYS = {"AP_p", "AP_a", "AP_b", "AP_c", "RP_l", "RP_a", "RP_b", "RP_c", "n"}
LENGTH_COLUMNS = {"x", "y", "z", "x_base", "y_base", "z_base"}
ANGLE_COLUMNS = {"a", "b", "c", "q1", "q2", "q3", "q4", "q5", "q6"}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("iso_cli") / "set"
    argv = ["simulate", "aubo_i5", "--out", str(out), "--poses", "10", "--validation", "0", "--seed", "3",
            "--preset", "aubo_i5_paper", "--iso"]
    assert main(argv) == 0
    return out


@pytest.fixture(scope="module")
def scored(sim, tmp_path_factory):
    """(printed text, iso.json, iso.md) of `calib iso` on the simulated set."""
    out = tmp_path_factory.mktemp("scored") / "res"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["iso", str(sim), "--out", str(out)]) == 0
    return buf.getvalue(), json.loads((out / "iso.json").read_text()), (out / "iso.md").read_text()


def copy_set(sim, dst):
    shutil.copytree(sim, dst)
    return dst


def rows_of(path):
    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def write_rows(path, rows):
    with path.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)


def run_error(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err.strip()


def test_prints_the_papers_tables_with_avg_rows(scored):
    text, _, md = scored
    for title in ("Table 2: pose accuracy", "Table 3: pose repeatability", "Table 4: distance accuracy",
                  "Table 5: path accuracy", "Tables 6-7: pose stabilization"):
        assert title in text and f"## {title}" in md
    assert sum(line.startswith("Avg ") for line in text.splitlines()) == 4
    assert md.count("| Avg |") == 4
    assert "P1-P2" in text and "AP_p mm" in text and "overshoot mm" in text


def test_json_layout(scored):
    _, r, _ = scored
    assert set(r) == {"info", "pose", "distance", "path", "stabilization"}
    assert list(r["pose"]) == ["P1", "P2", "P3", "P4", "P5", "Avg"]
    assert set(r["pose"]["P1"]) == POSE_KEYS and r["pose"]["P1"]["n"] == 30
    assert list(r["distance"]) == ["P1-P2", "P1-P3", "P2-P4", "P2-P5", "P3-P5", "Avg"]
    assert set(r["distance"]["P1-P2"]) == {"AD_p", "RD_l", "n"}
    assert list(r["path"]) == ["P1-P2", "P1-P3", "P2-P4", "P2-P5", "P3-P5", "Avg"]
    assert {"AT_p", "RT_p", "m", "n", "AV", "RV", "FV"} <= set(r["path"]["P1-P2"])
    assert r["path"]["P1-P2"]["m"] == 50 and r["path"]["P1-P2"]["n"] == 10
    assert set(r["stabilization"]) == {"P1", "P3"}
    assert set(r["stabilization"]["P1"]) == {"0.1", "0.5", "1.0"}
    assert set(r["stabilization"]["P1"]["0.1"]) == {"t_s", "t_max_s", "OV"}
    for table in ("pose", "distance", "path"):
        rows = [v for k, v in r[table].items() if k != "Avg"]
        for key, value in r[table]["Avg"].items():
            assert value == pytest.approx(np.mean([row[key] for row in rows]), rel=1e-12)
    assert r["info"]["units"] == {"length": "mm", "angle": "deg"}


def test_pose_accuracy_by_hand_in_mm_and_degrees(sim, scored):
    _, r, _ = scored
    reg = np.array([[float(v) for v in row[1:]] for row in rows_of(sim / "iso" / "registration.csv")[1:]])
    base_from_tracker = invert_transform(register_points(reg[:, :3], reg[:, 3:]))
    pose = rows_of(sim / "iso" / "pose.csv")
    header = pose[0]
    p1 = np.array([[float(row[header.index(c)]) for c in "xyz"] for row in pose[1:] if row[1] == "P1"])
    xyz = apply_transform(base_from_tracker, p1)
    assert r["pose"]["P1"]["AP_p"] == pytest.approx(np.linalg.norm(xyz.mean(axis=0) - [400.0, 0.0, 400.0]), rel=1e-9)
    l = np.linalg.norm(xyz - xyz.mean(axis=0), axis=1)
    assert r["pose"]["P1"]["RP_l"] == pytest.approx(l.mean() + 3 * l.std(ddof=1), rel=1e-9)
    # angles in degrees: the SMR frame is off by about a degree (targets 1 mm off their nominal offsets)
    assert 0.001 < abs(r["pose"]["P1"]["AP_a"]) + abs(r["pose"]["P1"]["AP_b"]) < 10
    assert 0.003 < r["pose"]["P1"]["RP_a"] < 0.3


def to_si_set(sim, dst):
    """The same recordings in m and rad, as an ISO-only set (cell.toml and iso/, no poses.csv)."""
    (dst / "iso").mkdir(parents=True)
    for src in (sim / "iso").iterdir():
        rows = rows_of(src)
        header = rows[0]
        out = [header]
        for row in rows[1:]:
            out.append([repr(float(v) * 1e-3) if h in LENGTH_COLUMNS else repr(math.radians(float(v)))
                        if h in ANGLE_COLUMNS else v for h, v in zip(header, row)])
        write_rows(dst / "iso" / src.name, out)
    (dst / "cell.toml").write_text(
        '[robot]\nmodel = "aubo_i5"\n\n[units]\nlength = "m"\nangle = "rad"\n\n[instrument]\nsigma = 8e-6\n\n'
        '[iso]\nframe = "measurement"\ndistance_pairs = [["P1", "P2"], ["P1", "P3"], ["P2", "P4"], ["P2", "P5"], '
        '["P3", "P5"]]\npath_points = 50\npath_speed = 0.25\n')
    return dst


def test_iso_only_set_in_metres_and_radians_gives_the_same_mm_deg_results(sim, scored, tmp_path):
    _, r, _ = scored
    si = to_si_set(sim, tmp_path / "si")
    assert not (si / "poses.csv").exists()
    assert main(["iso", str(si)]) == 0
    s = json.loads((si / "iso_results" / "iso.json").read_text())
    for table in ("pose", "distance", "path", "stabilization"):
        assert list(s[table]) == list(r[table])
    for table in ("pose", "distance", "path"):
        for row, values in r[table].items():
            for key, value in values.items():
                assert s[table][row][key] == pytest.approx(value, rel=1e-6, abs=1e-9), (table, row, key)
    assert s["stabilization"]["P3"]["0.1"]["OV"] == pytest.approx(r["stabilization"]["P3"]["0.1"]["OV"], rel=1e-6)


def test_refuses_to_overwrite_without_force(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    assert main(["iso", str(s)]) == 0
    capsys.readouterr()
    err = run_error(capsys, ["iso", str(s)])
    assert "iso_results" in err and "--force" in err
    assert main(["iso", str(s), "--force"]) == 0


def test_model_gives_the_after_block(sim, tmp_path, capsys):
    # the true robot as "calibrated model": the after block is what a perfect calibration would leave
    s = copy_set(sim, tmp_path / "s")
    assert main(["iso", str(s), "--model", str(sim / "truth.toml")]) == 0
    text = capsys.readouterr().out
    assert "after" in text and "before" in text
    # sweep 31B: the measured before is in the recordings' frame, the after in the model's: said, with where to
    # find a before scored in the after's frame
    note = "before and after are in two frames"
    assert f"note: {note}" in text and f"**Note**: {note}" in (s / "iso_results" / "iso.md").read_text()
    r = json.loads((s / "iso_results" / "iso.json").read_text())
    after = r["after"]
    assert set(after) == {"pose", "distance"}
    assert list(after["pose"]) == list(r["pose"]) and set(after["pose"]["P1"]) == {"AP_p", "RP_l", "n"}
    assert list(after["distance"]) == list(r["distance"])
    assert set(after["distance"]["P1-P2"]) == {"AD_p", "RD_l", "n"}
    assert r["pose"]["Avg"]["AP_p"] > 0.3 and after["pose"]["Avg"]["AP_p"] < 0.03
    assert max(abs(v["AD_p"]) for v in after["distance"].values()) < 0.03
    # repeatability is untouched: the correction is the same at every cycle of a pose
    assert after["pose"]["P2"]["RP_l"] == pytest.approx(r["pose"]["P2"]["RP_l"], rel=1e-9)
    assert r["info"]["tcp"] == "T1"


def test_model_that_knows_only_the_nominal_robot_changes_nothing(sim, tmp_path):
    # the joint commands are the nominal model's IK, so the nominal model predicts the commanded poses:
    # after = before (its base frame is the registered one: no [frames] in the model)
    nominal = load_model("aubo_i5")
    targets = {"T1": np.array([0.0, 0.0, 0.06]), "T2": np.array([0.05, 0.0, 0.04]), "T3": np.array([0.0, 0.05, 0.04])}
    model = tmp_path / "nominal.toml"
    model.write_text(model_to_toml(replace(nominal, targets=targets)))
    s = copy_set(sim, tmp_path / "s")
    assert main(["iso", str(s), "--model", str(model)]) == 0
    assert "two frames" not in (s / "iso_results" / "iso.md").read_text()  # one frame: the set's
    r = json.loads((s / "iso_results" / "iso.json").read_text())
    for name, row in r["after"]["pose"].items():
        assert row["AP_p"] == pytest.approx(r["pose"][name]["AP_p"], abs=1e-5)
    for name, row in r["after"]["distance"].items():
        assert row["AD_p"] == pytest.approx(r["distance"][name]["AD_p"], abs=1e-5)


def test_a_model_of_another_robot_or_cell_is_refused(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    truth = load_model(sim / "truth.toml")
    other = tmp_path / "ur5.toml"
    other.write_text(model_to_toml(replace(load_model("ur5"), targets=truth.targets)))
    assert "the model is of robot 'ur5', the set's robot is 'aubo_i5'" in run_error(capsys, ["iso", str(s), "--model", str(other)])
    moved = truth.measurement_to_base.copy()
    moved[:3, 3] += [1.0, 0.0, 0.0]  # another cell's frame: 1 m away
    far = tmp_path / "far.toml"
    far.write_text(model_to_toml(replace(truth, measurement_to_base=moved)))
    err = run_error(capsys, ["iso", str(s), "--model", str(far)])
    assert "1000 mm RMS" in err and "not a calibration of this robot in this cell" in err


def test_joint_columns_in_radians_under_deg_are_named_not_the_model(sim, tmp_path, capsys):
    # sweep 20B: the model was blamed ("not a calibration of this robot in this cell") and no file named
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    cols = [rows[0].index(f"q{k}") for k in range(1, 7)]
    for row in rows[1:]:
        for c in cols:
            row[c] = repr(math.radians(float(row[c])))
    write_rows(s / "iso" / "pose.csv", rows)
    err = run_error(capsys, ["iso", str(s), "--model", str(sim / "truth.toml")])
    assert "pose.csv: the joint columns: every revolute joint value is within +-3.15: they look like radians" in err


def test_recordings_outside_the_set_are_refused(sim, tmp_path, capsys):
    # sweep 20B: another set's recordings were scored against this set's cell.toml, the output written into it
    s = copy_set(sim, tmp_path / "s")
    other = copy_set(sim, tmp_path / "other")
    for folder in ("../other/iso", str(other / "iso"), "."):
        err = run_error(capsys, ["iso", str(s), "--recordings", folder, "--out", str(tmp_path / "out")])
        assert f"--recordings {folder}: a folder inside {s}" in err
    assert main(["iso", str(s), "--recordings", "iso/../iso", "--out", str(tmp_path / "out")]) == 0
    # sweep 21A: an absolute path inside the set is one of its folders; "iso/" put the default output in it
    assert main(["iso", str(s), "--recordings", str((s / "iso").resolve()), "--out", str(tmp_path / "o2")]) == 0
    assert main(["iso", str(s), "--recordings", "iso/"]) == 0 and (s / "iso_results" / "iso.json").is_file()


def test_model_needs_joint_columns(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    write_rows(s / "iso" / "pose.csv", [row[:8] for row in rows])
    err = run_error(capsys, ["iso", str(s), "--model", str(sim / "truth.toml")])
    assert "pose.csv" in err and "q1..q6" in err
    assert main(["iso", str(s), "--force"]) == 0  # without --model the joints are not needed


def test_nan_in_pose_file_names_file_row_and_column(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    rows[7][3] = "nan"
    write_rows(s / "iso" / "pose.csv", rows)
    err = run_error(capsys, ["iso", str(s)])
    assert "iso/pose.csv: row 8, column 'y'" in err
    assert not (s / "iso_results").exists()


def test_trace_that_misses_a_plane_is_left_out_and_named(sim, tmp_path, capsys):
    # sweep 13C: it was an input error (exit 2) that left every other part unscored
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "path.csv")
    trace = [k for k, row in enumerate(rows) if row[:2] == ["P2-P4", "3"]]
    del rows[trace[len(trace) // 2]:trace[-1] + 1]  # trace 3 of P2-P4 stops half way
    write_rows(s / "iso" / "path.csv", rows)
    assert main(["iso", str(s), "--out", str(tmp_path / "out")]) == 0
    r = json.loads((tmp_path / "out" / "iso.json").read_text())
    assert r["status"] == "warning" and r["pose"] and r["path"]["P2-P4"]["n"] == 9  # of its 10 traces
    assert [(f["path"], f["trace"]) for f in r["flagged_traces"]] == [("P2-P4", "3")]
    assert "does not reach" in r["flagged_traces"][0]["problems"][0]


def test_single_cycle_is_an_error(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    write_rows(s / "iso" / "pose.csv", [rows[0]] + [row for row in rows[1:] if row[0] == "1"])
    err = run_error(capsys, ["iso", str(s)])
    assert "iso/pose.csv: pose P1: 1 cycle(s) given" in err


def test_measurement_frame_needs_a_registration(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    (s / "iso" / "registration.csv").unlink()
    err = run_error(capsys, ["iso", str(s)])
    assert "frame = \"measurement\"" in err and "registration.csv" in err


def test_unknown_pose_and_missing_partner(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    good = [list(r) for r in rows]
    rows[4][1] = "P9"
    write_rows(s / "iso" / "pose.csv", rows)
    err = run_error(capsys, ["iso", str(s)])
    assert "iso/pose.csv: row 5, column 'pose': 'P9' is not in commanded.csv" in err
    write_rows(s / "iso" / "pose.csv", [r for k, r in enumerate(good) if k != 2])  # cycle 1 without P2
    err = run_error(capsys, ["iso", str(s)])
    assert "cycle '1' has pose 'P1' but no 'P2' (distance pair P1-P2)" in err


def test_a_distance_pair_listed_both_ways_is_refused_an_exact_repeat_is_one_pair(sim, scored, tmp_path, capsys):
    # sweep 31A: P1-P2 and P2-P1 were two rows of the distance table and weighed that distance twice in the Avg
    s = copy_set(sim, tmp_path / "s")
    cell = (s / "cell.toml").read_text()
    assert '["P1", "P2"], ' in cell
    (s / "cell.toml").write_text(cell.replace('["P1", "P2"], ', '["P1", "P2"], ["P2", "P1"], '))
    err = run_error(capsys, ["iso", str(s)])
    assert "cell.toml [iso] distance_pairs" in err and "['P1', 'P2'] and ['P2', 'P1']" in err
    assert "listed both ways" in err and not (s / "iso_results").exists()
    (s / "cell.toml").write_text(cell.replace('["P1", "P2"], ', '["P1", "P2"], ["P1", "P2"], '))
    assert main(["iso", str(s), "--out", str(tmp_path / "res")]) == 0
    r = json.loads((tmp_path / "res" / "iso.json").read_text())
    assert r["distance"] == scored[1]["distance"]


def test_direction_column_gives_multidirectional_variation(sim, tmp_path, capsys):
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    header = rows[0] + ["direction"]
    body = [row + ["+x" if int(row[0]) % 2 else "-x"] for row in rows[1:]]
    write_rows(s / "iso" / "pose.csv", [header] + body)
    assert main(["iso", str(s)]) == 0
    assert "Multi-directional pose accuracy variation" in capsys.readouterr().out
    r = json.loads((s / "iso_results" / "iso.json").read_text())
    assert list(r["vAP"]) == ["P1", "P2", "P3", "P4", "P5", "Avg"]
    reg = np.array([[float(v) for v in row[1:]] for row in rows_of(s / "iso" / "registration.csv")[1:]])
    to_base = invert_transform(register_points(reg[:, :3], reg[:, 3:]))
    p3 = [row for row in body if row[1] == "P3"]
    xyz = apply_transform(to_base, np.array([[float(row[k]) for k in (2, 3, 4)] for row in p3]))
    odd = np.array([row[-1] == "+x" for row in p3])
    expected = np.linalg.norm(xyz[odd].mean(axis=0) - xyz[~odd].mean(axis=0))
    assert r["vAP"]["P3"] == pytest.approx(expected, rel=1e-9)
    assert r["pose"]["P3"]["n"] == 30 and r["distance"]["P1-P2"]["n"] == 30


def test_a_test_that_cannot_be_scored_exits_3(sim, tmp_path, capsys):
    # one trace per path: no path can be scored (repeatability needs two); the files are written, the status is
    # failed and the exit status says so, as identify's does for a failed fit
    s = tmp_path / "set"
    shutil.copytree(sim, s)
    lines = (s / "iso" / "path.csv").read_text().splitlines()
    col = lines[0].split(",").index("trace")
    first = lines[1].split(",")[col]
    kept = [lines[0]] + [r for r in lines[1:] if r.split(",")[col] == first]
    (s / "iso" / "path.csv").write_text("\n".join(kept) + "\n")
    assert main(["iso", str(s), "--out", str(tmp_path / "res")]) == 3
    assert json.loads((tmp_path / "res" / "iso.json").read_text())["status"] == "failed"
    assert "could not be scored" in capsys.readouterr().err


def test_a_trial_that_never_settles_leaves_out_stabilization_only(sim, tmp_path, capsys):
    # P1's first trial oscillating 5 mm to the end of its record: the robot did not settle, a measured outcome;
    # the poses, distances and paths are scored, the stabilization part left out with the reason, exit 3 (sweep 4:
    # exit 2, nothing written; identify's report said the set had no ISO recordings)
    s = tmp_path / "set"
    shutil.copytree(sim, s)
    rows = list(csv.reader((s / "iso" / "stabilization.csv").open()))
    h = rows[0]
    for r in rows[1:]:
        if r[h.index("trial")] == "1" and r[h.index("pose")] == "P1":
            r[h.index("x")] = f"{float(r[h.index('x')]) + 5 * math.sin(60 * float(r[h.index('t')])):.6f}"
    with (s / "iso" / "stabilization.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    assert main(["iso", str(s), "--out", str(tmp_path / "res")]) == 3
    r = json.loads((tmp_path / "res" / "iso.json").read_text())
    assert r["status"] == "failed" and "stabilization" not in r and {"pose", "distance", "path"} <= set(r)
    assert any("pose P1, trial 1: still outside the band" in x and "left out" in x for x in r["reasons"])
    capsys.readouterr()


@pytest.mark.parametrize("edit, words", [
    ("metres", ["stabilization.csv: pose 'P1', trial '1': its last sample is", "[units] length (mm)"]),
    ("relabelled", ["stabilization.csv: pose 'P1', trial '", "from the commanded pose 'P1'"]),
    ("unknown", ["stabilization.csv: pose 'P7' is not in commanded.csv"]),
])
def test_stabilization_trials_are_checked_against_their_commanded_pose(sim, tmp_path, capsys, edit, words):
    # sweep 7: positions in m under a cell.toml in mm scored every band 0 s; P3's trials labelled P1 were merged
    # into P1; a pose not commanded was scored
    s = tmp_path / "set"
    shutil.copytree(sim, s)
    rows = list(csv.reader((s / "iso" / "stabilization.csv").open()))
    h = rows[0]
    poses = list(dict.fromkeys(r[h.index("pose")] for r in rows[1:]))
    for r in rows[1:]:
        if edit == "metres":
            for c in "xyz":
                r[h.index(c)] = f"{float(r[h.index(c)]) / 1000:.9f}"
        elif r[h.index("pose")] == poses[-1]:  # P3's trials as further trials of P1, or of a pose not commanded
            r[h.index("pose")], r[h.index("trial")] = "P1" if edit == "relabelled" else "P7", "x" + r[h.index("trial")]
    with (s / "iso" / "stabilization.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    assert poses[-1] != "P1"
    assert main(["iso", str(s), "--out", str(tmp_path / "res")]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words) and "Traceback" not in err and not (tmp_path / "res").exists()


@pytest.mark.parametrize("name, column, value, words", [
    ("path.csv", "x", "1e30", ["path.csv: row 2: position (1e+30", "more than 1000 m"]),
    ("stabilization.csv", "t", "1e300", ["stabilization.csv: row 2, column 't': 1e+300 s"]),
])
def test_iso_samples_far_off_in_space_or_time_are_refused(sim, tmp_path, capsys, name, column, value, words):
    # sweep 7: a sample at 1e30 mm only dropped its trace; a time of 1e300 s was reported without its row
    s = tmp_path / "set"
    shutil.copytree(sim, s)
    rows = list(csv.reader((s / "iso" / name).open()))
    rows[1][rows[0].index(column)] = value
    with (s / "iso" / name).open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    assert main(["iso", str(s), "--out", str(tmp_path / "res")]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words) and "Traceback" not in err, err


def test_a_pose_test_short_of_the_standard_is_a_warning(sim, tmp_path, capsys):
    # sweep 7: 2 cycles instead of 30, and a commanded pose never recorded, were scored without a word
    s = tmp_path / "set"
    shutil.copytree(sim, s)
    rows = list(csv.reader((s / "iso" / "pose.csv").open()))
    h = rows[0]
    cycles = list(dict.fromkeys(r[h.index("cycle")] for r in rows[1:]))[:2]
    kept = [r for r in rows[1:] if r[h.index("cycle")] in cycles and r[h.index("pose")] != "P5"]
    with (s / "iso" / "pose.csv").open("w", newline="") as f:
        csv.writer(f).writerows([h] + kept)
    with open(s / "cell.toml") as f:
        cell = f.read()
    (s / "cell.toml").write_text(cell.replace('["P3", "P5"]', '["P3", "P4"]').replace('["P2", "P5"], ', ''))
    assert main(["iso", str(s), "--out", str(tmp_path / "res")]) == 0
    r = json.loads((tmp_path / "res" / "iso.json").read_text())
    assert r["status"] == "warning" and r["pose"]["P1"]["n"] == 2 and "P5" not in r["pose"]
    assert any("attained 2 times at the fewest, ISO 9283 asks 30" in x for x in r["reasons"])
    assert any("commanded pose P5 never recorded" in x for x in r["reasons"])
    capsys.readouterr()


def test_attained_poses_far_off_are_scored_within_reason_and_refused_beyond(sim, tmp_path, capsys):
    # 30 mm off every command (a badly set-up TCP: beyond a robot's error, within 10 % of the reach) is scored
    # as such; 300 mm off (another frame or unit) is refused naming the file and the row
    for shift, code in ((30.0, 0), (300.0, 2)):
        s = tmp_path / f"set{shift:g}"
        shutil.copytree(sim, s)
        rows = list(csv.reader((s / "iso" / "pose.csv").read_text().splitlines()))
        k = rows[0].index("x")
        for r in rows[1:]:
            r[k] = repr(float(r[k]) + shift)
        (s / "iso" / "pose.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")
        assert main(["iso", str(s), "--out", str(tmp_path / f"res{shift:g}")]) == code
        err = capsys.readouterr().err
        if code:
            assert "pose.csv: row 2" in err and "10% of the robot's reach" in err
        else:
            ap = json.loads((tmp_path / f"res{shift:g}" / "iso.json").read_text())["pose"]["Avg"]["AP_p"]
            assert 25.0 < ap < 35.0


def test_identify_says_why_recordings_it_could_not_score_are_missing(sim, tmp_path):
    # a broken iso/pose.csv: the identification is reported without the ISO part, and the report says why
    # instead of "the set has no ISO 9283 recordings" (sweep 4); calib report, from the folder, says the same
    s = tmp_path / "set"
    shutil.copytree(sim, s)
    lines = (s / "iso" / "pose.csv").read_text().splitlines()
    cells = lines[1].split(",")
    cells[-1] = ""
    (s / "iso" / "pose.csv").write_text("\n".join([lines[0], ",".join(cells)] + lines[2:]) + "\n")
    out = tmp_path / "cal"
    assert main(["identify", str(s), "--out", str(out), "--quiet"]) == 0
    assert not (out / "iso.json").exists()
    first = (out / "report.md").read_text()
    assert "ISO 9283 section left out of the report" in first and "has no ISO 9283 recordings" not in first
    assert main(["report", str(out)]) == 0
    assert (out / "report.md").read_text() == first


def test_orientation_results_do_not_depend_on_how_the_commanded_angles_are_written(sim, scored, tmp_path):
    # sweep 10: a commanded pitch beyond +-90 deg (iso-program --orientation 0,120,0) was compared component by
    # component with attained angles re-expressed with the pitch within +-90: AP_b -60, AP_c 180, RP_a 549 deg.
    # The same rotations written the other way, (a + 180, 180 - b, c + 180), must score the same (the pitch's
    # deviation changes sign with its direction, 180 - b)
    d = copy_set(sim, tmp_path / "set")
    rows = rows_of(d / "iso" / "commanded.csv")
    k = [rows[0].index(c) for c in "abc"]
    for r in rows[1:]:
        a, b, c = (float(r[i]) for i in k)
        r[k[0]], r[k[1]], r[k[2]] = f"{a + 180:.6f}", f"{180 - b:.6f}", f"{c + 180:.6f}"
    write_rows(d / "iso" / "commanded.csv", rows)
    assert main(["iso", str(d), "--out", str(tmp_path / "res")]) == 0
    again = json.loads((tmp_path / "res" / "iso.json").read_text())
    for pose, values in scored[1]["pose"].items():
        for key, v in values.items():
            assert again["pose"][pose][key] == pytest.approx(-v if key == "AP_b" else v, abs=1e-6), (pose, key)


def test_a_commanded_pitch_at_gimbal_lock_is_said():
    # sweep 10: commanded (0, 90, 0) with 0.01 deg of noise scored RP_a 314 deg, exit 0, no word
    from pathlib import Path
    from types import SimpleNamespace

    from calib.iso.tables import _shortfalls

    commanded = {"P1": (np.zeros(3), np.radians([0.0, 88.0, 0.0])), "P2": (np.zeros(3), np.radians([180.0, 0, 0]))}
    poses = SimpleNamespace(source=Path("pose.csv"), pose=np.array(["P1", "P2"] * 30), abc=np.zeros((60, 3)),
                            direction=None, xyz=np.random.default_rng(0).normal(0.0, 1e-5, (60, 3)))
    out = _shortfalls(SimpleNamespace(poses=poses, commanded=commanded, angle_unit="deg"))
    assert len(out) == 1 and "pose P1 at a pitch b near +-90 deg" in out[0], out


def test_pooled_approach_directions_are_said():
    # sweep 10: with a direction column a pose's AP and RP pool every direction (RP_l 25 times a direction's own)
    from pathlib import Path
    from types import SimpleNamespace

    from calib.iso.tables import _shortfalls

    commanded = {"P1": (np.zeros(3), None), "P2": (np.zeros(3), None)}
    poses = SimpleNamespace(source=Path("pose.csv"), pose=np.array(["P1", "P1", "P2", "P2"] * 30),
                            direction=np.array(["+x", "-x", "+x", "+x"] * 30), abc=None,
                            xyz=np.random.default_rng(0).normal(0.0, 1e-5, (120, 3)))
    out = _shortfalls(SimpleNamespace(poses=poses, commanded=commanded, angle_unit="deg"))
    assert len(out) == 1 and "the AP and RP of pose P1 pool 2 approach directions" in out[0], out


def test_positions_that_drift_with_the_cycles_are_named(sim, tmp_path):
    # sweep 13C: x += 0.2 mm over the 30 cycles made RP_l 14 times larger without a word
    out = tmp_path / "out"
    assert main(["iso", str(sim), "--out", str(out)]) == 0
    assert not any("drift" in r for r in json.loads((out / "iso.json").read_text()).get("reasons", []))
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "pose.csv")
    x, cycle = rows[0].index("x"), rows[0].index("cycle")
    for row in rows[1:]:
        row[x] = f"{float(row[x]) + 0.2 * (int(row[cycle]) - 1) / 29:.6f}"
    write_rows(s / "iso" / "pose.csv", rows)
    assert main(["iso", str(s), "--out", str(out), "--force"]) == 0
    r = json.loads((out / "iso.json").read_text())
    assert r["status"] == "warning"
    assert any("drift with the cycles (0.2" in x and "mm over the test" in x for x in r["reasons"])


def test_directions_recorded_in_blocks_are_no_drift():
    # review: 30 "+x" cycles then 30 "-x", 0.05 mm apart (vAP's business), read as a 0.07 mm drift; and scatter
    # ten times larger along one axis raised false drifts (0.4-0.7 % per pose): each direction and coordinate apart
    from pathlib import Path
    from types import SimpleNamespace

    from calib.iso.tables import _shortfalls

    rng = np.random.default_rng(1)
    xyz = rng.normal(0.0, 1e-5, (60, 3)) * [1.0, 0.1, 0.1]
    xyz[30:, 0] += 5e-5
    poses = SimpleNamespace(source=Path("pose.csv"), pose=np.array(["P1"] * 60), abc=None, xyz=xyz,
                            direction=np.array(["+x"] * 30 + ["-x"] * 30))
    out = _shortfalls(SimpleNamespace(poses=poses, commanded={"P1": (np.zeros(3), None)}, angle_unit="deg"))
    assert not any("drift" in x for x in out), out
    trials = [_shortfalls(SimpleNamespace(
        commanded={"P1": (np.zeros(3), None)}, angle_unit="deg",
        poses=SimpleNamespace(source=Path("pose.csv"), pose=np.array(["P1"] * 30), abc=None, direction=None,
                              xyz=rng.normal(0.0, 1e-5, (30, 3)) * [1.0, 0.1, 0.1]))) for _ in range(300)]
    assert sum(any("drift" in x for x in t) for t in trials) <= 1  # clean, anisotropic: about 1e-4 per pose


def test_a_dropout_in_a_stabilization_trial_leaves_that_part_out(sim, tmp_path):
    # sweep 13C: 32 ms without samples read as settled at once; now exit 3, the others scored
    s = copy_set(sim, tmp_path / "s")
    rows = rows_of(s / "iso" / "stabilization.csv")
    t, trial = rows[0].index("t"), rows[0].index("trial")
    first = [k for k, row in enumerate(rows[1:], 1) if row[trial] == rows[1][trial]]
    times = [float(rows[k][t]) for k in first]
    gap = [k for k, v in zip(first, times) if times[0] + 0.2 * (times[-1] - times[0]) < v < times[0] + 0.4 *
           (times[-1] - times[0])]
    write_rows(s / "iso" / "stabilization.csv", [row for k, row in enumerate(rows) if k not in set(gap)])
    assert main(["iso", str(s), "--out", str(tmp_path / "out")]) == 3
    r = json.loads((tmp_path / "out" / "iso.json").read_text())
    assert r["status"] == "failed" and r["pose"] and "stabilization" not in r
    reason = next(x for x in r["reasons"] if "no sample for" in x)
    assert "tracker dropout" in reason and "did not settle" not in reason


def test_the_avg_row_gives_no_mean_of_the_counts():
    # sweep 24A: Table 5's Avg row printed 'n 2.5' for paths of 3 and 2 traces (iso.json keeps the plain mean)
    from calib.iso.tables import tables

    rows = {"A": {"AT_p": 0.1, "RT_p": 0.2, "m": 10, "n": 3}, "B": {"AT_p": 0.3, "RT_p": 0.4, "m": 10, "n": 2}}
    rows["Avg"] = {"AT_p": 0.2, "RT_p": 0.3, "m": 10.0, "n": 2.5}
    (title, headers, _, body), = [t for t in tables({"path": rows}) if t[0].startswith("Table 5")]
    avg = dict(zip(headers, body[-1]))
    assert avg["n"] == avg["m"] == "" and avg["AT_p mm"] == "0.2000"
    assert dict(zip(headers, body[0]))["n"] == "3"
