"""Pose lists: the CSV files the commands exchange, read and written in a model's units.

- joint lists ``pose[,target],q1..qN``: the input of ``calib predict`` (:func:`read_joint_list`), the task poses
  of ``calib design`` (:func:`read_task_poses`) and its chosen poses (:func:`poses_csv`);
- predicted positions ``pose,target,x,y,z`` (:func:`predictions_csv`);
- Cartesian targets ``name,x,y,z[,a,b,c][,q1..qN]`` of ``calib compensate`` (:func:`read_cartesian_targets`)
  and its joint commands (:func:`compensation_csv`).

Angles a, b, c are the ISO 9283 convention of :mod:`calib.frames`: ``R = Rz(c) Ry(b) Rx(a)`` of the tool.
"""

from __future__ import annotations

import csv
import math
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.inputs import closest
from calib.frames import invert_transform, matrix_to_rpy, transform_from_xyz_rpy
from calib.robots.branches import FLAG_NAMES, flag_columns
from calib.robots.model import RobotModel
from calib.tables import (check_pose_joints, check_unique, csv_rows, has_joint_columns, look_like_radians,
                          numeric_column, positions, read_joints, read_table, require_columns, text_column)
from calib.units import ANGLE, LENGTH, angle_factor, joint_factors, length_factor

ORIENTATION = ("a", "b", "c")
NANOMETRE = 1e-9  # m: the resolution predicted positions are written to


def refuse_misnamed(path, header: list[str], known: list[str], columns: str) -> None:
    """InputError naming a column of ``header`` that is not read but close to one of ``known`` (``sigam``,
    ``Q1``); ``columns`` (a format with one ``{}``) lists the columns read."""
    for name in header:
        if name not in known and ((hint := closest(name, known)) or name.lower() in known):
            raise InputError(f"{path}: column {name!r} is not read{hint or f' (did you mean {name.lower()!r}?)'}: "
                             + columns.format(", ".join(known)))


def label_column(path, header, preferred: str = "pose") -> str:
    """The column naming each row: ``preferred`` ("pose" or "name"), else the other one (``calib compensate``
    writes ``name``, ``calib design`` and ``calib predict`` ``pose``: each reads the others' lists); an error
    naming the file when neither is there."""
    other = "name" if preferred == "pose" else "pose"
    label = preferred if preferred in header or other not in header else other
    require_columns(path, header, [label])
    return label


def _joints_within(path: Path, header, rows, model: RobotModel, margin: float) -> np.ndarray:
    """The joints q1..qN of the rows (n, dof) SI, within the limits widened by ``margin`` (the model's joint
    units); beyond, an error saying how to widen them (``--limit-margin``)."""
    try:
        return read_joints(path, header, rows, model.chain, LENGTH[model.length_unit], ANGLE[model.angle_unit],
                           margin)
    except InputError as exc:
        if margin or "outside the joint limits" not in str(exc):
            raise
        raise InputError(f"{exc} (a reading at an end stop, as a set read with a [robot] limit_margin holds? "
                         f"--limit-margin M accepts joints up to M beyond)") from None


def read_joint_list(path, model: RobotModel, target: str | None = None,
                    margin: float = 0.0) -> tuple[list[str], list[str], np.ndarray]:
    """``pose,target,q1..qN`` (or ``pose,q1..qN`` with ``target`` for every row; the label column may be ``name``,
    as ``calib compensate`` writes it) in the model's units: (poses, target names, joints (n, dof) SI); joints
    within the limits widened by ``margin`` (the model's joint units, as a cell.toml's limit_margin), targets
    checked against the model's."""
    path = Path(path)
    header, rows = read_table(path)
    label = label_column(path, header)
    if "target" not in header and not target:
        raise InputError(f"{path}: no 'target' column; give --target NAME")
    if "target" in header and target:
        raise InputError(f"{path}: has a 'target' column and --target {target!r} is given: one or the other")
    if target and target not in model.targets:
        raise InputError(f"--target {target!r}: not in the model's [targets] ({', '.join(model.targets) or 'none'})")
    q = _joints_within(path, header, rows, model, margin)  # the model says nothing beyond its limits
    # a column meant as one of these and not read would predict other rows without a word (after the joints'
    # own check, which names a q01 more precisely)
    refuse_misnamed(path, header, [label, "target", *(f"q{k + 1}" for k in range(model.chain.dof))],
                    "the joint list's columns are {} (others, as x,y,z, are ignored)")
    poses = list(text_column(path, header, rows, label))
    check_pose_joints(path, poses, q)
    targets = list(text_column(path, header, rows, "target")) if "target" in header else [target] * len(rows)
    for i, t in enumerate(targets):
        if t not in model.targets:
            raise InputError(f"{path}: row {i + 2}: target {t!r} is not in the model's "
                             f"[targets] ({', '.join(model.targets) or 'none'})")
    return poses, targets, q


