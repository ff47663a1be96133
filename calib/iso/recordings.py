"""ISO 9283 recordings of a measurement set (``SET/iso/``): read, validate, convert to SI and to the base frame.

Files (lengths and angles in the units of ``cell.toml``, times in s; only ``cell.toml`` and ``iso/`` are needed):

- ``iso/commanded.csv``: ``pose,x,y,z[,a,b,c]``, the commanded poses (robot base frame, as sent to the controller);
- ``iso/pose.csv``: ``cycle,pose,x,y,z[,a,b,c][,direction][,q1..qN]``, attained poses, one row per cycle and pose
  (and direction, when given): ``direction`` labels the approach direction (multi-directional variation vAP;
  a pose's AP and RP then pool its directions, said as a warning: ISO 9283 scores one direction at a time),
  the joint columns let a calibrated model re-score the test (``calib iso --model``);
- ``iso/path_commanded.csv``: ``path,x,y,z``, the vertices of each commanded path (a polyline, in order, base
  frame); ``iso/path.csv``: ``path,trace,t,x,y,z``, the samples of each repeated trace;
- ``iso/stabilization.csv``: ``trial,pose,t,x,y,z``, samples from the end of the commanded motion on (with a
  commanded.csv, each pose one of it, each trial ending near it: as pose.csv, within 10 % of the reach);
- ``iso/registration.csv`` (optional): ``point,x_base,y_base,z_base,x,y,z``, taught points for the frame.

``[iso]`` in ``cell.toml``:

- ``frame = "base"`` (default: the attained recordings are in the robot base frame) or ``"measurement"`` (they
  are in the instrument's frame: mapped to the base frame with the rigid registration of the points in
  ``iso/registration.csv`` when that file exists, as the reference paper does with 4 taught points, otherwise
  with ``[frames] measurement_to_base = {xyz, rpy}``). Commanded poses and paths are always in the base frame.
- ``distance_pairs = [["P1", "P2"], ...]`` (default: every pair of commanded poses that were recorded; a pair
  listed both ways is refused);
  ``path_points`` (m, default 100); ``bands`` (mm, default ``[0.1, 0.5, 1.0]``); ``settle_window`` (s, default
  0.1); ``path_speed`` (commanded path speed, length unit / s; gives AV, RV, FV); ``tcp`` (the target of a
  calibrated model that is the TCP of the test, for ``calib iso --model``; default the model's first target).

Every violation raises :class:`~calib.errors.InputError` naming the file, the row (1-based, header = row 1) and
column or the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.frames import (apply_transform, invert_transform, matrix_to_rpy, register_points, rpy_nearest,
                          rpy_to_matrix, so3_log)
from calib.inputs import Table, present, vector
from calib.measurements import CELL_SECTIONS, load_cell, read_registration
from calib.robots.chain import FAR_FROM_MODEL, FAR_FROM_MODEL_TURN, PRISMATIC
from calib.robots.model import RobotModel
from calib.robots.predict import predict_poses
from calib.tables import (has_joint_columns, numeric_column, positions, radians_hint, read_joints, read_table,
                          require_columns, text_column)
from calib.units import ANGLE, LENGTH

ISO_DIR = "iso"
DEFAULT_BANDS_MM = (0.1, 0.5, 1.0)


@dataclass(frozen=True, eq=False)
class PoseRecords:
    """Rows of ``iso/pose.csv`` (SI). xyz, abc: base frame; xyz_recorded: as recorded (``frame``); q or None."""

    source: Path
    cycle: np.ndarray
    pose: np.ndarray
    xyz: np.ndarray
    xyz_recorded: np.ndarray
    row: np.ndarray
    abc: np.ndarray | None = None
    direction: np.ndarray | None = None
    q: np.ndarray | None = None


@dataclass(frozen=True)
class Trace:
    """One trace or trial: its label, times (k,) s and positions (k, 3) m (base frame), sorted by time."""

    label: str
    t: np.ndarray
    xyz: np.ndarray


@dataclass(frozen=True, eq=False)
class IsoSet:
    """The ISO recordings of one set, SI units, base frame; absent recordings are None / empty."""

    path: Path
    model: RobotModel
    length_unit: str
    angle_unit: str
    frame: str
    recorded_to_base: np.ndarray
    frame_source: str
    commanded: dict  # label -> (xyz (3,), abc (3,) or None)
    poses: PoseRecords | None
    path_commanded: dict  # name -> (k, 3)
    paths: dict  # name -> list[Trace]
    stabilization: dict  # pose -> list[Trace]
    distance_pairs: list  # [(a, b)]
    path_points: int
    bands_mm: list
    settle_window: float
    path_speed: float | None  # m/s
    tcp: str | None
    files: dict = field(default_factory=dict)  # kind -> Path


def _xyz(path: Path, header, rows, L: float) -> np.ndarray:
    """(n, 3) positions (m) of columns x, y, z, each within MAX_DISTANCE of its frame's origin."""
    return positions(path, header, rows, ("x", "y", "z"), L, "its frame's origin", "not a position in [units] length")


