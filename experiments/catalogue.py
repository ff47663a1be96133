"""A catalogue of bad inputs and misuse, run against the ``calib`` command as a new user and an adversary would.

Each case builds its inputs from a small virtual AUBO-i5 set (and a UR5 set for the other-robot case), runs one
command and classifies what happened against the contract:

- ``error`` cases must end with exit status 2 and one line on stderr (naming the file and the row or key where
  the case says which words), without a traceback, with the inputs byte-identical and no output left behind;
- ``failed`` cases (fits that cannot be right) must end with exit status 3 and ``"status": "failed"`` in
  result.json, the diagnosis among the reasons where the case names one;
- ``ok`` cases must succeed.

Outcome classes (the rows of the issue's table): ``correct error``, ``correct success``, ``traceback or other
exit status``, ``accepted without a word``, ``wrong fit reported as success``, ``inputs modified``, ``partial
output left``, ``hang``. ``tests/test_catalogue.py`` runs every case in-process and asserts the contract;
this script runs them as subprocesses (hangs and kills included) against a source tree and prints the counts::

    python experiments/catalogue.py                      # the working tree
    python experiments/catalogue.py --tree /tmp/old      # another checkout (e.g. an earlier commit), same cases
"""

from __future__ import annotations

import argparse
import atexit
import collections
import contextlib
import io
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
TIMEOUT = 120.0


@dataclass(frozen=True)
class Case:
    """One case: ``args`` of ``calib`` with ``{set}`` (the case's set folder), ``{out}`` (an output path that
    does not exist), ``{tmp}`` (the case's folder); ``setup(set_dir, tmp)`` breaks the inputs; ``expect`` is
    ``error``, ``failed`` or ``ok``; ``words``: what the error line (or the failed verdict) must contain."""

    name: str
    group: str
    args: tuple
    setup: object = None
    expect: str = "error"
    words: tuple = ()
    base: str = "aubo"
    outputs: tuple = ("{out}",)  # what must not exist after an error
    signal_after: float | None = None  # send SIGINT after this many seconds (subprocess runs only)
    fsize: int | None = None  # bytes: a file-size limit, as a full disk would stop the writes
    env: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- edits


def _edit(name: str, old: str, new: str, count: int = 1):
    def setup(d: Path, tmp: Path) -> None:
        p = d / name
        text = p.read_text()
        assert old in text, (name, old)
        p.write_text(text.replace(old, new, count))
    return setup


def _append(name: str, text: str):
    def setup(d: Path, tmp: Path) -> None:
        with open(d / name, "a") as f:
            f.write(text)
    return setup


def _encode(name: str, encoding: str, text_edit=None):
    def setup(d: Path, tmp: Path) -> None:
        p = d / name
        text = p.read_text()
        if text_edit:
            text = text_edit(text)
        p.write_bytes(text.encode(encoding))
    return setup


def _rows(name: str, fn):
    """Edit the data rows of a CSV (list of lists of strings, header first)."""
    def setup(d: Path, tmp: Path) -> None:
        p = d / name
        rows = [line.split(",") for line in p.read_text().splitlines()]
        rows = fn(rows)
        p.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return setup


def _cols(h, names):
    return [h.index(n) for n in names]


def _map_q(fn):
    def edit(rows):
        qi = [k for k, c in enumerate(rows[0]) if c.startswith("q") and c[1:].isdigit()]
        for r in rows[1:]:
            vals = fn([float(r[k]) for k in qi])
            for k, v in zip(qi, vals):
                r[k] = repr(float(v))
        return rows
    return edit


def _map_xyz(fn):
    def edit(rows):
        xi = _cols(rows[0], "xyz")
        for r in rows[1:]:
            for k in xi:
                r[k] = repr(fn(float(r[k])))
        return rows
    return edit


def _map_abc(fn):
    def edit(rows):
        for r in rows[1:]:
            for k in _cols(rows[0], "abc"):
                r[k] = repr(fn(float(r[k])))
        return rows
    return edit


def _swap_q(a: int, b: int):
    def edit(rows):
        i, j = rows[0].index(f"q{a}"), rows[0].index(f"q{b}")
        for r in rows[1:]:
            r[i], r[j] = r[j], r[i]
        return rows
    return edit


def _shuffle_poses(rows):
    import numpy as np

    qi = [k for k, c in enumerate(rows[0]) if c.startswith("q") and c[1:].isdigit()]
    poses = list(dict.fromkeys(r[0] for r in rows[1:]))
    joints = {}
    for r in rows[1:]:
        joints.setdefault(r[0], [r[k] for k in qi])
    perm = np.random.default_rng(0).permutation(len(poses))
    new = {p: joints[poses[perm[i]]] for i, p in enumerate(poses)}
    for r in rows[1:]:
        for k, v in zip(qi, new[r[0]]):
            r[k] = v
    return rows


def _same_joints(rows):
    qi = [k for k, c in enumerate(rows[0]) if c.startswith("q") and c[1:].isdigit()]
    first = [rows[1][k] for k in qi]
    for r in rows[1:]:
        for k, v in zip(qi, first):
            r[k] = v
    return rows


def _write(name: str, content: bytes | str):
    def setup(d: Path, tmp: Path) -> None:
        p = d / name
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return setup


def _both(*setups):
    def setup(d: Path, tmp: Path) -> None:
        for s in setups:
            s(d, tmp)
    return setup


def _urdf(body: str, joints: str = '"j1"') -> object:
    """A set whose model is a URDF file with ``body`` inside <robot>."""
    def setup(d: Path, tmp: Path) -> None:
        (d / "robot.urdf").write_text(f'<?xml version="1.0"?>\n<robot name="r">\n{body}\n</robot>\n')
        text = (d / "cell.toml").read_text().replace(
            'model = "aubo_i5"', f'model = "robot.urdf"\nbase_link = "base"\ntip_link = "tip"\njoints = [{joints}]')
        (d / "cell.toml").write_text(text)
    return setup


