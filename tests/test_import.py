"""`calib import FORMAT`: sets from instrument files (calib.importers, calib.workflows.importing), on small
files written here; the real datasets go through the same command in tests/real_sets.py."""

import csv
import math

import numpy as np
import pytest

from calib.cli import main
from calib.frames import quat_to_matrix, rot_x, rot_y, rot_z
from calib.measurements import load_set
from test_cli import one_error_line

Q = [[0.1 * k, -0.5 - 0.1 * k, 0.8, 0.2 * k, 0.5, -0.3 * k] for k in range(1, 7)]  # rad, ur5


def _leica(tmp_path, remark=" (a remark)", extra_line=""):
    export, joints = tmp_path / "scan.txt", tmp_path / "joints.txt"
    lines = []
    for k in range(1, 7):
        lines.append(f"Pos {k}{remark if k == 2 else ''}\r")
        for s in range(2):
            lines.append(f"Cnt=1  X={-5000 - 10 * k + s * 0.01:.3f} Y= -4000.000 Z= {100 * k:.3f} "
                         f"RotX=    0.100 RotY=   -0.200 RotZ=   {0.3 * k:.3f}\r")
        lines.append("\r")
    export.write_text("\n".join(lines) + extra_line)
    joints.write_text("\n".join(f"{k},{','.join(str(v) for v in Q[k - 1])}" for k in range(1, 7)) + "\n")
    return export, joints


def test_leica_tscan_every_sample_a_row_with_its_orientation(tmp_path):
    export, joints = _leica(tmp_path)
    out = tmp_path / "set"
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out", str(out),
                 "--probe-angles", "rad", "--probe-turn-deg", "90", "--hold-out-every", "3"]) == 0
    s = load_set(out)
    assert len(s.calibration) == 8 and len(s.validation) == 4  # poses 3 and 6 held out, 2 samples each
    assert set(s.validation.pose) == {"3", "6"}
    np.testing.assert_allclose(s.calibration.q[0], Q[0])
    np.testing.assert_allclose(s.calibration.xyz[0], [-5.010, -4.0, 0.1])  # mm -> m
    R = quat_to_matrix(s.calibration.quat[0])
    np.testing.assert_allclose(R, rot_z(math.pi / 2) @ rot_z(0.3) @ rot_y(-0.2) @ rot_x(0.1), atol=1e-12)
    rows = list(csv.DictReader((out / "poses.csv").open()))
    assert rows[0]["x"] == "-5010.000" and rows[1]["sample"] == "2"  # the numbers as written


def test_leica_joints_file_with_trailing_empty_fields(tmp_path):
    # a spreadsheet's export adds empty fields at the ends of lines: ignored, as in every other table (sweep 4)
    export, joints = _leica(tmp_path)
    joints.write_text("".join(line + ",,\n" for line in joints.read_text().splitlines()))
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out",
                 str(tmp_path / "set")]) == 0
    np.testing.assert_allclose(load_set(tmp_path / "set").calibration.q[0], Q[0])


@pytest.mark.parametrize("edit, words", [
    (dict(extra_line="\nthe operator's note\n"), ["scan.txt: line 25", "neither a 'Pos N' line nor a sample"]),
    (dict(remark="\nCnt=1 X=1 Y=2 RotX=0 RotY=0 RotZ=0"), ["scan.txt: line 6", "sample without Z"]),
    (dict(remark="\nCnt=1 X=1 Y=2 Z=3 RotX=0 RotY=0 RotZ=0 X=9"), ["scan.txt: line 6", "X= given twice"]),
    # a token not KEY=VALUE was dropped (sweep 25B: "X=3 160.4435", a thousands separator, read as X = 3 mm)
    (dict(remark="\nCnt=1 X=3 160.4435 Y=2 Z=3 RotX=0 RotY=0 RotZ=0"),
     ["scan.txt: line 6: '160.4435' is not KEY=VALUE (a number split by a space?)"]),
    (dict(remark="\nCnt=1 X=1 Y=2 Z= -224  0.5991 RotX=0 RotY=0 RotZ=0"), ["scan.txt: line 6: '0.5991' is not"]),
    (dict(remark="\nCnt=1 X=1 Y=2 Z=3 mm RotX=0 RotY=0 RotZ=0"), ["scan.txt: line 6: 'mm' is not KEY=VALUE"]),
])
def test_leica_tscan_lines_that_do_not_match_are_named(tmp_path, capsys, edit, words):
    export, joints = _leica(tmp_path, **edit)
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out",
                 str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert all(w in line for w in words), line
    assert not (tmp_path / "set").exists()


