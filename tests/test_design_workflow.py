"""``calib design`` end to end: a model alone, a measurement set, and the user errors."""

import csv
import io
import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calib.cli import main
from calib.robots.model_file import load_model

REPO = Path(__file__).resolve().parents[1]
SET = REPO / "data" / "aubo_i5"


def read_csv(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def check_folder(out: Path, n: int, model) -> dict:
    assert sorted(p.name for p in out.iterdir()) == [".calib", "design.json", "design.png", "poses.csv"]
    rows = read_csv(out / "poses.csv")
    assert list(rows[0]) == ["pose"] + [f"q{k + 1}" for k in range(model.chain.dof)] and len(rows) == n
    q = np.radians([[float(r[f"q{k + 1}"]) for k in range(model.chain.dof)] for r in rows])
    assert np.all((q >= model.chain.lower - 1e-9) & (q <= model.chain.upper + 1e-9))
    assert len({tuple(r.values())[1:] for r in rows}) == n
    assert (out / "design.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return json.loads((out / "design.json").read_text())


def test_design_for_a_model_alone(tmp_path):
    out = tmp_path / "tmp"
    p = subprocess.run([sys.executable, "-m", "calib.cli", "design", "aubo_i5", "--poses", "30", "--candidates", "3000",
                        "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "chosen" in p.stdout and "random" in p.stdout
    d = check_folder(out, 30, load_model("aubo_i5"))
    for label in ("chosen", "random"):
        assert set(d[label]) == {"O1", "O2", "O3", "O4", "O5", "D", "A", "E", "I", "predicted_rms_mm"}
    assert d["chosen"]["D"] > d["random"]["D"] and d["chosen"]["predicted_rms_mm"] > 0
    assert d["frame"].startswith("default") and d["candidates"]["n"] == 3000
    assert "j1.theta" in [u["name"] for u in d["parameters"]["unidentifiable"]]  # the base frame absorbs it


def test_the_robots_repeatability_adds_to_the_predicted_error_not_to_the_choice(tmp_path):
    """--repeatability-mm: the predicted error with the robot's repeatability beside the instrument-only one,
    for the chosen, the random and the measured poses; the same poses chosen."""
    args = ["design", str(SET), "--poses", "20", "--candidates", "1500", "--method", "greedy"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--repeatability-mm", "0.03", "--out", str(tmp_path / "b")]) == 0
    a, b = (json.loads((tmp_path / x / "design.json").read_text()) for x in "ab")
    assert (tmp_path / "a" / "poses.csv").read_text() == (tmp_path / "b" / "poses.csv").read_text()
    assert "repeatability" not in a and "predicted_rms_with_repeatability_mm" not in a["chosen"]
    assert b["repeatability"]["RP_l_mm"] == 0.03
    assert b["repeatability"]["sigma_mm"] == pytest.approx(0.03 / 3.6161, rel=1e-4)
    for label in ("chosen", "random", "measured"):
        assert b[label]["predicted_rms_mm"] == a[label]["predicted_rms_mm"]
        assert b[label]["predicted_rms_with_repeatability_mm"] > b[label]["predicted_rms_mm"]
    assert "predicted_rms_with_repeatability_mm" in b["units"]


@pytest.mark.parametrize("value", ["0", "-0.02", "nan", "x"])
def test_a_repeatability_not_above_zero_is_refused(tmp_path, value, capsys):
    with pytest.raises(SystemExit) as e:
        main(["design", "aubo_i5", "--poses", "20", f"--repeatability-mm={value}", "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "--repeatability-mm" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_design_for_a_set_reports_the_measured_poses(tmp_path):
    out = tmp_path / "next"
    assert main(["design", str(SET), "--poses", "20", "--candidates", "1500", "--method", "greedy", "--criterion", "A",
                 "--out", str(out)]) == 0
    d = check_folder(out, 20, load_model("aubo_i5"))
    assert d["measured"]["n_poses"] == 100 and d["measured"]["n_rows"] == 300 == d["measured"]["n_rows_used"]
    assert d["frame"].startswith("registered")
    assert d["measured"]["O3"] > 0 and d["chosen"]["A"] < d["random"]["A"]


def test_task_poses_file_and_relaxation_bound(tmp_path):
    task = tmp_path / "task.csv"
    task.write_text("pose,q1,q2,q3,q4,q5,q6\nT1,0,10,20,30,40,50\nT2,10,-20,30,-40,50,-60\n")
    out = tmp_path / "rel"
    assert main(["design", "aubo_i5", "--poses", "12", "--candidates", "150", "--method", "relaxation",
                 "--task-poses", str(task), "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    assert d["task_poses"] == str(task)
    assert d["relaxation_bound"]["D"] >= d["chosen"]["D"]


def test_workspace_box_range_and_floor_are_honoured(tmp_path):
    from calib.workflows.design import load_design_cell
    from calib.robots.predict import predict_positions

    out = tmp_path / "box"
    assert main(["design", "aubo_i5", "--poses", "10", "--candidates", "400", "--box-mm=-10000,-10000,-10000,3000,10000,10000",
                 "--range-m", "2.2,3.4", "--floor-mm", "200", "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    ws = d["candidates"]["workspace"]
    assert ws["box_max"] == pytest.approx([3.0, 10.0, 10.0]) and ws["floor"] == pytest.approx(0.2)
    assert (ws["min_distance"], ws["max_distance"]) == (2.2, 3.4) and d["candidates"]["rejected"]["box"] > 0
    model = load_design_cell("aubo_i5").model
    rows = read_csv(out / "poses.csv")
    q = np.radians([[float(r[f"q{k + 1}"]) for k in range(6)] for r in rows])
    names = list(model.targets)
    xyz = predict_positions(model, np.repeat(q, len(names), axis=0), names * len(q))  # measurement frame, m
    base = predict_positions(replace(model, measurement_to_base=None), np.repeat(q, len(names), axis=0), names * len(q))
    assert xyz[:, 0].max() <= 3.0 and base[:, 2].min() > 0.2
    assert np.all((np.linalg.norm(xyz, axis=1) >= 2.2) & (np.linalg.norm(xyz, axis=1) <= 3.4))


@pytest.mark.parametrize("args, message", [
    (["--box-mm", "0,0,0,1,1"], "--box-mm: expected 6 comma-separated finite numbers"),
    (["--box-mm", "0,0,0,1,-1,1"], "--box-mm: each minimum must be below its maximum"),
    (["--range-m", "5,1"], "--range-m: expected 0 <= MIN < MAX (m)"),
    (["--cell", str(SET / "cell.toml")], "give --cell only with a MODEL"),
    (["--method", "relaxation", "--criterion", "O2"], "not concave"),
    (["--candidates", "5"], "fewer than"),
    (["--criterion", "I", "--task-poses", "HEADER_ONLY"], "no data rows"),
    # enough coordinates in number; the parameters seen least named (sweep 24F)
    (["--poses", "4", "--candidates", "500"], "parameters of interest singular (so few poses do not separate every "
                                             "parameter; the least seen: j5.d, j2.a, j3.a)"),
])
def test_user_errors_exit_2_with_one_line(tmp_path, capsys, args, message):
    source = str(SET) if "--cell" in args else "aubo_i5"
    if "HEADER_ONLY" in args:
        (tmp_path / "task.csv").write_text("pose,q1,q2,q3,q4,q5,q6\n")
        args = [str(tmp_path / "task.csv") if a == "HEADER_ONLY" else a for a in args]
    assert main(["design", source, "--poses", "10", "--out", str(tmp_path / "o"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("calib design: error: ") and message in err[0]


@pytest.mark.parametrize("criterion", ["D", "I"])
def test_design_for_the_registration_level(tmp_path, criterion):
    # the frame and the targets are what the poses are chosen for: no nuisance parameters to marginalise
    out = tmp_path / "reg"
    assert main(["design", "aubo_i5", "--poses", "10", "--candidates", "500", "--level", "registration",
                 "--criterion", criterion, "--out", str(out)]) == 0
    d = check_folder(out, 10, load_model("aubo_i5"))
    assert d["chosen"]["D"] > d["random"]["D"]


def test_existing_output_needs_force(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    assert main(["design", "aubo_i5", "--poses", "10", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("extra, words", [
    (["--cell", "/nonexistent/cell.toml"], "--cell /nonexistent/cell.toml: no such file or folder"),
    (["--collision-margin-mm", "50"], "need --collision"),
    (["--collision-packages", "meshes"], "need --collision"),
])
def test_design_options_that_would_be_ignored_are_refused(tmp_path, capsys, extra, words):
    # sweep 8: a margin without --collision was ignored; --cell /nonexistent said "/cell.toml: missing file"
    assert main(["design", "ur5", "--poses", "10", "--candidates", "100", "--out", str(tmp_path / "d"), *extra]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and not (tmp_path / "d").exists()


def test_repeated_readings_add_no_information_to_the_measured_poses(tmp_path):
    # sweep 10: a UR5 set of 27 poses read 5 times each was credited with 5 times their information (D 30561
    # against 6342 for one reading each), and looked better than the new design
    import csv
    import json
    import shutil

    twice = tmp_path / "twice"
    shutil.copytree(SET, twice, ignore=shutil.ignore_patterns("iso*"))
    rows = list(csv.reader((SET / "poses.csv").read_text().splitlines()))
    out = [rows[0] + ["sample"]]
    for r in rows[1:]:
        out += [r + ["1"], r[:-3] + [f"{float(v) + 0.004:.6f}" for v in r[-3:]] + ["2"]]
    (twice / "poses.csv").write_text("\n".join(",".join(r) for r in out) + "\n")
    got = {}
    for name, folder in (("once", SET), ("twice", twice)):
        assert main(["design", str(folder), "--poses", "20", "--candidates", "600", "--method", "greedy",
                     "--out", str(tmp_path / f"d_{name}")]) == 0
        got[name] = json.loads((tmp_path / f"d_{name}" / "design.json").read_text())["measured"]
    assert got["twice"]["n_rows"] == 2 * got["once"]["n_rows"] and got["twice"]["n_rows_used"] == got["once"]["n_rows"]
    assert got["twice"]["D"] == pytest.approx(got["once"]["D"], rel=1e-6)


def test_a_calibrated_model_designs_with_its_own_targets_and_frame(tmp_path):
    # sweep 12C: `calib design CAL.toml --cell SET` took the imported cell.toml's placeholder target (the flange
    # origin, a probe 370 mm away), and CAL.toml alone the virtual tracker's T1..T3: designs for another tool
    from calib.workflows.design import load_design_cell
    from calib.measurements import load_set
    from calib.robots.model_file import model_to_toml
    from calib.virtual_cell import simulate_set
    from calib.workflows.identify import calibrate

    simulate_set("ur5", tmp_path / "s", 30, 5, 2)
    result = calibrate(load_set(tmp_path / "s"))
    model_toml = tmp_path / "model.toml"
    model_toml.write_text(model_to_toml(result.model))
    cal = load_model(model_toml)
    cell = tmp_path / "cell.toml"
    text = (tmp_path / "s" / "cell.toml").read_text()
    placeholder = "\n".join(f"{k} = [0.0, 0.0, 0.0]" if k in cal.targets else line
                            for line in text.splitlines() for k in [line.split("=")[0].strip()])
    cell.write_text(placeholder + "\n")
    for c in (load_design_cell(str(model_toml)), load_design_cell(str(model_toml), str(cell))):
        assert set(c.model.targets) == set(cal.targets)
        for k, v in cal.targets.items():
            np.testing.assert_array_equal(c.model.targets[k], v)
        np.testing.assert_array_equal(c.model.measurement_to_base, cal.measurement_to_base)
        assert c.frame == f"{model_toml} [frames]" and c.targets_from == {k: "model" for k in cal.targets}
    assert load_design_cell("ur5").targets_from == {"T1": "default", "T2": "default", "T3": "default"}


def test_a_tool_down_robot_fails_early_and_designs_with_a_sideways_smr(tmp_path, capsys):
    # sweep 13B: a SCARA (its flange z always down, the tracker above) drew 8 million candidates for 25 s before
    # refusing, with no way to say that its SMRs face sideways; now it stops at the first batch none passes,
    # names the options, and --smr-axis turns the SMRs
    from models import SCARA

    model = tmp_path / "scara.toml"
    model.write_text(SCARA)
    out = tmp_path / "d"
    assert main(["design", str(model), "--poses", "20", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "only 0 of 16384 candidate poses" in err and "'cone' (--acceptance-angle, --smr-axis)" in err
    assert main(["design", str(model), "--poses", "30", "--smr-axis", "1,0,0", "--acceptance-angle", "60",
                 "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    assert d["candidates"]["workspace"]["axis"] == [1.0, 0.0, 0.0] and d["chosen"]["D"] > d["random"]["D"]
    assert main(["design", str(model), "--poses", "30", "--smr-axis", "0,0,0", "--out", str(out), "--force"]) == 2
    assert "--smr-axis: expected a direction" in capsys.readouterr().err


def test_a_set_too_small_to_register_is_a_one_line_error(tmp_path, capsys):
    # review: one pose (9 coordinates for 9 frame and target parameters) died in the solver's "underdetermined"
    assert main(["simulate", "ur5", "--out", str(tmp_path / "s"), "--poses", "1", "--validation", "0"]) == 0
    capsys.readouterr()
    assert main(["design", str(tmp_path / "s"), "--poses", "20", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be registered on its 3 rows for the design" in err[0], err


def test_task_poses_in_radians_and_a_level_below_geometric_are_warned_of(tmp_path, capsys):
    # sweep 22B: task poses in radians under deg were read as +-1 deg without a word; at level offsets the
    # prediction (0.014 mm) took the link errors as exact (1.27 mm reached)
    from calib.cli import main

    (tmp_path / "task.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nH1,0.1,0.2,0.3,0.1,0.2,0.3\n"
                                       "H2,1.1,-0.2,0.5,0.1,0.2,0.3\n")
    assert main(["design", "aubo_i5", "--poses", "12", "--candidates", "500", "--criterion", "I", "--task-poses",
                 str(tmp_path / "task.csv"), "--level", "offsets", "--out", str(tmp_path / "d")]) == 0
    err = capsys.readouterr().err
    assert "task.csv: every revolute joint value is within +-3.15: they look like radians, and the model's angle " \
           "unit is deg" in err
    assert "at level offsets the predicted figures take the parameters it leaves out" in err
    d = json.loads((tmp_path / "d" / "design.json").read_text())
    assert len(d["warnings"]) == 2


def test_a_design_names_the_parameters_of_interest_it_would_leave_poorly_determined(tmp_path, capsys):
    # sweep 22B: at the compliance level j6.k (joint 6 sees almost no gravity torque) kept a 1-sigma of 0.105
    # rad/(N m), 5000 times a real compliance, counted "of interest" without a word (the sweep's own computation
    # of the 1-sigma at those poses: 0.105)
    from calib.cli import main

    assert main(["design", "aubo_i5", "--poses", "40", "--level", "compliance", "--candidates", "1000", "--out",
                 str(tmp_path / "d")]) == 0
    d = json.loads((tmp_path / "d" / "design.json").read_text())
    poor = {p["name"]: p for p in d["parameters"]["poorly_determined"]}
    assert "j6.k" in poor and poor["j6.k"]["std"] > 1e-2 and poor["j6.k"]["unit"] == "rad/(N m)"
    assert not any(n.endswith((".a", ".d")) for n in poor)  # the geometry is well determined
    assert "would be poorly determined" in capsys.readouterr().err
    assert main(["design", "aubo_i5", "--poses", "30", "--candidates", "1000", "--out", str(tmp_path / "g")]) == 0
    assert json.loads((tmp_path / "g" / "design.json").read_text())["parameters"]["poorly_determined"] == []


@pytest.mark.parametrize("kwargs, words", [
    ({"n": True}, "n: expected a whole number >= 1"), ({"n": 12.5}, "n: expected a whole number"),
    ({"seed": -1}, "seed: expected a whole number >= 0"), ({"level": "geo"}, "level: unknown level 'geo'"),
    ({"acceptance_deg": 200}, "acceptance_deg: expected a half-angle"),
    ({"repeatability_mm": float("nan")}, "repeatability_mm: expected a number > 0"),
])
def test_the_python_design_checks_its_arguments_as_the_command_does(kwargs, words):
    # sweep 22B: n=True designed one pose, 200 deg an SMR facing away, nan dropped the figure; others raw TypeErrors
    import calib
    from calib.errors import InputError

    args = {"n": 10} | kwargs
    with pytest.raises(InputError, match=re.escape(words)):
        calib.design("aubo_i5", args.pop("n"), n_candidates=500, **args)


def test_the_design_runs_with_one_blas_thread(monkeypatch):
    """Reread of stop 27: the one-BLAS-thread decorator had slid onto a helper above design(), which then ran
    with every BLAS thread (issue 14: they spin against a competing process on small matrices)."""
    from threadpoolctl import threadpool_info

    import calib.workflows.design as dw

    seen = []
    inner = dw._poorly_determined

    def spy(*args):
        seen.extend(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")
        return inner(*args)

    monkeypatch.setattr(dw, "_poorly_determined", spy)
    dw.design("aubo_i5", 30, n_candidates=300)
    assert seen and set(seen) == {1}, seen


def test_the_poorly_determined_parameters_count_the_robots_repeatability(tmp_path):
    """sweep 24F: with --repeatability-mm the predicted error counted the repeatability, the poorly determined
    parameters' 1-sigma did not (j4.k 2.12e-5 with or without it; 4.47e-5 over 30 virtual cells with that shared
    error, 5.56e-5 by the covariance with it). Checked against task_variance's own path to that covariance (a
    task 'pose' whose one row is the parameter)."""
    from calib.workflows.design import design, pose_set_information
    from identification.observability import task_variance

    kw = dict(n=40, level="compliance", n_candidates=1000)
    plain, rp = design("aubo_i5", **kw), design("aubo_i5", repeatability_mm=0.05, **kw)
    std = lambda d: {p["name"]: p["std"] for p in d.result["parameters"]["poorly_determined"]}  # noqa: E731
    a, b = std(plain), std(rp)
    assert set(a) <= set(b) and b["j4.k"] > 2 * a["j4.k"]
    space, index = rp.space, rp.order
    M = space.blocks.information(index)
    Q, shared = pose_set_information(space, index), rp.result["repeatability"]["sigma_mm"] * 1e-3
    i = space.ps.names.index("j4.k")
    row = np.zeros((3, M.shape[0]))
    row[0, list(space.ident.estimated).index(i)] = 1.0
    assert b["j4.k"] == pytest.approx(np.sqrt(task_variance(M, row, Q, shared)) * space.ps.scale[i], rel=1e-6)


def test_a_design_whose_poses_predict_worse_than_random_ones_says_so():
    """sweep 24F: at --level offsets the D design of 12 UR5 poses predicted 0.01452 mm RMS, random poses 0.01075
    (achieved on 60 virtual cells: 0.0143 and 0.0108), and nothing said it: D weighs the four joint zeros, not
    the frame and targets that carry most of the error at that level. At the geometric level the design wins."""
    from calib.workflows.design import design

    off = design("ur5", 12, level="offsets")
    chosen, random = off.result["chosen"]["predicted_rms_mm"], off.result["random"]["predicted_rms_mm"]
    assert chosen > random and any(w.startswith(f"the chosen poses predict {chosen:.4g} mm RMS, random ones")
                                   for w in off.result["warnings"])
    geo = design("ur5", 12)
    assert geo.result["chosen"]["predicted_rms_mm"] < geo.result["random"]["predicted_rms_mm"]
    assert not any("random ones" in w for w in geo.result["warnings"])


def test_a_parameter_no_pose_set_sees_is_named_as_such(tmp_path, capsys):
    # sweep 24K: the AUBO URDF's wrist3 carries 0.16 kg 0.18 mm off its axis: every compliance design was refused
    # with 'more poses are needed', at 40 poses as at 300
    from real_sets import dataset

    from calib.cli import main

    urdf = dataset("aubo_i5_official") / "aubo_i5.urdf"
    model = tmp_path / "aubo_urdf.toml"
    model.write_text(f'name = "aubo_urdf"\nurdf = "{urdf}"\nbase_link = "base_link"\ntip_link = "wrist3_Link"\n'
                     'joints = ["shoulder_joint", "upperArm_joint", "foreArm_joint", "wrist1_joint", "wrist2_joint", '
                     '"wrist3_joint"]\n')
    assert main(["design", str(model), "--poses", "40", "--level", "compliance", "--candidates", "1000", "--out",
                 str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "even all 1000 candidates leave" in err and "wrist3_joint.k is seen by no pose set" in err


def _with_orientations(tmp_path: Path) -> Path:
    """data/aubo_i5's cell.toml and poses.csv, the rows given a 6-DoF probe's orientations (qw..qz: the nominal
    model's, in its base frame; the design reads them and leaves them out)."""
    import shutil

    from calib.frames import matrix_to_quat
    from calib.robots.predict import predict_poses

    d = tmp_path / "six"
    d.mkdir()
    shutil.copy(SET / "cell.toml", d / "cell.toml")
    rows = list(csv.reader(io.StringIO((SET / "poses.csv").read_text())))
    header, body = rows[0], rows[1:]
    q = np.radians([[float(r[header.index(f"q{k}")]) for k in range(1, 7)] for r in body])
    from calib.measurements import load_set

    model = load_set(SET).model  # with the cell's targets
    quat = matrix_to_quat(predict_poses(model, q, [r[header.index("target")] for r in body])[:, :3, :3])
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([header + ["qw", "qx", "qy", "qz"]]
                                                    + [r + [f"{v:.12f}" for v in qt] for r, qt in zip(body, quat)])
    (d / "poses.csv").write_text(buf.getvalue())
    return d


def test_a_6dof_probe_is_said_to_be_counted_by_its_positions_only(tmp_path, capsys):
    # sweep 31A: a UR5 set imported with its probe's orientations designed to the position-only import's criteria
    # to the last digit, without a word: the design counts positions only
    six = _with_orientations(tmp_path)
    args = ["--poses", "20", "--candidates", "600", "--method", "greedy"]
    got = {}
    for name, folder in (("positions", SET), ("six", six)):
        assert main(["design", str(folder), *args, "--out", str(tmp_path / f"d_{name}")]) == 0
        got[name] = (json.loads((tmp_path / f"d_{name}" / "design.json").read_text()), capsys.readouterr().err)
    (pos, pos_err), (d, err) = got["positions"], got["six"]
    assert not any("orientation" in w for w in pos["warnings"]) and "orientation" not in pos_err
    note = f"{six / 'poses.csv'} reads the probe's orientations (qw..qz): the design counts the probe's positions only"
    assert sum(w.startswith(note) for w in d["warnings"]) == 1, d["warnings"]
    assert f"calib design: warning: {note}" in err
    for key in ("chosen", "random", "measured"):  # the orientations are not counted: the same figures
        assert d[key] == pos[key], key
    assert set(pos) == set(d)  # the note is a warning: design.json keeps its keys

    # a MODEL with a --cell whose target has an orientation (6 numbers)
    (tmp_path / "cell6").mkdir()
    cell = tmp_path / "cell6" / "cell.toml"
    text = (SET / "cell.toml").read_text()
    assert text.count("T1 = [") == 1
    cell.write_text(re.sub(r"T1 = \[([^\]]*)\]", r"T1 = [\1, 0.0, 0.0, 90.0]", text))
    assert main(["design", "aubo_i5", "--cell", str(cell), *args, "--out", str(tmp_path / "cell")]) == 0
    warnings = json.loads((tmp_path / "cell" / "design.json").read_text())["warnings"]
    note = f"--cell {cell} [targets] T1 has an orientation (6 numbers: a 6-DoF probe): the design counts"
    assert sum(w.startswith(note) for w in warnings) == 1, warnings
    assert note in capsys.readouterr().err