_LINK = '<link name="{}"/>'
_JOINT = ('<joint name="{n}" type="revolute"><parent link="{p}"/><child link="{c}"/>'
          '<origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="{lo}" upper="3" effort="1" velocity="1"/>'
          '</joint>')


def _make_file(rel: str, content: str = "x"):
    def setup(d: Path, tmp: Path) -> None:
        p = tmp / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(content)
    return setup


def _make_dir(rel: str, mode: int | None = None, marker: bool = False):
    def setup(d: Path, tmp: Path) -> None:
        p = tmp / rel
        p.mkdir(parents=True, exist_ok=True)
        (p / "mine.txt").write_text("the user's own file\n")
        if marker:
            (p / ".calib").write_text("written by calib\n")
        if mode is not None:
            os.chmod(p, mode)
    return setup


def _symlink(rel: str, to: str):
    def setup(d: Path, tmp: Path) -> None:
        (tmp / to).mkdir(parents=True, exist_ok=True)
        (tmp / rel).symlink_to(tmp / to)
    return setup


_CALIBRATED: dict[tuple, tuple[Path, Path]] = {}  # set content -> (its set folder, the identify folder of it)


def _calibrated(d: Path, tmp: Path) -> None:
    """An identification folder in {tmp}/cal (for report, predict, compensate, export cases): ``calib identify``
    of the set once per set content, then copies of that folder with its set and output paths made this case's
    (what identify writes for the same set is the same but for them)."""
    from calib.cli import main

    key = tuple(hashes(d).items())
    if key not in _CALIBRATED:
        keep = Path(tempfile.mkdtemp(prefix="catalogue-cal-"))
        atexit.register(shutil.rmtree, keep, True)
        shutil.copytree(d, keep / "set")
        assert main(["identify", str(keep / "set"), "--out", str(keep / "cal"), "--quiet"]) == 0
        _CALIBRATED[key] = keep / "set", keep / "cal"
    set0, cal0 = _CALIBRATED[key]
    shutil.copytree(cal0, tmp / "cal")
    for p in (tmp / "cal").rglob("*"):
        if p.is_file() and p.suffix in (".json", ".md", ".html", ".toml", ".csv"):
            text = p.read_text(encoding="utf-8")
            p.write_text(text.replace(str(cal0), str(tmp / "cal")).replace(str(set0), str(d)), encoding="utf-8")


def _then(first, second):
    return _both(first, second)


def _joints_csv(name: str, rows: str):
    def setup(d: Path, tmp: Path) -> None:
        (tmp / name).write_text("pose,target,q1,q2,q3,q4,q5,q6\n" + rows)
    return setup


# ---------------------------------------------------------------------------------------------- cases