@pytest.mark.filterwarnings("error")  # a warning is a second line on stderr
def test_leica_joint_value_near_the_largest_float_is_one_error_line(tmp_path, capsys):
    # sweep 25B: 1e308 rad made numpy warn "overflow encountered in multiply" (the degrees hint) before the error
    export, joints = _leica(tmp_path)
    joints.write_text(joints.read_text().replace(f"3,{Q[2][0]},", "3,1e308,", 1))
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out",
                 str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert "column 'q1': 1e+308 is far outside the joint limits" in line, line


@pytest.mark.parametrize("q3, hint", [(1.3, False), (50.0, True)])
def test_the_degrees_hint_only_for_values_far_beyond_the_limits(tmp_path, capsys, q3, hint):
    # sweep 25B: radians a little beyond another robot's limits (the IRB 120's q3 <= 1.22) were said to "look like
    # degrees"; 50 "rad", 50 deg within them, still do
    export, joints = _leica(tmp_path)
    joints.write_text(joints.read_text().replace(f"1,{Q[0][0]},{Q[0][1]},{Q[0][2]},", f"1,{Q[0][0]},{Q[0][1]},{q3},"))
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "abb_irb120", "--out",
                 str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert f"column 'q3': {q3:g} is outside the joint limits [-1.91986, 1.22173]" in line, line
    assert ("look like degrees" in line) == hint, line


def test_leica_tscan_pose_without_joints(tmp_path, capsys):
    export, joints = _leica(tmp_path)
    joints.write_text("\n".join(joints.read_text().splitlines()[:-1]) + "\n")  # pose 6 dropped
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out",
                 str(tmp_path / "set")]) == 2
    assert "no joints for pose 6" in one_error_line(capsys.readouterr().err, "import")


def _qualisys(path, n=8, seed=0):
    rng = np.random.default_rng(seed)
    names = [f"j{k}" for k in range(1, 7)]
    with path.open("w") as f:
        f.write(",".join([f"{a}{m}" for m in (1, 2) for a in "xyz"] + names + ["marker_std_mm"]) + "\n")
        for _ in range(n):
            f.write(",".join(f"{v:.6f}" for v in [*rng.uniform(0.2, 0.6, 6), *rng.uniform(-1, 1, 6), 0.1]) + "\n")


def test_qualisys_static_markers_as_targets(tmp_path):
    _qualisys(tmp_path / "a.csv")
    _qualisys(tmp_path / "b.csv", n=5, seed=1)
    out = tmp_path / "set"
    # the ur5 model is in mm/deg: the set is in m/rad, so its joints are read as radians
    assert main(["import", "qualisys-static", str(tmp_path / "a.csv"), "--validation", str(tmp_path / "b.csv"),
                 "--model", "ur5", "--markers", "1,2", "--out", str(out)]) == 0
    s = load_set(out)
    assert len(s.calibration) == 16 and len(s.validation) == 10 and set(s.calibration.target) == {"M1", "M2"}
    assert s.length_unit == "m" and s.instrument.sigma == pytest.approx(0.0005)
    assert s.calibration.pose[0] == "A001" and s.validation.pose[-1] == "B005"


@pytest.mark.parametrize("args, words", [
    (["--joint-columns", "j1,j1,j3,j4,j5,j6"], "--joint-columns: column 'j1' named twice"),  # sweep 17A: q1 == q2
    (["--markers", ""], "--markers: no marker in ''"),  # sweep 17A: taken silently as marker 1
])
def test_qualisys_static_options_that_name_nothing_or_twice(tmp_path, capsys, args, words):
    _qualisys(tmp_path / "a.csv")
    assert main(["import", "qualisys-static", str(tmp_path / "a.csv"), "--model", "ur5", *args,
                 "--out", str(tmp_path / "set")]) == 2
    assert words in one_error_line(capsys.readouterr().err, "import")
    assert not (tmp_path / "set").exists()


