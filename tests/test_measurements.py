"""Measurement sets: every contract violation is a one-line InputError naming the file, the row/key/column and
the problem; a good set converts to SI exactly (mm/deg or m/rad, csv or xlsx, extra columns, row sigma)."""

import csv
import hashlib
import io
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from calib.errors import CalibError, InputError
from calib.measurements import load_set, read_registration

SRC = Path(__file__).resolve().parents[1] / "data" / "aubo_i5"
SET_FILES = ("cell.toml", "poses.csv", "validation.csv")


# ---------------------------------------------------------------- helpers: bad sets built from copies of SRC


def make_set(tmp_path: Path, files=SET_FILES, name="set") -> Path:
    d = tmp_path / name
    d.mkdir()
    for f in files:
        shutil.copy(SRC / f, d / f)
    return d


def read_rows(path: Path) -> list[list[str]]:
    return list(csv.reader(io.StringIO(path.read_text())))


def write_rows(path: Path, rows) -> None:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    path.write_text(buf.getvalue())


def set_value(path: Path, row: int, column: str, value: str) -> None:
    """Set a cell: ``row`` is 1-based with the header as row 1 (the numbering of the error messages)."""
    rows = read_rows(path)
    rows[row - 1][rows[0].index(column)] = value
    write_rows(path, rows)


def edit_cell(d: Path, old: str, new: str) -> None:
    text = (d / "cell.toml").read_text()
    assert text.count(old) == 1, old
    (d / "cell.toml").write_text(text.replace(old, new))