def cases() -> list[Case]:
    C = []
    I = ("identify", "{set}", "--out", "{out}", "--quiet")  # noqa: E741
    info = ("info", "{set}")
    iso = ("iso", "{set}", "--out", "{out}")
    cell, poses = "cell.toml", "poses.csv"

    # --- tracebacks: encodings
    for name in (cell, poses, "validation.csv"):
        C.append(Case(f"{name} in UTF-16", "traceback", I, _encode(name, "utf-16"), words=(name, "UTF-16")))
        C.append(Case(f"{name} in Latin-1", "traceback", I,
                      _encode(name, "latin-1", lambda t: t.replace("T1", "T\u00e91") if name != cell else
                              t.replace("laser_tracker", "laser_tr\u00e4cker")), words=(name, "UTF-8")))
        C.append(Case(f"{name} in UTF-8 with BOM", "traceback", I, _encode(name, "utf-8-sig"), expect="ok"))
    C.append(Case("model file in UTF-16", "traceback", info, _both(
        _edit(cell, 'model = "aubo_i5"', 'model = "m.toml"'), lambda d, t: (d / "m.toml").write_bytes(
            (Path(__file__).resolve().parents[1] / "calib/robots/models/aubo_i5.toml").read_text().encode("utf-16"))),
        words=("m.toml", "UTF-16")))
    # --- tracebacks: TOML values of the wrong type
    wrong_types = [
        ("units is a string", _edit(cell, '[units]\nlength = "mm"\nangle = "deg"', 'units = "mm"'), ("units",)),
        ("frames is a string", _edit(cell, '[frames]\nmeasurement_to_base = "estimate"', 'frames = "estimate"'),
         ("frames",)),
        ("targets is a list", _edit(cell, "[targets]\nT1 = [0.000, 0.000, 60.000]\nT2 = [50.000, 0.000, 40.000]\n"
                                          "T3 = [0.000, 50.000, 40.000]", "targets = [1, 2, 3]"), ("targets",)),
        ("angle is a list", _edit(cell, 'angle = "deg"', 'angle = ["deg"]'), ("angle",)),
        ("prior sigma a string", _append(cell, '\n[priors]\n"j2.a" = { sigma = "abc" }\n'), ("[priors] j2.a", "sigma")),
        ("integer 10**400", _edit(cell, "sigma = 0.008000", "sigma = 1" + "0" * 400), ("sigma",)),
        ("sigma a string", _edit(cell, "sigma = 0.008000", 'sigma = "x"'), ("sigma",)),
        ("robot is a number", _edit(cell, '[robot]\nmodel = "aubo_i5"', "robot = 5"), ("robot",)),
        ("model is a number", _edit(cell, 'model = "aubo_i5"', "model = 5"), ("model",)),
        ("limit_margin a string", _edit(cell, 'model = "aubo_i5"', 'model = "aubo_i5"\nlimit_margin = "a"'),
         ("limit_margin",)),
        ("target a string", _edit(cell, "T1 = [0.000, 0.000, 60.000]", 'T1 = "x"'), ("T1",)),
        ("target of 2 numbers", _edit(cell, "T1 = [0.000, 0.000, 60.000]", "T1 = [1, 2]"), ("T1",)),
        ("frame a number", _edit(cell, 'measurement_to_base = "estimate"', "measurement_to_base = 5"),
         ("measurement_to_base",)),
        ("frame xyz a string", _edit(cell, 'measurement_to_base = "estimate"', 'measurement_to_base = { xyz = "a" }'),
         ("xyz",)),
        ("bound a string", _append(cell, '\n[bounds]\n"j2.a" = "x"\n'), ("[bounds] j2.a",)),
        ("prior a number", _append(cell, '\n[priors]\n"j2.a" = 5\n'), ("[priors] j2.a",)),
        ("sigma a boolean", _edit(cell, "sigma = 0.008000", "sigma = true"), ("sigma",)),
        ("not TOML", _append(cell, "\nthis is = = not toml\n"), ("cell.toml", "TOML")),
    ]
    for name, setup, words in wrong_types:
        C.append(Case(f"cell.toml: {name}", "traceback", info, setup, words=("cell.toml", *words)))
    # --- tracebacks: numbers out of range
    for name, old, new, words in [
            ("sigma = inf", "sigma = 0.008000", "sigma = inf", ("sigma",)),
            ("sigma = 1e308", "sigma = 0.008000", "sigma = 1e308", ("sigma",)),
            ("sigma = nan", "sigma = 0.008000", "sigma = nan", ("sigma",)),
            ("sigma = 0", "sigma = 0.008000", "sigma = 0", ("sigma",)),
            ("sigma negative", "sigma = 0.008000", "sigma = -0.008", ("sigma",)),
            ("target at 1e300", "T1 = [0.000, 0.000, 60.000]", "T1 = [0.0, 0.0, 1e300]", ("T1",)),
            ("target nan", "T1 = [0.000, 0.000, 60.000]", "T1 = [nan, 0.0, 60.0]", ("T1",)),
            ("limit_margin nan", 'model = "aubo_i5"', 'model = "aubo_i5"\nlimit_margin = nan', ("limit_margin",)),
            ("frame xyz nan", 'measurement_to_base = "estimate"', "measurement_to_base = { xyz = [nan, 0, 0] }",
             ("measurement_to_base",)),
            ("sigma_per_m huge", "sigma_per_m = 0.0004000", "sigma_per_m = 1e9", ("sigma_per_m",))]:
        C.append(Case(f"cell.toml: {name}", "accepted", info, _edit(cell, old, new), words=("cell.toml", *words)))
    C.append(Case("prior sigma negative", "accepted", I, _append(cell, '\n[priors]\n"j2.a" = { sigma = -1 }\n'),
                  words=("[priors] j2.a", "sigma")))
    C.append(Case("prior sigma zero", "accepted", I, _append(cell, '\n[priors]\n"j2.a" = { sigma = 0 }\n'),
                  words=("[priors] j2.a", "sigma")))
    C.append(Case("bounds reversed", "accepted", I, _append(cell, '\n[bounds]\n"j2.a" = [1.0, -1.0]\n'),
                  words=("[bounds] j2.a",)))
    C.append(Case("prior sigma 1e-300", "accepted", I, _append(cell, '\n[priors]\n"j2.a" = { sigma = 1e-300 }\n'),
                  words=("[priors] j2.a", "sigma")))
    C.append(Case("prior mean 1e6 mm", "accepted", I, _append(cell, '\n[priors]\n"j2.a" = { sigma = 1, mean = 1e6 }\n'),
                  words=("[priors] j2.a", "mean")))
    C.append(Case("poses.csv with a comment line", "accepted", info, _encode(poses, "utf-8", lambda t: "# recorded today\n" + t),
                  words=("poses.csv", "row 1", "comment")))
    C.append(Case("poses.csv separated by semicolons", "accepted", info,
                  _encode(poses, "utf-8", lambda t: t.replace(",", ";")), words=("poses.csv", "semicolons")))
    C.append(Case("iso: a stabilization trial shorter than the settle window", "accepted", iso,
                  _rows("iso/stabilization.csv", lambda r: r[:4]), words=("stabilization.csv", "settle window")))
    C.append(Case("[iso] tcp not a target", "accepted", iso, _edit(cell, 'tcp = "T1"', 'tcp = "T9"'),
                  words=("[iso] tcp", "T9")))
    C.append(Case("design --cell of another robot", "accepted", ("design", "ur5", "{N}", "10", "--candidates", "200",
                                                                 "--cell", "{set}/cell.toml", "--out", "{out}"),
                  words=("--cell", "aubo_i5")))
    C.append(Case("compensate: a target angle of 1e300", "accepted", ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv",
                                                                      "--out", "{out}"),
                  _then(_calibrated, _write_in("t.csv", "name,x,y,z,a,b,c\nA,400,0,400,1e300,0,0\n")),
                  words=("t.csv", "row 2", "'a'")))
    C.append(Case("compensate: reference joints beyond the limits", "accepted",
                  ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv", "--out", "{out}"),
                  _then(_calibrated, _write_in("t.csv", "name,x,y,z,q1,q2,q3,q4,q5,q6\nA,400,0,400,500,0,90,0,90,0\n")),
                  words=("t.csv", "row 2", "q1")))
    C.append(Case("iso-program --orientation 1e300", "accepted", ("iso-program", "aubo_i5", "--cube-center", "400,0,400",
                                                                  "--cube-size", "300", "--orientation", "1e300,0,0",
                                                                  "--out", "{out}"), words=("--orientation",)))
    C.append(Case("iso-program --cube-size 1e300", "accepted", ("iso-program", "aubo_i5", "--cube-center", "400,0,400",
                                                                "--cube-size", "1e300", "--out", "{out}"),
                  words=("--cube-size", "reach")))
    # --- accepted without a word: unknown keys and sections
    for name, setup, key, near in [
            ("lenght", _edit(cell, 'length = "mm"', 'lenght = "mm"'), "lenght", "length"),
            ("angel", _edit(cell, 'angle = "deg"', 'angel = "deg"'), "angel", "angle"),
            ("sigma_per_n", _edit(cell, "sigma_per_m", "sigma_per_n"), "sigma_per_n", "sigma_per_m"),
            ("[prior]", _append(cell, '\n[prior]\n"j2.a" = { sigma = 0.1 }\n'), "prior", "priors"),
            ("limit_margn", _edit(cell, 'model = "aubo_i5"', 'model = "aubo_i5"\nlimit_margn = 0.1'), "limit_margn",
             "limit_margin"),
            ("measurement_to_bas", _edit(cell, "measurement_to_base", "measurement_to_bas"), "measurement_to_bas",
             "measurement_to_base"),
            ("rpz", _edit(cell, 'measurement_to_base = "estimate"', "measurement_to_base = { xyz = [0, 0, 0], rpz = "
                          "[0, 0, 0] }"), "rpz", "rpy"),
            ("meen", _append(cell, '\n[priors]\n"j2.a" = { sigma = 0.1, meen = 1.0 }\n'), "meen", "mean"),
            ("[foo]", _append(cell, "\n[foo]\nx = 1\n"), "foo", ""),
            ("[iso] key", _edit(cell, "path_points = 50", "path_pionts = 50"), "path_pionts", "path_points")]:
        C.append(Case(f"unknown key {name}", "accepted", info, setup,
                      words=("cell.toml", key, f"did you mean {near!r}" if near else key)))
    C.append(Case("prior on a parameter that does not exist", "accepted", I,
                  _append(cell, '\n[priors]\n"j2.aa" = { sigma = 0.1 }\n'), words=("[priors] j2.aa", "j2.a")))
    C.append(Case("no [units]", "accepted", info, _edit(cell, '[units]\nlength = "mm"\nangle = "deg"\n', ""),
                  words=("cell.toml", "[units]")))
    C.append(Case("no [frames] (default estimate)", "accepted", info,
                  _edit(cell, '[frames]\nmeasurement_to_base = "estimate"\n', ""), expect="ok"))
    C.append(Case("row with more fields than the header", "accepted", info,
                  _rows(poses, lambda r: r[:5] + [r[5] + ["7"]] + r[6:]), words=(poses, "row 6")))
    C.append(Case("decimal commas", "accepted", info,
                  _rows(poses, lambda r: [r[0]] + [x[:8] + [x[8].replace(".", ",", 1)] + x[9:] for x in r[1:]]),
                  words=(poses,)))
    C.append(Case("x = 1e308 in one row", "hang", I, _rows(poses, lambda r: r[:4] + [r[4][:8] + ["1e308"] + r[4][9:]]
                                                           + r[5:]), words=(poses, "row 5")))
    C.append(Case("x = nan in one row", "accepted", info, _rows(poses, lambda r: r[:4] + [r[4][:8] + ["nan"] + r[4][9:]]
                                                                + r[5:]), words=(poses, "row 5")))
    C.append(Case("a field over 128 KB", "traceback", info, _rows(poses, lambda r: r[:3] + [["P" * 140000] + r[3][1:]]
                                                                  + r[4:]), words=(poses,)))
    C.append(Case("joints far outside the limits", "accepted", info, _rows(poses, _map_q(lambda q: [v * 1000 for v in q])),
                  words=(poses, "limits")))
    # --- xlsx and URDF files
    C.append(Case("garbage poses.xlsx", "traceback", info, _both(
        lambda d, t: (d / poses).unlink(), _write("poses.xlsx", b"PK\x03\x04 this is no workbook")),
        words=("poses.xlsx",)))
    C.append(Case("truncated poses.xlsx", "traceback", info, _both(lambda d, t: _xlsx(d), lambda d, t: _truncate(
        d / "poses.xlsx")), words=("poses.xlsx",)))
    links = "".join(_LINK.format(n) for n in ("base", "l1", "tip"))
    ok_joints = (_JOINT.format(n="j1", p="base", c="l1", xyz="0 0 0.1", lo="-3")
                 + '<joint name="f" type="fixed"><parent link="l1"/><child link="tip"/></joint>')
    for name, body, words in [
            ("joint without <parent>", links + '<joint name="j1" type="revolute"><child link="l1"/></joint>',
             ("robot.urdf", "parent")),
            ('lower="abc"', links + ok_joints.replace('lower="-3"', 'lower="abc"'), ("robot.urdf", "lower")),
            ('xyz="nan 0 0"', links + ok_joints.replace('xyz="0 0 0.1"', 'xyz="nan 0 0"'), ("robot.urdf", "xyz")),
            ("links in a cycle", links + _JOINT.format(n="j1", p="l1", c="tip", xyz="0 0 0.1", lo="-3")
             + _JOINT.format(n="j2", p="tip", c="l1", xyz="0 0 0", lo="-3"), ("robot.urdf", "cycle")),
            ("not XML", "<<<", ("robot.urdf",)),
            ("lengths in millimetres", links + ok_joints.replace('xyz="0 0 0.1"', 'xyz="0 0 400"'),
             ("robot.urdf", "millimetres")),
            ("a joint without type", links + ok_joints.replace(' type="revolute"', '', 1), ("robot.urdf", "type")),
            ("a joint naming a link that is not there", "".join(_LINK.format(n) for n in ("base", "tip")) + ok_joints,
             ("robot.urdf", "'l1'", "<link>"))]:
        C.append(Case(f"URDF: {name}", "traceback" if "cycle" not in name else "hang", info, _urdf(body),
                      words=words))
    C.append(Case("model file: lengths in m under [units] mm", "accepted", ("export", "{tmp}/m.toml", "--table", "{out}"),
                  _write_in("m.toml", 'name = "arm"\nconvention = "dh"\n[units]\nlength = "mm"\nangle = "deg"\n'
                                      '[[joints]]\nname = "j1"\nalpha = 90.0\na = 0.0\nd = 0.089\ntheta = 0.0\n'
                                      '[[joints]]\nname = "j2"\nalpha = 0.0\na = -0.425\nd = 0.0\ntheta = 0.0\n'),
                  words=("m.toml", "reaches", "[units] length")))
    # --- report of a damaged folder
    for name, damage in [("result.json not JSON", _write_in("cal/result.json", "{ not json")),
                         ("result.json a list", _write_in("cal/result.json", "[1, 2]")),
                         ("result.json without keys", _write_in("cal/result.json", '{"level": "geometric"}')),
                         ("iso.json not JSON", _write_in("cal/iso.json", "{")),
                         ("residuals.csv damaged", _write_in("cal/residuals.csv", "set,pose\nx,y\n")),
                         ("residuals.csv with text numbers", _sub_in("cal/residuals.csv", ",0.", ",abc"))]:
        C.append(Case(f"report: {name}", "traceback", ("report", "{tmp}/cal"), _then(_calibrated, damage),
                      words=("cal/",), outputs=()))
    # --- --out in the wrong place
    for name, setup, out, words in [
            ("a file", _make_file("f.txt"), "{tmp}/f.txt", ("f.txt", "file")),
            ("under a file", _make_file("f.txt"), "{tmp}/f.txt/sub", ("f.txt",)),
            ("the current folder", None, ".", ("",)),
            ("a symlink", _symlink("link", "real"), "{tmp}/link", ("link", "symbolic link")),
            ("a file-size limit (a full disk)", None, "{tmp}/big", ("big", "cannot write")),
            ("the user's folder (--force)", _make_dir("mine"), "{tmp}/mine", ("mine", "not written by calib"))]:
        C.append(Case(f"identify --out {name}", "traceback", ("identify", "{set}", "--out", out, "--quiet", "--force")
                      if "force" in name or name == "the current folder" else ("identify", "{set}", "--out", out,
                                                                              "--quiet"), setup, words=words,
                      outputs=(), fsize=20000 if "file-size" in name else None))
    C.append(Case("identify --out lies inside the set's iso/", "inputs", ("identify", "{set}", "--out", "{set}/iso/x",
                                                                          "--quiet"), words=("iso",), outputs=()))
    C.append(Case("identify --out SET --force", "inputs", ("identify", "{set}", "--out", "{set}", "--quiet", "--force"),
                  words=("input",), outputs=()))
    C.append(Case("identify --out the folder holding the set --force", "inputs",
                  ("identify", "{set}", "--out", "{tmp}", "--quiet", "--force"), words=("input",), outputs=()))
    C.append(Case("iso --out SET/iso --force", "inputs", ("iso", "{set}", "--out", "{set}/iso", "--force"),
                  words=("iso",), outputs=()))
    C.append(Case("design --out SET --force", "inputs", ("design", "{set}", "{N}", "10", "--candidates", "200",
                                                         "--out", "{set}", "--force"), words=("input",), outputs=()))
    C.append(Case("simulate --out over a model file's folder", "inputs",
                  ("simulate", "{tmp}/m/model.toml", "--out", "{tmp}/m", "--force", "--poses", "5"),
                  _both(_make_dir("m", marker=True), lambda d, t: shutil.copy(
                      Path(__file__).resolve().parents[1] / "calib/robots/models/aubo_i5.toml", t / "m" / "model.toml")),
                  words=("model.toml",), outputs=()))
    # --- options
    sim = ("simulate", "aubo_i5", "--out", "{out}")
    for name, args, words in [
            ("simulate --preset bogus", (*sim, "--preset", "bogus"), ("preset", "bogus")),
            ("simulate --seed -1", (*sim, "--seed", "-1"), ("seed",)),
            ("simulate --poses 0", (*sim, "--poses", "0"), ("poses",)),
            ("simulate --poses -5", (*sim, "--poses", "-5"), ("poses",)),
            ("simulate --validation -1", (*sim, "--validation", "-1"), ("validation",)),
            ("identify --outlier-threshold nan", (*I, "--outlier-threshold", "nan"), ("outlier-threshold",)),
            ("identify --outlier-threshold 0", (*I, "--outlier-threshold", "0"), ("outlier-threshold",)),
            ("identify --outlier-threshold -1", (*I, "--outlier-threshold", "-1"), ("outlier-threshold",)),
            ("identify --outlier-threshold 0.01", (*I, "--outlier-threshold", "0.01"),
             ("outlier-threshold", "from 3")),
            ("identify --keep-outliers --outlier-threshold 3", (*I, "--keep-outliers", "--outlier-threshold", "3"),
             ("--outlier-threshold", "--keep-outliers", "one or the other")),
            ("identify --outlier-threshold 1e308", (*I, "--outlier-threshold", "1e308"),
             ("outlier-threshold", "to 1e+06", "--keep-outliers")),
            ("design --repeatability-mm 1e300", ("design", "aubo_i5", "{N}", "10", "--repeatability-mm", "1e300",
                                                 "--out", "{out}"), ("repeatability-mm", "<= 100")),
            ("identify --level bogus", (*I, "--level", "bogus"), ("level",)),
            ("design --acceptance-angle -10", ("design", "aubo_i5", "{N}", "10", "--acceptance-angle", "-10", "--out",
                                               "{out}"), ("acceptance-angle",)),
            ("design with fewer poses than parameters", ("design", "aubo_i5", "{N}", "1", "--candidates", "300",
                                                         "--out", "{out}"), ("1 pose",)),
            ("iso-program --cube-size 0", ("iso-program", "aubo_i5", "--cube-center", "400,0,400", "--cube-size", "0",
                                           "--out", "{out}"), ("cube",)),
            ("iso-program --cycles 1", ("iso-program", "aubo_i5", "--cube-center", "400,0,400", "--cube-size", "300",
                                        "--cycles", "1", "--out", "{out}"), ("cycles",)),
            ("import --probe-turn-deg without --probe-angles", ("import", "leica-tscan", "{tmp}/t.txt", "--joints",
                                                                "{tmp}/j.txt", "--model", "ur5", "--probe-turn-deg",
                                                                "90", "--out", "{out}"), ("--probe-angles",)),
            ("import --markers 1,1", ("import", "qualisys-static", "{tmp}/r.csv", "--model", "ur5", "--markers", "1,1",
                                      "--out", "{out}"), ("--markers", "twice")),
            ("iso-program --cycles 10**8 (hours, GBs)", ("iso-program", "aubo_i5", "--cycles", "100000000", "--out",
                                                         "{out}"), ("cycles", "<= 1000")),
            ("simulate --poses 10**8 (hours, GBs)", (*sim, "--poses", "100000000"), ("poses", "from 1 to 1000000")),
            ("simulate --poses 20000 --samples 100 (6e6 rows, GBs)", (*sim, "--poses", "20000", "--samples", "100"),
             ("--samples 100", "6,015,000 rows", "at most"))]:
        C.append(Case(name, "accepted", args, words=words))
    C.append(Case("predict --out a folder", "traceback", ("predict", "{tmp}/cal/model.toml", "{tmp}/j.csv", "--out",
                                                          "{tmp}/d"),
                  _then(_calibrated, _both(_joints_csv("j.csv", "A,T1,0,0,0,0,0,0\n"), _make_dir("d"))),
                  words=("folder",), outputs=()))
    C.append(Case("predict joints far outside the limits", "accepted",
                  ("predict", "{tmp}/cal/model.toml", "{tmp}/j.csv", "--out", "{out}"),
                  _then(_calibrated, _joints_csv("j.csv", "A,T1,0,9000,0,0,0,0\n")), words=("j.csv", "q2")))
    # --- the other commands' readers
    reg = "point,x_base,y_base,z_base,x,y,z\nR1,0,0,0,1,2,3\nR2,100,0,0,101,2,3\nR3,0,100,0,1,102,3\n"
    for name, args, setup, words in [
            ("predict: joints CSV in UTF-16", ("predict", "{tmp}/cal/model.toml", "{tmp}/j.csv", "--out", "{out}"),
             _then(_calibrated, lambda d, t: (t / "j.csv").write_bytes(
                 "pose,target,q1,q2,q3,q4,q5,q6\nA,T1,0,0,0,0,0,0\n".encode("utf-16"))), ("j.csv", "UTF-16")),
            ("predict: a row with a field too many", ("predict", "{tmp}/cal/model.toml", "{tmp}/j.csv", "--out", "{out}"),
             _then(_calibrated, _joints_csv("j.csv", "A,T1,0,0,0,0,0,0,9\n")), ("j.csv", "row 2")),
            ("compensate: targets CSV in Latin-1", ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv", "--out",
                                                    "{out}"),
             _then(_calibrated, lambda d, t: (t / "t.csv").write_bytes("name,x,y,z\nP\u00e9,400,0,400\n".encode(
                 "latin-1"))), ("t.csv", "UTF-8")),
            ("compensate: a target out of reach", ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv", "--out", "{out}"),
             _then(_calibrated, _write_in("t.csv", "name,x,y,z\nfar,9000,0,400\n")), ("far",)),
            ("register: a point with text", ("register", "{tmp}/r.csv"), _write_in("r.csv", reg.replace("101", "1o1")),
             ("r.csv", "row 3")),
            ("register: collinear points", ("register", "{tmp}/r.csv"), _write_in(
                "r.csv", "point,x_base,y_base,z_base,x,y,z\nR1,0,0,0,1,2,3\nR2,1,0,0,2,2,3\nR3,2,0,0,3,2,3\n"),
             ("r.csv", "collinear")),
            ("iso: pose.csv in UTF-16", iso, _encode("iso/pose.csv", "utf-16"), ("pose.csv", "UTF-16")),
            ("iso: a path sample without time", iso, _rows("iso/path.csv", lambda r: r[:3] + [r[3][:2] + [""] + r[3][3:]]
                                                             + r[4:]), ("path.csv", "row 4")),
            ("design: task poses of garbage", ("design", "aubo_i5", "{N}", "10", "--candidates", "200", "--criterion", "I",
                                               "--task-poses", "{tmp}/task.csv", "--out", "{out}"),
             _write_in("task.csv", "\x00\x01garbage"), ("task.csv",)),
            ("export: a model file in UTF-16", ("export", "{tmp}/m.toml", "--table", "{out}"),
             lambda d, t: (t / "m.toml").write_bytes((Path(__file__).resolve().parents[1] / "calib/robots/models/"
                                                      "ur5.toml").read_text().encode("utf-16")), ("m.toml", "UTF-16")),
            ("export: --urdf over its own model file", ("export", "{tmp}/m.toml", "--urdf", "{tmp}/m.toml",
                                                         "--force"),
             lambda d, t: shutil.copy(Path(__file__).resolve().parents[1] / "calib/robots/models/ur5.toml", t / "m.toml"),
             ("input",)),
            ("poses.csv: a number written 1_000", info, _rows(poses, lambda r: [r[0], r[1][:2] + ["1_0"] + r[1][3:]]
                                                               + r[2:]), ("poses.csv", "row 2", "'1_0'")),
            ("poses.csv and poses.xlsx both there", info, _write("poses.xlsx", b""), ("poses.xlsx", "keep one")),
            ("design --level registration", ("design", "aubo_i5", "{N}", "10", "--candidates", "300", "--level",
                                             "registration", "--out", "{out}"), None, ()),
            ("design: task poses header only", ("design", "aubo_i5", "{N}", "10", "--candidates", "200", "--criterion",
                                                "I", "--task-poses", "{tmp}/task.csv", "--out", "{out}"),
             _write_in("task.csv", "pose,q1,q2,q3,q4,q5,q6\n"), ("task.csv", "no data rows")),
            ("predict: joints header only", ("predict", "{tmp}/cal/model.toml", "{tmp}/j.csv", "--out", "{out}"),
             _then(_calibrated, _joints_csv("j.csv", "")), ("j.csv", "no data rows")),
            ("compensate: a target name twice", ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv", "--out", "{out}"),
             _then(_calibrated, _write_in("t.csv", "name,x,y,z\nA,400,0,400\nA,410,0,400\n")), ("t.csv", "row 3", "'A'")),
            ("compensate: a target at 1e300", ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv", "--out", "{out}"),
             _then(_calibrated, _write_in("t.csv", "name,x,y,z\nfar,1e300,0,400\n")), ("t.csv", "row 2", "1000 m")),
            ("identify: one pose", I, _rows(poses, lambda r: r[:4]), ("poses.csv", "underdetermined")),
            ("iso-program --cube-size -240", ("iso-program", "aubo_i5", "--cube-center", "400,0,400", "--cube-size",
                                              "-240", "--out", "{out}"), None, ("--cube-size", "'-240'")),
            ("register: mm and m points", ("register", "{tmp}/r.csv"), _write_in(
                "r.csv", "point,x_base,y_base,z_base,x,y,z\nR1,0,0,0,1,2,3\nR2,0.1,0,0,101,2,3\nR3,0,0.1,0,1,102,3\n"),
             ("r.csv", "another length unit")),
            ("register: two points' base coordinates swapped", ("register", "{tmp}/r.csv"), _write_in(
                "r.csv", "point,x_base,y_base,z_base,x,y,z\nR1,0,0,0,1,2,3\nR2,0,100,0,101,2,3\nR3,100,0,0,1,102,3\n"
                         "R4,0,0,100,1,2,103\n"), ("r.csv", "mirrored", "swapped")),
            ("register: a mirrored instrument frame", ("register", "{tmp}/r.csv"), _write_in(
                "r.csv", "point,x_base,y_base,z_base,x,y,z\nR1,0,0,0,0,0,0\nR2,100,0,0,-100,0,0\nR3,0,100,0,0,100,0\n"
                         "R4,0,0,100,0,0,100\n"), ("r.csv", "mirrored", "flipped")),
            ("iso: attained positions in m under mm", iso, _rows("iso/pose.csv", _map_xyz(lambda x: x / 1000)),
             ("pose.csv", "row 2", "[units] length")),
            ("iso: attained angles in radians under deg", iso, _rows("iso/pose.csv", _map_abc(lambda a: a * 0.017453292519943295)),
             ("pose.csv", "row 2", "[units] angle")),
            ("iso: a distance pair of one pose", iso, _edit(cell, '[["P1", "P2"], ["P1", "P3"]', '[["P1", "P2"], ["P1", "P1"]'),
             ("distance_pairs", "one pose twice")),
            ("compensate --program over its own --out", ("compensate", "{tmp}/cal/model.toml", "{tmp}/t.csv", "--program",
                                                         "urscript", "--out", "{out}.script"),
             _then(_calibrated, _write_in("t.csv", "name,x,y,z\nA,400,0,400\n")), ("--out", "urscript")),
            ("export: --table and --changes of one name", ("export", "{tmp}/cal/model.toml", "--table", "{out}",
                                                           "--changes", "aubo_i5", "--out", "{out}"),
             _calibrated, ("two exports",)),
            ("predict --target and a target column", ("predict", "{tmp}/cal/model.toml", "{tmp}/j.csv", "--target", "T2",
                                                      "--out", "{out}"),
             _then(_calibrated, _joints_csv("j.csv", "A,T1,0,0,0,0,0,0\n")), ("j.csv", "--target")),
            ("simulate --iso-controller of another robot", ("simulate", "ur5", "--out", "{out}", "--poses", "10", "--iso",
                                                            "--iso-controller", "{tmp}/cal/model.toml"),
             _calibrated, ("--iso-controller", "aubo_i5", "ur5"))]:
        C.append(Case(name, "traceback", args, setup, words=words, outputs=("{out}", "{out}.csv", "{out}.script"),
                      expect="ok" if name == "design --level registration" else "error"))

    # --- wrong fits
    for name, setup, words in [
            ("joints in radians under angle = deg", _rows(poses, _map_q(lambda q: [v * 3.141592653589793 / 180
                                                                                  for v in q])), ("radians",)),
            ("positions in inches under mm", _rows(poses, _map_xyz(lambda x: x / 25.4)), ("inches",)),
            ("validation.csv in m under mm", _rows("validation.csv", _map_xyz(lambda x: x / 1000)),
             ("validation.csv", "m")),
            ("q2 and q3 swapped", _rows(poses, _swap_q(2, 3)), ("q2 and q3",)),
            ("poses shuffled against positions", _rows(poses, _shuffle_poses), ("",)),
            ("all joints zero", _rows(poses, _map_q(lambda q: [0.0] * len(q))), ("",)),
            ("all poses identical", _rows(poses, _same_joints), ("",)),
            ("another robot's data", _edit(cell, 'model = "aubo_i5"', 'model = "ur5"'), ("",))]:
        C.append(Case(f"fit: {name}", "wrong fit", I, setup, expect="failed", words=words))
    C.append(Case("positions in m under mm (reader)", "wrong fit", info, _rows(poses, _map_xyz(lambda x: x / 1000)),
                  words=("[units]",)))
    C.append(Case("a valid set", "wrong fit", I, None, expect="ok", outputs=()))
    C.append(Case("identify with an unknown MPLBACKEND", "traceback", I, None, expect="ok", outputs=(),
                  env={"MPLBACKEND": "bogus"}))
    # --- interruption
    C.append(Case("Ctrl-C during identify", "partial", I, None, expect="interrupted", signal_after=3.0, outputs=(),
                  base="big"))
    return C


