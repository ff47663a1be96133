"""The ``calib`` command end to end: in-process through ``calib.cli.main`` and as a subprocess."""

import csv
import hashlib
import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.cli import main
from calib.frames import apply_transform, transform_from_xyz_rpy
from calib.robots.model_file import load_model

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "data" / "aubo_i5"


def run(*args, check_rc=None):
    """``python -m calib.cli ARGS`` in a fresh interpreter: (returncode, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "calib.cli", *map(str, args)], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    if check_rc is not None:
        assert p.returncode == check_rc, p.stderr
    return p.returncode, p.stdout, p.stderr


def hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def read_csv(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def write_csv(path: Path, header, rows) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    path.write_text(buf.getvalue())


def one_error_line(err: str, command: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"calib {command}: error: ")
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "set"
    assert main(["simulate", "aubo_i5", "--out", str(out), "--poses", "30", "--validation", "10", "--seed", "11"]) == 0
    return out


@pytest.fixture(scope="module")
def cal(sim):
    """``calib identify SET --out SET/cal --quiet``; returns (out folder, input hashes taken before)."""
    before = hashes(sim)
    out = sim / "cal"
    assert main(["identify", str(sim), "--out", str(out), "--quiet"]) == 0
    return out, before


# ---------------------------------------------------------------- help

HELP_WORDS = {
    (): ["info", "simulate", "identify", "predict", "register", "units", "mm", "degrees"],
    ("info",): ["measurement-set folder"],
    ("simulate",): ["--poses", "--seed", "byte-identical", "0.3 mm", "0.05 deg", "rad/(N m)"],
    ("identify",): ["--level", "registration", "geometric", "--outlier-threshold", "robust sigmas", "--force"],
    ("predict",): ["--target", "model units", "length unit"],
    ("register",): ["--unit", "{mm,m}", "length unit", "default: mm"],
}


@pytest.mark.parametrize("command", list(HELP_WORDS), ids=lambda c: " ".join(c) or "calib")
def test_help(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([*command, "--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for word in HELP_WORDS[command]:
        assert word in text, word


@pytest.mark.parametrize("command", ["info", "simulate", "identify", "report", "predict", "import", "register", "iso",
                                     "iso-program", "design", "compensate", "export"])
def test_every_default_is_stated_once_and_none_is_none(command, capsys):
    """sweep 15B: "(mm, default 50) (default: None)", the help's own default and argparse's None after it."""
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: None)" not in text and "default: False" not in text


def test_help_subprocess():
    rc, out, err = run("--help")
    assert rc == 0 and err == ""
    for name in ("info", "simulate", "identify", "predict", "register"):
        assert name in out


# ---------------------------------------------------------------- info, simulate


def test_info(capsys):
    assert main(["info", str(SRC)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "robot aubo_i5 (mdh, 6 joints: j1, j2, j3, j4, j5, j6)" in out
    assert "units length mm, angle deg" in out
    assert "sigma 0.008 mm + 0.0004 mm/m" in out
    assert "targets T1, T2, T3" in out
    assert "calibration 100 poses, 300 target measurements (poses.csv)" in out
    assert "validation 50 poses, 150 target measurements (validation.csv)" in out
    assert "q1 j1" in out and "q6 j6" in out


def test_simulate_writes_a_set(sim, capsys):
    assert sorted(p.name for p in sim.iterdir() if p.name != "cal") == [
        ".calib",
        "README.md", "cell.toml", "poses.csv", "truth.toml", "validation.csv"]
    assert len(read_csv(sim / "poses.csv")) == 90 and len(read_csv(sim / "validation.csv")) == 30


def test_simulate_refuses_existing_folder(sim, capsys):
    before = hashes(sim)
    assert main(["simulate", "aubo_i5", "--out", str(sim), "--poses", "5"]) == 2
    line = one_error_line(capsys.readouterr().err, "simulate")
    assert str(sim) in line and "--force" in line
    assert hashes(sim) == before


# ---------------------------------------------------------------- identify

PARAMETER_KEYS = {"name", "unit", "nominal", "estimate", "std", "status"}
STATS_KEYS = {"rms_mm", "mean_mm", "max_mm", "p95_mm", "n"}


def test_identify_writes_model_and_result(sim, cal):
    out, _ = cal
    assert sorted(p.name for p in out.iterdir()) == [".calib", "figures", "model.toml", "report.html", "report.md",
                                                     "residuals.csv", "result.json"]
    r = json.loads((out / "result.json").read_text())
    assert r["level"] == "geometric"
    for block, n in ((r["calibration"], 90), (r["validation"], 30)):
        for when in ("before", "after"):
            assert STATS_KEYS <= block[when].keys()
        assert block["before"]["n"] == n and block["after"]["n"] + len(r["outliers"]) * (n == 90) == n
        assert block["after"]["rms_mm"] < 0.05 < 0.1 < block["before"]["rms_mm"]
        assert block["after"]["mean_mm"] <= block["after"]["rms_mm"] <= block["after"]["max_mm"]
        assert block["after"]["p95_mm"] <= block["after"]["max_mm"]
    assert r["parameters"]
    for p in r["parameters"]:
        assert PARAMETER_KEYS <= p.keys(), p
        assert p["status"] in ("estimated", "unidentifiable", "fixed")
        assert p["unit"] in ("mm", "deg")
        assert (p["std"] is not None) == (p["status"] == "estimated"), p
    names = {p["name"] for p in r["parameters"]}
    assert {"j2.a", "j3.theta", "base.tx", "T1.x"} <= names
    ident = r["identifiability"]
    assert {"rank", "n_parameters", "condition_number", "unidentifiable", "correlated"} <= ident.keys()
    assert ident["rank"] == sum(p["status"] == "estimated" for p in r["parameters"]) <= ident["n_parameters"]
    assert ident["condition_number"] > 0
    assert all({"name", "reason"} <= u.keys() for u in ident["unidentifiable"])
    assert isinstance(r["outliers"], list)
    assert {"iterations", "status", "message", "cost_initial", "cost_final"} <= r["solver"].keys()
    assert r["solver"]["cost_final"] <= r["solver"]["cost_initial"]
    assert {"build_s", "solve_s"} <= r["timing"].keys() and r["timing"]["solve_s"] >= 0
    prov = r["provenance"]
    assert {"inputs", "version", "command"} <= prov.keys()
    assert prov["inputs"] == {k: v for k, v in hashes(sim).items() if k in ("cell.toml", "poses.csv", "validation.csv")}
    assert isinstance(prov["version"], str) and prov["command"].startswith("calib")
    model = load_model(out / "model.toml")
    assert model.measurement_to_base is not None and list(model.targets) == ["T1", "T2", "T3"]


def test_provenance_hashes_the_iso_recordings_the_report_scores(tmp_path):
    """sweep 15B: the report's ISO tables come from iso/ and iso_compensated/, whose files were not hashed."""
    from calib.measurements import load_set
    from calib.workflows.identify import calibrate

    bundled = REPO / "data" / "aubo_i5"
    inputs = calibrate(load_set(bundled)).provenance["inputs"]
    on_disk = hashes(bundled)
    assert {"cell.toml", "poses.csv", "validation.csv", "iso/pose.csv", "iso_compensated/pose.csv"} <= inputs.keys()
    assert all(inputs[k] == on_disk[k] for k in inputs)
    assert not any(k.startswith("calibration/") for k in inputs)