def _angles(path: Path, header, rows, A: float) -> np.ndarray | None:
    present = [c for c in "abc" if c in header]
    if not present:
        return None
    require_columns(path, header, ["a", "b", "c"])
    return np.column_stack([numeric_column(path, header, rows, c) for c in "abc"]) * A


def _table(path: Path, required) -> tuple[list[str], list[list[str]]]:
    header, rows = read_table(path)
    require_columns(path, header, required)
    if not rows:
        raise InputError(f"{path}: no data rows")
    return header, rows


def _no_reversed_pairs(pairs: list, where: str) -> None:
    """Refuse a distance pair listed both ways (P1-P2 and P2-P1): the same distance, it would be two rows and
    weigh twice in the average. An exact repeat is one pair (the tables collapse it)."""
    seen = set()
    for a, b in pairs:
        if (b, a) in seen:
            raise InputError(f"{where}: the pairs [{b!r}, {a!r}] and [{a!r}, {b!r}] are one distance listed both "
                             f"ways; it would count twice in the average; keep one of them")
        seen.add((a, b))


def options(cell: dict, cell_path: Path, L: float, model: RobotModel) -> dict:
    """The ``[iso]`` options of a cell.toml (L: m per length unit), checked: keys, values, the tcp one of the
    model's targets."""
    t = Table(cell.get("iso", {}), f"{cell_path} [iso]", CELL_SECTIONS["iso"])
    m = cell.get("iso", {}).get("path_points", 100)
    if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 100000:
        raise InputError(f"{t.key('path_points')}: expected a whole number from 1 to 100000, got {m!r}")
    bands = vector(t.get("bands", list(DEFAULT_BANDS_MM)), tuple(range(1, 33)), t.key("bands"), 1e6)
    if not all(b > 0 for b in bands):
        raise InputError(f"{t.key('bands')}: expected a list of numbers > 0 (mm), got {t.get('bands')!r}")
    pairs = t.get("distance_pairs")
    if pairs is not None:
        if not isinstance(pairs, list) or not all(
                isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p) for p in pairs):
            raise InputError(f"{t.key('distance_pairs')}: expected a list of pose-name pairs like [[\"P1\", \"P2\"]], "
                             f"got {pairs!r}")
        pairs = [tuple(p) for p in pairs]
        for a, b in pairs:
            if a == b:
                raise InputError(f"{t.key('distance_pairs')}: the pair [{a!r}, {b!r}] is one pose twice; a distance "
                                 f"needs two poses")
        _no_reversed_pairs(pairs, t.key("distance_pairs"))
    speed = t.number("path_speed", 0.0, 0.0, 10.0 / L, low_open=True) if "path_speed" in t else None  # <= 10 m/s
    if "tcp" in t and t.string("tcp") not in model.targets:
        raise InputError(f"{cell_path} [iso] tcp: {t.string('tcp')!r} is not one of the [targets] "
                         f"({', '.join(model.targets) or 'none'})")
    return {"frame": t.string("frame", "base", ("base", "measurement")), "path_points": m, "bands_mm": bands,
            "distance_pairs": pairs, "settle_window": t.number("settle_window", 0.1, 0.0, 1e4, low_open=True),
            "path_speed": None if speed is None else speed * L,
            "tcp": t.string("tcp") if "tcp" in t else None}


