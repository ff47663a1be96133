"""ISO 9283 results of a set's recordings: the characteristics (mm, deg), the paper's tables, text and Markdown.

:func:`evaluate` turns an :class:`~calib.iso.recordings.IsoSet` into the JSON-ready result (lengths in mm, angles in
degrees whatever the input units; each table with an ``Avg`` row, the plain mean of each column over the rows)::

    {"info": {...}, "pose": {"P1": {"AP_p", "AP_a", ..., "RP_l", ..., "n"}, ..., "Avg": {...}},
     "vAP": {"P1": mm, ..., "Avg": mm}, "distance": {"P1-P2": {"AD_p", "RD_l", "n"}, ..., "Avg": {...}},
     "path": {"P1-P2": {"AT_p", "RT_p", "m", "n"[, "AV", "RV", "FV", "T_v"][, "CO", "CR"]}, ..., "Avg": {...}},
     "stabilization": {"P1": {"0.1": {"t_s", "t_max_s", "OV"}, ...}},
     "after": {"pose": ..., "vAP": ..., "distance": ...}}

Keys are absent where there is no recording. When a recorded path trace cannot be a robot following its path
(a jump, a gap, a stray: :func:`calib.iso.characteristics.trace_problems`) it is left out of the path table and
the result also holds ``"status": "warning"`` (``"failed"`` when no path is left to score), ``"reasons"`` and
``"flagged_traces": [{"path", "trace", "problems"}]``. With a ``direction`` column, a pose's AP and RP use all its rows
(every direction), vAP compares the direction groups, and a distance pair matches rows of the same cycle and
direction. ``after`` (with a calibrated model and joint columns in
``iso/pose.csv``) holds the characteristics predicted after calibration: each attained position is replaced by
``commanded + (attained - predicted)``, the prediction being the calibrated model's TCP at the recorded joints,
``fk(q) @ tcp`` in the base frame (``tcp``: the model target named by ``[iso] tcp``, default its first target;
the flange origin when the model has none). When the recordings are in the measurement frame and the model
holds ``[frames] measurement_to_base`` (a model from ``calib identify`` does), the attained positions are taken
to the model's own base frame with it, so that attained and predicted share one frame; otherwise the set's
base-frame positions are used (``info.after_frame`` says which). Positions only: the model's targets are points,
so it predicts no TCP orientation beyond the flange's and ``after`` has no angle columns.

The measured "before" is in the recordings' frame (``info.frame_source``: a registration on taught points, the
cell's measurement_to_base, or the base frame as recorded), the predicted "after" in the calibrated model's own:
their ratio mixes two frames. ``calib identify`` therefore also writes ``before_identified_frame`` (tables as
``after``'s) when both sides have an identified frame: the recorded poses scored exactly as ``after`` is, with the
nominal model in the frame the registration-only fit identified for it, so that before and after are computed the
same way.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np

from calib.errors import InputError
from calib.frames import apply_transform, invert_transform
from calib.iso.characteristics import (NotSettled, Unscorable, average_row, distance_characteristics,
                                       multidirectional_variation, path_characteristics, pose_characteristics,
                                       span, stabilization, stabilization_summary, trace_problems, unit_factor)
from calib.iso.recordings import IsoSet
from calib.robots.branches import branch_changes
from calib.robots.chain import FAR_FROM_MODEL
from calib.robots.model import RobotModel
from calib.robots.predict import predict_positions
from calib.tables import look_like_radians, radians_hint
from calib.units import ANGLE, angle_factor

MM = 1e3
ANGLE_KEYS = ("AP_a", "AP_b", "AP_c", "RP_a", "RP_b", "RP_c")


def _deg(row: dict) -> dict:
    return {k: (math.degrees(v) if k in ANGLE_KEYS else v) for k, v in row.items()}


def _with_avg(rows: dict) -> dict:
    return {**rows, "Avg": average_row(rows)} if rows else {}


def _pose_tables(iso: IsoSet, xyz: np.ndarray, abc: np.ndarray | None) -> dict:
    """pose, vAP and distance tables of attained positions xyz (n, 3) m (rows of iso.poses), mm / deg."""
    rec = iso.poses
    src = rec.source
    out = {}
    pose = {}
    vap = {}
    for name, (c_xyz, c_abc) in iso.commanded.items():
        rows = np.flatnonzero(rec.pose == name)
        if rows.size == 0:
            continue
        label = f"{src}: pose {name}"
        if abc is None:
            r = pose_characteristics(xyz[rows] * MM, c_xyz * MM, label=label)
        else:
            r = pose_characteristics(xyz[rows] * MM, c_xyz * MM, abc[rows], c_abc, label=label)
        pose[name] = _deg(r)
        if rec.direction is not None and len(set(rec.direction[rows])) >= 2:
            vap[name] = multidirectional_variation(xyz[rows] * MM, list(rec.direction[rows]), label=label)
    out["pose"] = _with_avg(pose)
    if vap:
        out["vAP"] = {**vap, "Avg": float(np.mean(list(vap.values())))}
    distance = {}
    for a, b in iso.distance_pairs:
        key = lambda i: (rec.cycle[i], None if rec.direction is None else rec.direction[i])
        rows_a = {key(i): i for i in np.flatnonzero(rec.pose == a)}
        rows_b = {key(i): i for i in np.flatnonzero(rec.pose == b)}
        for k in list(rows_a) + list(rows_b):
            if k not in rows_a or k not in rows_b:
                have, lack = (a, b) if k in rows_a else (b, a)
                row = rows_a.get(k, rows_b.get(k)) + 2
                raise InputError(f"{src}: row {row}: cycle {k[0]!r}" + ("" if k[1] is None else f", direction {k[1]!r}")
                                 + f" has pose {have!r} but no {lack!r} (distance pair {a}-{b}): the pair's "
                                 f"distances are per cycle; remove that cycle's rows, or the pair from [iso] "
                                 f"distance_pairs")
        common = list(rows_a)
        ia, ib = [rows_a[k] for k in common], [rows_b[k] for k in common]
        distance[f"{a}-{b}"] = distance_characteristics(xyz[ia] * MM, xyz[ib] * MM, iso.commanded[a][0] * MM,
                                                        iso.commanded[b][0] * MM, label=f"{src}: pair {a}-{b}")
    if distance:
        out["distance"] = _with_avg(distance)
    return out


def _rename_traces(exc: InputError, traces, m: int) -> InputError:
    """The message with 0-based trace indices replaced by the traces' labels in the file, and a hint when a
    trace stops short of the first or last calculation point."""
    text = re.sub(r"\btrace (\d+)\b", lambda g: f"trace {traces[int(g.group(1))].label!r}"
                  if int(g.group(1)) < len(traces) else g.group(0), str(exc))
    point = re.search(r"normal plane at calculation point (\d+)", text)
    if point and int(point.group(1)) in (0, m - 1):
        text += (f"; the trace starts or ends short of the commanded path by more than 1/(2 m) of its length "
                 f"(m = {m}): record the whole motion, or lower [iso] path_points")
    return InputError(text)


def _path_table(iso: IsoSet) -> tuple[dict, list, list]:
    """(path table, flagged traces [{path, trace, problems}], reasons) of the recorded paths: traces that cannot
    be a robot following its path (:func:`calib.iso.characteristics.trace_problems`) are left out of AT_p, RT_p
    and the velocity characteristics and listed; a path with fewer than 2 plausible traces is not scored."""
    src = iso.files.get("path")
    rows, flagged, reasons = {}, [], []
    speed = None if iso.path_speed is None else iso.path_speed * MM
    factor = unit_factor((span(iso.path_commanded[name]), span(tr.xyz)) for name, traces in iso.paths.items()
                         for tr in traces)
    for name, traces in iso.paths.items():
        commanded = iso.path_commanded[name] * MM
        good, left = [], []
        for tr in traces:
            problems = trace_problems(tr.t, tr.xyz * MM, commanded, speed, points=iso.path_points, unit_factor=factor)
            if problems:
                flagged.append({"path": name, "trace": tr.label, "problems": problems})
                left.append((tr.label, problems[0]))
            else:
                good.append(tr)
        # one line per path, with the first left-out trace's first problem (each one's: flagged_traces)
        which = (f"trace {left[0][0]} left out: {left[0][1]}" if len(left) == 1 else
                 f"traces {', '.join(str(k) for k, _ in left)} left out: trace {left[0][0]} {left[0][1]}"
                 if left else "")
        if len(good) < 2:
            reasons.append(f"path {name} not scored: {len(good)} plausible trace(s) of {len(traces)}, and RT (the "
                           f"spread of the traces) needs at least 2" + (f"; {which}" if which else ""))
            continue
        if which:
            reasons.append(f"path {name}, {which}")
        times = [tr.t for tr in good] if speed is not None else None
        try:
            rows[name] = path_characteristics(commanded, [tr.xyz * MM for tr in good], iso.path_points, times, speed,
                                              label=f"{src}: path {name}")
        except InputError as exc:
            raise _rename_traces(exc, good, iso.path_points) from None
    return _with_avg(rows), flagged, reasons


def _stabilization_table(iso: IsoSet) -> dict:
    src = iso.files.get("stabilization")
    out = {}
    for name, trials in iso.stabilization.items():
        results = [stabilization(tr.t, tr.xyz * MM, iso.bands_mm, iso.settle_window,
                                 label=f"{src}: pose {name}, trial {tr.label}") for tr in trials]
        summary = stabilization_summary(results, label=f"{src}: pose {name}")
        out[name] = {str(float(b)): v for b, v in summary.items()}
    return out


def tcp_point(model: RobotModel, name: str | None, where: str) -> tuple[str, np.ndarray]:
    """(TCP name, (3,) flange-frame point m): target ``name``, else the model's first target, else the flange."""
    if name is not None:
        if name not in model.targets:
            raise InputError(f"{where} [iso] tcp: {name!r} is not a target of the model "
                             f"({', '.join(model.targets) or 'none'})")
        return name, np.asarray(model.targets[name][:3], dtype=float)
    if model.targets:
        first = next(iter(model.targets))
        return first, np.asarray(model.targets[first][:3], dtype=float)
    return "flange", np.zeros(3)