def test_qualisys_static_missing_marker_is_named(tmp_path, capsys):
    _qualisys(tmp_path / "a.csv")
    assert main(["import", "qualisys-static", str(tmp_path / "a.csv"), "--model", "ur5", "--markers", "3",
                 "--out", str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert "a.csv" in line and "no column 'x3' (marker 3)" in line


def _points(path, points=(1, 2), unit="mm", angle="deg", n=6, single=False):
    cols = ["pose"] + [f"q{k}_{angle}" for k in range(1, 7)]
    cols += [f"p{a}_{unit}" for a in "xyz"] if single else [f"p{p}{a}_{unit}" for p in points for a in "xyz"]
    rng = np.random.default_rng(2)
    with path.open("w") as f:
        f.write(",".join(cols) + "\n")
        for i in range(n):
            f.write(",".join([str(i + 1)] + [f"{v:.4f}" for v in rng.uniform(-40, 40, 6)]
                             + [f"{v:.4f}" for v in rng.uniform(100, 600, len(cols) - 7)]) + "\n")


def test_points_csv_calibration_and_a_validation_point(tmp_path):
    _points(tmp_path / "cal.csv")
    _points(tmp_path / "test.csv", single=True)
    out = tmp_path / "set"
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--validation", str(tmp_path / "test.csv"),
                 "--validation-target", "P9", "--model", "abb_irb120", "--sigma", "0.05", "--out", str(out)]) == 0
    s = load_set(out)
    assert list(s.model.targets) == ["P1", "P2", "P9"] and len(s.calibration) == 12 and len(s.validation) == 6
    assert s.length_unit == "mm" and s.angle_unit == "deg"


def test_names_with_quotes_and_line_breaks_survive_into_cell_toml(tmp_path):
    # the instrument's kind and a target's name are the user's text: written as TOML strings and keys, read back
    _points(tmp_path / "cal.csv")
    _points(tmp_path / "test.csv", single=True)
    out = tmp_path / "set"
    kind, target = 'tracker "B"\nsecond line', 'tip "9", left'
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--validation", str(tmp_path / "test.csv"),
                 "--validation-target", target, "--model", "abb_irb120", "--sigma", "0.05", "--kind", kind,
                 "--out", str(out)]) == 0
    s = load_set(out)
    assert s.instrument.kind == kind and list(s.model.targets) == ["P1", "P2", target]


def _points_with(path, name, copy_of):
    """_points, and a column ``name`` holding column ``copy_of``'s values plus 3 (another reading of it)."""
    _points(path)
    lines = path.read_text().splitlines()
    k = lines[0].split(",").index(copy_of)
    path.write_text("\n".join([lines[0] + "," + name]
                              + [line + f",{float(line.split(',')[k]) + 3:.4f}" for line in lines[1:]]) + "\n")