def _frame(set_dir: Path, frame: str, model: RobotModel, L: float, folder: str = ISO_DIR) -> tuple[np.ndarray, str]:
    """(4, 4) transform base <- recording frame, and where it came from."""
    if frame == "base":
        return np.eye(4), "base frame (as recorded)"
    reg = set_dir / folder / "registration.csv"
    if present(reg):
        labels, base, meas = read_registration(reg, L, f"{set_dir / 'cell.toml'} [units] length")
        T_mb = register_points(base, meas)
        rms = math.sqrt(np.mean(np.sum((apply_transform(T_mb, base) - meas) ** 2, axis=1)))
        return invert_transform(T_mb), f"registered with {len(labels)} points of {reg} (RMS residual {rms * 1e3:.4f} mm)"
    if model.measurement_to_base is not None:
        return invert_transform(model.measurement_to_base), "[frames] measurement_to_base of cell.toml"
    raise InputError(f"{set_dir / 'cell.toml'} [iso] frame = \"measurement\": needs {reg} (point,x_base,y_base,"
                     f"z_base,x,y,z) or [frames] measurement_to_base = {{xyz = [...], rpy = [...]}}")


def _commanded(path: Path, L: float, A: float) -> dict:
    header, rows = _table(path, ["pose", "x", "y", "z"])
    labels = text_column(path, header, rows, "pose")
    xyz = _xyz(path, header, rows, L)
    abc = _angles(path, header, rows, A)
    out = {}
    for i, name in enumerate(labels):
        if name in out:
            raise InputError(f"{path}: row {i + 2}, column 'pose': pose {name!r} is listed twice")
        out[name] = (xyz[i], None if abc is None else abc[i])
    return out


def _poses(path: Path, commanded: dict, model: RobotModel, L: float, A: float, to_base: np.ndarray) -> PoseRecords:
    header, rows = _table(path, ["cycle", "pose", "x", "y", "z"])
    cycle = text_column(path, header, rows, "cycle")
    pose = text_column(path, header, rows, "pose")
    direction = text_column(path, header, rows, "direction") if "direction" in header else None
    xyz_rec = _xyz(path, header, rows, L)
    abc = _angles(path, header, rows, A)
    q = None
    if has_joint_columns(header):
        q = read_joints(path, header, rows, model.chain, L, A, margin=None)
    seen = {}
    for i, name in enumerate(pose):
        if name not in commanded:
            raise InputError(f"{path}: row {i + 2}, column 'pose': {name!r} is not in commanded.csv "
                             f"({', '.join(commanded)})")
        key = (cycle[i], name, None if direction is None else direction[i])
        if key in seen:
            raise InputError(f"{path}: row {i + 2}: cycle {cycle[i]!r}, pose {name!r}"
                             + ("" if direction is None else f", direction {direction[i]!r}")
                             + f" is recorded twice (first at row {seen[key]})")
        seen[key] = i + 2
    if abc is not None:
        missing = [n for n in dict.fromkeys(pose) if commanded[n][1] is None]
        if missing:
            raise InputError(f"{path}: attained angles a,b,c are given but commanded.csv has none for pose {missing[0]!r}")
        R = to_base[:3, :3] @ rpy_to_matrix(abc)
        abc = rpy_nearest(matrix_to_rpy(R), np.array([commanded[n][1] for n in pose]))  # as commanded, in turn
    return PoseRecords(path, cycle, pose, apply_transform(to_base, xyz_rec), xyz_rec, np.arange(2, len(rows) + 2),
                       abc, direction, q)