MODEL_FRAME = "the model's [frames] measurement_to_base (its own, identified with its kinematics)"


def mixed_frames(results: dict) -> str | None:
    """The note that the measured "before" and the predicted "after" of ``results`` (iso.json content) are in two
    frames, when they are and no before in the after's frame is given; None otherwise."""
    info = results["info"]
    if "after" not in results or "before_identified_frame" in results or info.get("after_frame") != MODEL_FRAME:
        return None
    return (f"before and after are in two frames: the measured before in the recordings' ({info['frame_source']}), "
            f"the predicted after in the model's own identified measurement_to_base; their ratio counts the frame "
            f"change too. calib identify of the set also scores the before in the nominal model's identified frame "
            f"(iso.json before_identified_frame), the same way as the after")


def predicted_after(iso: IsoSet, model: RobotModel) -> tuple[np.ndarray, str, str]:
    """(n, 3) attained positions predicted after calibration (base frame, m), the TCP name used, and the frame
    the attained positions were taken to the base in."""
    rec = iso.poses
    if rec.q is None:
        raise InputError(f"{rec.source}: --model needs the joint columns q1..q{iso.model.chain.dof} of every attained pose")
    if model.chain.dof != rec.q.shape[1]:
        raise InputError(f"{rec.source}: the model has {model.chain.dof} joints but the file has {rec.q.shape[1]}")
    mine, theirs = iso.model.chain, model.chain
    if not theirs.same_robot(mine):
        raise InputError(f"the model is of robot {theirs.name!r}, the set's robot is {mine.name!r} (cell.toml)")
    name, point = tcp_point(model, iso.tcp, iso.path / "cell.toml")
    base_model = replace(model, measurement_to_base=None, targets={"__tcp__": point})
    predicted = predict_positions(base_model, rec.q, ["__tcp__"] * len(rec.q))
    if iso.frame == "measurement" and model.measurement_to_base is not None:
        attained = apply_transform(invert_transform(model.measurement_to_base), rec.xyz_recorded)
        frame = MODEL_FRAME
    else:
        attained, frame = rec.xyz, f"the recordings' ({iso.frame_source})"
    rms = float(np.sqrt(np.mean(np.sum((attained - predicted) ** 2, axis=1))))
    if rms > FAR_FROM_MODEL * theirs.reach:
        if hint := radians_hint(rec.q, mine, angle_factor(iso.angle_unit, f"{iso.path / 'cell.toml'} [units]")):
            raise InputError(f"{rec.source}: the joint columns: {hint} (the model puts the attained poses "
                             f"{rms * 1e3:.4g} mm RMS from where they were measured)")
        raise InputError(f"{rec.source}: the model puts the attained poses {rms * 1e3:.4g} mm RMS from where they "
                         f"were measured, more than {FAR_FROM_MODEL:.0%} of the robot's reach: not a calibration of "
                         f"this robot in this cell (another cell's measurement_to_base, or another robot's model), or "
                         f"joint columns not as the model counts them")
    commanded = np.array([iso.commanded[p][0] for p in rec.pose])
    return commanded + (attained - predicted), name, frame