def _write_in(rel: str, content: str):
    def setup(d: Path, tmp: Path) -> None:
        (tmp / rel).write_text(content)
    return setup


def _sub_in(rel: str, old: str, new: str):
    def setup(d: Path, tmp: Path) -> None:
        p = tmp / rel
        p.write_text(p.read_text().replace(old, new))
    return setup


def _xlsx(d: Path) -> None:
    import openpyxl

    book = openpyxl.Workbook()
    sheet = book.active
    for line in (d / "poses.csv").read_text().splitlines():
        sheet.append(line.split(","))
    book.save(d / "poses.xlsx")
    (d / "poses.csv").unlink()


def _truncate(p: Path) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


# ---------------------------------------------------------------------------------------------- running


def base_sets(root: Path, env: dict) -> dict[str, Path]:
    """The sets the cases start from: a small virtual AUBO-i5 set (30 + 10 poses, its ISO test), and a large one
    (3000 poses) for the interruption."""
    out = {"aubo": root / "aubo", "big": root / "big"}
    for name, poses in (("aubo", "30"), ("big", "3000")):
        if not out[name].exists():
            subprocess.run([sys.executable, "-m", "calib.cli", "simulate", "aubo_i5", "--out", str(out[name]), "--poses",
                            poses, "--validation", "10", "--seed", "3", "--iso"], env=env, check=True,
                           capture_output=True, cwd=root)  # not this tree's folder: -m would import from it
    return out


def hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def prepare(case: Case, base: dict[str, Path], work: Path) -> tuple[Path, Path, list[str]]:
    """(set folder, case folder, argv) of a case, its inputs broken as it says."""
    tmp = work / "case"
    set_dir = tmp / "set"
    shutil.copytree(base[case.base], set_dir, ignore=shutil.ignore_patterns(".calib"))
    if case.setup is not None:
        with contextlib.redirect_stdout(io.StringIO()):
            case.setup(set_dir, tmp)
    return set_dir, tmp, [a.format(set=set_dir, out=tmp / "out", tmp=tmp, N="{N}") for a in case.args]


def _design_option(env: dict, cwd: Path) -> str:
    text = subprocess.run([sys.executable, "-m", "calib.cli", "design", "--help"], env=env, capture_output=True,
                          text=True, cwd=cwd).stdout
    return "--poses" if "--poses" in text else "--n"


OUTCOMES = ("correct error", "correct success", "traceback or other exit status", "accepted without a word",
            "wrong fit reported as success", "inputs modified", "partial output left", "hang")


def classify(case: Case, rc: int | None, err: str, set_dir: Path, tmp: Path, before: dict, outputs: list) -> str:
    """The outcome of one run (see the module docstring)."""
    if rc is None:
        return "hang"
    if hashes(set_dir) != before:
        return "inputs modified"
    if "Traceback" in err or rc not in (0, 2, 3, 130):
        return "traceback or other exit status"
    if case.expect == "interrupted":
        left = [p for p in tmp.iterdir() if p.name != "set"]
        ok = rc == 130 and len(err.strip().splitlines()) == 1 and not left
        return "correct error" if ok else ("partial output left" if left else "traceback or other exit status")
    leftovers = [o for o in outputs if Path(o).exists()] + [str(p) for p in tmp.rglob("*.partial")] + \
        [str(p) for p in tmp.rglob("*.old")]
    if case.expect == "error":
        if rc == 0:
            return "accepted without a word"
        if rc != 2 or len(err.strip().splitlines()) != 1:
            return "traceback or other exit status"
        if leftovers:
            return "partial output left"
        return "correct error" if all(w in err for w in case.words) else "traceback or other exit status"
    if case.expect == "failed":
        if rc == 3:
            result = tmp / "out" / "result.json"
            status = json.loads(result.read_text()).get("status") if result.exists() else None
            reasons = " ".join(json.loads(result.read_text()).get("reasons", [])) if result.exists() else ""
            return "correct error" if status == "failed" and all(w in reasons for w in case.words) \
                else "wrong fit reported as success"
        return "wrong fit reported as success" if rc == 0 else "correct error"
    return "correct success" if rc == 0 else "traceback or other exit status"