FAR_FROM_COMMAND = 0.1  # of the reach: an attained pose this far from its command is not the robot's error but
# another unit or frame (a robot is within 2 % of its model; the rest allows a TCP or frame set up badly)


def _near_commanded(poses: PoseRecords, commanded: dict, model: RobotModel, lu: str, au: str, frame: str) -> None:
    """Error naming the first attained pose further from its commanded pose than ``FAR_FROM_COMMAND`` of the
    robot's reach or :data:`~calib.robots.chain.FAR_FROM_MODEL_TURN`: positions or angles in another unit, or
    recordings in another frame than ``[iso] frame`` says."""
    far = FAR_FROM_COMMAND * model.chain.reach
    d = np.linalg.norm(poses.xyz - np.array([commanded[p][0] for p in poses.pose]), axis=1)
    turn = np.zeros(len(d))
    if poses.abc is not None:
        turn = np.array([np.linalg.norm(so3_log(rpy_to_matrix(commanded[p][1]).T @ rpy_to_matrix(abc)))
                         for p, abc in zip(poses.pose, poses.abc)])
    for i in range(len(d)):
        if d[i] > far:
            raise InputError(f"{poses.source}: row {poses.row[i]}: the attained position is "
                             f"{_too_far(d[i], poses.pose[i], far, lu, frame)}")
        if turn[i] > FAR_FROM_MODEL_TURN:
            raise InputError(f"{poses.source}: row {poses.row[i]}: the attained orientation is "
                             f"{math.degrees(turn[i]):.4g} deg from the commanded pose {poses.pose[i]!r}: not a pose "
                             f"error; are a,b,c in the [units] angle ({au}), as roll, pitch, yaw about x, y, z?")


def _too_far(d: float, pose: str, far: float, lu: str, frame: str) -> str:
    return (f"{d * 1e3:.4g} mm from the commanded pose {pose!r}, more than {FAR_FROM_COMMAND:.0%} of the robot's "
            f"reach ({far * 1e3:.0f} mm): not a pose error; are the positions in the [units] length ({lu}) and in "
            f"the frame [iso] frame says ({frame!r})?")


SMALL_SPAN = 1e-3  # of the reach: a test's commanded positions, with the robot's base, span more than this (a test
# written in m under a length unit of mm spans at most this)


def _tcp_reach(model: RobotModel) -> float:
    """An upper bound (m) of the distance from the base to a TCP: the flange's reach and the farthest target;
    infinite for a chain with a slide of unbounded travel (a rail or a lift written without limits)."""
    if any(j.kind == PRISMATIC and not (np.isfinite(j.lower) and np.isfinite(j.upper)) for j in model.chain.joints):
        return math.inf
    return model.chain.reach + max((float(np.linalg.norm(v[:3])) for v in model.targets.values()), default=0.0)


def _commanded_plausible(path: Path, commanded: dict, model: RobotModel, lu: str) -> None:
    """Error naming the first commanded position (row) the robot cannot reach from its base, or the rows when the
    commanded positions and the base all lie within ``SMALL_SPAN`` of the reach of each other: positions in
    another length unit than ``lu``."""
    n = len(commanded)
    _positions_plausible(path, np.array([c[0] for c in commanded.values()]), [f"row {k + 2}" for k in range(n)],
                         f"rows 2-{n + 1}", "the commanded position", model, lu)


