"""Measurement sets from the files instruments and robots write: ``calib import FORMAT``.

Each importer reads its files as they are and returns the set's text files (``cell.toml``, ``poses.csv``,
``validation.csv``); nothing is written here. A file that does not match its format is an
:class:`~calib.errors.InputError` naming the file, the line or column and the problem.

Formats:

- ``leica-tscan``: a Leica tracker export of ``Pos N`` blocks, each with repeated samples
  ``Cnt=1 X=... Y=... Z=... RotX=... RotY=... RotZ=...`` (mm) of a 6-DoF probe, and the robot's joints file
  ``N,q1..q6`` (rad), one line per pose. Every sample becomes a row. The probe's angles enter only when their
  unit is given (``probe_angles``: the export does not say it; the UR5 set's are radians though its notes say
  degrees), as ``R = Rz Ry Rx`` in a frame turned ``probe_turn_deg`` about the tracker's z axis from the frame
  of X/Y/Z (the UR5 set: 90).
- ``qualisys-static``: a Qualisys static-posture CSV: marker columns ``x1,y1,z1,...`` (m) of virtual points of
  one rigid body, joint columns named after the model's joints (m, rad); each chosen marker k becomes target Mk.
- ``points-csv``: a wide CSV ``pose,q1_deg..qN_deg`` (or ``_rad``; a prismatic joint ``_mm`` or ``_m``) and points
  ``p1x_mm,p1y_mm,p1z_mm,...`` (or ``_m``), one line per configuration, each point k a target Pk; a file with a
  single ``px,py,pz`` point (a validation file measuring another point) names it with ``single_target``.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

from calib.errors import InputError
from calib.frames import matrix_to_quat, rot_x, rot_y, rot_z
from calib.inputs import number_text, read_text, toml_key, toml_string
from calib.tables import read_table
from calib.units import LENGTH

FORMATS = ("leica-tscan", "qualisys-static", "points-csv")


@dataclass(frozen=True)
class Rows:
    """Measured rows of one file in the set's contract: the header and the rows as text fields, and where each
    row came from (``origin``: "FILE line N", for errors about a file the user never sees)."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    origin: tuple[str, ...] = ()

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.header)
        w.writerows(self.rows)
        return buf.getvalue()


def _checked(text: str, where: str) -> str:
    """A number's text as written (no digit lost), once it is checked to be a finite number."""
    number_text(text.strip(), where)
    return text.strip()


def _column(path: Path, header: list[str], name: str, what: str) -> int:
    if name not in header:
        raise InputError(f"{path}: no column {name!r} ({what}); columns: {', '.join(header)}")
    return header.index(name)


# ------------------------------------------------------------------------------------------- leica-tscan

SAMPLE = re.compile(r"(\w+)=\s*(\S+)")


def read_leica_tscan(path: Path) -> dict[int, list[dict[str, str]]]:
    """Pose number -> samples {X, Y, Z, RotX, RotY, RotZ} (the numbers' text) of a Leica ``Pos N`` export."""
    blocks: dict[int, list[dict[str, str]]] = {}
    current = None
    for n, line in enumerate(read_text(path, "tracker export").splitlines(), start=1):
        if m := re.match(r"\s*Pos\s+(\d+)(?:\s+.*)?$", line):  # "Pos 19 (a remark)" too
            current = int(m.group(1))
            if current in blocks:
                raise InputError(f"{path}: line {n}: a second block 'Pos {current}'")
            blocks[current] = []
        elif "X=" in line:
            if current is None:
                raise InputError(f"{path}: line {n}: a sample before the first 'Pos N' line")
            if stray := SAMPLE.sub(" ", line).split():  # "X=3 160.4435" would be read as X=3, the rest dropped
                hint = " (a number split by a space?)" if re.fullmatch(r"[-+.,\d]+", stray[0]) else ""
                raise InputError(f"{path}: line {n}: {stray[0][:40]!r} is not KEY=VALUE{hint}")
            pairs = SAMPLE.findall(line)
            values = dict(pairs)
            if len(values) < len(pairs):
                twice = next(k for i, (k, _) in enumerate(pairs) if k in dict(pairs[:i]))
                raise InputError(f"{path}: line {n}: {twice}= given twice in one sample")
            missing = [k for k in ("X", "Y", "Z", "RotX", "RotY", "RotZ") if k not in values]
            if missing:
                raise InputError(f"{path}: line {n}: sample without {', '.join(missing)}")
            blocks[current].append({k: _checked(values[k], f"{path}: line {n}, {k}")
                                    for k in ("X", "Y", "Z", "RotX", "RotY", "RotZ")})
        elif line.strip():
            raise InputError(f"{path}: line {n}: neither a 'Pos N' line nor a sample (X=... Y=... Z=...): "
                             f"{line.strip()[:60]!r}")
    if not blocks:
        raise InputError(f"{path}: no 'Pos N' blocks: not a Leica tscan export")
    empty = [k for k, v in blocks.items() if not v]
    if empty:
        raise InputError(f"{path}: block 'Pos {empty[0]}' has no samples")
    return blocks