def predictions_csv(poses, targets, xyz: np.ndarray, model: RobotModel, sigma: np.ndarray | None = None) -> str:
    """``pose,target,x,y,z`` of predicted positions xyz (n, 3) m, in the model's length unit, and ``sigma`` when
    given: the predicted 1-sigma uncertainty of each position (n,) m, the RMS of its 3-D error, the model's own
    (without the instrument's noise). Written to 1 nm whatever the unit (6 decimals of mm, 9 of m)."""
    f = LENGTH[model.length_unit]
    extra = np.zeros((len(xyz), 0)) if sigma is None else np.asarray(sigma)[:, None]
    header = ",".join(["pose", "target", "x", "y", "z"] + ([] if sigma is None else ["sigma"]))
    digits = math.ceil(round(math.log10(f / NANOMETRE), 9))
    return "\n".join([header] + csv_rows([poses, targets], np.hstack([xyz, extra]) / f, digits)) + "\n"


def read_task_poses(path: Path, model: RobotModel) -> np.ndarray:
    """Joint values (n, dof) (SI) of a CSV ``pose,q1..qN`` (or ``name,q1..qN``) in the model's units."""
    header, rows = read_table(path)
    label_column(path, header)
    L, A = LENGTH[model.length_unit], ANGLE[model.angle_unit]
    return read_joints(path, header, rows, model.chain, L, A)


def poses_csv(q: np.ndarray, model: RobotModel) -> str:
    """``pose,q1..qN`` rows (D001, ...) in the model's joint units, to 2e-8 rad and 1 nm whatever the unit (6
    decimals of deg or mm, 8 of rad, 9 of m: a robot program from the same joints agrees with it)."""
    L, A = LENGTH[model.length_unit], ANGLE[model.angle_unit]
    factors = joint_factors(model.chain, L, A)
    resolution = np.where(model.chain.is_revolute, 2e-8, NANOMETRE)  # rad, m
    digits = [max(0, math.ceil(round(math.log10(f / r), 9))) for f, r in zip(factors, resolution)]
    lines = ["pose," + ",".join(f"q{k + 1}" for k in range(q.shape[1]))]
    lines += [f"D{i + 1:03d}," + ",".join(f"{v:.{d}f}" for v, d in zip(row, digits))
              for i, row in enumerate(q / factors)]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True, eq=False)
class CartesianTargets:
    """Targets read from a file, SI: names (n,), poses (n, 4, 4) in the base frame, position_only, and the
    optional per-target reference joints q_ref (n, dof) (rad / m) that choose the IK branch."""

    names: list[str]
    poses: np.ndarray
    position_only: bool
    q_ref: np.ndarray | None = None
    config: np.ndarray | None = None  # (n, 3) branch flags shoulder, elbow, wrist (+1 / -1), when given
    source: Path | None = None  # the file, when read from one (errors name its row)
    target: list[str] | None = None  # (n,) the target (TCP) each row is a position of, when a column says it
    warnings: tuple[str, ...] = ()  # what looks wrong in the file without being an error