def _positions_plausible(path: Path, xyz: np.ndarray, names: list, all_names: str, what: str, model: RobotModel,
                         lu: str) -> None:
    """:func:`_commanded_plausible` of positions xyz (n, 3) m, base frame, each named by ``names`` (all of them by
    ``all_names``) and called ``what``."""
    reach = _tcp_reach(model)
    d = np.linalg.norm(xyz, axis=1)
    if (far := np.flatnonzero(d > (1.0 + FAR_FROM_COMMAND) * reach)).size:
        r = int(far[0])
        raise InputError(f"{path}: {names[r]}: {what} is {d[r] * 1e3:.4g} mm from the robot's base, farther than "
                         f"the robot reaches ({reach * 1e3:.0f} mm): are the positions in the [units] length ({lu}) "
                         f"and in the base frame?")
    points = np.vstack([np.zeros(3), xyz])
    extent = float(np.max(np.linalg.norm(points[:, None] - points[None], axis=-1)))
    if extent < SMALL_SPAN * model.chain.reach:
        r = int(np.argmax(d))
        raise InputError(f"{path}: {all_names}: {what}s and the robot's base all lie within {extent * 1e3:.4g} mm of "
                         f"each other ({names[r]} the farthest from the base), where the robot reaches "
                         f"{model.chain.reach * 1e3:.0f} mm: not a test's poses; are the positions in the [units] "
                         f"length ({lu})?")


def _joints_match_commanded(poses: PoseRecords, commanded: dict, model: RobotModel, tcp: str | None, lu: str,
                            au: str) -> None:
    """Error naming the first row of pose.csv whose joints put the model's TCP (``tcp``, default its first
    target, else the flange) farther than ``FAR_FROM_COMMAND`` of the reach from its commanded position (unless one
    offset in the flange frame, within ``FAR_FROM_MODEL`` of the reach, explains them all: the test's TCP is
    elsewhere on the tool), or,
    with commanded angles, whose commanded orientation differs from the flange's by another rotation than the
    first row's by more than FAR_FROM_MODEL_TURN (one tool: a constant rotation between them): the commanded
    poses or the joints in another unit."""
    names = list(model.targets)
    tcp = tcp if tcp is not None else (names[0] if names else None)
    targets = {"__tcp__": model.targets[tcp] if tcp is not None else np.zeros(3)}
    T = predict_poses(replace(model, measurement_to_base=None, targets=targets), poses.q, ["__tcp__"] * len(poses.q))
    c = np.array([commanded[p][0] for p in poses.pose])
    d = np.linalg.norm(T[:, :3, 3] - c, axis=1)
    far = FAR_FROM_COMMAND * model.chain.reach
    # the test's TCP elsewhere on the tool than the one named (no [iso] tcp, the first target an SMR): one offset
    # in the flange frame explains every commanded position; joints or positions in another unit do not
    tool = np.einsum("nji,nj->ni", T[:, :3, :3], c - T[:, :3, 3])
    spread = float(np.max(np.linalg.norm(tool - np.median(tool, axis=0), axis=1)))
    one_tool = spread <= FAR_FROM_MODEL * model.chain.reach
    if not one_tool and (bad := np.flatnonzero(d > far)).size:
        i = int(bad[0])
        if hint := radians_hint(poses.q, model.chain, ANGLE[au]):
            raise InputError(f"{poses.source}: the joint columns: {hint} (at row {poses.row[i]} they put the TCP "
                             f"{d[i] * 1e3:.4g} mm from the commanded pose {poses.pose[i]!r})")
        raise InputError(f"{poses.source}: row {poses.row[i]}: its joints put the TCP {d[i] * 1e3:.4g} mm from the "
                         f"commanded pose {poses.pose[i]!r} (over {far * 1e3:.0f} mm): are commanded.csv and the "
                         f"joint columns in the [units] length ({lu}) and angle ({au})?")
    if all(commanded[p][1] is not None for p in poses.pose):
        tool = np.einsum("nji,njk->nik", T[:, :3, :3], rpy_to_matrix(np.array([commanded[p][1] for p in poses.pose])))
        turn = np.array([np.linalg.norm(so3_log(tool[0].T @ R)) for R in tool])
        if (bad := np.flatnonzero(turn > FAR_FROM_MODEL_TURN)).size:
            i = int(bad[0])
            raise InputError(f"{poses.source}: row {poses.row[i]}: the commanded orientation of pose {poses.pose[i]!r} "
                             f"is turned {math.degrees(turn[i]):.4g} deg from its joints' flange otherwise than row "
                             f"{poses.row[0]}'s: are a,b,c in commanded.csv in the [units] angle ({au}), as roll, "
                             f"pitch, yaw about x, y, z?")