ISO_CYCLES = 30  # ISO 9283: each pose attained 30 times
GIMBAL_GAIN = 10.0  # 1 / cos(b) beyond which the angle components a and c of a pose are said to be ill-defined


DRIFT_TREND = 5.0  # standard errors of its slope over the cycles beyond which a pose's attained positions drift


def _shortfalls(iso: IsoSet) -> list[str]:
    """How the recorded pose test falls short of the standard's protocol: fewer than 30 cycles, commanded poses
    never recorded, approach directions pooled, attained positions that drift with the cycles (a least-squares
    line over the recording order, per approach direction, a coordinate of whose slope stands ``DRIFT_TREND`` of
    its standard errors out: 1e-4 per pose on clean data), commanded pitches at
    gimbal lock (the angle components meaningless there)."""
    rec, out = iso.poses, []
    counts = {name: int(np.sum(rec.pose == name)) for name in iso.commanded}
    fewest = min((n for n in counts.values() if n), default=0)
    if fewest < ISO_CYCLES:
        out.append(f"{rec.source.name}: poses attained {fewest} times at the fewest, ISO 9283 asks {ISO_CYCLES}: "
                   f"the repeatabilities rest on fewer cycles")
    missing = [name for name, n in counts.items() if n == 0]
    if missing:
        out.append(f"{rec.source.name}: commanded pose{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                   f"never recorded: left out of the tables")
    if rec.direction is not None:
        pooled = [name for name in iso.commanded if len(set(rec.direction[rec.pose == name])) >= 2]
        if pooled:
            out.append(f"{rec.source.name}: the AP and RP of pose{'s' if len(pooled) > 1 else ''} "
                       f"{', '.join(pooled)} pool {len(set(rec.direction))} approach directions (ISO 9283 scores "
                       f"one direction at a time; vAP compares them): a direction's own RP is smaller")
    drifting = []
    directions = rec.direction if rec.direction is not None else np.full(len(rec.pose), "")
    for name in iso.commanded:  # each approach direction apart (their difference is vAP's, not a drift)
        for direction in dict.fromkeys(directions[rec.pose == name]):
            X = rec.xyz[(rec.pose == name) & (directions == direction)]  # in recording order
            if len(X) >= 5:
                k = np.arange(len(X)) - (len(X) - 1) / 2
                slope = k @ (X - X.mean(axis=0)) / (k @ k)
                res = X - X.mean(axis=0) - np.outer(k, slope)
                se = np.sqrt(np.sum(res ** 2, axis=0) / (len(X) - 2) / (k @ k))  # each coordinate's own
                if np.any(np.abs(slope) > DRIFT_TREND * np.maximum(se, 1e-300)):
                    drifting.append((float(np.linalg.norm(slope)) * (len(X) - 1), name))
    if drifting:
        metres, name = max(drifting)
        names = ", ".join(dict.fromkeys(n for _, n in drifting))
        out.append(f"{rec.source.name}: the attained positions of pose{'s' if ', ' in names else ''} {names} drift "
                   f"with the cycles ({metres * MM:.3g} mm over the test at {name}, a trend beyond {DRIFT_TREND:g} "
                   f"standard errors): RP_l counts the drift as scatter (warm-up? ISO 9283 measures drift apart, "
                   f"over hours)")
    angles = [abc for _, abc in iso.commanded.values() if abc is not None]
    A = ANGLE[iso.angle_unit]
    if angles and look_like_radians(np.array(angles), A):
        out.append("commanded.csv: every commanded angle a, b, c is within +-3.15: they look like radians, and the "
                   "[units] angle is deg (the angle characteristics would then be 57 times too small)")
    locked = [name for name, (_, abc) in iso.commanded.items()
              if abc is not None and abs(np.cos(abc[1])) < 1.0 / GIMBAL_GAIN]
    if locked and rec.abc is not None:
        out.append(f"commanded.csv: pose{'s' if len(locked) > 1 else ''} {', '.join(locked)} at a pitch b near "
                   f"+-90 deg, where the angles a and c are nearly one rotation: their errors are amplified more "
                   f"than {GIMBAL_GAIN:g} times (AP_a, AP_c, RP_a, RP_c there are not the robot's)")
    return out


def evaluate(iso: IsoSet, model: RobotModel | None = None, model_label: str | None = None,
             before_model: RobotModel | None = None) -> dict:
    """The ISO 9283 results of a set (see the module docstring); ``before_model``: the nominal model with the
    frame an identification gave it, for "before_identified_frame"."""
    info = {"set": str(iso.path), "units": {"length": "mm", "angle": "deg"}, "frame": iso.frame,
            "frame_source": iso.frame_source}
    out: dict = {"info": info}
    if iso.poses is not None:
        out.update(_pose_tables(iso, iso.poses.xyz, iso.poses.abc))
        shortfalls = _shortfalls(iso)
        if shortfalls:
            out["status"] = "warning"
            out.setdefault("reasons", []).extend(shortfalls)
        if iso.poses.q is not None:  # the program's joints: one branch for the whole test
            first = {}
            for i, name in enumerate(iso.poses.pose):
                first.setdefault(name, i)
            names = list(first)
            changes = branch_changes(iso.model.chain, iso.poses.q[list(first.values())])
            for k, before, now in changes:
                out.setdefault("reasons", []).append(
                    f"{iso.poses.source.name}: pose {names[k]} is on another branch than pose {names[k - 1]} "
                    f"(shoulder, elbow, wrist {now} against {before}): the robot flips between them" if now != before
                    else f"{iso.poses.source.name}: from pose {names[k - 1]} to pose {names[k]} a joint turns by more "
                         f"than half a turn (shoulder, elbow, wrist {now} at both): another turn of a multi-turn "
                         f"joint, not the shortest way")
            if changes:
                out["status"] = "warning"
    if iso.paths:
        out["path"], flagged, reasons = _path_table(iso)
        if flagged or reasons:
            out["status"] = "failed" if len(out["path"]) == 0 else "warning"
            out["reasons"] = out.get("reasons", []) + reasons
            out["flagged_traces"] = flagged
        info["path_points"] = iso.path_points
        if iso.path_speed is not None:
            info["path_speed_mm_s"] = iso.path_speed * MM
    if iso.stabilization:
        try:
            out["stabilization"] = _stabilization_table(iso)
        except Unscorable as exc:  # the other parts are scored; this one cannot be
            out["status"] = "failed"
            why = " (the robot did not settle within the record)" if isinstance(exc, NotSettled) else ""
            out["reasons"] = out.get("reasons", []) + [f"{exc}: the stabilization part is left out{why}"]
        info["bands_mm"] = iso.bands_mm
        info["settle_window_s"] = iso.settle_window
    if model is not None:
        if iso.poses is None:
            raise InputError(f"{iso.path / 'iso' / 'pose.csv'}: --model needs the attained poses with joint columns")
        xyz, tcp, frame = predicted_after(iso, model)
        out["after"] = _pose_tables(iso, xyz, None)
        info["model"] = model_label
        info["tcp"] = tcp
        info["after"] = ("predicted after calibration: attained = commanded + (attained - model prediction at the "
                         "recorded joints), positions only")
        info["after_frame"] = frame
    if before_model is not None and model is not None and iso.frame == "measurement" and \
            model.measurement_to_base is not None and before_model.measurement_to_base is not None:
        out["before_identified_frame"] = _pose_tables(iso, predicted_after(iso, before_model)[0], None)
        info["before_identified_frame"] = (
            "the recorded poses scored as the prediction is, with the nominal model in the frame the "
            "identification's registration-only fit gave it (its own, identified with its kinematics on the "
            "calibration rows): before and after computed the same way, positions only")
    return out


# ----------------------------------------------------------------------------------------------
# tables

POSE_ACCURACY = (("AP_p", "AP_p mm", 4), ("AP_a", "AP_a deg", 4), ("AP_b", "AP_b deg", 4), ("AP_c", "AP_c deg", 4))
POSE_REPEATABILITY = (("RP_l", "RP_l mm", 4), ("RP_a", "RP_a deg", 4), ("RP_b", "RP_b deg", 4),
                      ("RP_c", "RP_c deg", 4), ("n", "n", None))
DISTANCE = (("AD_p", "AD_p mm", 4), ("RD_l", "RD_l mm", 4), ("n", "n", None))
PATH = (("AT_p", "AT_p mm", 4), ("RT_p", "RT_p mm", 4), ("AV", "AV %", 2), ("RV", "RV %", 2), ("FV", "FV %", 2),
        ("T_v", "T_v s", 3), ("CO", "CO mm", 4), ("CR", "CR mm", 4), ("m", "m", None), ("n", "n", None))


def _fmt(value, decimals) -> str:
    if value is None:
        return ""
    if decimals is None:
        return f"{value:g}" if float(value) != int(value) else str(int(value))
    return f"{value:.{decimals}f}"


def _grid(rows: dict, columns, after: dict | None, first: str):
    """(headers, subheaders, body rows) of one table; an 'after' column follows each column after holds."""
    cols = [c for c in columns if any(c[0] in r for r in rows.values())]
    headers, sub, specs = [first], [""], []
    for key, head, dec in cols:
        paired = bool(after) and key != "n" and any(key in r for r in after.values())
        headers.append(head)
        sub.append("before" if paired else "")
        specs.append((key, dec, False))
        if paired:
            headers.append(head)
            sub.append("after")
            specs.append((key, dec, True))
    body = []
    for label, r in rows.items():
        line = [label]
        for key, dec, is_after in specs:
            src = (after or {}).get(label, {}) if is_after else r
            count = dec is None and label == "Avg"  # a count (n, m) is no characteristic: its mean says nothing
            line.append("" if count else _fmt(src.get(key), dec))
        body.append(line)
    return headers, (sub if after else None), body


def tables(results: dict) -> list[tuple[str, list, list | None, list]]:
    """(title, headers, subheaders or None, rows) of each table, laid out like the paper's Tables 2-7."""
    after = results.get("after", {})
    out = []
    if "pose" in results:
        out.append(("Table 2: pose accuracy", *_grid(results["pose"], POSE_ACCURACY, after.get("pose"), "pose")))
        out.append(("Table 3: pose repeatability",
                    *_grid(results["pose"], POSE_REPEATABILITY, after.get("pose"), "pose")))
    if "vAP" in results:
        rows = {k: {"vAP_p": v} for k, v in results["vAP"].items()}
        a = {k: {"vAP_p": v} for k, v in after.get("vAP", {}).items()} or None
        out.append(("Multi-directional pose accuracy variation", *_grid(rows, (("vAP_p", "vAP_p mm", 4),), a, "pose")))
    if "distance" in results:
        out.append(("Table 4: distance accuracy and repeatability",
                    *_grid(results["distance"], DISTANCE, after.get("distance"), "pair")))
    if results.get("path"):
        out.append(("Table 5: path accuracy and repeatability", *_grid(results["path"], PATH, None, "path")))
    if "stabilization" in results:
        body = []
        for name, bands in results["stabilization"].items():
            for band, v in bands.items():
                body.append([name, _fmt(float(band), None), f"{v['t_s']:.3f}", f"{v['t_max_s']:.3f}", f"{v['OV']:.3f}"])
        out.append(("Tables 6-7: pose stabilization", ["point", "band mm", "time s", "max time s", "overshoot mm"],
                    None, body))
    return out


def format_text(results: dict) -> str:
    """The tables as aligned plain text."""
    lines = []
    info = results["info"]
    lines.append(f"ISO 9283 results of {info['set']} (lengths mm, angles deg; frame: {info['frame_source']})")
    if "after" in results:
        lines.append(f"after = {info['after']}; model {info['model']}, TCP {info['tcp']}")
    if note := mixed_frames(results):
        lines.append(f"note: {note}")
    if results.get("status"):
        lines.append(f"status: {results['status'].upper()}")
        lines += [f"  - {r}" for r in results["reasons"]]
    for title, headers, sub, body in tables(results):
        grid = [headers] + ([sub] if sub else []) + body
        widths = [max(len(r[k]) for r in grid) for k in range(len(headers))]
        lines.append("")
        lines.append(title)
        for r in grid:
            lines.append("  ".join(c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(lines) + "\n"


def format_markdown(results: dict) -> str:
    """The tables as Markdown."""
    info = results["info"]
    lines = ["# ISO 9283 results", "", f"Set `{info['set']}`; lengths in mm, angles in degrees; "
             f"frame: {info['frame_source']}."]
    if "after" in results:
        lines += ["", f"*after*: {info['after']} (model `{info['model']}`, TCP {info['tcp']})."]
    if note := mixed_frames(results):
        lines += ["", f"**Note**: {note}."]
    if results.get("status"):
        lines += ["", f"**Status: {results['status']}**", ""] + [f"- {r}" for r in results["reasons"]]
    for title, headers, sub, body in tables(results):
        head = headers if not sub else [f"{h} ({s})" if s else h for h, s in zip(headers, sub)]
        lines += ["", f"## {title}", "", "| " + " | ".join(head) + " |",
                  "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines) + "\n"