def run_case(case: Case, base: dict, work: Path, env: dict, design_option: str) -> tuple[str, str]:
    if work.exists():
        shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    set_dir, tmp, argv = prepare(case, base, work)
    argv = [design_option if a == "{N}" else a for a in argv]
    before = hashes(set_dir)
    outputs = [o.format(set=set_dir, out=tmp / "out", tmp=tmp) for o in case.outputs]
    def limit():
        if case.fsize is not None:
            import resource

            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (case.fsize, case.fsize))

    proc = subprocess.Popen([sys.executable, "-m", "calib.cli", *argv], env={**env, **case.env}, cwd=tmp,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=limit)
    try:
        if case.signal_after is not None:
            time.sleep(case.signal_after)
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=TIMEOUT)
        rc = proc.returncode
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        rc = None
    outcome = classify(case, rc, err, set_dir, tmp, before, outputs)
    for p in tmp.rglob("*"):  # read-only folders of the cases
        if p.is_dir():
            os.chmod(p, 0o755)
    return outcome, (err.strip().splitlines() or [""])[-1][:200]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default=str(HERE.parent), help="source tree whose calib is run (PYTHONPATH)")
    ap.add_argument("--only", help="run the cases whose name contains this")
    ap.add_argument("--json", help="write the outcomes here")
    a = ap.parse_args(argv)
    env = {**os.environ, "PYTHONPATH": a.tree, "OPENBLAS_NUM_THREADS": "1"}
    root = Path(tempfile.mkdtemp(prefix="calib-catalogue-"))
    base = base_sets(root, env)
    option = _design_option(env, root)
    counts = collections.Counter()
    rows = []
    for case in cases():
        if a.only and a.only not in case.name:
            continue
        outcome, last = run_case(case, base, root / "work", env, option)
        counts[outcome] += 1
        rows.append({"case": case.name, "group": case.group, "outcome": outcome, "stderr": last})
        print(f"{outcome:32s} {case.name}  | {last}", flush=True)
    print()
    print(f"{len(rows)} cases against {a.tree}:")
    for o in OUTCOMES:
        print(f"  {o:32s} {counts.get(o, 0)}")
    if a.json:
        Path(a.json).write_text(json.dumps({"tree": a.tree, "counts": dict(counts), "cases": rows}, indent=2) + "\n")
    shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