@pytest.mark.parametrize("make, args, words", [
    (lambda p: _points(p, unit="mm", angle="rad") or p.write_text(p.read_text().replace("p2z_mm", "p2z_m")), [],
     ["mixed units"]),
    (lambda p: _points(p), ["--sigma", "0.05", "--validation-target", "X"], None),  # valid: control case
    (lambda p: _points(p, single=True), ["--sigma", "0.05"], ["single point", "--validation-target"]),
    (lambda p: _points(p), [], ["give --sigma"]),
    # another format's options, silently ignored before (sweep 4: --hold-out-every gave no validation.csv)
    (lambda p: _points(p), ["--sigma", "0.05", "--hold-out-every", "3"], ["--hold-out-every", "leica-tscan", "points-csv"]),
    (lambda p: _points(p), ["--sigma", "0.05", "--probe-angles", "deg"], ["--probe-angles", "leica-tscan"]),
    (lambda p: _points(p), ["--sigma", "0.05", "--joint-columns", "a,b"], ["--joint-columns", "qualisys-static"]),
    (lambda p: _points(p), ["--sigma", "0.05", "--markers", "1"], ["--markers", "qualisys-static"]),
    (lambda p: _points(p), ["--sigma", "0.05", "--validation", "CAL"], ["the calibration recording itself"]),
    # a column given twice was read from one of its copies (sweep 7: 99.7 mm imported as 1099.7 mm)
    (lambda p: _points(p) or p.write_text("\n".join(line + "," + line.split(",")[-1] for line in
                                                    p.read_text().splitlines()) + "\n"), ["--sigma", "0.05"],
     ["cal.csv: duplicated column"]),
    (lambda p: _points(p) or p.write_text(p.read_text() + "\n\n"), ["--sigma", "0.05"], None),  # trailing blanks
    # an empty label became the pose "C" (sweep 17A; two of them one pose, "joint values that disagree")
    (lambda p: _points(p) or p.write_text(p.read_text().replace("\n3,", "\n,", 1)), ["--sigma", "0.05"],
     ["cal.csv: line 4, column pose: empty label"]),
    # two columns of one joint or coordinate: the last was read silently (sweep 25B: q01_deg beside q1_deg)
    (lambda p: _points_with(p, "q01_deg", "q1_deg"), ["--sigma", "0.05"],
     ["cal.csv: columns 'q1_deg' and 'q01_deg' are both joint 1"]),
    (lambda p: _points_with(p, "q2_rad", "q2_deg"), ["--sigma", "0.05"],
     ["cal.csv: columns 'q2_deg' and 'q2_rad' are both joint 2"]),
    (lambda p: _points_with(p, "p1x_m", "p1x_mm"), ["--sigma", "0.05"],
     ["cal.csv: columns 'p1x_mm' and 'p1x_m' are both point 1's x"]),
    (lambda p: _points_with(p, "p02y_mm", "p2y_mm"), ["--sigma", "0.05"],
     ["cal.csv: columns 'p2y_mm' and 'p02y_mm' are both point 2's y"]),
    # a row commented out with all its fields was imported as pose 'C#5' (sweep 25B): a comment line, as the
    # shorter ones are (every table calib reads refuses them, naming the row)
    (lambda p: _points(p) or p.write_text(p.read_text().replace("\n5,", "\n#5,", 1)), ["--sigma", "0.05"],
     ["cal.csv: row 6 is a comment ('#5'", "remove the comment lines"]),
])
def test_points_csv_errors(tmp_path, capsys, make, args, words):
    make(tmp_path / "cal.csv")
    args = [str(tmp_path / "cal.csv") if a == "CAL" else a for a in args]
    code = main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", "abb_irb120", "--out",
                 str(tmp_path / "set"), *args])
    if words is None:
        assert code == 0
        return
    assert code == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert all(w in line for w in words), line


def test_import_refuses_to_overwrite_without_force(tmp_path, capsys):
    _points(tmp_path / "cal.csv")
    args = ["import", "points-csv", str(tmp_path / "cal.csv"), "--model", "abb_irb120", "--sigma", "0.05",
            "--out", str(tmp_path / "set")]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2 and "--force" in one_error_line(capsys.readouterr().err, "import")
    assert main(args + ["--force"]) == 0


def test_an_imported_set_that_does_not_load_is_not_written(tmp_path, capsys):
    """Joint values beyond the model's limits: the check after import refuses the set, naming the input and the
    set's file that would not load."""
    _points(tmp_path / "cal.csv")
    text = (tmp_path / "cal.csv").read_text().splitlines()
    cells = text[1].split(",")
    cells[1] = "999"  # q1 = 999 deg
    (tmp_path / "cal.csv").write_text("\n".join([text[0], ",".join(cells), *text[2:]]) + "\n")
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", "abb_irb120", "--sigma", "0.05",
                 "--out", str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert str(tmp_path / "cal.csv") in line and "poses.csv: row" in line and not (tmp_path / "set").exists()
    # sweep 20B: "poses.csv: row 2" named a row of a file never written; the input line it came from is named
    assert f"poses.csv: row 2 (from {tmp_path / 'cal.csv'} line 2), column 'q1'" in line
    cells = text[2].split(",")
    cells[4] = "999"  # line 3's two points are rows 4 and 5 of poses.csv
    (tmp_path / "cal.csv").write_text("\n".join([text[0], text[1], ",".join(cells), *text[3:]]) + "\n")
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", "abb_irb120", "--sigma", "0.05",
                 "--out", str(tmp_path / "set")]) == 2
    assert f"poses.csv: row 4 (from {tmp_path / 'cal.csv'} line 3), column 'q4'" in capsys.readouterr().err