def expect_error(d: Path, *fragments: str) -> str:
    """Loading ``d`` fails with a one-line InputError containing every fragment; returns the message."""
    with pytest.raises(InputError) as info:
        load_set(d)
    assert isinstance(info.value, CalibError)
    msg = str(info.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, (f, msg)
    return msg


def file_hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- one test per error of the contract


def test_missing_cell_toml(tmp_path):
    d = make_set(tmp_path, files=("poses.csv",))
    expect_error(d, str(d / "cell.toml"), "missing file")


def test_missing_poses_file(tmp_path):
    d = make_set(tmp_path, files=("cell.toml", "validation.csv"))
    expect_error(d, str(d / "poses.csv"), "missing file")


def test_missing_column(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    k = rows[0].index("y")
    write_rows(d / "poses.csv", [r[:k] + r[k + 1:] for r in rows])
    expect_error(d, str(d / "poses.csv"), "missing column 'y'")


def test_duplicated_column(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    k = rows[0].index("x")
    write_rows(d / "poses.csv", [r + [r[k]] for r in rows])
    expect_error(d, str(d / "poses.csv"), "duplicated column 'x'")


def test_wrong_number_of_joint_columns(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    k = rows[0].index("q6")
    write_rows(d / "poses.csv", [r[:k] + r[k + 1:] for r in rows])
    expect_error(d, str(d / "poses.csv"), "the model has 6 joints", "q1..q6", "found q1, q2, q3, q4, q5")


def test_non_numeric_value(tmp_path):
    d = make_set(tmp_path)
    set_value(d / "poses.csv", 5, "q3", "12,5deg")
    expect_error(d, str(d / "poses.csv"), "row 5", "column 'q3'", "not a number", "'12,5deg'")


def test_nan_value(tmp_path):
    d = make_set(tmp_path)
    set_value(d / "poses.csv", 7, "z", "NaN")
    expect_error(d, str(d / "poses.csv"), "row 7", "column 'z'", "'NaN'")


def test_pose_rows_disagree_on_joints(tmp_path):
    d = make_set(tmp_path)  # rows 2-4 are pose P001 (targets T1, T2, T3)
    set_value(d / "poses.csv", 4, "q2", "80.56")
    msg = expect_error(d, str(d / "poses.csv"), "row 4", "pose 'P001'", "disagree", "row 2")
    assert "np.str_" not in msg


def test_target_missing_from_targets(tmp_path):
    d = make_set(tmp_path)
    set_value(d / "poses.csv", 6, "target", "SMR9")
    msg = expect_error(d, str(d / "poses.csv"), "row 6", "column 'target'", "'SMR9'", "[targets]",
                       "T1, T2, T3")
    assert "np.str_" not in msg


@pytest.mark.parametrize("key, old, new", [("length", 'length = "mm"', 'length = "inch"'),
                                           ("angle", 'angle = "deg"', 'angle = "grad"')])
def test_unknown_unit(tmp_path, key, old, new):
    d = make_set(tmp_path)
    edit_cell(d, old, new)
    bad = new.split('"')[1]
    expect_error(d, str(d / "cell.toml"), f"[units] {key}", f"got {bad!r}")


def test_unknown_model(tmp_path):
    d = make_set(tmp_path)
    edit_cell(d, 'model = "aubo_i5"', 'model = "aubo_i9"')
    expect_error(d, str(d / "cell.toml"), "[robot] model", "unknown model 'aubo_i9'", "aubo_i5")


def test_joint_outside_limits(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    for r in rows[1:]:
        if r[0] == "P003":  # rows 8-10
            r[rows[0].index("q1")] = "200"
    write_rows(d / "poses.csv", rows)
    expect_error(d, str(d / "poses.csv"), "row 8", "column 'q1'", "200", "outside the joint limits",
                 "[-174.18, 174.18]", "j1")


def test_a_joint_a_hair_beyond_its_limit_says_how_to_widen_them(tmp_path):
    # sweep 20B: TIAGo's torso at 0.350181 m against a 0.35 limit was refused without a word of limit_margin
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    for r in rows[1:]:
        if r[0] == "P003":
            r[rows[0].index("q1")] = "174.19"
    write_rows(d / "poses.csv", rows)
    expect_error(d, "row 8", "column 'q1'", "outside the joint limits", "(by 0.01: a joint at its limit can read a "
                 "little beyond it; [robot] limit_margin widens the limits)")


def test_length_unit_does_not_fit_data(tmp_path):
    # mm data declared in m: the measured spread is ~1000 "m" for a robot reaching ~1 m
    d = make_set(tmp_path, name="mm_as_m")
    edit_cell(d, 'length = "mm"', 'length = "m"')
    expect_error(d, str(d / "cell.toml"), "[targets] T1", "[units]", "looks wrong", 'try length = "mm"')  # 60 "m" tool

    # m data (positions and targets) declared in mm: the spread is ~1 mm
    d = make_set(tmp_path, files=("cell.toml", "poses.csv"), name="m_as_mm")
    rows = read_rows(d / "poses.csv")
    for r in rows[1:]:
        for c in ("x", "y", "z"):
            k = rows[0].index(c)
            r[k] = repr(float(r[k]) * 1e-3)
    write_rows(d / "poses.csv", rows)
    for old, new in (("T1 = [0.000, 0.000, 60.000]", "T1 = [0.0, 0.0, 0.06]"),
                     ("T2 = [50.000, 0.000, 40.000]", "T2 = [0.05, 0.0, 0.04]"),
                     ("T3 = [0.000, 50.000, 40.000]", "T3 = [0.0, 0.05, 0.04]")):
        edit_cell(d, old, new)
    expect_error(d, str(d / "poses.csv"), "[units]", "looks wrong", 'try length = "m"')


def test_interior_blank_row_is_an_error_with_the_file_row_number(tmp_path):
    d = make_set(tmp_path)
    lines = (d / "poses.csv").read_text().splitlines()
    lines.insert(4, "")  # becomes row 5
    (d / "poses.csv").write_text("\n".join(lines) + "\n\n\n")  # trailing blank lines are fine
    expect_error(d, str(d / "poses.csv"), "row 5", "empty row")


def test_trailing_blank_lines_and_row_numbers(tmp_path):
    d = make_set(tmp_path)
    (d / "poses.csv").write_text((d / "poses.csv").read_text() + "\n,,,\n\n")
    s = load_set(d)
    assert len(s.calibration) == 300
    assert list(s.calibration.row[:3]) == [2, 3, 4] and s.calibration.row[-1] == 301


@pytest.mark.parametrize("cut, fields, why", [
    (4, 4, "a field missing, or the row cut short?"),  # sweep 31A: "row 4, column 'q3': not a number: ''"
    (12, 12, "a comma too many"),
])
def test_a_row_short_or_long_of_the_header_is_named_by_its_field_count(tmp_path, cut, fields, why):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    assert len(rows[0]) == 11
    rows[3] = (rows[3] + ["7"])[:cut]
    write_rows(d / "poses.csv", rows)
    expect_error(d, f"{d / 'poses.csv'}: row 4: {fields} fields, the header has 11 ({why}")


def test_every_table_reader_refuses_a_short_row_and_reads_trailing_empty_fields(tmp_path):
    base = np.array([[400.0, 0, 300], [0, 400, 300], [-300, -200, 500], [200, 100, 800]])
    write_points(tmp_path / "pts.csv", base, base + 1000.0)
    lines = (tmp_path / "pts.csv").read_text().splitlines()
    (tmp_path / "pts.csv").write_text("\n".join(lines[:2] + [lines[2].rsplit(",", 1)[0]] + lines[3:]) + "\n")
    with pytest.raises(InputError, match=r"pts.csv: row 3: 6 fields, the header has 7 \(a field missing"):
        read_registration(tmp_path / "pts.csv", 1e-3)
    (tmp_path / "pts.csv").write_text("\n".join(lines[:1] + [line + ",," for line in lines[1:]]) + "\n")  # Excel's
    assert read_registration(tmp_path / "pts.csv", 1e-3)[0] == ["P1", "P2", "P3", "P4"]


def test_an_xlsx_row_that_ends_early_has_empty_cells(tmp_path):
    openpyxl = pytest.importorskip("openpyxl")
    d = make_set(tmp_path, files=("cell.toml",))
    rows = read_rows(SRC / "poses.csv")
    wb = openpyxl.Workbook()
    for i, r in enumerate(rows[:6]):
        wb.active.append(r if i != 4 else r[:-1])  # row 5 ends at y: its z cell empty
    wb.save(d / "poses.xlsx")
    expect_error(d, str(d / "poses.xlsx"), "row 5", "column 'z'", "not a number")


def with_row_sigma(d: Path, row: int, value: str) -> None:
    """poses.csv given a sigma column of 0.01, ``value`` at ``row`` (the file's numbering, header = 1)."""
    rows = read_rows(d / "poses.csv")
    rows[0].append("sigma")
    for i, r in enumerate(rows[1:]):
        r.append(value if i + 2 == row else "0.01")
    write_rows(d / "poses.csv", rows)


def test_non_positive_row_sigma(tmp_path):
    d = make_set(tmp_path)
    with_row_sigma(d, 6, "0")
    expect_error(d, str(d / "poses.csv"), "row 6", "column 'sigma'", ">= 1e-06 (1 nm)", "got 0")


# ---------------------------------------------------------------- good sets


def test_good_set_loads_in_si():
    s = load_set(SRC)
    assert (s.length_unit, s.angle_unit) == ("mm", "deg")
    m = s.calibration
    assert len(m) == 300 and len(s.validation) == 150 and m.q.shape == (300, 6)
    assert m.source == SRC / "poses.csv" and m.row[0] == 2
    assert (m.pose[0], m.target[0]) == ("P001", "T1")
    # poses.csv row 2: P001,T1,103.22752280,-93.83348007,...,-2076.726502,2484.801624,-56.719797
    assert m.q[0, 0] == pytest.approx(103.22752280 * math.pi / 180, rel=1e-15)
    assert m.q[0, 1] == pytest.approx(-1.6377032, abs=1e-7)  # -93.83348007 deg * 0.01745329 rad/deg
    np.testing.assert_allclose(m.xyz[0], [-2.076726502, 2.484801624, -0.056719797], rtol=1e-15)
    np.testing.assert_allclose(s.model.targets["T2"], [0.05, 0.0, 0.04], rtol=1e-15)
    assert s.instrument.sigma == pytest.approx(8e-6) and s.instrument.sigma_per_m == pytest.approx(0.4e-6)
    # sigma of a row: 0.008 mm + 0.0004 mm per metre of distance from the tracker
    assert m.sigma[0] == pytest.approx(8e-6 + 0.4e-6 * np.linalg.norm(m.xyz[0]), rel=1e-12)
    assert s.model.measurement_to_base is None  # "estimate"
    assert m.quat is None and m.t is None
    assert s.warnings == []


def test_xlsx_equivalent_to_csv(tmp_path):
    openpyxl = pytest.importorskip("openpyxl")
    d = make_set(tmp_path, files=("cell.toml", "validation.csv"))
    rows = read_rows(SRC / "poses.csv")
    wb = openpyxl.Workbook()
    ws = wb.active
    ws.append(rows[0])
    for r in rows[1:]:
        ws.append(r[:2] + [float(v) for v in r[2:]])
    wb.create_sheet("notes").append(["ignored: only the first sheet is read"])
    wb.save(d / "poses.xlsx")
    a, b = load_set(SRC).calibration, load_set(d).calibration
    assert b.source == d / "poses.xlsx"
    for k in ("pose", "target", "q", "xyz", "sigma", "row"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)

    ws.cell(row=5, column=rows[0].index("q3") + 1, value="n/a")  # row numbering as in the csv
    wb.save(d / "poses.xlsx")
    expect_error(d, str(d / "poses.xlsx"), "row 5", "column 'q3'", "not a number")


@pytest.mark.parametrize("line", [1, 5])
def test_an_unmatched_quote_is_named_on_one_line(tmp_path, line):
    # sweep 12B: the quoted field ran to the end of the file, and the missing-column error echoed all of it
    d = make_set(tmp_path)
    lines = (d / "poses.csv").read_text().splitlines(True)
    lines[line - 1] = '"' + lines[line - 1]
    (d / "poses.csv").write_text("".join(lines))
    msg = expect_error(d, str(d / "poses.csv"), f"line {line}: a quoted field runs over", "unmatched")
    assert len(msg) < 300


def test_a_missing_column_lists_a_long_header_shortly(tmp_path):
    d = make_set(tmp_path)
    lines = (d / "poses.csv").read_text().splitlines(True)
    extra = "".join(f",extra{k}_{'x' * 40}" for k in range(50))
    lines[0] = lines[0].replace("pose,", "p0se,").rstrip("\n") + extra + "\n"
    lines[1:] = [line.rstrip("\n") + "," * 50 + "\n" for line in lines[1:]]  # the extra columns' empty fields
    (d / "poses.csv").write_text("".join(lines))
    msg = expect_error(d, "missing column 'pose'", "... 61 in all")
    assert len(msg) < 600


def test_extra_columns_ignored(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    rows[0][2:2] = ["operator"]
    rows[0] += ["temperature_C", "note"]
    for i, r in enumerate(rows[1:]):
        r[2:2] = ["jd"]
        r += ["21.5", f"shot {i}, re-measured"]
    write_rows(d / "poses.csv", rows)
    a, s = load_set(SRC).calibration, load_set(d)
    for k in ("pose", "target", "q", "xyz", "sigma", "row"):
        np.testing.assert_array_equal(getattr(a, k), getattr(s.calibration, k), err_msg=k)
    assert s.warnings == []  # nothing like a column it reads


def test_a_column_named_almost_like_one_read_is_a_warning(tmp_path):
    # a per-row sigma misspelled would be dropped without a word: the set says so, and identify's notes too
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    rows[0].append("sigam")
    for r in rows[1:]:
        r.append("0.01")
    write_rows(d / "poses.csv", rows)
    s = load_set(d)
    assert s.warnings == [f"{d / 'poses.csv'}: column 'sigam' is not read (did you mean 'sigma'?)"]
    from calib.workflows.identify import calibrate

    assert s.warnings[0] in calibrate(s, level="registration").notes


def test_row_sigma_column_used(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    rows[0].append("sigma")
    for i, r in enumerate(rows[1:]):
        r.append("0.05" if i == 1 else "0.02")  # mm
    write_rows(d / "poses.csv", rows)
    m = load_set(d).calibration
    expected = np.full(300, 2e-5)
    expected[1] = 5e-5
    np.testing.assert_allclose(m.sigma, expected, rtol=1e-12)
    assert load_set(d).validation.sigma[0] != pytest.approx(2e-5)  # the instrument's sigma there


def test_validation_optional(tmp_path):
    d = make_set(tmp_path, files=("cell.toml", "poses.csv"))
    s = load_set(d)
    assert s.validation is None and len(s.calibration) == 300


def test_m_rad_units_give_the_same_si_arrays(tmp_path):
    L, A = 1e-3, math.pi / 180
    d = tmp_path / "si"
    d.mkdir()
    ref = load_set(SRC)
    cell = (SRC / "cell.toml").read_text()
    for old, new in (('length = "mm"', 'length = "m"'), ('angle = "deg"', 'angle = "rad"'),
                     ("sigma = 0.008000", f"sigma = {0.008 * L!r}"),
                     ("sigma_per_m = 0.0004000", f"sigma_per_m = {0.0004 * L!r}"),
                     ("T1 = [0.000, 0.000, 60.000]", f"T1 = [0.0, 0.0, {60.0 * L!r}]"),
                     ("T2 = [50.000, 0.000, 40.000]", f"T2 = [{50.0 * L!r}, 0.0, {40.0 * L!r}]"),
                     ("T3 = [0.000, 50.000, 40.000]", f"T3 = [0.0, {50.0 * L!r}, {40.0 * L!r}]"),
                     ("path_speed = 250", "path_speed = 0.25")):  # the [iso] section is checked too
        assert cell.count(old) == 1
        cell = cell.replace(old, new)
    (d / "cell.toml").write_text(cell)
    for name in ("poses.csv", "validation.csv"):
        rows = read_rows(SRC / name)
        h = rows[0]
        for r in rows[1:]:
            for k, c in enumerate(h):
                if c.startswith("q"):
                    r[k] = repr(float(r[k]) * A)
                elif c in ("x", "y", "z"):
                    r[k] = repr(float(r[k]) * L)
        write_rows(d / name, rows)
    s = load_set(d)
    assert (s.length_unit, s.angle_unit) == ("m", "rad")
    for a, b in ((ref.calibration, s.calibration), (ref.validation, s.validation)):
        for k in ("q", "xyz", "sigma"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    for t in ref.model.targets:
        np.testing.assert_array_equal(ref.model.targets[t], s.model.targets[t])
    assert (ref.instrument.sigma, ref.instrument.sigma_per_m) == (s.instrument.sigma, s.instrument.sigma_per_m)


def test_loader_never_modifies_inputs(tmp_path):
    d = make_set(tmp_path)
    (d / "iso").mkdir()
    (d / "iso" / "readme.txt").write_text("iso runs go here\n")
    before, before_src = file_hashes(d), file_hashes(SRC)
    load_set(d)
    load_set(SRC)
    assert file_hashes(d) == before and file_hashes(SRC) == before_src
    set_value(d / "validation.csv", 3, "x", "oops")  # a failing load must not touch anything either
    before_bad = file_hashes(d)
    with pytest.raises(InputError):
        load_set(d)
    assert file_hashes(d) == before_bad
    assert before.keys() == before_bad.keys()  # no file created or removed


# ---------------------------------------------------------------- registration points


def write_points(path: Path, base, meas) -> None:
    rows = [["point", "x_base", "y_base", "z_base", "x", "y", "z"]]
    rows += [[f"P{i + 1}"] + [repr(float(v)) for v in (*b, *m)] for i, (b, m) in enumerate(zip(base, meas))]
    write_rows(path, rows)


def test_read_registration_good(tmp_path):
    base = np.array([[400.0, 0, 300], [0, 400, 300], [-300, -200, 500], [200, 100, 800]])
    write_points(tmp_path / "pts.csv", base, base + 1000.0)
    labels, b, m = read_registration(tmp_path / "pts.csv", 1e-3)
    assert labels == ["P1", "P2", "P3", "P4"]
    np.testing.assert_allclose(b, base * 1e-3, rtol=1e-15)
    np.testing.assert_allclose(m, (base + 1000.0) * 1e-3, rtol=1e-15)


def test_read_registration_needs_three_points(tmp_path):
    base = np.array([[400.0, 0, 300], [0, 400, 300]])
    write_points(tmp_path / "pts.csv", base, base)
    with pytest.raises(InputError) as info:
        read_registration(tmp_path / "pts.csv", 1e-3)
    msg = str(info.value)
    assert str(tmp_path / "pts.csv") in msg and "2 points" in msg and "at least 3" in msg


def test_read_registration_collinear(tmp_path):
    base = np.array([[0.0, 0, 300], [100, 50, 300], [200, 100, 300], [400, 200, 300]])
    write_points(tmp_path / "pts.csv", base, base + 5.0)
    with pytest.raises(InputError) as info:
        read_registration(tmp_path / "pts.csv", 1e-3)
    msg = str(info.value)
    assert str(tmp_path / "pts.csv") in msg and "collinear" in msg


def test_read_registration_bad_value(tmp_path):
    base = np.array([[400.0, 0, 300], [0, 400, 300], [-300, -200, 500]])
    write_points(tmp_path / "pts.csv", base, base)
    set_value(tmp_path / "pts.csv", 3, "y", "")
    with pytest.raises(InputError) as info:
        read_registration(tmp_path / "pts.csv", 1e-3)
    msg = str(info.value)
    assert str(tmp_path / "pts.csv") in msg and "row 3" in msg and "column 'y'" in msg


def test_a_urdf_model_beside_cell_toml_loads_from_a_relative_set_path(tmp_path, monkeypatch):
    """``model = "robot.urdf"`` is relative to cell.toml, whether the set is named by an absolute or a relative
    path (the URDF was once looked for under the set folder twice)."""
    from calib.robots.model_file import load_model
    from calib.robots.urdf import model_to_urdf

    folder = make_set(tmp_path)
    (folder / "robot.urdf").write_text(model_to_urdf(load_model("aubo_i5"), measurement_frame=False))
    cell = (folder / "cell.toml").read_text()
    start = cell.index("model = ")
    end = cell.index("\n", start)
    (folder / "cell.toml").write_text(cell[:start] + 'model = "robot.urdf"\nbase_link = "base_link"\n'
                                      'tip_link = "flange"\njoints = ["j1", "j2", "j3", "j4", "j5", "j6"]'
                                      + cell[end:])
    monkeypatch.chdir(tmp_path)
    relative = load_set(Path(folder.name))
    absolute = load_set(folder)
    assert relative.model.urdf["path"] == absolute.model.urdf["path"] == str((folder / "robot.urdf").resolve())
    assert relative.model.chain.dof == 6


def test_a_target_defined_but_never_measured_is_a_warning(tmp_path):
    d = make_set(tmp_path)
    with open(d / "cell.toml") as f:
        text = f.read()
    (d / "cell.toml").write_text(text.replace("[targets]\n", "[targets]\nT9 = [0.0, 0.0, 10.0]\n"))
    assert load_set(d).warnings == ["targets defined in cell.toml but never measured: T9"]


def test_joints_in_radians_under_deg_are_warned_about(tmp_path):
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    qi = [k for k, c in enumerate(rows[0]) if c.startswith("q")]
    for r in rows[1:]:
        for k in qi:
            r[k] = repr(math.radians(float(r[k])))
    write_rows(d / "poses.csv", rows)
    assert any("look like radians" in w and "poses.csv" in w for w in load_set(d).warnings)
    assert not any("radians" in w for w in load_set(make_set(tmp_path, name="ok")).warnings)


def test_an_iso_file_where_the_folder_belongs_is_refused(tmp_path):
    d = make_set(tmp_path)
    (d / "iso").write_text("not a folder")
    expect_error(d, "iso", "a file", "folder")


def test_a_number_numpy_does_not_parse_but_python_does_is_read(tmp_path):
    # found by the long fuzz: a control character Python strips as a space (0x1c) made numeric_column
    # return None (a traceback later); the column is now the values read one by one
    from calib.tables import numeric_column

    col = numeric_column(tmp_path / "f.csv", ["x"], [["1.5\x1c"], ["2"]], "x")
    assert col.tolist() == [1.5, 2.0]


def test_a_length_joint_past_its_limit_gets_no_degrees_hint():
    # a prismatic joint (TIAGo's torso lift, m) 0.14 mm past its limit, the rest radians within theirs: no "look
    # like degrees" (sweep 4); a revolute joint past its limit with values that fit as degrees still gets it
    from calib.errors import InputError
    from calib.robots.chain import PRISMATIC, Chain, Joint
    from calib.tables import check_limits

    chain = Chain("lift", "mdh", (Joint("lift", kind=PRISMATIC, lower=0.0, upper=0.35),
                                  Joint("j1", lower=-3.0, upper=3.0)))
    with pytest.raises(InputError) as lift:
        check_limits(Path("q.csv"), np.array([[0.35014, 0.1]]), np.array([2]), chain, 1.0, 1.0)
    assert "outside the joint limits" in str(lift.value) and "degrees" not in str(lift.value)
    with pytest.raises(InputError, match="look like degrees"):
        check_limits(Path("q.csv"), np.array([[0.1, 90.0]]), np.array([2]), chain, 1.0, 1.0)


@pytest.mark.parametrize("name, target", [("validation.csv", "/nonexistent/validation.csv"),
                                          ("poses.csv", "poses.csv")])  # dangling, and a link to itself
def test_a_link_that_leads_nowhere_is_an_error_not_an_absent_file(tmp_path, name, target):
    # sweep 7: a dangling validation.csv gave a calibration without validation, status ok
    d = make_set(tmp_path)
    (d / name).unlink(missing_ok=True)
    (d / name).symlink_to(target)
    expect_error(d, str(d / name), "a link that leads to no file")


def test_an_iso_section_is_checked_by_every_command(tmp_path):
    # sweep 7: tcp = "T9" passed calib info and let identify leave the ISO part out with a warning, exit 0
    d = make_set(tmp_path)
    edit_cell(d, 'tcp = "T1"', 'tcp = "T9"')
    expect_error(d, "cell.toml [iso] tcp: 'T9' is not one of the [targets]")


def test_readings_copied_from_another_pose_are_named(tmp_path):
    # sweep 8: the UR5 export's pose 18 is pose 17's block copied, to the last digit; nothing said so
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    h = rows[0]
    first = [r for r in rows[1:] if r[h.index("pose")] == rows[1][h.index("pose")]]
    second = [r for r in rows[1:] if r[h.index("pose")] == rows[len(first) + 1][h.index("pose")]]
    for a, b in zip(first, second):
        for c in "xyz":
            b[h.index(c)] = a[h.index(c)]
    write_rows(d / "poses.csv", rows)
    s = load_set(d)
    assert any(f"{len(first)} readings of pose {second[0][h.index('pose')]!r} repeat those of pose "
               f"{first[0][h.index('pose')]!r} to the last digit" in w for w in s.warnings), s.warnings
    assert not any("copied" in w for w in load_set(SRC).warnings)


def test_a_row_written_twice_is_named(tmp_path):
    # sweep 16A: rows repeated under their own pose label were counted twice in the fit without a word
    d = make_set(tmp_path)
    rows = read_rows(d / "poses.csv")
    write_rows(d / "poses.csv", rows[:4] + [rows[2]] + rows[4:])  # data row 2 again after row 3 (file row 5)
    said = [w for w in load_set(d).warnings if "written twice" in w]
    assert len(said) == 1 and "1 row repeats an earlier row of its pose" in said[0] and "row 5 repeats row 3" in said[0]
    assert not any("written twice" in w for w in load_set(SRC).warnings)


def test_read_registration_refuses_a_mirrored_frame_the_points_cannot_hide(tmp_path):
    # sweep 9: a table-top of 4 taught points (2 mm of relief over 300 x 500 mm) seen in a left-handed export:
    # registered at 1.5 mm RMS (pendant-like) and 180 deg off; a reflection fits them to the noise
    from calib.frames import apply_transform, rpy_to_matrix, make_transform

    base = np.array([[400.0, -250, 300], [400, 250, 302], [700, 250, 300], [700, -250, 301]])
    T = make_transform(rpy_to_matrix(np.radians([10, 20, 30])), np.array([1000.0, 2000, 300]))
    meas = apply_transform(T, base) + np.random.default_rng(0).normal(0, 0.02, base.shape)
    write_points(tmp_path / "pts.csv", base, meas)
    assert read_registration(tmp_path / "pts.csv", 1e-3)[0] == ["P1", "P2", "P3", "P4"]
    write_points(tmp_path / "pts.csv", base, meas * [-1, 1, 1])
    with pytest.raises(InputError, match="a mirrored .left-handed. frame maps .* far better than any rigid motion"):
        read_registration(tmp_path / "pts.csv", 1e-3)


@pytest.mark.parametrize("where", ["cell", "row"])
def test_a_sigma_below_a_nanometre_is_refused(tmp_path, where):
    # sweep 12B: sigma = 1e-300 loaded, and calib identify died in an eigen-decomposition (a traceback)
    d = make_set(tmp_path)
    if where == "cell":
        edit_cell(d, "sigma = 0.008000", "sigma = 1e-300")
        expect_error(d, "[instrument] sigma", ">= 1e-06")
    else:
        with_row_sigma(d, 4, "1e-300")
        expect_error(d, str(d / "poses.csv"), "row 4", "column 'sigma'", ">= 1e-06 (1 nm)")


def test_the_radians_hint_reaches_as_far_as_the_joints_limits_read_as_radians():
    """A UR5's joints turn +-360 deg: radians up to 2 pi, read as degrees, are as implausible a set as radians up
    to pi (sweep 25C: 'calib predict' of radian joints up to 5.7 in a deg model said nothing); an AUBO-i5's
    +-174 deg keeps the bound at pi; degrees never warned of."""
    from calib.robots.model_file import load_model
    from calib.tables import radians_hint

    rng = np.random.default_rng(0)
    ur5, aubo = load_model("ur5").chain, load_model("aubo_i5").chain
    radians = rng.uniform(-6.2, 6.2, (20, 6))
    A = math.pi / 180  # the numbers read as degrees
    assert "within +-6.29: they look like radians" in radians_hint(radians * A, ur5, A)
    assert radians_hint(np.degrees(radians) * A, ur5, A) == ""
    assert radians_hint(radians * A, aubo, A) == ""  # beyond pi: degrees near 0 rather than radians beyond limits
    assert "within +-3.15" in radians_hint(np.clip(radians, -3.0, 3.0) * A, aubo, A)


def test_digits_of_other_scripts_are_refused_whatever_parses_the_column():
    """Sweep 25L: numpy reads a whole column with full-width digits ('１４２.01'), so they passed where the values
    read one by one are refused (inputs.number_text)."""
    from calib.tables import numeric_column

    with pytest.raises(InputError, match=r"x.csv: row 3, column 'q1': not a number: '１４２.01'"):
        numeric_column(Path("x.csv"), ["q1"], [["1.5"], ["１４２.01"]], "q1")
