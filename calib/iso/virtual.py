"""Virtual ISO 9283 recordings: the virtual cell's true robot runs the nominal model's ISO test program.

What the virtual cell does (all randomness from ``np.random.default_rng([seed, 9283])``, drawn after and apart
from the set's own draws, so adding ``--iso`` leaves poses.csv and validation.csv unchanged):

- **Program.** The ISO cube (:mod:`calib.iso.program`; for the AUBO-i5 centre (400, 0, 400) mm, edge 300 mm,
  scaled by reach for other arms), tool pointing down, TCP = the first target (``T1``) at its *nominal* offset.
  The controller knows only the nominal model: the joint commands are its inverse kinematics, so the attained
  poses carry the true robot's real geometric and target-offset errors.
- **Frames, as the paper does.** The recordings are in the tracker (measurement) frame, with
  ``[iso] frame = "measurement"``; ``iso/registration.csv`` holds 4 taught points: base-frame coordinates of the
  TCP from the nominal model at 4 joint configurations spread round the cube (different tool headings), and the
  tracker's measurement of the true robot there. ``calib iso`` registers the base frame with them.
- **Poses.** Each visit of a pose: commanded joints + joint jitter (the preset's repeatability, 1 sigma per
  joint and visit); the tracker measures the three targets; x, y, z is T1, the orientation a, b, c is the frame
  fitted to the three measured targets with their nominal (cell.toml) offsets. ``q1..qN`` are the commanded
  joints, so a calibrated model can re-score the test.
- **Paths.** The paper's lines P1-P2, P1-P3, P2-P4, P2-P5, P3-P5, 10 traces each, trapezoidal speed profile
  (250 mm/s, 2.5 m/s^2), TCP orientation held, sampled at 100 Hz from the start until 0.2 s after the end of
  the motion. The controller interpolates the line in Cartesian space with the nominal model (inverse
  kinematics every 5 mm, cubic spline in arc length between). Dynamic deviations: each joint follows its
  command with a servo delay (8 ms on average, a fixed 1 ms 1-sigma spread between joints, so that the joints
  fall out of step and the tool leaves the line, and 0.05 ms jitter from trace to trace), plus a smooth
  per-trace joint wobble (three sinusoids of 0.5-3 Hz, 3.5e-5 rad 1 sigma per joint: servo tracking errors
  that differ from run to run) and the per-trace joint jitter. Path repeatability RT_p thus comes out about
  twice the pose repeatability, as the paper measured (0.08 against 0.037 mm).
  The set scores them at ``path_points = 50`` calculation points: the first and last normal planes then lie
  L / (2 m) = 2-4 mm inside the ends of the lines, beyond the ~1 mm by which the robot's attained ends miss
  the commanded ones (at 100 points the planes of the 208 mm lines lie 1 mm inside, and a trace that stops
  short of one is an error).
- **Stabilization.** P1 and P3, 3 trials each, 0.5 s at 1 kHz from the end of the commanded motion: an
  under-damped second-order response (natural frequency 8-11 Hz, damping ratio 0.17-0.23, a structural mode of
  a collaborative arm's flexible joints) starting at rest 0.22-0.30 mm behind the final position along the
  approach direction, plus 10 % of that amplitude across it.
- The tracker adds its ``a + b * distance`` noise to every measured coordinate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.interpolate import CubicSpline

from calib.errors import InputError, ReachError
from calib.frames import matrix_to_rpy, register_points, transform_from_xyz_rpy
from calib.iso.program import AUBO_I5_CUBE, PAPER_PAIRS, TOOL_DOWN, IsoProgram, make_program
from calib.robots.chain import PRISMATIC
from calib.robots.branches import flag_tuple
from calib.robots.ik import solve_ik
from calib.robots.predict import commanded_joints, effective_joints, predict_positions

DEG = math.pi / 180


@dataclass(frozen=True)
class IsoSettings:
    """The virtual ISO test (SI units: m, rad, s)."""

    cycles: int = 30
    traces: int = 10
    path_speed: float = 0.25
    path_accel: float = 2.5
    path_rate: float = 100.0
    path_tail: float = 0.2
    spline_step: float = 0.005
    joint_lag: float = 8e-3
    joint_lag_spread: float = 1e-3
    lag_jitter: float = 0.05e-3
    wobble: float = 3.5e-5
    wobble_hz: tuple[float, float] = (0.5, 3.0)
    stab_poses: tuple[str, ...] = ("P1", "P3")
    stab_trials: int = 3
    stab_rate: float = 1000.0
    stab_duration: float = 0.5
    stab_hz: tuple[float, float] = (8.0, 11.0)
    stab_zeta: tuple[float, float] = (0.17, 0.23)
    stab_amplitude: tuple[float, float] = (0.22e-3, 0.30e-3)
    stab_lateral: float = 0.1
    bands_mm: tuple[float, ...] = (0.1, 0.5, 1.0)
    path_points: int = 50
    settle_window: float = 0.1


def default_cube(model) -> tuple[np.ndarray, float]:
    """A test cube (centre m, edge m): the AUBO-i5's (400, 0, 400) mm / 300 mm, scaled by the arm's reach."""
    reach = model.chain.reach
    scale = reach / 1.224 if reach > 0 else 1.0  # the AUBO-i5's sum of link lengths, m
    center, size = AUBO_I5_CUBE
    return np.array(center) * scale, size * scale


def _observe(cell, q: np.ndarray, names: list[str], rng: np.random.Generator, jitter: bool = True) -> np.ndarray:
    """(n, len(names), 3) tracker measurements (m, measurement frame) of the true targets at joints q (n, dof)."""
    q = np.atleast_2d(q)
    if jitter:
        q = q + cell.repeatability * rng.standard_normal(q.shape)
    return _noisy(cell, _true_positions(cell, q, names), rng)


def _true_positions(cell, q: np.ndarray, names: list[str]) -> np.ndarray:
    """(n, len(names), 3) true target positions (m, measurement frame) at true joints q (n, dof)."""
    n, k = len(q), len(names)
    xyz = predict_positions(cell.truth, np.repeat(q, k, axis=0), np.tile(names, n))
    return xyz.reshape(n, k, 3)


def _noisy(cell, xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=-1)
    return xyz + sigma[..., None] * rng.standard_normal(xyz.shape)


def _trapezoid(length: float, v: float, acc: float):
    """s(t) (vectorised) of a rest-to-rest trapezoidal profile over ``length``, and its duration."""
    t_acc = v / acc
    if acc * t_acc ** 2 > length:  # triangular
        t_acc = math.sqrt(length / acc)
        v = acc * t_acc
    t_flat = (length - acc * t_acc ** 2) / v
    total = 2 * t_acc + t_flat

    def s(t):
        t = np.clip(np.asarray(t, dtype=float), 0.0, total)
        up = 0.5 * acc * t ** 2
        flat = 0.5 * acc * t_acc ** 2 + v * (t - t_acc)
        down = length - 0.5 * acc * (total - t) ** 2
        return np.where(t < t_acc, up, np.where(t <= t_acc + t_flat, flat, down))

    return s, total


def _registration(cell, program: IsoProgram, rng, tcp_name: str):
    """4 taught points round the cube with different tool headings: (base (4, 3) nominal, measured (4, 3))."""
    corners = program.center + 0.5 * program.size * np.array([[1, 1, -1], [1, -1, 1], [-1, 1, 1], [-1, -1, -1]])
    headings = np.array([-90.0, -45.0, 0.0, 45.0]) * DEG
    tool = program.tool
    q = [program.q[0]]
    for k, (p, yaw) in enumerate(zip(corners, headings)):  # on the program's branch, each from the one before
        target = transform_from_xyz_rpy(p, [TOOL_DOWN[0], TOOL_DOWN[1], yaw])
        q.append(solve_ik(cell.nominal.chain, target, q[-1], tool=tool, label=f"registration point R{k + 1}",
                          branch=flag_tuple(cell.nominal.chain, program.q[0])).q)
    q = np.array(q[1:])
    base = predict_positions(replace(cell.nominal, measurement_to_base=None), q, [tcp_name] * len(q))
    measured = _observe(cell, q, [tcp_name], rng)[:, 0]
    return base, measured


def _path_joints(cell, program: IsoProgram, name: str, settings: IsoSettings):
    """Cubic spline q(s) (s in m along the line) of the nominal controller's joint commands, and the length."""
    vertices = program.paths[name]
    start, end = vertices[0], vertices[-1]
    length = float(np.linalg.norm(end - start))
    knots = np.linspace(0.0, length, max(2, int(math.ceil(length / settings.spline_step)) + 1))
    tool = program.tool
    abc = program.abc[0]
    labels = [f"path {name} at s = {s * 1e3:.1f} mm" for s in knots]
    q = [effective_joints(cell.nominal, program.path_q[name][:1])[0]]  # the IK's joints: deflected, when compliant
    branch = flag_tuple(cell.nominal.chain, q[0])
    for s, label in zip(knots[1:], labels[1:]):
        p = start + (end - start) * s / length
        q.append(solve_ik(cell.nominal.chain, transform_from_xyz_rpy(p, abc), q[-1], tool=tool, label=label,
                          branch=branch).q)
    return CubicSpline(knots, commanded_joints(cell.nominal, np.array(q), labels), axis=0), length