def read_joint_lines(path: Path, dof: int) -> dict[int, list[str]]:
    """Pose number -> joint values (their text) of a ``N,q1..qN`` file (no header)."""
    out = {}
    for n, line in enumerate(read_text(path, "joints file").splitlines(), start=1):
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split(",")]
        while len(fields) > dof + 1 and not fields[-1]:  # trailing empty fields, as spreadsheets export them
            fields.pop()
        if len(fields) != dof + 1:
            raise InputError(f"{path}: line {n}: {len(fields)} fields, expected N,q1..q{dof} ({dof + 1})")
        try:
            k = int(fields[0])
        except ValueError:
            raise InputError(f"{path}: line {n}: pose number {fields[0]!r} is not a whole number") from None
        if k in out:
            raise InputError(f"{path}: line {n}: pose {k} listed twice")
        out[k] = [_checked(v, f"{path}: line {n}, q{i + 1}") for i, v in enumerate(fields[1:])]
    if not out:
        raise InputError(f"{path}: no joint lines")
    return out


def leica_tscan(export: Path, joints: Path, dof: int, probe_angles: str | None, probe_turn_deg: float,
                hold_out_every: int | None) -> tuple[Rows, Rows | None]:
    """(calibration rows, validation rows or None): every sample a row of target T (mm; joints rad), every
    ``hold_out_every``-th pose (by number) to validation."""
    blocks = read_leica_tscan(export)
    q = read_joint_lines(joints, dof)
    missing = sorted(set(blocks) - set(q))
    if missing:
        raise InputError(f"{joints}: no joints for pose {missing[0]} of {export}")
    six = probe_angles is not None
    header = ("pose", "target", *(f"q{k + 1}" for k in range(dof)), "x", "y", "z",
              *(("qw", "qx", "qy", "qz") if six else ()), "sample")
    f = 1.0 if probe_angles == "rad" else math.pi / 180
    turn = rot_z(math.radians(probe_turn_deg))
    out = {"calibration": [], "validation": []}
    origin = {"calibration": [], "validation": []}
    for k in sorted(blocks):
        for s, v in enumerate(blocks[k]):
            row = [str(k), "T", *q[k], *(v[c] for c in "XYZ")]
            if six:
                rx, ry, rz = (float(v[c]) * f for c in ("RotX", "RotY", "RotZ"))
                for c, a in zip(("RotX", "RotY", "RotZ"), (rx, ry, rz)):
                    if abs(a) > 2 * math.pi:  # an export's angles are within a turn: another unit, or a misreading
                        raise InputError(f"{export}: pose {k}, sample {s + 1}: {c} = {v[c]} is more than a turn "
                                         f"in {probe_angles} (--probe-angles {probe_angles}: is that the unit?)")
                R = turn @ rot_z(rz) @ rot_y(ry) @ rot_x(rx)
                row += [f"{c:.12f}" for c in matrix_to_quat(R)]
            which = "validation" if hold_out_every and k % hold_out_every == 0 else "calibration"
            out[which].append(tuple(row + [str(s + 1)]))
            origin[which].append(f"{export} Pos {k}, sample {s + 1}")
    val = Rows(header, tuple(out["validation"]), tuple(origin["validation"])) if hold_out_every else None
    return Rows(header, tuple(out["calibration"]), tuple(origin["calibration"])), val


# --------------------------------------------------------------------------------------- qualisys-static


def qualisys_static(path: Path, joint_columns: list[str], markers: list[int], prefix: str) -> Rows:
    """Rows ``{prefix}NNN`` (file line order), one per posture and marker k (target Mk), m and rad."""
    header, body = read_table(path)
    jc = [_column(path, header, j, "a joint of the model") for j in joint_columns]
    mc = {k: [_column(path, header, f"{a}{k}", f"marker {k}") for a in "xyz"] for k in markers}
    rows, origin = [], []
    for i, r in enumerate(body):
        where = f"{path}: line {i + 2}"
        q = [_checked(r[c], f"{where}, {header[c]}") for c in jc]
        for k in markers:
            xyz = [_checked(r[c], f"{where}, {header[c]}") for c in mc[k]]
            rows.append((f"{prefix}{i + 1:03d}", f"M{k}", *q, *xyz))
            origin.append(f"{path} line {i + 2}")
    if not rows:
        raise InputError(f"{path}: no postures")
    return Rows(("pose", "target", *(f"q{k + 1}" for k in range(len(joint_columns))), "x", "y", "z"), tuple(rows),
                tuple(origin))


# ------------------------------------------------------------------------------------------- points-csv

POINT = re.compile(r"p(\d*)([xyz])_(mm|m)$")
JOINT = re.compile(r"q(\d+)_(deg|rad|mm|m)$")