def test_identify_provenance_command_in_process(cal):
    r = json.loads((cal[0] / "result.json").read_text())
    assert r["provenance"]["command"].startswith("calib identify ")


def test_identify_subprocess_provenance(sim, tmp_path):
    out = tmp_path / "reg"
    run("identify", sim, "--out", out, "--level", "registration", "--quiet", check_rc=0)
    r = json.loads((out / "result.json").read_text())
    assert r["level"] == "registration"
    assert r["provenance"]["command"] == f"calib identify {sim} --out {out} --level registration --quiet"


def test_identify_refuses_to_overwrite(sim, cal, capsys):
    out, _ = cal
    before = hashes(out)
    capsys.readouterr()
    assert main(["identify", str(sim), "--out", str(out), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err, "identify")
    assert str(out) in line and "exists" in line and "--force" in line
    assert hashes(out) == before


def test_identify_never_touches_inputs(sim, cal):
    out, before = cal
    after = {k: v for k, v in hashes(sim).items() if not k.startswith("cal/")}
    assert after == before
    assert sorted(p.name for p in sim.iterdir()) == sorted(["cal", *before])  # no .partial or other debris


def test_identify_few_poses_warns(tmp_path, capsys):
    """Fewer than 3 coordinates per parameter is a warning in the verdict, not a refusal."""
    small = tmp_path / "small"
    assert main(["simulate", "aubo_i5", "--out", str(small), "--poses", "3", "--validation", "0"]) == 0
    capsys.readouterr()
    assert main(["identify", str(small), "--out", str(tmp_path / "cal"), "--quiet"]) == 0
    result = json.loads((tmp_path / "cal" / "result.json").read_text())
    assert result["status"] == "warning"
    assert any("fewer than 3 per parameter" in r for r in result["reasons"])


def test_identify_underdetermined(tmp_path, capsys):
    """One pose of three targets (9 coordinates) cannot fix a frame and three targets (15 parameters)."""
    small = tmp_path / "small"
    assert main(["simulate", "aubo_i5", "--out", str(small), "--poses", "1", "--validation", "0"]) == 0
    capsys.readouterr()
    assert main(["identify", str(small), "--out", str(tmp_path / "cal"), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err, "identify")
    assert "9 measured coordinates" in line and "underdetermined" in line
    assert not (tmp_path / "cal").exists()


# ---------------------------------------------------------------- predict


def test_predict_reproduces_validation(sim, cal, tmp_path, capsys):
    out, _ = cal
    val = read_csv(sim / "validation.csv")
    qcols = [f"q{k}" for k in range(1, 7)]
    write_csv(tmp_path / "joints.csv", ["pose", "target", *qcols], [[r["pose"], r["target"], *(r[c] for c in qcols)]
                                                                     for r in val])
    assert main(["predict", str(out / "model.toml"), str(tmp_path / "joints.csv"), "--out", str(tmp_path / "pred.csv")]) == 0
    assert "measurement frame" in capsys.readouterr().out
    pred = read_csv(tmp_path / "pred.csv")
    assert [(r["pose"], r["target"]) for r in pred] == [(r["pose"], r["target"]) for r in val]
    err = np.linalg.norm([[float(p[c]) - float(v[c]) for c in "xyz"] for p, v in zip(pred, val)], axis=1)  # mm
    assert err.max() < 0.1 and np.sqrt(np.mean(err ** 2)) < 0.05


def test_predict_single_target(sim, cal, tmp_path):
    out, _ = cal
    val = [r for r in read_csv(sim / "validation.csv") if r["target"] == "T2"]
    qcols = [f"q{k}" for k in range(1, 7)]
    write_csv(tmp_path / "joints.csv", ["pose", *qcols], [[r["pose"], *(r[c] for c in qcols)] for r in val])
    assert main(["predict", str(out / "model.toml"), str(tmp_path / "joints.csv"), "--target", "T2",
                 "--out", str(tmp_path / "pred.csv")]) == 0
    pred = read_csv(tmp_path / "pred.csv")
    assert len(pred) == 10 and {r["target"] for r in pred} == {"T2"}
    err = np.linalg.norm([[float(p[c]) - float(v[c]) for c in "xyz"] for p, v in zip(pred, val)], axis=1)
    assert err.max() < 0.1


def test_predict_needs_a_target(sim, cal, tmp_path, capsys):
    out, _ = cal
    write_csv(tmp_path / "joints.csv", ["pose", *(f"q{k}" for k in range(1, 7))], [["A", 0, 0, 0, 0, 0, 0]])
    assert main(["predict", str(out / "model.toml"), str(tmp_path / "joints.csv"), "--out", str(tmp_path / "p.csv")]) == 2
    line = one_error_line(capsys.readouterr().err, "predict")
    assert str(tmp_path / "joints.csv") in line and "--target" in line
    assert not (tmp_path / "p.csv").exists()


def test_predict_of_a_header_only_file_is_an_error(sim, cal, tmp_path, capsys):
    out, _ = cal
    write_csv(tmp_path / "joints.csv", ["pose", "target", *(f"q{k}" for k in range(1, 7))], [])
    assert main(["predict", str(out / "model.toml"), str(tmp_path / "joints.csv"), "--out", str(tmp_path / "p.csv")]) == 2
    line = one_error_line(capsys.readouterr().err, "predict")
    assert str(tmp_path / "joints.csv") in line and "no data rows" in line
    assert not (tmp_path / "p.csv").exists()


@pytest.mark.parametrize("header, rows, words", [
    # sweep 7: tracebacks (q01 read as joint 1 then looked up as 'q1'; a short row's label after the numbers)
    (["pose", "target", "q01", *(f"q{k}" for k in range(2, 7))], [["A", "T1", 0, 0, 0, 0, 0, 0]],
     ["column 'q01'", "without leading zeros"]),
    ([*(f"q{k}" for k in range(1, 7)), "target", "pose"], [[0, 0, 0, 0, 0, 0, "T1", "A"], [1, 2, 3, 4, 5, 6, "T1"]],
     ["row 3: 7 fields, the header has 8"]),
    ([*(f"q{k}" for k in range(1, 7)), "target", "pose"], [[0, 0, 0, 0, 0, 0, "T1", "A"], [1, 2, 3, 4, 5, 6, "T1", ""]],
     ["row 3, column 'pose': empty label"]),
    (["pose", "target", *(f"q{k}" for k in range(1, 7))], [["", "T1", 0, 0, 0, 0, 0, 0]],
     ["row 2, column 'pose': empty label"]),
])
def test_predict_reads_its_joints_strictly(sim, cal, tmp_path, capsys, header, rows, words):
    out, _ = cal
    write_csv(tmp_path / "joints.csv", header, rows)
    assert main(["predict", str(out / "model.toml"), str(tmp_path / "joints.csv"), "--out",
                 str(tmp_path / "p.csv")]) == 2
    line = one_error_line(capsys.readouterr().err, "predict")
    assert str(tmp_path / "joints.csv") in line and all(w in line for w in words), line


def _result_of_another_robot(result):
    result["robot"]["name"] = "ur5"


def _negated_covariance(result):
    result["covariance"]["matrix"] = [[-v for v in row] for row in result["covariance"]["matrix"]]


def _foreign_names(result):
    result["covariance"]["names"] = [f"x{k}" for k in range(len(result["covariance"]["names"]))]


@pytest.mark.parametrize("edit, message", [
    (_result_of_another_robot, "not of this model's 'aubo_i5'"),
    (_negated_covariance, "not symmetric positive semi-definite"),
    (_foreign_names, "covariance: parameter 'x0' is not one of this model's"),
    (lambda r: r["covariance"]["names"].__setitem__(-1, "j9.theta"), "parameter 'j9.theta' is not one of"),
    (lambda r: r["covariance"].update(matrix=[[v * 1e300 for v in row] for row in r["covariance"]["matrix"]]),
     "no calibration's estimate is known to worse than 1000 m or rad"),
])
def test_predict_refuses_a_covariance_not_of_the_model(sim, cal, tmp_path, capsys, edit, message):
    out, _ = cal
    result = json.loads((out / "result.json").read_text())
    edit(result)
    (tmp_path / "result.json").write_text(json.dumps(result))
    write_csv(tmp_path / "joints.csv", ["pose", "target", *(f"q{k}" for k in range(1, 7))], [["A", "T1", 0, 0, 0, 0, 0, 0]])
    assert main(["predict", str(out / "model.toml"), str(tmp_path / "joints.csv"), "--result", str(tmp_path / "result.json"),
                 "--out", str(tmp_path / "p.csv")]) == 2
    line = one_error_line(capsys.readouterr().err, "predict")
    assert message in line
    assert not (tmp_path / "p.csv").exists()


# ---------------------------------------------------------------- register

XYZ, RPY = np.array([1250.0, -340.0, 85.0]), np.array([0.4, -0.3, 35.0])  # mm, deg


def _points(tmp_path: Path, scale: float) -> Path:
    T = transform_from_xyz_rpy(XYZ * 1e-3, np.radians(RPY))
    base = np.array([[400.0, 0.0, 300.0], [0.0, 400.0, 300.0], [-300.0, -200.0, 500.0], [200.0, 100.0, 800.0]]) * 1e-3
    meas = apply_transform(T, base)
    path = tmp_path / f"points_{scale}.csv"
    write_csv(path, ["point", "x_base", "y_base", "z_base", "x", "y", "z"],
              [[f"P{i + 1}", *(f"{v / scale:.9f}" for v in (*b, *m))] for i, (b, m) in enumerate(zip(base, meas))])
    return path


def _printed_transform(out: str):
    m = re.search(r"xyz = \[([^\]]*)\], rpy = \[([^\]]*)\]", out)
    assert m, out
    return np.array(m.group(1).split(","), float), np.array(m.group(2).split(","), float)


def test_register(tmp_path, capsys):
    assert main(["register", str(_points(tmp_path, 1e-3))]) == 0
    out = capsys.readouterr().out
    xyz, rpy = _printed_transform(out)
    np.testing.assert_allclose(xyz, XYZ, atol=1e-5)
    np.testing.assert_allclose(rpy, RPY, atol=1e-6)
    for label in ("P1", "P2", "P3", "P4"):
        m = re.search(rf"^\s+{label}\s+([0-9.]+)", out, re.M)
        assert m and float(m.group(1)) < 1e-3, out
    rms = re.search(r"RMS\s+([0-9.]+)", out)
    assert rms and float(rms.group(1)) < 1e-3
    assert "rotation known to" in out

    assert main(["register", str(_points(tmp_path, 1.0)), "--unit", "m"]) == 0
    out = capsys.readouterr().out
    xyz_m, rpy_m = _printed_transform(out)
    np.testing.assert_allclose(xyz_m * 1e3, XYZ, atol=1e-5)
    np.testing.assert_allclose(rpy_m, RPY, atol=1e-6)
    # sweep 20B: residuals in m were printed to 0.1 mm, the rotation only in degrees (import writes rad cells)
    rad = re.search(r"\[units\] angle is rad: rpy = \[([^\]]*)\]", out)
    np.testing.assert_allclose(np.array(rad.group(1).split(","), float), np.radians(RPY), atol=1e-8)
    assert re.search(r"^\s+P1\s+0\.\d{7}\s", out, re.M), out


def test_register_collinear_points(tmp_path, capsys):
    path = tmp_path / "line.csv"
    write_csv(path, ["point", "x_base", "y_base", "z_base", "x", "y", "z"],
              [[f"P{i}", 100 * i, 50 * i, 300, 100 * i + 5, 50 * i, 300] for i in range(4)])
    assert main(["register", str(path)]) == 2
    line = one_error_line(capsys.readouterr().err, "register")
    assert str(path) in line and "collinear" in line
    # 0.05 mm off a 300 mm line: the rotation about it follows the noise (sweep 3: 75 deg, exit 0)
    write_csv(path, ["point", "x_base", "y_base", "z_base", "x", "y", "z"],
              [["A", 0, 0, 0, 1000, 2000, 0], ["B", 100, 0, 0, 1100, 2000.02, -0.03],
               ["C", 200, 0.05, 0, 1200, 2000.03, 0.04], ["D", 300, 0, 0.02, 1300.01, 2000, -0.02]])
    assert main(["register", str(path)]) == 2
    line = one_error_line(capsys.readouterr().err, "register")
    assert str(path) in line and "nearly lie on one line" in line
    # the same line, the points mapped exactly (typed, or noise-free): "known to 1.86e-11 deg" (sweep 17B)
    write_csv(path, ["point", "x_base", "y_base", "z_base", "x", "y", "z"],
              [[f"P{i}", 100 * i, 0.5 * (i == 2), 0, 1000 + 100 * i, 2000 + 0.5 * (i == 2), 0] for i in range(4)])
    assert main(["register", str(path)]) == 2
    line = one_error_line(capsys.readouterr().err, "register")
    assert "nearly lie on one line" in line and "at least 0.01 mm per coordinate" in line


def test_register_rotation_lost_to_large_residuals_names_them_not_a_line(tmp_path, capsys):
    # sweep 31A: a regular tetrahedron (singular values 300/300/300 mm), one point 30 mm off, was "nearly on one
    # line ... teach points farther off that line": the rotation was uncertain only for the 9 mm residuals
    from scipy.spatial.transform import Rotation

    base = np.array([[550.0, 150.0, 250.0], [550.0, -150.0, 550.0], [250.0, 150.0, 550.0], [250.0, -150.0, 250.0]])
    meas = apply_transform(transform_from_xyz_rpy(XYZ, np.radians(RPY)), base)
    meas[1] += [0.0, 18.0, 24.0]  # R2, 30 mm off
    path = tmp_path / "outlier.csv"
    write_csv(path, ["point", "x_base", "y_base", "z_base", "x", "y", "z"],
              [[f"R{i + 1}", *(f"{v:.6f}" for v in (*b, *m))] for i, (b, m) in enumerate(zip(base, meas))])
    assert main(["register", str(path)]) == 2
    line = one_error_line(capsys.readouterr().err, "register")
    # by hand: the best rotation of the centred points (scipy), its residuals; the information of a rotation about
    # any axis is 2 x 300^2 mm^2 (centred points +-150 mm on each axis), the noise sum(res^2) / (3 x 4 - 6)
    cb, cm = base - base.mean(axis=0), meas - meas.mean(axis=0)
    rot, _ = Rotation.align_vectors(cm, cb)
    res = np.linalg.norm(rot.apply(cb) - cm, axis=1)
    turn = np.degrees(np.sqrt(np.sum(res ** 2) / 6 / (2 * 300.0 ** 2)))
    assert 1.0 < turn < 1.1 and f"known to {turn:.3g} deg" in line
    off_line = np.sqrt(2 * 300.0 ** 2 / 4)  # RMS distance from the best line through the centre: 212 mm
    assert "one line" not in line and f"lying {off_line:.4g} mm (RMS) off their line" in line and f"{np.sqrt(np.mean(res ** 2)):.3g} mm RMS" in line
    assert f"{res.max():.3g} mm at point 'R{np.argmax(res) + 1}' (row {np.argmax(res) + 2})" in line
    # the other three are the exact rigid motion: without R2 they fit to the file's rounding and put it 30 mm off
    assert "without 'R2' (row 3)" in line and "put it 30 mm from where it was measured" in line
    assert "measured wrongly" in line


def _edited_points(tmp_path, edit):
    rows = read_csv(_points(tmp_path, 1e-3))
    edit(rows)
    path = tmp_path / "edited.csv"
    write_csv(path, list(rows[0]), [list(r.values()) for r in rows])
    return path


def _base_in_metres(rows, columns=("x_base", "y_base", "z_base")):
    for r in rows:
        for c in columns:
            r[c] = f"{float(r[c]) / 1000:.9f}"


def _all_in_metres(rows):
    _base_in_metres(rows, ("x_base", "y_base", "z_base", "x", "y", "z"))


@pytest.mark.parametrize("edit, unit, words", [
    (lambda rows: rows[2].update(point="P1"), "mm", ["row 4, column 'point'", "'P1' is given twice"]),
    (lambda rows: rows[0].update(point=" "), "mm", ["row 2, column 'point': empty label"]),
    (_base_in_metres, "mm", ["lie 0.", "from their centre", "another length unit (--unit)"]),
    # sweep 12B: every point in metres read as mm registered without a word (xyz 1000 times too small)
    (_all_in_metres, "mm", ["lie 0.", "from their centre", "another length unit (--unit)"]),
    (lambda rows: None, "m", ["row 2", "more than 1000 m from the instrument",  # mm read as m
                              "not a position in the length unit --unit gives (m)"]),  # sweep 15B: was cut off
    (lambda rows: rows[1].update(x="1e300"), "mm", ["row 3", "more than 1000 m from the instrument"]),
    # sweep 23B: a row copied under another name counted as a second measurement (the rotation's sigma 0.11 deg
    # for the three distinct points' 0.146)
    (lambda rows: rows.append({**rows[2], "point": "R9"}), "mm", ["rows 4 and", "repeat each other to the last digit"]),
])
def test_register_refuses_points_no_rigid_motion_relates(tmp_path, capsys, edit, unit, words):
    path = _edited_points(tmp_path, edit)
    assert main(["register", "--unit", unit, str(path)]) == 2
    line = one_error_line(capsys.readouterr().err, "register")
    assert str(path) in line and all(w in line for w in words), line


# ---------------------------------------------------------------- errors through the real command line


def test_bad_set_one_line_error_subprocess(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in ("cell.toml", "poses.csv"):
        shutil.copy(SRC / f, bad / f)
    rows = list(csv.reader(io.StringIO((bad / "poses.csv").read_text())))
    rows[4][rows[0].index("q3")] = "abc"  # row 5
    write_csv(bad / "poses.csv", rows[0], rows[1:])
    before = hashes(bad)
    for command in ("info", "identify"):
        rc, out, err = run(command, bad, *(["--quiet"] if command == "identify" else []))
        assert rc == 2 and out == ""
        line = one_error_line(err, command)
        assert str(bad / "poses.csv") in line and "row 5" in line and "column 'q3'" in line and "not a number" in line
    assert hashes(bad) == before
    assert sorted(p.name for p in bad.iterdir()) == ["cell.toml", "poses.csv"]


def test_out_of_memory_is_one_line_and_nothing_written(tmp_path, capsys, monkeypatch):
    # design with a huge candidate count ran out of memory in numpy's QR with a traceback, exit 1 (sweep 5)
    import calib.workflows.design as design

    def short_of_memory(*args, **kwargs):
        raise MemoryError("Unable to allocate 1.53 GiB for an array with shape (400000, 513) and data type float64")

    monkeypatch.setattr(design, "design_space", short_of_memory)
    assert main(["design", "aubo_i5", "--poses", "10", "--out", str(tmp_path / "d")]) == 2
    line = one_error_line(capsys.readouterr().err, "design")
    assert "out of memory (Unable to allocate 1.53 GiB" in line and not (tmp_path / "d").exists()


def test_option_values_that_start_with_a_minus_sign_are_read():
    # sweep 9: --config -1,+1,+1 and --q-ref -10,20,... gave argparse's "expected one argument"
    from calib.cli import _negative_values_attached, build_parser

    parser = build_parser()
    argv = ["compensate", "m.toml", "t.csv", "--out", "o.csv", "--config", "-1,+1,+1", "--q-ref", "-10,20,30,0,40,0"]
    args = parser.parse_args(_negative_values_attached(parser, argv))
    assert args.config == "-1,+1,+1" and args.q_ref == "-10,20,30,0,40,0"
    args = parser.parse_args(_negative_values_attached(parser, ["iso-program", "ur5", "--cube-center", "-.4,0,.4",
                                                                "--cube-size", "300", "--out", "d", "--force"]))
    assert args.cube_center == "-.4,0,.4" and args.force
    args = parser.parse_args(_negative_values_attached(parser, ["iso-program", "ur5", "--cube-center", "0,0,0",
                                                                "--cube-size", "300", "--q-r", "-10,0,0,0,0,0",
                                                                "--out", "d"]))
    assert args.q_ref == "-10,0,0,0,0,0"  # an abbreviation, as argparse accepts


def test_the_command_lines_choices_are_the_engines():
    # the CLI keeps its own copies of the levels and criteria so that `calib --help` imports nothing heavy
    # (sweep 10: two definitions can drift): they must be the engine's
    from calib import cli
    from identification.observability import CRITERIA
    from identification.parameters import LEVELS

    assert cli.LEVELS == LEVELS and cli.CRITERIA == CRITERIA


def test_an_error_before_any_iteration_is_alone_on_stderr(tmp_path, capsys):
    # sweep 12B: one pose printed "before: registration only (nominal kinematics)" above its one-line error
    assert main(["simulate", "ur5", "--out", str(tmp_path / "s"), "--poses", "1", "--validation", "0"]) == 0
    capsys.readouterr()
    assert main(["identify", str(tmp_path / "s"), "--out", str(tmp_path / "o")]) == 2
    assert "underdetermined" in one_error_line(capsys.readouterr().err, "identify")


@pytest.mark.parametrize("args, words", [
    # sweep 17A: no upper bound, a traceback (OverflowError) at 1e160 and more
    (["design", "aubo_i5", "--poses", "10", "--repeatability-mm", "1e300", "--out", "OUT"],
     "--repeatability-mm: expected a finite number > 0 and <= 100, got '1e300'"),
    (["design", "aubo_i5", "--poses", "10", "--floor-mm", "inf", "--out", "OUT"],
     "--floor-mm: expected a finite number, got 'inf'"),  # was "a finite number >= -inf"
    (["identify", "data/aubo_i5", "--outlier-threshold", "1e308", "--out", "OUT"],
     "--outlier-threshold 1e+308: expected a number of robust sigmas from 3 "),  # was an overflow warning, exit 0
])
def test_option_values_beyond_any_use_are_one_line_errors(tmp_path, capsys, args, words):
    root = Path(__file__).resolve().parents[1]
    args = [str(tmp_path / "out") if a == "OUT" else str(root / a) if a.startswith("data/") else a for a in args]
    try:
        code = main(args)
    except SystemExit as exc:  # argparse's own refusal
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_a_model_option_names_itself_and_what_is_wrong(tmp_path, capsys):
    # sweep 17A: "model: unknown model '/etc/passwd' ... nor an existing .toml/.urdf file" for an option's file
    # that exists and is no model
    notes = tmp_path / "notes.txt"
    notes.write_text("not a model\n")
    assert main(["simulate", "aubo_i5", "--iso", "--iso-controller", str(notes), "--out", str(tmp_path / "s")]) == 2
    line = one_error_line(capsys.readouterr().err, "simulate")
    assert line.endswith(f"--iso-controller '{notes}': not a model: a built-in name (abb_irb120, aubo_i5, "
                         f"aubo_i5_paper, ur5) or a .toml or .urdf file"), line


def test_info_gives_no_registration_figure_for_rows_any_model_fits(tmp_path, capsys):
    # sweep 20B: one pose of 3 targets (9 coordinates for 15 parameters) "registered to 7e-13 mm"
    root = Path(__file__).resolve().parents[1]
    d = tmp_path / "one"
    shutil.copytree(root / "data" / "aubo_i5", d, ignore=shutil.ignore_patterns("validation.csv", "iso"))
    lines = (d / "poses.csv").read_text().splitlines()
    (d / "poses.csv").write_text("\n".join(lines[:4]) + "\n")
    assert main(["info", str(d)]) == 0
    out = capsys.readouterr().out
    assert "nominal fit  too few rows to check: 9 coordinates for the registration's 15 parameters" in out
    (d / "poses.csv").write_text("\n".join(lines[:7]) + "\n")
    assert main(["info", str(d)]) == 0
    assert "only 3 coordinates beyond the registration's 15 parameters: the figure flatters" in capsys.readouterr().out


def test_info_checks_a_set_before_any_fit(tmp_path, capsys):
    # calib info registers the nominal model to the rows in closed form (calib.misreadings): the figure
    # identify's registration-only fit reaches, and the usual misreadings named before any fit is run
    from calib.measurements import load_set
    from calib.workflows.identify import calibrate

    root = Path(__file__).resolve().parents[1]
    assert main(["info", str(root / "data" / "aubo_i5")]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("nominal fit"))
    before = calibrate(load_set(root / "data" / "aubo_i5"), level="registration").calibration.before.rms_mm
    assert float(line.split("registers to ")[1].split()[0]) == pytest.approx(before, rel=1e-3)
    d = tmp_path / "swapped"
    shutil.copytree(root / "data" / "aubo_i5", d)
    rows = list(csv.reader((d / "poses.csv").open()))
    i, j = rows[0].index("q2"), rows[0].index("q3")
    for r in rows[1:]:
        r[i], r[j] = r[j], r[i]
    with (d / "poses.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    assert main(["info", str(d)]) == 0
    out = capsys.readouterr().out
    assert "warning: poses.csv: the joint columns q2 and q3 look swapped (read that way, the nominal model " \
           "registers to 0.312 mm RMS" in out, out


def test_info_checks_the_validation_rows_for_the_same_misreadings(tmp_path, capsys):
    """sweep 23B: validation.csv in m under mm, or with q2 and q3 swapped, passed calib info without a word (the
    same in poses.csv is named); a validation file alone, without poses.csv, is checked too."""
    root = Path(__file__).resolve().parents[1]

    def edited(name, edit, drop_poses=False):
        d = tmp_path / name
        shutil.copytree(root / "data" / "aubo_i5", d, ignore=shutil.ignore_patterns("iso*"))
        rows = list(csv.reader((d / "validation.csv").open()))
        edit(rows[0], rows[1:])
        with (d / "validation.csv").open("w", newline="") as f:
            csv.writer(f).writerows(rows)
        if drop_poses:
            (d / "poses.csv").unlink()
        return d

    def metres(header, rows):
        for r in rows:
            for c in ("x", "y", "z"):
                r[header.index(c)] = f"{float(r[header.index(c)]) / 1000:.9f}"

    def swapped(header, rows):
        i, j = header.index("q2"), header.index("q3")
        for r in rows:
            r[i], r[j] = r[j], r[i]

    for d, words in ((edited("m", metres), "validation.csv: the positions look like m"),
                     (edited("m_alone", metres, drop_poses=True), "validation.csv: the positions look like m"),
                     (edited("swapped", swapped), "validation.csv: the joint columns q2 and q3 look swapped")):
        capsys.readouterr()
        assert main(["info", str(d)]) == 0
        out = capsys.readouterr().out
        assert f"warning: {words}" in out, out
    assert main(["info", str(root / "data" / "aubo_i5")]) == 0
    assert "warning" not in capsys.readouterr().out


def test_cell_keys_that_would_do_nothing_are_said_to(tmp_path, capsys):
    """sweep 23C: [instrument] angle_sigma on a position-only set, and a [validation] section without a
    validation.csv (a file lost), were kept without a word."""
    root = Path(__file__).resolve().parents[1]
    d = tmp_path / "set"
    shutil.copytree(root / "data" / "aubo_i5", d, ignore=shutil.ignore_patterns("iso*"))
    (d / "validation.csv").unlink()
    text = (d / "cell.toml").read_text()
    (d / "cell.toml").write_text(text.replace("[instrument]\n", "[instrument]\nangle_sigma = 0.005\n", 1)
                                 + '\n[validation]\nframe = "refit"\n')
    assert main(["info", str(d)]) == 0
    out = capsys.readouterr().out
    assert "angle_sigma is given, but no row has an orientation" in out, out
    assert "[validation] is given but the set has no validation.csv" in out, out


def test_control_characters_of_an_input_are_escaped_in_its_error(tmp_path, capsys):
    """Sweep 25L: a header 'x<ESC>[2J<FF>q' was quoted raw: the terminal cleared its screen and broke the line."""
    (tmp_path / "j.csv").write_text("x\x1b[2J\x0cq,q1\nP1,0\n")
    assert main(["predict", "ur5", str(tmp_path / "j.csv"), "--out", str(tmp_path / "p.csv")]) == 2
    line = one_error_line(capsys.readouterr().err, "predict")
    assert "\x1b" not in line and "\x0c" not in line and "x\\x1b[2J\\x0cq" in line