def _traces(cell, program: IsoProgram, name: str, settings: IsoSettings, lags: np.ndarray, rng, tcp_name: str):
    """The n traces of one path: list of (t (k,), xyz (k, 3) measured, measurement frame)."""
    spline, length = _path_joints(cell, program, name, settings)
    s_of_t, duration = _trapezoid(length, settings.path_speed, settings.path_accel)
    t = np.arange(0.0, duration + settings.path_tail + 1e-9, 1.0 / settings.path_rate)
    dof = cell.nominal.chain.dof
    out = []
    for _ in range(settings.traces):
        lag = lags + settings.lag_jitter * rng.standard_normal(dof)
        q = np.column_stack([spline(s_of_t(t - lag[k]))[:, k] for k in range(dof)])
        q = q + cell.repeatability * rng.standard_normal(dof)
        freq = rng.uniform(*settings.wobble_hz, size=(3, dof))
        phase = rng.uniform(0.0, 2 * math.pi, size=(3, dof))
        amp = settings.wobble / math.sqrt(3) * rng.standard_normal((3, dof))
        q = q + np.sum(amp[None] * np.sin(2 * math.pi * freq[None] * t[:, None, None] + phase[None]), axis=1)
        xyz = _noisy(cell, _true_positions(cell, q, [tcp_name])[:, 0], rng)
        out.append((t, xyz))
    return out