def read_cartesian_targets(path, model: RobotModel, frame: str = "base", margin: float = 0.0) -> CartesianTargets:
    """Read ``name,x,y,z[,a,b,c][,q1..qN][,shoulder,elbow,wrist][,target]`` in the model's units (the label column
    may be ``pose`` instead of ``name``, as ``calib iso-program``'s commanded.csv and ``calib design`` write it);
    ``frame`` "base" or "measurement" (mapped to the base frame through the model's ``measurement_to_base``).
    q1..qN, when present, are reference joints (within the limits widened by ``margin``, the model's joint units:
    a robot's recorded joints at an end stop); shoulder, elbow, wrist (+1 or -1 each) the branch of each target
    (:mod:`calib.robots.branches`); target, the TCP each row is a position of (``calib predict``'s output has it;
    the compensation checks it against its TCP)."""
    path = Path(path)
    header, rows = read_table(path)
    label = label_column(path, header, "name")
    require_columns(path, header, ["x", "y", "z"])
    if not rows:
        raise InputError(f"{path}: no data rows")
    known = [label, "x", "y", "z", *ORIENTATION, *(f"q{k + 1}" for k in range(model.chain.dof)), *FLAG_NAMES,
             "target"]
    # a column meant as one of these and not read would change the commands silently
    refuse_misnamed(path, header, known, "the targets' columns are {}")
    L = length_factor(model.length_unit, "model units")
    A = angle_factor(model.angle_unit, "model units")
    present = [c for c in ORIENTATION if c in header]
    if present and len(present) != 3:
        raise InputError(f"{path}: orientation needs all of columns a, b, c (found {', '.join(present)})")
    k = header.index(label)
    names = [r[k].strip() for r in rows]
    for i, n in enumerate(names):
        if not n:
            raise InputError(f"{path}: row {i + 2}, column {label!r}: empty label")
    check_unique(path, names, label)  # the output's rows are named by it
    xyz = positions(path, header, rows, ("x", "y", "z"), L, f"the {frame} frame's origin",
                    "not a target in the model's length unit")
    abc = (np.column_stack([numeric_column(path, header, rows, c) for c in ORIENTATION]) * A
           if present else np.zeros_like(xyz))
    if (bad := np.argwhere(np.abs(abc) > 2 * np.pi + 1e-9)).size:
        i, k = bad[0]
        raise InputError(f"{path}: row {i + 2}, column {ORIENTATION[k]!r}: {abc[i, k] / A:.6g} {model.angle_unit} is "
                         f"not an orientation angle (beyond one turn)")
    poses = np.array([transform_from_xyz_rpy(p, r) for p, r in zip(xyz, abc)])
    if frame == "measurement":
        if model.measurement_to_base is None:
            raise InputError(f"{path}: targets in the measurement frame need the model's [frames] measurement_to_base")
        poses = invert_transform(model.measurement_to_base) @ poses
    elif frame != "base":
        raise InputError(f"--frame {frame!r}: use 'base' or 'measurement'")
    _check_length_unit(path, poses[:, :3, 3], model)
    q_ref = None
    if has_joint_columns(header):
        q_ref = _joints_within(path, header, rows, model, margin)  # a reference the robot can take
    config = None
    if any(c in header for c in FLAG_NAMES):
        require_columns(path, header, FLAG_NAMES)
        config = np.column_stack([numeric_column(path, header, rows, c) for c in FLAG_NAMES])
        if (bad := np.argwhere((config != 1) & (config != -1))).size:
            i, k = bad[0]
            raise InputError(f"{path}: row {i + 2}, column {FLAG_NAMES[k]!r}: expected +1 or -1, got {config[i, k]:g}")
        config = config.astype(int)
    target = list(text_column(path, header, rows, "target")) if "target" in header else None
    warnings = ((f"{path}: every angle a, b, c is within +-3.15: they look like radians, and the model's angle unit "
                 f"is deg",) if present and look_like_radians(abc, A) else ())
    return CartesianTargets(names, poses, not present, q_ref, config, path, target, warnings)


NEAR_BASE = 0.005  # of the robot's reach: a tool point this close to the base origin is inside the robot


def _check_length_unit(path: Path, p: np.ndarray, model: RobotModel) -> None:
    """InputError when every target position p (n, 3) (base frame, m) lies within ``NEAR_BASE`` of the robot's
    reach from its base origin, inside the robot: positions written in m read as the model's mm (a sweep's target
    at 0.4, 0, 0.4 m was compensated to a folded arm 0.57 mm from the origin, with no word)."""
    reach, unit = model.chain.reach, model.length_unit
    L = length_factor(unit, "model units")
    d = float(np.linalg.norm(p, axis=1).max())
    if d < NEAR_BASE * reach:
        hint = " (in m, where the model's length unit is mm?)" if unit == "mm" else ""
        raise InputError(f"{path}: every target lies within {d / L:.4g} {unit} of the robot's base origin, inside a "
                         f"robot reaching {reach / L:.4g} {unit}: the positions are not in the model's length unit"
                         f"{hint}")


def compensation_csv(result, model: RobotModel) -> str:
    """``name,q1..qN,x_f,y_f,z_f[,a_f,b_f,c_f],residual_mm[,residual_deg],dq_max[,shoulder,elbow,wrist]`` in the
    model's units, of a :class:`calib.workflows.compensate.Compensation`: dq_max is the largest joint change from
    the nominal controller's solution (joint units; empty where the nominal model does not reach the target), the
    flags the command's branch."""
    L = length_factor(model.length_unit, "model units")
    A = angle_factor(model.angle_unit, "model units")
    qf = joint_factors(model.chain, L, A)
    dof = result.q.shape[1]
    header = ["name"] + [f"q{k + 1}" for k in range(dof)] + ["x_f", "y_f", "z_f"]
    if not result.position_only:
        header += ["a_f", "b_f", "c_f"]
    header += ["residual_mm"] + ([] if result.position_only else ["residual_deg"]) + ["dq_max"]
    config = flag_columns(model.chain, result.q)
    dq = result.corrections(qf)  # joint units
    lines = [",".join(header) + config[0]]
    for k, name in enumerate(result.names):
        T = result.filtered[k]
        row = [name] + [f"{v:.10f}" for v in result.q[k] / qf] + [f"{v:.9f}" for v in T[:3, 3] / L]
        if not result.position_only:
            row += [f"{v:.10f}" for v in matrix_to_rpy(T[:3, :3]) / A]
        row.append(f"{result.residual_m[k] * 1e3:.3e}")
        if not result.position_only:
            row.append(f"{np.degrees(result.residual_rad[k]):.3e}")
        row.append("" if np.isnan(dq[k]) else f"{dq[k]:.6f}")
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(row)  # a name holding a line break quoted: "\n" is special
        lines.append(buf.getvalue()[:-1] + config[k + 1])
    return "\n".join(lines) + "\n"