def test_import_errors_name_the_options_not_a_scratch_file(tmp_path, capsys):
    # sweep 20B: an unknown --model was reported as "/tmp/tmpXXXX/cell.toml [robot] model: unknown model"
    _points(tmp_path / "cal.csv")
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", "abb_irb12", "--sigma", "0.05",
                 "--out", str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert line.startswith("calib import: error: --model: unknown model 'abb_irb12'") and "tmp" not in line


def test_an_imported_set_the_nominal_model_cannot_explain_is_warned_of(tmp_path, capsys):
    # sweep 20B: another robot's model imported without a word (calib info then asked "is this the robot's model?")
    _points(tmp_path / "cal.csv")
    out = tmp_path / "set"
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", "abb_irb120", "--sigma", "0.05",
                 "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "nominal fit: the nominal model registers to" in captured.out
    assert "none of the usual misreadings explains it: is this the robot's model" in captured.err


def test_leica_tscan_probe_angles_beyond_a_turn_are_refused(tmp_path, capsys):
    # sweep 9: RotX = 1000 (or 1e300) was imported, the orientation garbage
    export, joints = _leica(tmp_path)
    export.write_text(export.read_text().replace("RotX=    0.100", "RotX= 1000.000", 1))
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out",
                 str(tmp_path / "set"), "--probe-angles", "rad"]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert "pose 1, sample 1: RotX = 1000.000 is more than a turn in rad" in line, line
    assert main(["import", "leica-tscan", str(export), "--joints", str(joints), "--model", "ur5", "--out",
                 str(tmp_path / "set")]) == 0  # without --probe-angles the angles are not read


def test_points_csv_reads_a_prismatic_joint_in_its_own_length_unit(tmp_path, capsys):
    # sweep 17B: a SCARA's prismatic joint could only be named _deg or _rad, and was then read in the points'
    # length unit: a ROS-style file (radians, the stroke in m, points in mm) imported 1000 times too short
    from models import SCARA

    model = tmp_path / "scara.toml"
    model.write_text(SCARA)
    rows = ["pose,q1_rad,q2_rad,q3_m,q4_rad,p1x_mm,p1y_mm,p1z_mm"]
    rows += [f"{k},{0.1 * k},{-0.2 * k},{0.02 * k},{0.3},{300 + k},{100 - k},{200 - 10 * k}" for k in range(1, 8)]
    (tmp_path / "cal.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "set"
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", str(model), "--sigma", "0.01",
                 "--out", str(out)]) == 0
    s = load_set(out)
    assert s.length_unit == "mm" and s.angle_unit == "rad"
    np.testing.assert_allclose(s.calibration.q[:, 2], [20.0 * k * 1e-3 for k in range(1, 8)])  # m, as read
    (tmp_path / "cal.csv").write_text("\n".join(rows).replace("q3_m", "q3_rad") + "\n")
    assert main(["import", "points-csv", str(tmp_path / "cal.csv"), "--model", str(model), "--sigma", "0.01",
                 "--out", str(tmp_path / "set2")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert "column q3_rad: joint 3 of the model is prismatic" in line, line


@pytest.mark.parametrize("args, edit, said", [
    (["--sigma", "0.5"], None, "--sigma (1-sigma per coordinate, the input's length unit): expected a number"),
    ([], "cm", "the positions were read in m and look like mm"),
])
def test_a_set_error_about_its_cell_toml_is_said_of_the_import_inputs(tmp_path, capsys, args, edit, said):
    """Sweep 25B: an imported set's errors named a cell.toml [instrument] sigma or [units] length the user never
    wrote (the import wrote them from --sigma and the format's unit)."""
    _qualisys(tmp_path / "a.csv")
    if edit == "cm":  # the markers' columns written in cm, where the format reads m
        lines = (tmp_path / "a.csv").read_text().splitlines()
        lines[1:] = [",".join(f"{float(v) * 100:.4f}" if i < 6 else v for i, v in enumerate(r.split(",")))
                     for r in lines[1:]]
        (tmp_path / "a.csv").write_text("\n".join(lines) + "\n")
    assert main(["import", "qualisys-static", str(tmp_path / "a.csv"), "--model", "ur5", "--markers", "1,2",
                 *args, "--out", str(tmp_path / "set")]) == 2
    line = one_error_line(capsys.readouterr().err, "import")
    assert said in line and "cell.toml" not in line