def _stabilization(cell, program: IsoProgram, settings: IsoSettings, rng, tcp_name: str):
    """Rows (trial, pose, t (k,), xyz (k, 3) measured) of the stabilization trials."""
    R_mb = cell.truth.measurement_to_base[:3, :3]
    t = np.arange(0.0, settings.stab_duration + 1e-9, 1.0 / settings.stab_rate)
    rows = []
    for name in settings.stab_poses:
        k = program.pose_index(name)
        u = program.xyz[k] - program.xyz[k - 1]  # approached from the previous pose of the cycle
        u = R_mb @ (u / np.linalg.norm(u))
        side = np.cross(u, R_mb @ np.array([0.0, 0.0, 1.0]))
        side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.cross(u, [1.0, 0.0, 0.0])
        for trial in range(1, settings.stab_trials + 1):
            final = _true_positions(cell, program.q[k][None] + cell.repeatability * rng.standard_normal((1, len(program.q[k]))),
                                    [tcp_name])[0, 0]
            w = 2 * math.pi * rng.uniform(*settings.stab_hz)
            zeta = rng.uniform(*settings.stab_zeta)
            amp = rng.uniform(*settings.stab_amplitude)
            wd = w * math.sqrt(1 - zeta ** 2)
            decay = np.exp(-zeta * w * t)
            e = amp * decay * (np.cos(wd * t) + zeta * w / wd * np.sin(wd * t))  # from rest at +amp
            lateral = settings.stab_lateral * amp * decay * np.sin(wd * t)
            xyz = final - np.outer(e, u) + np.outer(lateral, side)
            rows.append((trial, name, t, _noisy(cell, xyz, rng)))
    return rows


