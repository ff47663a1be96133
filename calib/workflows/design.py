"""``calib design``: the poses of the next measurement campaign, chosen for observability.

Glue between the files and :mod:`identification.design`. The cell comes from a measurement set (its
cell.toml; the frame, from cell.toml's when it gives one, and the targets the rows measure registered on them
with the nominal kinematics), from a MODEL with
``--cell`` (the model's robot with that cell's instrument and targets, the targets at the model's offsets
where it has them, a calibrated model.toml; the cell's frame, else the model's), or from a MODEL alone (the
virtual tracker of :mod:`calib.virtual_cell`, sigma 8 um + 0.4 um/m, with the model's targets and frame when it
has them, else the robot 3 m from the instrument, facing it, and targets T1..T3). A cell without a known frame
gets that default frame; design.json's ``targets_from`` says where each target's offset comes from.

Writes ``poses.csv`` (pose,q1..qN in the model's units, in travel order), ``design.json`` (the criteria of
the chosen poses, of a random set of the same size and, for a set, of the poses already measured) and
``design.png`` (the chosen target positions in the robot's base frame).

The design is of position measurements: a 6-DoF probe's orientations (a set's qw..qz columns, targets written
with 6 numbers) are not counted, which a warning says (on stderr and in design.json's ``warnings``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from calib import __version__
from calib.errors import FitError, InputError
from calib.frames import apply_transform, invert_transform, transform_from_xyz_rpy
from calib.measurements import Measurements, load_cell, load_set
from calib.pose_lists import poses_csv, read_task_poses
from calib.report.drawing import Drawers, render
from calib.result import json_text
from calib.robots.model import RobotModel
from calib.robots.model_file import load_model
from calib.tables import radians_hint
from calib.units import angle_factor
from calib.virtual_cell import DEFAULT_TARGETS, Tracker
from identification import candidates as cz
from identification import design as dz
from identification.identifiability import Identifiability, analyse
from identification.observability import criteria, marginal_information, task_variance
from identification.parameters import LEVELS, ParameterSet, free_mask, parameter_set
from identification.problem import Problem, State, gram_root
from identification.solver import identify
from identification.threads import one_blas_thread

#: Pose of the robot base in the default measurement frame: 3 m along the instrument's x axis, facing it.
DEFAULT_FRAME = transform_from_xyz_rpy(np.array([3.0, 0.0, 0.0]), np.array([0.0, 0.0, math.pi]))
N_TASK = 1000
PREDICTED_RMS = ("mm: RMS position error at the task poses from the parameter uncertainty of a calibration whose "
                 "rows' only error is the instrument's sigma (its own noise not included); the robot's repeatability "
                 "(shared by a pose's readings) and errors the model lacks add to that error: on virtual cells with "
                 "1-2e-5 rad of joint jitter the actual error was 1.1-2.6 times this figure (--repeatability-mm: "
                 "predicted_rms_with_repeatability_mm counts the repeatability)")
BASIS = ("O1..O5, D, A, E: the kinematic parameters, with the base frame and the targets marginalised (Schur "
         "complement of the information of every identifiable parameter); I: every identifiable parameter, "
         "through the task points as the instrument sees them")
#: ISO 9283's RP_l (mean + 3 S of the distances to the barycentre) of an isotropic normal error, in its sigma
#: per coordinate: 2 sqrt(2 / pi) + 3 sqrt(3 - 8 / pi) = 3.616
RP_PER_SIGMA = 2 * math.sqrt(2 / math.pi) + 3 * math.sqrt(3 - 8 / math.pi)
PREDICTED_WITH_REPEATABILITY = ("mm: as predicted_rms_mm, the rows' errors being the instrument's sigma and the "
                                "robot's repeatability (--repeatability-mm, ISO 9283 RP_l), taken as an isotropic "
                                "normal error a pose's targets share, RP_l / 3.616 per coordinate")


@dataclass(frozen=True, eq=False)
class Cell:
    """What a design needs of the measurement cell (SI): the model with its targets and measurement frame,
    the instrument's sigma ``a + b * distance`` (m, m/m), the source of the frame, where each target's offset
    comes from (target -> "registered" on the set's rows, "model" the (calibrated) model file's, "cell.toml" as
    written there, "default" the virtual tracker's T1..T3), the rows already measured, and what gives the probe an
    orientation the design does not count ("" when nothing does; see :func:`_orientations`)."""

    model: RobotModel
    sigma: float
    sigma_per_m: float
    frame: str
    targets_from: dict
    measured: Measurements | None = None
    orientations: str = ""


def _orientations(targets: dict, where: str, rows: Measurements | None = None) -> str:
    """What gives the probe an orientation, which the design (of position measurements) leaves out: the rows'
    quaternion columns, else the targets of ``where`` written with 6 numbers (position and rpy); "" if none."""
    if rows is not None and rows.quat is not None:
        return f"{rows.source} reads the probe's orientations (qw..qz)"
    six = [name for name, v in targets.items() if len(v) == 6]
    if not six:
        return ""
    return (f"{where} [targets] {', '.join(six)} {'has' if len(six) == 1 else 'have'} an orientation (6 numbers: a "
            f"6-DoF probe)")


#: the warning (on stderr, and in design.json's warnings) of a cell whose probe has an orientation
POSITIONS_ONLY = ("the design counts the probe's positions only, not its orientations: the criteria and predicted "
                  "figures are those of position measurements and the poses are chosen for them (the orientations a "
                  "calibration fits too can only add information)")


@dataclass(frozen=True, eq=False)
class Space:
    """The candidate poses and their information: q (n, dof), target positions (n, k, 3) in the measurement
    frame and their sigma (n, k) (m), blocks, the parameter set, the identifiable parameters, the candidate
    report."""

    q: np.ndarray
    xyz: np.ndarray
    sigma: np.ndarray
    blocks: dz.Blocks
    ps: ParameterSet
    ident: Identifiability
    state: State
    report: dict
    J_task: np.ndarray | None


def _cell_toml(path: Path) -> Path:
    if not path.exists():
        raise InputError(f"--cell {path}: no such file or folder")
    folder = path if path.is_dir() else path.parent
    if path.is_file() and path.name != "cell.toml":
        raise InputError(f"--cell {path}: expected a file named cell.toml or the folder holding it")
    return folder


def _register(model: RobotModel, meas: Measurements) -> tuple[RobotModel, float]:
    """(model, RMS m of the rows the fit kept): the frame and the targets' positions registered on measured rows
    with the nominal kinematics, as ``calib identify``'s registration-only fit (robust start, Levenberg-Marquardt,
    outlier rounds), from cell.toml's frame when it gives one (its closed-form start alone left a UR5 probe 370 mm
    from its placeholder 55.6 mm RMS off, against 1.41 fitted); a 6-DoF target keeps its rotation. FitError when
    the rows cannot register them (fewer coordinates than parameters)."""
    ps = parameter_set(model.chain, model.targets, 3)
    problem = Problem(model.chain, ps, meas.data(list(model.targets), orientations=False))
    x0, R0 = ps.nominal.copy(), np.eye(3)
    if model.measurement_to_base is not None:
        x0[ps.base] = np.concatenate([model.measurement_to_base[:3, 3], np.zeros(3)])
        R0 = model.measurement_to_base[:3, :3].copy()
    fit = identify(problem, State(x0, R0), free_mask(model.chain, ps, "registration"))
    kept = fit.weights > 0
    rms = float(np.sqrt(np.mean(np.sum((problem.predict(fit.state)[0] - meas.xyz)[kept] ** 2, axis=1))))
    targets = {t: np.concatenate([fit.state.target_vector(ps, i), model.targets[t][3:]])
               for i, t in enumerate(ps.targets)}
    return replace(model, measurement_to_base=fit.state.base_transform(ps), targets=targets), rms


def load_design_cell(source: str, cell: str | None = None) -> Cell:
    """The cell of ``calib design SOURCE [--cell CELL]`` (see the module docstring)."""
    path = Path(source)
    if path.is_dir():
        if cell:
            raise InputError(f"--cell: {source} is a measurement set with its own cell.toml; give --cell only "
                             f"with a MODEL")
        s = load_set(path, require_poses=False)
        model, frame, origin = s.model, "cell.toml [frames]", "cell.toml"
        if s.calibration is not None:  # the targets the rows measure (a validation-only one has no offset here)
            measured = replace(model, targets={t: model.targets[t] for t in s.targets})
            try:
                model, rms = _register(measured, s.calibration)
                frame, origin = (f"registered on the {len(s.calibration)} measured rows ({rms * 1e3:.4g} mm RMS "
                                 f"with the nominal kinematics)", "registered")
            except FitError as exc:
                if model.measurement_to_base is None:
                    raise InputError(f"{path}: the frame and targets cannot be registered on its "
                                     f"{len(s.calibration)} rows for the design ({exc}): give the frame in "
                                     f"cell.toml [frames], or measure more poses") from None
                model = measured
                frame = f"cell.toml [frames] ({len(s.calibration)} rows too few to register it)"
        if model.measurement_to_base is None:
            model, frame = replace(model, measurement_to_base=DEFAULT_FRAME), "default (3 m from the instrument)"
        return Cell(model, s.instrument.sigma, s.instrument.sigma_per_m, frame, {t: origin for t in model.targets},
                    s.calibration, _orientations(s.model.targets, str(path / "cell.toml"), s.calibration))
    model = load_model(source)
    own = model.measurement_to_base  # a calibrated model.toml's [frames]
    if cell:
        _, cmodel, inst, _, _ = load_cell(_cell_toml(Path(cell)))
        if not cmodel.chain.same_robot(model.chain):
            raise InputError(f"--cell {cell}: a cell of robot {cmodel.chain.name!r}, the design is for "
                             f"{model.chain.name!r}: its targets and frame belong to another robot")
        # the cell's targets, at the model's calibrated offsets where it has them (an imported cell.toml often
        # holds placeholders: a probe 370 mm from the flange designed for as if at the flange)
        targets = {k: model.targets.get(k, v) for k, v in cmodel.targets.items()}
        frame, T = (("cell.toml [frames]", cmodel.measurement_to_base) if cmodel.measurement_to_base is not None
                    else (f"{source} [frames]", own) if own is not None
                    else ("default (3 m from the instrument)", DEFAULT_FRAME))
        return Cell(replace(model, targets=targets, measurement_to_base=T), inst.sigma, inst.sigma_per_m, frame,
                    {k: "model" if k in model.targets else "cell.toml" for k in targets},
                    orientations=_orientations(cmodel.targets, f"--cell {cell}") or _orientations(targets, source))
    tr = Tracker()
    if model.targets:  # a calibrated model: its targets and frame
        return Cell(replace(model, measurement_to_base=DEFAULT_FRAME if own is None else own), tr.a, tr.b,
                    "default (3 m from the instrument)" if own is None else f"{source} [frames]",
                    {k: "model" for k in model.targets}, orientations=_orientations(model.targets, source))
    targets = {k: np.array(v, float) for k, v in DEFAULT_TARGETS.items()}
    return Cell(replace(model, targets=targets, measurement_to_base=DEFAULT_FRAME, compliance={}), tr.a, tr.b,
                "default (3 m from the instrument)", {k: "default" for k in targets})


def _tau(model: RobotModel, q: np.ndarray, level: str) -> np.ndarray | None:
    if level != "compliance":
        return None
    from calib.robots.compliance import has_mass_model

    if not has_mass_model(model):
        raise InputError("--level compliance needs a mass model (mass, com per joint in the robot model file, or a URDF with inertials)")
    from calib.robots.compliance import gravity_torques

    return gravity_torques(model, q)


def design_space(cell: Cell, level: str, ws: cz.Workspace, n_candidates: int, seed: int,
                 task_q: np.ndarray | None) -> Space:
    """Candidates, their scaled Jacobian blocks on the parameters the candidates identify, and the task Jacobian."""
    model = cell.model
    q, report = cz.candidate_poses(model, ws, n_candidates, seed)
    ps = parameter_set(model.chain, model.targets, 3)
    x = ps.nominal.copy()
    x[ps.base] = np.concatenate([model.measurement_to_base[:3, 3], np.zeros(3)])
    state = State(x, model.measurement_to_base[:3, :3].copy())
    xyz, Jw = dz.pose_rows(model.chain, ps, state, q, _tau(model, q, level))
    sigma = cell.sigma + cell.sigma_per_m * np.linalg.norm(xyz, axis=2)  # (n, k)
    Jw /= np.repeat(sigma, 3, axis=1)[:, :, None]  # in place: the rows weighted (the largest array held)
    # the analysis sees J only through J^T J: a root R (p, p) of it is an equivalent, smaller J
    flat = Jw.reshape(-1, ps.size)
    R = gram_root(flat.T @ flat)
    ident = analyse(R, ps.scale, ps.names, free_mask(model.chain, ps, level), ps.is_frame())
    est = ident.estimated
    keep = ~ps.is_frame()[est]
    if not keep.any():  # registration level: the frames and targets are all there is
        keep = np.ones(len(est), bool)
    J_task = None
    if task_q is not None:
        _, Jt = dz.pose_rows(model.chain, ps, state, task_q, _tau(model, task_q, level))
        J_task = (Jt * ps.scale)[:, :, est].reshape(-1, len(est))
    blocks = dz.Blocks(Jw[:, :, est] * ps.scale[est], keep, None if J_task is None else dz.task_factor(J_task))
    return Space(q, xyz, sigma, blocks, ps, ident, state, report, J_task)


def _workspace_json(ws: cz.Workspace) -> dict:
    """The candidate tests (SI; the cone in degrees; unbounded box sides as null)."""
    out = {f.name: getattr(ws, f.name) for f in fields(ws) if f.name not in ("acceptance", "collision")}
    if ws.collision is not None:
        out["collision"] = {"urdf": str(ws.collision.source), "margin_m": ws.collision.margin,
                            "pairs": ws.collision.pairs}
    for k in ("box_min", "box_max"):
        out[k] = [x if math.isfinite(x) else None for x in out[k]]
    return out | {"axis": list(ws.axis), "acceptance_deg": round(math.degrees(ws.acceptance), 9)}


def _finite(d: dict) -> dict:
    return {k: (v if math.isfinite(v) else None) for k, v in d.items()}


def design_criteria(space: Space, M: np.ndarray, m: int, Q: np.ndarray | None = None, shared: float = 0.0) -> dict:
    """Every criterion of information M (p, p) from m rows; I in mm^2 and the predicted RMS error in mm; with
    an error of ``shared`` (m per coordinate) each pose's rows share, of information Q (p, p)
    (:func:`identification.design.shared_information`), that error too."""
    c = criteria(M, space.blocks.keep, m, space.J_task)
    if "I" in c:
        c["I"] *= 1e6
        c["predicted_rms_mm"] = math.sqrt(c["I"])
        if shared > 0:
            c["predicted_rms_with_repeatability_mm"] = math.sqrt(task_variance(M, space.J_task, Q, shared)) * 1e3
    return _finite(c)


def _poorly_determined(space: Space, M: np.ndarray, Q: np.ndarray | None = None, shared: float = 0.0) -> list[dict]:
    """The parameters of interest whose 1-sigma the information M (p, p) (scaled: a column is a parameter's
    effect per unit of its scale, 1 mm, 1 mrad, 1e-5 rad/(N m)) leaves beyond one unit of that scale: [{name, std,
    unit}] in mm, mrad or rad/(N m); with an error of ``shared`` (m per coordinate) each pose's rows share, of
    information Q (p, p), the covariance ``M^-1 + shared^2 M^-1 Q M^-1`` (as the predicted error counts it)."""
    ps, est, keep = space.ps, space.ident.estimated, space.blocks.keep
    if Q is not None and shared > 0:  # the parameters' block of the full covariance: the marginal's inverse
        C = np.linalg.pinv(M, hermitian=True)
        var = np.diag(C + shared ** 2 * C @ Q @ C)[keep]
    else:
        var = np.diag(np.linalg.pinv(marginal_information(M, keep), hermitian=True))
    std = np.sqrt(np.clip(var, 0.0, None))
    shown = {"m": (1e3, "mm"), "rad": (1e3, "mrad")}
    out = []
    for i, s in zip(est[keep], std):
        if s > 1.0:
            f, unit = shown.get(ps.units[i], (1.0, ps.units[i]))
            out.append({"name": ps.names[i], "std": float(s * ps.scale[i] * f), "unit": unit})
    return out


def _least_seen(space: Space, M: np.ndarray, most: int = 3) -> str:
    """The parameters of interest the information M (p, p) sees least: the largest components of the
    eigenvector of its marginal information's smallest eigenvalue (sweep 24F: at the compliance level, j6.k)."""
    keep = space.blocks.keep
    v = np.linalg.eigh(marginal_information(M, keep))[1][:, 0]
    names = [space.ps.names[i] for i in space.ident.estimated[keep]]
    top = np.argsort(-np.abs(v), kind="stable")[:most]
    return ", ".join(names[k] for k in top if abs(v[k]) >= 0.3 * np.abs(v).max())