def _stabilization_near_commanded(path: Path, trials: dict, commanded: dict, model: RobotModel, lu: str,
                                  frame: str) -> None:
    """Error naming the first stabilization pose that is not a commanded one, or trial that settles further
    from its commanded pose than ``FAR_FROM_COMMAND`` of the reach (its last sample)."""
    far = FAR_FROM_COMMAND * model.chain.reach
    for name, recorded in trials.items():
        if name not in commanded:
            raise InputError(f"{path}: pose {name!r} is not in commanded.csv ({', '.join(commanded)})")
        for tr in recorded:
            d = float(np.linalg.norm(tr.xyz[-1] - commanded[name][0]))
            if d > far:
                raise InputError(f"{path}: pose {name!r}, trial {tr.label!r}: its last sample is "
                                 f"{_too_far(d, name, far, lu, frame)}")


MAX_RECORD = 86400.0  # s: the samples of an ISO 9283 recording lie within a day of each other


def _grouped(path: Path, group: str, member: str, L: float, to_base: np.ndarray) -> dict:
    """``{group label: [Trace]}`` from a file with columns group, member, t, x, y, z (first-appearance order)."""
    header, rows = _table(path, [group, member, "t", "x", "y", "z"])
    g = text_column(path, header, rows, group)
    k = text_column(path, header, rows, member)
    t = numeric_column(path, header, rows, "t")
    far = np.abs(t - np.median(t)) > MAX_RECORD
    if far.any():
        r = int(np.argmax(np.abs(t - np.median(t))))
        raise InputError(f"{path}: row {r + 2}, column 't': {t[r]:g} s, more than {MAX_RECORD:g} s from the "
                         f"file's median time: not a time of one test (the times are in s)")
    xyz = apply_transform(to_base, _xyz(path, header, rows, L))
    index: dict = {}
    for i, key in enumerate(zip(g, k)):
        index.setdefault(key, []).append(i)
    out: dict = {}
    for (gname, kname), idx in index.items():
        idx = np.array(idx)
        order = np.argsort(t[idx], kind="stable")
        ti = t[idx][order]
        same = np.flatnonzero(np.diff(ti) == 0)
        if same.size:
            r = idx[order][same[0] + 1]
            raise InputError(f"{path}: row {r + 2}, column 't': {group} {gname!r}, {member} {kname!r} has two samples "
                             f"at t = {ti[same[0]]:g} s")
        out.setdefault(gname, []).append(Trace(str(kname), ti, xyz[idx][order]))
    return out


def _path_commanded(path: Path, L: float) -> dict:
    header, rows = _table(path, ["path", "x", "y", "z"])
    names = text_column(path, header, rows, "path")
    xyz = _xyz(path, header, rows, L)
    out: dict = {}
    last: dict = {}
    for i, name in enumerate(names):
        if name in last and np.array_equal(xyz[i], xyz[last[name]]):
            raise InputError(f"{path}: row {i + 2}: path {name!r} repeats the vertex of row {last[name] + 2} (a path "
                             f"goes from each vertex to the next)")
        out.setdefault(name, []).append(xyz[i])
        last[name] = i
    for name, v in out.items():
        if len(v) < 2:
            raise InputError(f"{path}: path {name!r} has {len(v)} vertex; a path needs at least 2")
    return {name: np.array(v) for name, v in out.items()}