def _program(model, cube, settings: IsoSettings, seeds=None) -> IsoProgram:
    """The ISO test program the controller runs with ``model`` (TCP: its first target) on ``cube``."""
    center, size = cube
    return make_program(replace(model, length_unit="mm", angle_unit="deg"), center, size, TOOL_DOWN,
                        settings.cycles, tcp=model.targets[next(iter(model.targets))][:3], seeds=seeds)


def simulate_iso(cell, seed: int, settings: IsoSettings = IsoSettings(), controller=None,
                 folder: str = "iso") -> dict[str, str]:
    """The ISO recordings of a virtual cell, as text to add to a simulated set (lengths mm, angles deg).

    Returns ``{"iso/commanded.csv", "iso/pose.csv", "iso/path_commanded.csv", "iso/path.csv",
    "iso/stabilization.csv", "iso/registration.csv"}`` plus ``"cell.toml"`` (an ``[iso]`` table) and
    ``"README.md"`` (a paragraph), both to be appended to the set's files of those names.

    ``controller``: the model whose inverse kinematics, TCP and base frame the controller uses (default the
    nominal model). A calibrated model makes a re-run of the test with compensated commands, written under
    ``folder`` (e.g. ``iso_compensated``) with its own random stream; the ``[iso]`` table is then not repeated.
    """
    rng = np.random.default_rng([seed, 9283] if controller is None else [seed, 9283, 1])
    seeds = None
    cube = default_cube(cell.nominal)

    def program_of(model, seeds=None):  # a cube out of reach named as the virtual test's, not as the user's
        try:
            return _program(model, cube, settings, seeds)
        except (InputError, ReachError) as exc:
            centre = ", ".join(f"{v * 1e3:.4g}" for v in cube[0])
            raise InputError(f"the virtual ISO 9283 test's cube (centre {centre} mm, edge {cube[1] * 1e3:.4g} mm: "
                             f"the AUBO-i5's scaled by the arm's reach) does not suit {model.chain.name}: "
                             f"{exc}") from None
    # the tracker's tool definition (the targets' offsets its software fits the orientation with) is the cell's,
    # in a re-run too: a before/after pair reduced the same way (with the controller's calibrated offsets, a
    # 1.5 mm difference read as a 1.7 deg orientation error "corrected", sweep 13C)
    tool_definition = {n: np.asarray(v[:3], dtype=float) for n, v in cell.nominal.targets.items()}
    if controller is not None:  # the nominal program's joints seed the controller's, keeping the same branches
        seeds = program_of(cell.nominal).q
        # a controller model without [targets] (a nominal model file) keeps the cell's TCP
        targets = controller.targets or cell.nominal.targets
        cell = replace(cell, nominal=replace(controller, targets=targets))
    nominal = cell.nominal
    names = list(nominal.targets)
    tcp_name = names[0]
    L, A = 1e-3, DEG
    qf = np.array([L if j.kind == PRISMATIC else A for j in nominal.chain.joints])
    program = program_of(nominal, seeds)
    q_cmd = np.round(program.q / qf, 8) * qf  # what the file holds is what the robot was sent
    program = replace(program, q=q_cmd)
    dof = nominal.chain.dof
    qcols = ",".join(f"q{k + 1}" for k in range(dof))
    f6 = lambda v, s=L: ",".join(f"{x / s:.6f}" for x in v)

    base, measured = _registration(cell, program, rng, tcp_name)
    registration = ["point,x_base,y_base,z_base,x,y,z"]
    registration += [f"R{k + 1},{f6(b)},{f6(m)}" for k, (b, m) in enumerate(zip(base, measured))]

    commanded = ["pose,x,y,z,a,b,c"]
    commanded += [f"{n},{f6(p)},{f6(o, A)}" for n, p, o in zip(program.labels, program.xyz, program.abc)]

    # pose cycles: the three targets measured at every visit; T1 is the position, their frame the orientation
    n_pose = len(program.labels)
    visits = np.tile(program.q, (settings.cycles, 1))
    seen = _observe(cell, visits, names, rng)
    nominal_offsets = np.array([tool_definition[n] for n in names])
    pose = ["cycle,pose,x,y,z" + (",a,b,c" if len(names) >= 3 else "") + f",{qcols}"]
    for i, xyz in enumerate(seen):
        cycle, k = divmod(i, n_pose)
        abc = ""
        if len(names) >= 3:
            abc = "," + f6(matrix_to_rpy(register_points(nominal_offsets, xyz)[:3, :3]), A)
        joints = ",".join(f"{v:.8f}" for v in program.q[k] / qf)
        pose.append(f"{cycle + 1},{program.labels[k]},{f6(xyz[0])}{abc},{joints}")

    # paths: per-joint servo delays fixed for this robot
    # servo delays belong to the robot: the same in a re-run with other commands (a stream of their own)
    lags = settings.joint_lag + settings.joint_lag_spread * np.random.default_rng([seed, 9283, 2]).standard_normal(dof)
    path_cmd, path = ["path,x,y,z"], ["path,trace,t,x,y,z"]
    for name, vertices in program.paths.items():
        path_cmd += [f"{name},{f6(v)}" for v in vertices]
        for j, (t, xyz) in enumerate(_traces(cell, program, name, settings, lags, rng, tcp_name)):
            path += [f"{name},{j + 1},{ti:.4f},{f6(p)}" for ti, p in zip(t, xyz)]

    stab = ["trial,pose,t,x,y,z"]
    for trial, name, t, xyz in _stabilization(cell, program, settings, rng, tcp_name):
        stab += [f"{trial},{name},{ti:.4f},{f6(p)}" for ti, p in zip(t, xyz)]

    pairs = ", ".join(f'["{a}", "{b}"]' for a, b in PAPER_PAIRS)
    toml = (f"\n[iso]\n# ISO 9283 recordings in iso/: attained poses in the tracker frame, registered to the robot base "
            f"frame\n# by the 4 taught points of iso/registration.csv (see README.md)\nframe = \"measurement\"\n"
            f"tcp = \"{tcp_name}\"\ndistance_pairs = [{pairs}]\npath_points = {settings.path_points}\n"
            f"bands = [{', '.join(f'{b:g}' for b in settings.bands_mm)}]\nsettle_window = {settings.settle_window:g}\n"
            f"path_speed = {settings.path_speed / L:g}\n")
    cx = ", ".join(f"{v / L:.6g}" for v in program.center)
    readme = (f"- `iso/`: an ISO 9283 test (calib.iso.virtual; its own random generator, seed [{seed}, 9283]): cube "
              f"centre ({cx}) mm, edge {program.size / L:.6g} mm, tool down, TCP {tcp_name} at its nominal offset; "
              f"{settings.cycles} cycles P1..P5 run with the nominal model's joint solutions; paths "
              f"{', '.join(program.paths)} ({settings.traces} traces at {settings.path_speed / L:g} mm/s); "
              f"stabilization at {', '.join(settings.stab_poses)} ({settings.stab_trials} trials). Recorded in the tracker "
              f"frame with 4 taught points in `iso/registration.csv`; score with `calib iso <SET>`.\n")
    lines = lambda rows: "\n".join(rows) + "\n"
    files = {f"{folder}/{name}": lines(rows) for name, rows in (
        ("commanded.csv", commanded), ("pose.csv", pose), ("path_commanded.csv", path_cmd), ("path.csv", path),
        ("stabilization.csv", stab), ("registration.csv", registration))}
    if controller is None:
        return files | {"cell.toml": toml, "README.md": readme}
    return files | {"README.md": (
        f"- `{folder}/`: the same ISO 9283 test re-run with compensated commands: the controller uses the model "
        f"`{folder}/controller.toml` (its inverse kinematics, TCP {tcp_name} and base frame; its own random stream, "
        f"seed [{seed}, 9283, 1]); score with `calib iso <SET> --recordings {folder}`; `calib identify` reports it "
        f"as the measured 'after'.\n")}