def pose_set_information(space: Space, index: np.ndarray) -> np.ndarray:
    """Q (p, p) of the candidates ``index``: the information of an error their targets share at each pose."""
    J, k = space.blocks.J[index], space.sigma.shape[1]
    return dz.shared_information(J.reshape(-1, 3, J.shape[2]), space.sigma[index].ravel(),
                                 np.repeat(np.arange(len(index)), k))


def measured_information(space: Space, cell: Cell) -> tuple[np.ndarray, int, np.ndarray]:
    """(M (p, p), rows, Q (p, p)) of the rows already measured, on the design's parameters: their positions (the
    design is of position measurements; a 6-DoF probe's orientations are left out), one reading of each target
    at each pose (repeated readings share the robot's error at the pose, which they do not average out: counted
    as independent, a UR5 set of 27 poses read 5 times each looked better than a design of 20); Q the
    information of an error each pose's rows share (:func:`pose_set_information`)."""
    meas, model, ps = cell.measured, cell.model, space.ps
    _, first = np.unique(np.stack([meas.pose.astype(str), meas.target.astype(str)], axis=1), axis=0,
                         return_index=True)
    keep = np.zeros(len(meas), bool)
    keep[first] = True
    data = meas.subset(keep).data(list(model.targets), orientations=False)
    _, J = Problem(model.chain, ps, data).residuals_and_jacobian(space.state)
    Js = (J * ps.scale)[:, space.ident.estimated]
    pose = np.unique(meas.pose[keep].astype(str), return_inverse=True)[1].ravel()
    Q = dz.shared_information(Js.reshape(-1, 3, Js.shape[1]), data.sigma, pose)
    return Js.T @ Js, len(Js), Q


