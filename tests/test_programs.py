"""Robot programs (calib.programs): each kind read back by a small parser of its own syntax recovers every pose,
its name and its joint values to the printed precision; the commands write them."""

import csv
import math
import re

import numpy as np
import pytest

from calib.cli import main
from calib.errors import InputError
from calib.programs import DIGITS, KINDS, program
from calib.robots.model_file import load_model
from test_cli import one_error_line


def parse_urscript(text):
    """[(name, q rad)], cycles of a calib URScript."""
    moves = re.findall(r"# (.+)\n\s*movej\(\[([^\]]+)\], a=[\d.]+, v=[\d.]+\)\n\s*sleep\([\d.]+\)", text)
    cycles = re.search(r"while cycle < (\d+):", text)
    return [(n, np.array([float(v) for v in q.split(",")])) for n, q in moves], int(cycles.group(1)) if cycles else 1


def parse_rapid(text):
    """[(name, q rad)], cycles of a calib RAPID module: jointtargets by name, MoveAbsJ in order."""
    targets = {m.group(1): np.radians([float(v) for v in m.group(2).split(",")])
               for m in re.finditer(r"CONST jointtarget (\w+) := \[\[([^\]]+)\],\[9E9(?:,9E9){5}\]\];", text)}
    moves = re.findall(r"! (.+)\n\s*MoveAbsJ (\w+)\\NoEOffs, v\d+, fine, tool0;\n\s*WaitTime [\d.]+;", text)
    cycles = re.search(r"FOR cycle FROM 1 TO (\d+) DO", text)
    return [(n, targets[t]) for n, t in moves], int(cycles.group(1)) if cycles else 1


def parse_krl(text):
    """[(name, q rad)], cycles of a calib KRL program."""
    moves = re.findall(r"; (.+)\n\s*PTP \{AXIS: ([^}]+)\}\n\s*WAIT SEC [\d.]+", text)
    out = []
    for name, axes in moves:
        values = dict(re.findall(r"(A\d) (-?[\d.]+)", axes))
        out.append((name, np.radians([float(values[f"A{k}"]) for k in range(1, 7)])))
    cycles = re.search(r"FOR CYCLE = 1 TO (\d+)", text)
    return out, int(cycles.group(1)) if cycles else 1


PARSE = {"urscript": parse_urscript, "rapid": parse_rapid, "krl": parse_krl}
TOL = {"urscript": 0.5 * 10 ** -DIGITS, "rapid": math.radians(0.5 * 10 ** -DIGITS),
       "krl": math.radians(0.5 * 10 ** -DIGITS)}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("cycles", [1, 4])
def test_program_read_back_recovers_every_pose(kind, cycles):
    model = load_model("ur5")
    rng = np.random.default_rng(3)
    q = rng.uniform(-3, 3, (7, 6))
    q[0, 2] = -1e-9  # prints as 0, not -0
    names = ["D001", "pose 2", "P-3", "4", "x" * 40, "D001b", "d001"]  # identifiers made from awkward names
    text = program(kind, names, q, model, cycles=cycles)
    moves, n = PARSE[kind](text)
    assert n == cycles and [m[0] for m in moves] == names
    np.testing.assert_allclose(np.array([m[1] for m in moves]), q, rtol=0, atol=TOL[kind] * 1.0001)
    assert "-0.000000" not in text


def test_programs_refuse_what_they_cannot_write():
    with pytest.raises(InputError, match="not a 6-axis arm"):
        program("rapid", ["a"], np.zeros((1, 7)), _seven_axes())
    # sweep 8: END.csv wrote "DEF END()"
    for stem in ("END", "ptp"):
        with pytest.raises(InputError, match="no reserved word"):
            program("krl", ["a"], np.zeros((1, 6)), load_model("ur5"), stem=stem)


def _seven_axes():
    from dataclasses import replace

    m = load_model("ur5")
    return replace(m, chain=replace(m.chain, joints=m.chain.joints + (m.chain.joints[-1],)))


def test_design_iso_program_and_compensate_write_programs(tmp_path, capsys):
    out = tmp_path / "design"
    assert main(["design", "ur5", "--poses", "6", "--candidates", "400", "--out", str(out), "--program",
                 "urscript"]) == 0
    moves, _ = parse_urscript((out / "poses.script").read_text())
    rows = list(csv.DictReader((out / "poses.csv").open()))
    assert [m[0] for m in moves] == [r["pose"] for r in rows]
    q_csv = np.radians([[float(r[f"q{k}"]) for k in range(1, 7)] for r in rows])  # ur5 model: degrees
    np.testing.assert_allclose([m[1] for m in moves], q_csv, atol=1e-5)

    iso = tmp_path / "iso"
    assert main(["iso-program", "abb_irb120", "--cube-center", "400,0,500", "--cube-size", "200", "--cycles", "3",
                 "--out", str(iso), "--program", "rapid"]) == 0
    moves, cycles = parse_rapid((iso / "program.mod").read_text())
    steps = list(csv.DictReader((iso / "program.csv").open()))
    assert cycles == 3 and [m[0] for m in moves] * cycles == [s["pose"] for s in steps]

    cal = tmp_path / "cal"
    s = tmp_path / "set"
    assert main(["simulate", "ur5", "--out", str(s), "--poses", "25", "--validation", "0"]) == 0
    assert main(["identify", str(s), "--out", str(cal), "--quiet"]) == 0
    targets = tmp_path / "targets.csv"
    targets.write_text("name,x,y,z\nA,-400,-100,400\nB,-350,50,450\n")
    comp = tmp_path / "comp.csv"
    assert main(["compensate", str(cal / "model.toml"), str(targets), "--out", str(comp), "--program", "krl"]) == 0
    moves, _ = parse_krl((tmp_path / "comp.src").read_text())
    rows = list(csv.DictReader(comp.open()))
    assert [m[0] for m in moves] == ["A", "B"]
    np.testing.assert_allclose([m[1] for m in moves], np.radians([[float(r[f"q{k}"]) for k in range(1, 7)]
                                                                  for r in rows]), atol=1e-8)
    # KUKA loads a program whose DEF is named as its file (sweep 5: always DEF calib_poses())
    assert (tmp_path / "comp.src").read_text().startswith("DEF comp()\n")
    capsys.readouterr()
    assert main(["compensate", str(cal / "model.toml"), str(targets), "--out", str(comp), "--program", "krl"]) == 2
    assert "--force" in one_error_line(capsys.readouterr().err, "compensate")
    # a file name KRL cannot name its program by: refused before anything is written
    odd = tmp_path / "2 joints.csv"
    assert main(["compensate", str(cal / "model.toml"), str(targets), "--out", str(odd), "--program", "krl"]) == 2
    assert "DEF name" in one_error_line(capsys.readouterr().err, "compensate") and not odd.exists()