def points_csv(path: Path, dof: int, prefix: str, single_target: str | None = None,
               prismatic: tuple[int, ...] = ()) -> tuple[Rows, str, str]:
    """(rows, length unit, angle unit) of a wide points CSV: one row per configuration and point. prismatic: the
    numbers (from 1) of the prismatic joints, whose columns are lengths (``_mm`` or ``_m``, written in the
    points' unit), the others angles."""
    header, body = read_table(path)
    _column(path, header, "pose", "the configuration's label")
    joints: dict[int, tuple[int, str]] = {}  # joint number -> (column, unit)
    for i, h in enumerate(header):
        if m := JOINT.match(h):
            if (k := int(m.group(1))) in joints:  # q1_deg and q01_deg (or q1_rad): the last would win unsaid
                raise InputError(f"{path}: columns {header[joints[k][0]]!r} and {h!r} are both joint {k}")
            joints[k] = (i, m.group(2))
    if sorted(joints) != list(range(1, dof + 1)):
        raise InputError(f"{path}: expected joint columns q1_deg..q{dof}_deg (or _rad; a prismatic joint's _mm or "
                         f"_m), found {', '.join(header[i] for i, _ in joints.values()) or 'none'}")
    for k, (i, u) in joints.items():
        if (u in LENGTH) != (k in prismatic):
            kind = "prismatic: a length, _mm or _m" if k in prismatic else "revolute: an angle, _deg or _rad"
            raise InputError(f"{path}: column {header[i]}: joint {k} of the model is {kind}")
    angle = {u for k, (_, u) in joints.items() if k not in prismatic} or {"rad"}
    points: dict[str, dict[str, tuple[int, str]]] = {}  # the point's number as written -> axis -> (column, unit)
    seen: dict[tuple[int | None, str], str] = {}  # (point number, axis) -> its column: p1x_mm, p01x_mm, p1x_m
    for i, h in enumerate(header):
        if m := POINT.match(h):
            k, a = m.group(1), m.group(2)
            if (same := seen.setdefault((int(k) if k else None, a), h)) != h:
                raise InputError(f"{path}: columns {same!r} and {h!r} are both "
                                 f"{f'point {int(k)}' if k else 'the point'}'s {a}")
            points.setdefault(k, {})[a] = (i, m.group(3))
    bad = [k for k, v in points.items() if set(v) != set("xyz")]
    if not points or bad:
        raise InputError(f"{path}: expected point columns p1x_mm,p1y_mm,p1z_mm,... (or px_mm,py_mm,pz_mm)")
    length = {u for v in points.values() for _, u in v.values()}
    if len(angle) > 1 or len(length) > 1:
        raise InputError(f"{path}: mixed units in the column names ({', '.join(sorted(angle | length))})")
    if "" in points and (len(points) > 1 or single_target is None):
        raise InputError(f"{path}: a single point px,py,pz needs a target name (--validation-target)")
    names = {k: (single_target if k == "" else f"P{k}") for k in points}
    pose_col = header.index("pose")
    unit = next(iter(length))
    scale = {k: LENGTH[joints[k][1]] / LENGTH[unit] for k in prismatic}  # a prismatic joint in the points' unit

    def joint(text: str, k: int, where: str) -> str:
        text = _checked(text, f"{where}, {header[joints[k][0]]}")
        return text if scale.get(k, 1.0) == 1.0 else repr(float(text) * scale[k])

    rows, origin = [], []
    for n, r in enumerate(body):
        where = f"{path}: line {n + 2}"
        if not r[pose_col].strip():  # the set's label would be the prefix alone, shared with other such rows
            raise InputError(f"{where}, column pose: empty label")
        q = [joint(r[joints[k][0]], k, where) for k in range(1, dof + 1)]
        for k in sorted(points, key=lambda s: int(s) if s else 0):
            xyz = [_checked(r[points[k][a][0]], f"{where}, {header[points[k][a][0]]}") for a in "xyz"]
            rows.append((f"{prefix}{r[pose_col].strip()}", names[k], *q, *xyz))
            origin.append(f"{path} line {n + 2}")
    if not rows:
        raise InputError(f"{path}: no configurations")
    header_out = ("pose", "target", *(f"q{k}" for k in range(1, dof + 1)), "x", "y", "z")
    return Rows(header_out, tuple(rows), tuple(origin)), length.pop(), angle.pop()


def cell_toml(robot: dict, length: str, angle: str, kind: str, sigma: float, targets, extra: dict | None = None
              ) -> str:
    """The text of a cell.toml: [robot] (a dict of TOML-ready values), [units], [instrument], [targets] at
    zero (their offsets are estimated)."""
    def value(v):
        if isinstance(v, str):
            return toml_string(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = ["# Written by calib import", "[robot]"] + [f"{k} = {value(v)}" for k, v in robot.items()]
    lines += ["[units]", f'length = "{length}"', f'angle = "{angle}"', "[instrument]", f"kind = {value(kind)}",
              f"sigma = {sigma!r}"]
    lines += [f"{k} = {value(v)}" for k, v in (extra or {}).items()]
    lines += ["[targets]"] + [f"{toml_key(t)} = [0.0, 0.0, 0.0]" for t in targets]
    return "\n".join(lines) + "\n"