@dataclass(frozen=True, eq=False)
class Design:
    """A designed pose set: ``result`` (the design.json content), the chosen poses ``q`` (n, dof) (rad / m,
    in travel order), their indices ``order`` among the candidates of ``space``, and the cell's model."""

    result: dict
    q: np.ndarray
    order: np.ndarray
    space: Space
    model: RobotModel


def _whole(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _check_arguments(n, n_candidates, seed, level, acceptance_deg, repeatability_mm) -> None:
    """InputError for the arguments of :func:`design` the command's parser checks (sweep 22B: the Python API took
    n=True for one pose, an acceptance of 200 deg, a repeatability of nan without a word, and raised raw
    TypeErrors for others)."""
    for name, v, low in (("n", n, 1), ("n_candidates", n_candidates, 1), ("seed", seed, 0)):
        if not _whole(v) or v < low:
            raise InputError(f"{name}: expected a whole number >= {low}, got {v!r}")
    if level not in LEVELS:
        raise InputError(f"level: unknown level {level!r}; one of {', '.join(LEVELS)}")
    if not isinstance(acceptance_deg, (int, float)) or not 0 < acceptance_deg <= 90:
        raise InputError(f"acceptance_deg: expected a half-angle > 0 and <= 90 deg, got {acceptance_deg!r}")
    if repeatability_mm is not None and not (isinstance(repeatability_mm, (int, float))
                                             and 0 < repeatability_mm <= 100):
        raise InputError(f"repeatability_mm: expected a number > 0 and <= 100 (mm), or None, got {repeatability_mm!r}")


@one_blas_thread
def design(source: str, n: int, criterion: str = "D", method: str = "exchange", n_candidates: int = 10000,
           cell_path: str | None = None, seed: int = 0, level: str = "geometric", task_poses: str | None = None,
           acceptance_deg: float = 30.0, command: str = "", collision: str | None = None,
           collision_margin_mm: float = 10.0, collision_packages=(), workspace: dict | None = None,
           repeatability_mm: float | None = None) -> Design:
    """Design n poses for ``source`` (a model name or file, or a measurement set; see :func:`load_design_cell`).

    criterion, method: :mod:`identification.design`; n_candidates: measurable candidates drawn; seed:
    candidates, task poses and the random baseline; level: the error model to identify; task_poses: CSV
    ``pose,q1..qN`` for the I criterion (default 1000 random poses within the limits); acceptance_deg: the
    SMR's cone half-angle (deg); collision: a URDF whose collision geometry rejects self-colliding candidates
    (clearance ``collision_margin_mm``, mm); workspace: other fields of
    :class:`identification.candidates.Workspace` (SI); repeatability_mm: the robot's ISO 9283 RP_l (mm), for
    the predicted error with it (``predicted_rms_with_repeatability_mm``; the choice of poses is the same).
    """
    _check_arguments(n, n_candidates, seed, level, acceptance_deg, repeatability_mm)
    dz.check_choice(criterion, method)
    if n_candidates < n:
        raise InputError(f"--candidates {n_candidates}: fewer than the {n} poses asked for")
    t0 = time.perf_counter()
    cell = load_design_cell(source, cell_path)
    model = cell.model
    self_collision = None
    if collision:
        from calib.robots.urdf import load_self_collision

        names = [j.name for j in model.chain.joints]
        self_collision = load_self_collision(collision, names, collision_margin_mm * 1e-3, collision_packages,
                                             [not r for r in model.chain.is_revolute], model.chain)
    ws = cz.Workspace(acceptance=math.radians(acceptance_deg), collision=self_collision, **(workspace or {}))
    warnings = [f"{cell.orientations}: {POSITIONS_ONLY}"] if cell.orientations else []
    if task_poses:
        task_q, task_src = read_task_poses(Path(task_poses), model), str(task_poses)
        if hint := radians_hint(task_q, model.chain, angle_factor(model.angle_unit, "model units"),
                                unit="the model's angle unit"):
            warnings.append(f"{task_poses}: {hint}")
    else:
        lo, hi = cz.joint_box(model.chain)
        task_q = np.random.default_rng([seed, 1]).uniform(lo, hi, size=(N_TASK, model.chain.dof))
        task_src = f"{N_TASK} random poses within the joint limits (seed {seed})"
    space = design_space(cell, level, ws, n_candidates, seed, task_q)
    rows_per_pose, rank = space.blocks.J.shape[1], len(space.ident.estimated)
    if n * rows_per_pose <= rank:
        need = rank // rows_per_pose + 1
        raise InputError(f"--poses {n}: {n} pose{'s' if n > 1 else ''} measure{'' if n > 1 else 's'} "
                         f"{n * rows_per_pose} coordinates for {rank} identifiable parameters: at least {need} poses "
                         f"are needed")
    sel = dz.select(space.blocks, n, criterion, method, seed)
    rand = dz.random_design(space.blocks, n, criterion, seed)
    order = sel.index[dz.travel_order(space.q[sel.index])]
    blocks, r = space.blocks, space.blocks.J.shape[1]
    ps, est = space.ps, space.ident.estimated
    shared = 0.0 if not repeatability_mm else repeatability_mm * 1e-3 / RP_PER_SIGMA
    shared_of = (lambda index: pose_set_information(space, index) if shared else None)  # noqa: E731 - when asked
    chosen = design_criteria(space, blocks.information(sel.index), n * r, shared_of(sel.index), shared)
    if not chosen.get("D"):  # singular: enough coordinates in number, not in what they see
        every = blocks.information(np.arange(blocks.n))
        if not design_criteria(space, every, blocks.n * r).get("D"):  # sweep 24K: a wrist the URDF hardly loads
            raise InputError(f"--level {level}: even all {blocks.n} candidates leave the information of the "
                             f"{int(blocks.keep.sum())} parameters of interest singular (to the numerical precision "
                             f"of its eigenvalues): {_least_seen(space, every)} is seen by no pose set, more poses "
                             f"will not help; design at a level without it (a fit estimates it, poorly determined)")
        raise InputError(f"--poses {n}: the best {n} poses found leave the information of the "
                         f"{int(blocks.keep.sum())} parameters of interest singular (so few poses do not separate "
                         f"every parameter; the least seen: {_least_seen(space, blocks.information(sel.index))}): "
                         f"more poses are needed, or a level without those")
    result = {
        "robot": model.chain.name, "source": str(source), "level": level, "criterion": criterion, "method": method,
        "n_poses": n, "seed": seed, "frame": cell.frame,
        "targets_from": cell.targets_from,
        "instrument": {"sigma_mm": cell.sigma * 1e3, "sigma_per_m_mm": cell.sigma_per_m * 1e3},
        "candidates": {"n": blocks.n, "drawn": space.report["drawn"], "rejected": space.report["rejected"],
                       "workspace": _workspace_json(ws)},
        "parameters": {"of_interest": [ps.names[i] for i in est[blocks.keep]],
                       "marginalised": [ps.names[i] for i in est[~blocks.keep]],
                       "unidentifiable": [{"name": ps.names[i], "reason": why}
                                          for i, why in space.ident.unidentifiable]},
        "criteria_basis": BASIS,
        "task_poses": task_src,
        "chosen": chosen,
        "random": design_criteria(space, blocks.information(rand.index), n * r, shared_of(rand.index), shared),
    }
    # sweep 24F: at the offsets level D chose poses 1.6x better by D and 1.35x worse in RMS than random ones
    rms_random, rms_chosen = result["random"].get("predicted_rms_mm"), chosen.get("predicted_rms_mm")
    if criterion != "I" and None not in (rms_random, rms_chosen) and rms_chosen > rms_random:
        warnings.append(f"the chosen poses predict {rms_chosen:.4g} mm RMS, random ones {rms_random:.4g} mm: "
                        f"criterion {criterion} weighs the parameters of interest, not the frame and targets, which "
                        f"carry much of the error here (--criterion I chooses for the predicted error)")
    poor = _poorly_determined(space, blocks.information(sel.index), shared_of(sel.index), shared)
    result["parameters"]["poorly_determined"] = poor
    if poor:  # sweep 22B: a compliance design "of interest" j6.k at a 1-sigma of 0.1 rad/(N m), without a word
        warnings.append("at the chosen poses these parameters of interest would be poorly determined (1-sigma "
                        "beyond 1 mm, 1 mrad, 1e-5 rad/(N m)): " + ", ".join(f"{p['name']} +- {p['std']:.3g} "
                                                                           f"{p['unit']}" for p in poor))
    if shared:
        result["repeatability"] = {"RP_l_mm": repeatability_mm, "sigma_mm": shared * 1e3}
    if sel.bound is not None:
        p = int(blocks.keep.sum())
        value = dz.criterion_value(sel.bound, criterion, p, n * r)
        result["relaxation_bound"] = _finite({criterion: value * (1e6 if criterion == "I" else 1.0)})
    if cell.measured is not None:
        M, m, Q = measured_information(space, cell)
        result["measured"] = {"n_poses": len(set(cell.measured.pose)), "n_rows": int(len(cell.measured)),
                              "n_rows_used": int(m // 3)} | design_criteria(space, M, m, Q, shared)
    result["units"] = {"O1..O5": "singular values of the scaled Jacobian of the parameters of interest, the frame "
                                 "and targets marginalised (rows / sigma, columns x 1 mm, 1 mrad or 1e-5 rad/(N m)); "
                                 "O1 divided by sqrt(rows)",
                       "D, E": "eigenvalues of the marginal information (same scaling)", "A": "its inverse",
                       "I": "mm^2", "predicted_rms_mm": PREDICTED_RMS}
    if shared:
        result["units"]["predicted_rms_with_repeatability_mm"] = PREDICTED_WITH_REPEATABILITY
    if level in ("registration", "offsets"):  # sweep 22B: at offsets 0.014 mm predicted, 1.27 mm reached
        warnings.append(f"at level {level} the predicted figures take the parameters it leaves out (link lengths, "
                        f"twists) as exact: a robot's errors in them, about 1 mm, are not in the figures, a lower "
                        f"bound of the accuracy reached")
    result["warnings"] = warnings
    result["provenance"] = {"version": __version__, "command": command, "seconds": round(time.perf_counter() - t0, 3)}
    return Design(result, space.q[order], order, space, model)


def design_files(d: Design, drawers: Drawers | None = None) -> dict:
    """The design folder's files: poses.csv, design.json, design.png (the candidates' and the chosen poses'
    target positions in the base frame, drawn by ``drawers`` when given, see :mod:`calib.report.drawing`)."""
    T_bm = invert_transform(d.model.measurement_to_base)
    base_points = apply_transform(T_bm, d.space.xyz.reshape(-1, 3)).reshape(d.space.xyz.shape)
    tracker = apply_transform(T_bm, np.zeros((1, 3)))[0]
    job = ("design_views", (base_points, d.order, tracker, list(d.model.targets)))
    return {"poses.csv": poses_csv(d.q, d.model), "design.json": json_text(d.result),
            "design.png": render({"design": job}, drawers)["design"]}