def load_iso(path, folder: str = ISO_DIR) -> IsoSet:
    """Read and validate the ``iso/`` recordings of a set (only ``cell.toml`` and ``iso/`` are needed).

    ``folder`` names another folder of the same layout, e.g. ``iso_compensated/``: a re-run of the test with
    compensated joint commands."""
    set_dir = Path(path)
    cell, model, _instrument, lu, au = load_cell(set_dir)
    L, A = LENGTH[lu], ANGLE[au]
    iso_dir = set_dir / folder
    if not iso_dir.is_dir():
        raise InputError(f"{iso_dir}: missing folder (the ISO 9283 recordings: commanded.csv, pose.csv, ...)")
    opts = options(cell, set_dir / "cell.toml", L, model)
    files = {kind: iso_dir / name for kind, name in (
        ("commanded", "commanded.csv"), ("pose", "pose.csv"), ("path_commanded", "path_commanded.csv"),
        ("path", "path.csv"), ("stabilization", "stabilization.csv")) if present(iso_dir / name)}
    if not any(k in files for k in ("pose", "path", "stabilization")):
        raise InputError(f"{iso_dir}: no recordings (pose.csv, path.csv or stabilization.csv)")
    to_base, frame_source = _frame(set_dir, opts["frame"], model, L, folder)

    commanded, poses = {}, None
    if "pose" in files:
        if "commanded" not in files:
            raise InputError(f"{iso_dir / 'commanded.csv'}: missing file (pose.csv needs the commanded poses)")
        commanded = _commanded(files["commanded"], L, A)
        _commanded_plausible(files["commanded"], commanded, model, lu)
        poses = _poses(files["pose"], commanded, model, L, A, to_base)
        _near_commanded(poses, commanded, model, lu, au, opts["frame"])
        if poses.q is not None:
            _joints_match_commanded(poses, commanded, model, opts["tcp"], lu, au)
    elif "commanded" in files:
        commanded = _commanded(files["commanded"], L, A)
        _commanded_plausible(files["commanded"], commanded, model, lu)

    path_commanded, paths = {}, {}
    if "path" in files:
        if "path_commanded" not in files:
            raise InputError(f"{iso_dir / 'path_commanded.csv'}: missing file (path.csv needs the commanded paths)")
        path_commanded = _path_commanded(files["path_commanded"], L)
        paths = _grouped(files["path"], "path", "trace", L, to_base)
        for name in paths:
            if name not in path_commanded:
                raise InputError(f"{files['path']}: path {name!r} is not in path_commanded.csv "
                                 f"({', '.join(path_commanded)})")

    stab = _grouped(files["stabilization"], "pose", "trial", L, to_base) if "stabilization" in files else {}
    if stab and commanded:
        _stabilization_near_commanded(files["stabilization"], stab, commanded, model, lu, opts["frame"])
    elif stab:  # nothing to hold the trials against but the robot: where they settle, with the base
        ends = [(f"pose {name!r}, trial {tr.label!r}", tr.xyz[-1]) for name, trials in stab.items() for tr in trials]
        _positions_plausible(files["stabilization"], np.array([x for _, x in ends]), [k for k, _ in ends],
                             "every trial", "the last sample", model, lu)

    pairs = opts["distance_pairs"]
    if poses is not None:
        recorded = list(dict.fromkeys(poses.pose))
        if pairs is None:
            order = [n for n in commanded if n in recorded]
            pairs = [(a, b) for i, a in enumerate(order) for b in order[i + 1:]]
        for a, b in pairs:
            for name in (a, b):
                if name not in recorded:
                    raise InputError(f"{set_dir / 'cell.toml'} [iso] distance_pairs: pose {name!r} of pair {a}-{b} "
                                     f"has no rows in {files['pose']}")
    return IsoSet(set_dir, model, lu, au, opts["frame"], to_base, frame_source, commanded, poses, path_commanded, paths,
                  stab, list(pairs or []), opts["path_points"], opts["bands_mm"], opts["settle_window"],
                  opts["path_speed"], opts["tcp"], files)
