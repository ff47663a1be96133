"""Measurement sets: read, validate and convert to SI (the only place that knows the set's file formats).

A set is a folder with ``cell.toml`` (what was measured and how), ``poses.csv`` (or ``poses.xlsx``),
optionally ``validation.csv`` and ``iso/``. Every violation raises :class:`~calib.errors.InputError` naming the
file, the row (1-based, header = row 1) or key, and the problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.frames import (apply_transform, left_out_misses, quat_to_matrix, register_points,
                          registration_rotation_sigmas)
from calib.inputs import Table, closest, present, read_toml, vector
from calib.robots.model import RobotModel
from calib.robots.model_file import (chain_from_urdf_spec, load_model, read_pose, read_targets, read_units,
                                     resolve_model_path)
from calib.tables import (MAX_DISTANCE, MAX_JOINT, check_limits, check_pose_joints, check_unique, degrees_hint,
                          numeric_column, positions, radians_hint, read_joints, read_table, require_columns,
                          text_column)
from calib.units import ANGLE, LENGTH, joint_factors
from identification.parameters import parameter_set
from identification.problem import Data

REQUIRED = ("pose", "target", "x", "y", "z")
QUATERNION = ("qw", "qx", "qy", "qz")
DEFAULT_ANGLE_SIGMA = 1e-4  # rad, 6-DoF probe orientation when [instrument] angle_sigma is absent


@dataclass(frozen=True, eq=False)
class Measurements:
    """Rows of one measurement file, SI units (m, rad, s).

    pose, target: (m,) labels; q: (m, dof) controller joint values; xyz: (m, 3) measured target positions in
    the measurement frame; quat: (m, 4) measured probe orientations [w, x, y, z] or None; t: (m,) s or None;
    sigma: (m,) 1-sigma coordinate uncertainty, m; row: (m,) 1-based row numbers in ``source``.
    """

    source: Path
    pose: np.ndarray
    target: np.ndarray
    q: np.ndarray
    xyz: np.ndarray
    sigma: np.ndarray
    row: np.ndarray
    quat: np.ndarray | None = None
    t: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pose)

    def subset(self, mask) -> Measurements:
        """The rows selected by a boolean mask or an index array."""
        pick = lambda a: None if a is None else a[mask]
        return Measurements(self.source, self.pose[mask], self.target[mask], self.q[mask], self.xyz[mask],
                            self.sigma[mask], self.row[mask], pick(self.quat), pick(self.t))

    def data(self, targets, angle_sigma: float = DEFAULT_ANGLE_SIGMA, tau: np.ndarray | None = None,
             orientations: bool = True) -> Data:
        """The rows as identification data: targets indexed in the order ``targets`` (names), orientations
        from the quaternions (unless ``orientations`` is False: positions only, as a position-target parameter
        set needs), angle sigma (rad), gravity torques tau (m, dof) N m or None."""
        R = None if self.quat is None or not orientations else quat_to_matrix(self.quat)
        return Data.from_rows(self.q, self.xyz, self.sigma, self.target, list(targets), tau, R, angle_sigma)


@dataclass(frozen=True, eq=False)
class Instrument:
    """The measuring instrument: 1-sigma coordinate uncertainty ``sigma + sigma_per_m * distance`` (m, m/m)."""

    kind: str
    sigma: float
    sigma_per_m: float = 0.0
    angle_sigma: float | None = None  # rad, 6-DoF probes

    def coordinate_sigma(self, xyz) -> np.ndarray:
        """(m,) sigma (m) of points (m, 3) in the measurement frame (instrument at its origin)."""
        return self.sigma + self.sigma_per_m * np.linalg.norm(np.asarray(xyz), axis=-1)


@dataclass(frozen=True)
class Prior:
    """A Gaussian prior on one parameter (SI): mean None for the nominal value."""

    name: str
    mean: float | None
    sigma: float


@dataclass(frozen=True, eq=False)
class MeasurementSet:
    """A loaded set: nominal model (with the cell's targets and frames), instrument, rows, raw cell table,
    the priors and bounds of cell.toml (SI, by parameter name; bounds: name -> (lower, upper))."""

    path: Path
    model: RobotModel
    instrument: Instrument
    calibration: Measurements | None
    validation: Measurements | None
    cell: dict
    length_unit: str
    angle_unit: str
    warnings: list[str] = field(default_factory=list)
    priors: tuple[Prior, ...] = ()
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    validation_frame: str = "same"  # [validation] frame: "same" instrument frame, or "refit" on the rows
    validation_targets: str = "same"  # [validation] targets: "same" offsets, or "refit" on the rows

    @property
    def targets(self) -> list[str]:
        """The targets the calibration rows measure, in cell.toml's order."""
        seen = set(self.calibration.target) if self.calibration is not None else set()
        return [t for t in self.model.targets if t in seen]

    @property
    def inputs(self) -> tuple[Path, ...]:
        """The files and folders the set is read from (what no output may replace): cell.toml, the rows, the
        ISO recordings, the robot model file."""
        out = [self.path / "cell.toml"]
        out += [m.source for m in (self.calibration, self.validation) if m is not None]
        out += [self.path / d for d in ("iso", "iso_compensated") if (self.path / d).is_dir()]
        return tuple(out + [f for f in self.model.files if f not in out])

    @property
    def angle_sigma(self) -> float:
        """Orientation sigma (rad) of 6-DoF rows: [instrument] angle_sigma, else the default 1e-4 rad."""
        return self.instrument.angle_sigma or DEFAULT_ANGLE_SIGMA

    @property
    def L(self) -> float:
        return LENGTH[self.length_unit]

    @property
    def A(self) -> float:
        return ANGLE[self.angle_unit]


#: [validation] frame / targets: "same" as the calibration (a same-session hold-out) or "refit" on the
#: validation rows with the calibrated kinematics held fixed (another day, another world frame or instrument).
VALIDATION_CHOICES = ("same", "refit")

#: The sections of cell.toml and their keys.
CELL_SECTIONS = {
    "robot": ("model", "base_link", "tip_link", "joints", "name", "limit_margin"),
    "units": ("length", "angle"),
    "instrument": ("kind", "sigma", "sigma_per_m", "angle_sigma"),
    "targets": None,  # target names
    "frames": ("measurement_to_base",),
    "validation": ("frame", "targets"),
    "priors": None,  # parameter names
    "bounds": None,
    "iso": ("frame", "distance_pairs", "path_points", "bands", "settle_window", "path_speed", "tcp"),
}
MAX_SIGMA = 0.1  # m: a coordinate uncertainty beyond 10 cm is not a calibration instrument
MIN_SIGMA = 1e-9  # m, and rad for angle_sigma: below 1 nm no instrument measures, and weights of 1e300 break the
# arithmetic (sigma = 1e-300: an eigen-decomposition that did not converge, a traceback)
MAX_SIGMA_PER_M = 0.01  # m/m
MAX_ANGLE_SIGMA = 0.1  # rad


def _copied_readings(pose: np.ndarray, xyz: np.ndarray, row: np.ndarray) -> str | None:
    """The first pose whose readings repeat another pose's to the last digit (no instrument reads two poses, or
    one pose twice, to the last digit: a block copied in the file), else the rows that repeat an earlier row of
    their own pose (a row written twice), described with their file row numbers ``row`` (m,); None when there is
    none."""
    _, first, group = np.unique(xyz, axis=0, return_index=True, return_inverse=True)
    source = pose[first[group.ravel()]]  # each row's pose of the first reading of its numbers
    copied = np.flatnonzero(pose != source)  # rows reading what an earlier pose read
    if not copied.size:
        again = np.flatnonzero(np.arange(len(pose)) != first[group.ravel()])  # a reading of its own pose again
        if not again.size:
            return None
        k = again[0]
        return (f"{len(again)} row{'s' if len(again) > 1 else ''} repeat{'' if len(again) > 1 else 's'} an earlier "
                f"row of {'their' if len(again) > 1 else 'its'} pose to the last digit (first: pose {str(pose[k])!r}, "
                f"row {row[k]} repeats row {row[first[group.ravel()][k]]}): a row written twice, counted twice in "
                f"the fit?")
    p, src = pose[copied[0]], source[copied[0]]
    n = int(np.sum((pose[copied] == p) & (source[copied] == src)))
    return (f"{n} readings of pose {str(p)!r} repeat those of pose {str(src)!r} to the last digit: a copied "
            f"block, not a measurement of that pose?")


def read_measurements(path: Path, model: RobotModel, L: float, A: float, instrument: Instrument,
                      limit_margin: float = 0.0, warnings: list | None = None) -> Measurements:
    """Read and validate one poses/validation file against the model (SI result). Columns it does not read are
    ignored; one whose name is close to a column it reads (``sigam``) is named in ``warnings``."""
    header, rows = read_table(path)
    require_columns(path, header, REQUIRED)
    known = [*REQUIRED, *(f"q{k + 1}" for k in range(model.chain.dof)), *QUATERNION, "t", "sigma"]
    for name in header if warnings is not None else ():
        if name not in known and (hint := closest(name, known)):
            warnings.append(f"{path}: column {name!r} is not read{hint}")
    if not rows:
        raise InputError(f"{path}: no data rows")
    pose = text_column(path, header, rows, "pose").astype(str)
    target = text_column(path, header, rows, "target").astype(str)
    rownum = np.arange(2, len(rows) + 2)
    if (unknown := np.flatnonzero(~np.isin(target, list(model.targets)))).size:
        i = unknown[0]
        raise InputError(f"{path}: row {i + 2}, column 'target': {str(target[i])!r} is not a key of [targets] in "
                         f"cell.toml ({', '.join(model.targets) or 'none defined'})")
    q = read_joints(path, header, rows, model.chain, L, A, margin=None)
    if (bad := np.argwhere(np.abs(q) > MAX_JOINT)).size:
        i, k = bad[0]
        raise InputError(f"{path}: row {i + 2}, column 'q{k + 1}': {q[i, k] / joint_factors(model.chain, L, A)[k]:.6g} "
                         f"is far outside the joint limits: not a joint reading (beyond {MAX_JOINT:g} rad / m)"
                         f"{degrees_hint(q, model.chain, A)}")
    xyz = positions(path, header, rows, ("x", "y", "z"), L, "the instrument", "not a measurement in [units] length")
    check_pose_joints(path, pose, q)
    check_limits(path, q, rownum, model.chain, L, A, limit_margin, "[robot] limit_margin")
    if warnings is not None and (hint := radians_hint(q, model.chain, A)):
        warnings.append(f"{path}: {hint}")
    if warnings is not None and (copied := _copied_readings(pose, xyz, rownum)):
        warnings.append(f"{path}: {copied}")
    quat = None
    if any(c in header for c in QUATERNION):
        require_columns(path, header, QUATERNION)
        quat = np.column_stack([numeric_column(path, header, rows, c) for c in QUATERNION])
        norms = np.linalg.norm(quat, axis=1)
        if (bad := np.nonzero(np.abs(norms - 1) > 1e-3)[0]).size:
            raise InputError(f"{path}: row {bad[0] + 2}: quaternion qw,qx,qy,qz has norm {norms[bad[0]]:.6g}, not 1")
        quat = quat / norms[:, None]
    t = numeric_column(path, header, rows, "t") if "t" in header else None
    if "sigma" in header:
        sigma = numeric_column(path, header, rows, "sigma") * L
        if (bad := np.nonzero((sigma < MIN_SIGMA) | (sigma > MAX_SIGMA))[0]).size:
            raise InputError(f"{path}: row {bad[0] + 2}, column 'sigma': expected a number >= {MIN_SIGMA / L:g} "
                             f"({MIN_SIGMA * 1e9:g} nm) and <= {MAX_SIGMA / L:g} ({MAX_SIGMA * 1e3:g} mm), got "
                             f"{sigma[bad[0]] / L:g}")
    else:
        sigma = instrument.coordinate_sigma(xyz)
    return Measurements(path, pose, target, q, xyz, sigma, rownum, quat, t)


def check_length_unit(meas: Measurements, model: RobotModel, unit: str) -> None:
    """A length unit that does not fit the data: measured spread far larger or smaller than the robot's reach."""
    if len(meas) < 4:
        return
    reach = model.chain.reach
    # the targets are in the cell's (possibly wrong) unit: cap them so that they cannot hide the mismatch
    reach += min(max((np.linalg.norm(v[:3]) for v in model.targets.values()), default=0.0), reach)
    spread = np.max(np.linalg.norm(meas.xyz - meas.xyz.mean(axis=0), axis=1))
    ratio = spread / max(reach, 1e-9)
    if ratio > 20 and unit == "m":
        raise InputError(f"{meas.source}: measured positions spread {spread:.4g} m, far beyond the robot's reach "
                         f"({reach:.3g} m): the length unit in cell.toml [units] looks wrong; try length = \"mm\"")
    if ratio < 0.005 and unit == "mm":
        raise InputError(f"{meas.source}: measured positions spread only {spread * 1e3:.4g} mm for a robot reaching "
                         f"{reach * 1e3:.4g} mm: the length unit in cell.toml [units] looks wrong; try length = \"m\"")


def _robot_model(robot: Table, cell_path: Path) -> RobotModel:
    spec = robot.string("model")
    path = resolve_model_path(spec, cell_path.parent, where=robot.key("model"))
    if path.suffix == ".urdf":
        # path is resolved already (relative to cell.toml): joined to the folder again, a relative set path
        # would name the folder twice
        chain, info = chain_from_urdf_spec({**robot.d, "path": str(path.resolve())}, cell_path.parent, robot.where)
        return RobotModel(chain=chain, urdf=info)
    for key in ("base_link", "tip_link", "joints"):
        if key in robot:
            raise InputError(f"{robot.key(key)}: only for a URDF model ({spec!r} is a .toml model file)")
    return load_model(path)


def _instrument(inst: Table, L: float, A: float) -> Instrument:
    if "sigma" not in inst:
        raise InputError(f"{inst.where}: missing key 'sigma' (1-sigma coordinate uncertainty in [units].length)")
    angle = inst.number("angle_sigma", 0.0, MIN_SIGMA / A, MAX_ANGLE_SIGMA / A) if "angle_sigma" in inst else None
    return Instrument(kind=inst.string("kind", "unknown"), sigma=inst.number("sigma", None, MIN_SIGMA / L,
                                                                          MAX_SIGMA / L) * L,
                      sigma_per_m=inst.number("sigma_per_m", 0.0, 0.0, MAX_SIGMA_PER_M / L) * L,
                      angle_sigma=None if angle is None else angle * A)


def _frame(frames: Table, L: float, A: float) -> np.ndarray | None:
    mtb = frames.get("measurement_to_base", "estimate")
    if mtb == "estimate":
        return None
    if not isinstance(mtb, dict):
        raise InputError(f"{frames.key('measurement_to_base')}: expected \"estimate\" or "
                         f"{{xyz = [...], rpy = [...]}}, got {mtb!r}")
    T = read_pose(mtb, L, A, frames.key("measurement_to_base"))
    if np.linalg.norm(T[:3, 3]) > MAX_DISTANCE:
        raise InputError(f"{frames.key('measurement_to_base')}: the base is more than {MAX_DISTANCE:g} m from the "
                         f"instrument")
    return T


def load_cell(path) -> tuple[dict, RobotModel, Instrument, str, str]:
    """Read ``cell.toml`` of a set: (raw table, nominal model with the cell's targets/frames, instrument, units).

    Strict: an unknown section or key is an error naming the closest valid one; [robot], [units] (length and
    angle) and [instrument] (sigma) are required; [frames] defaults to ``measurement_to_base = "estimate"``.
    """
    set_dir = Path(path)
    if not set_dir.is_dir():
        raise InputError(f"{set_dir}: not a measurement-set folder")
    cell_path = set_dir / "cell.toml"
    cell = read_toml(cell_path)
    top = Table(cell, str(cell_path), tuple(CELL_SECTIONS))
    sections = {name: top.table(name, known) for name, known in CELL_SECTIONS.items()}
    for name in ("robot", "instrument"):
        if name not in cell:
            raise InputError(f"{cell_path}: missing table [{name}]")
    lu, au, L, A = read_units(cell, str(cell_path), required=True)
    model = _robot_model(sections["robot"], cell_path)
    targets = read_targets(sections["targets"].d, L, A, str(cell_path)) or model.targets
    T = _frame(sections["frames"], L, A)
    model = replace(model, targets=targets, measurement_to_base=T if T is not None else model.measurement_to_base,
                    length_unit=lu, angle_unit=au)
    return cell, model, _instrument(sections["instrument"], L, A), lu, au


def load_set(path, require_poses: bool = True) -> MeasurementSet:
    """Load and validate a whole measurement set (see the module docstring)."""
    set_dir = Path(path)
    cell, model, instrument, lu, au = load_cell(set_dir)
    L, A = LENGTH[lu], ANGLE[au]
    poses_path = set_dir / "poses.csv"
    if present(set_dir / "poses.xlsx"):
        if present(poses_path):
            raise InputError(f"{set_dir}: both poses.csv and poses.xlsx: which are the calibration rows? keep one")
        poses_path = set_dir / "poses.xlsx"
    if "iso" in cell:  # checked with the rest of cell.toml, whatever the command (not only by calib iso)
        from calib.iso.recordings import options  # it reads cell.toml with this module

        options(cell, set_dir / "cell.toml", L, model)
    robot = Table(cell["robot"], f"{set_dir / 'cell.toml'} [robot]")
    margin = robot.number("limit_margin", 0.0, 0.0, 1e3)
    for folder in ("iso", "iso_compensated"):
        if (set_dir / folder).exists() and not (set_dir / folder).is_dir():
            raise InputError(f"{set_dir / folder}: a file; the ISO 9283 recordings are a folder of that name "
                             f"(commanded.csv, pose.csv, ...)")
    warnings = []
    calibration = None
    if present(poses_path) or require_poses:
        if not model.targets:
            raise InputError(f"{set_dir / 'cell.toml'}: no [targets] defined")
        calibration = read_measurements(poses_path, model, L, A, instrument, margin, warnings)
        check_length_unit(calibration, model, lu)
    validation = None
    if present(set_dir / "validation.csv"):
        validation = read_measurements(set_dir / "validation.csv", model, L, A, instrument, margin, warnings)
    priors, bounds = (), {}
    if calibration is not None:
        seen = set(calibration.target)
        unused = sorted(set(model.targets) - seen - set(() if validation is None else validation.target))
        if unused:
            warnings.append(f"targets defined in cell.toml but never measured: {', '.join(unused)}")
        measured = [t for t in model.targets if t in seen]
        ps = parameter_set(model.chain, {t: model.targets[t] for t in measured}, 3 if calibration.quat is None else 6)
        where = str(set_dir / "cell.toml")
        priors = _priors(ps, cell.get("priors"), L, A, where)
        bounds = _bounds(ps, cell.get("bounds"), L, A, where)
    if "validation" in cell and validation is None:  # a lost validation file would go unnoticed
        warnings.append(f"{set_dir / 'cell.toml'}: [validation] is given but the set has no validation.csv: "
                        f"nothing is validated")
    rows = [m for m in (calibration, validation) if m is not None]
    if instrument.angle_sigma is not None and rows and all(m.quat is None for m in rows):
        warnings.append(f"{set_dir / 'cell.toml'}: [instrument] angle_sigma is given, but no row has an "
                        f"orientation (qw, qx, qy, qz) for it to weigh: it has no effect")
    vt = Table(cell.get("validation", {}), f"{set_dir / 'cell.toml'} [validation]")
    return MeasurementSet(set_dir, model, instrument, calibration, validation, cell, lu, au, warnings, priors,
                          bounds, vt.string("frame", "same", VALIDATION_CHOICES),
                          vt.string("targets", "same", VALIDATION_CHOICES))


def _factor(unit: str, L: float, A: float) -> float:
    return L if unit == "m" else A if unit == "rad" else 1.0


def _priors(ps, table, L: float, A: float, where: str) -> tuple[Prior, ...]:
    """``[priors] "j2.a" = { sigma = ...[, mean = ...] }`` (file units) -> priors in SI."""
    out = []
    for name, spec in (table or {}).items():
        if name not in ps.names:
            raise InputError(f"{where} [priors] {name}: not a parameter{closest(name, ps.names)} (e.g. j2.a, j3.theta, "
                             f"base.tx, T1.x)")
        if not isinstance(spec, dict) or "sigma" not in spec:
            raise InputError(f"{where} [priors] {name}: expected {{sigma = ...[, mean = ...]}} in file units")
        t = Table(spec, f"{where} [priors] {name}", ("sigma", "mean"))
        if name.startswith("base.") and "mean" not in t:  # it would default to a nominal value: there is none
            raise InputError(f"{where} [priors] {name}: the instrument-to-base frame has no nominal value: give the "
                             f"prior's mean")
        f = _factor(ps.units[ps.index(name)], L, A)
        mean = t.number("mean", None, -1e6, 1e6) * f if "mean" in t else None
        sigma = t.number("sigma", None, 0.0, 1e6, low_open=True) * f
        unit = ps.units[ps.index(name)]
        if sigma < PRIOR_SIGMA_MIN.get(unit, 0.0):
            raise InputError(f"{where} [priors] {name}: sigma {spec['sigma']!r} (file units) is below "
                             f"{PRIOR_SIGMA_MIN[unit]:g} {unit}: the parameter is fixed in effect, and so tight a "
                             f"prior only breaks the arithmetic; give a wider one")
        if mean is not None and abs(mean) > PRIOR_MEAN_MAX.get(unit, np.inf):
            raise InputError(f"{where} [priors] {name}: mean {spec['mean']!r} (file units) is beyond "
                             f"{PRIOR_MEAN_MAX[unit]:g} {unit}: no robot's parameter (a unit mistake?)")
        out.append(Prior(name, mean, sigma))
    return tuple(out)


PRIOR_SIGMA_MIN = {"m": 1e-9, "rad": 1e-9}  # 1 nm, 1 nrad: tighter is a fixed parameter
PRIOR_MEAN_MAX = {"m": 10.0, "rad": 2 * np.pi}  # as far as any target from the flange; a full turn


def _bounds(ps, table, L: float, A: float, where: str) -> dict[str, tuple[float, float]]:
    """``[bounds] "j2.a" = [lower, upper]`` (absolute values, file units) -> name -> (lower, upper) in SI."""
    out = {}
    for name, spec in (table or {}).items():
        if name not in ps.names:
            raise InputError(f"{where} [bounds] {name}: not a parameter{closest(name, ps.names)} (e.g. j2.a, j3.theta, "
                             f"T1.x)")
        lo, hi = vector(spec, (2,), f"{where} [bounds] {name}")
        if not lo < hi:
            raise InputError(f"{where} [bounds] {name}: expected [lower, upper] with lower < upper, got {spec!r}")
        k = ps.index(name)
        f = _factor(ps.units[k], L, A)
        if not ps.base.start <= k < ps.base.stop and not lo * f <= ps.nominal[k] <= hi * f:  # fits start there
            raise InputError(f"{where} [bounds] {name}: [{lo:g}, {hi:g}] excludes its nominal value "
                             f"{ps.nominal[k] / f:g} (file units): bounds must contain the model's value")
        out[name] = (lo * f, hi * f)
    return out


REGISTRATION = ("point", "x_base", "y_base", "z_base", "x", "y", "z")


ROTATION_UNDETERMINED = np.radians(1.0)  # a frame's rotation known no better than this is no registration: 1 deg
# is 17 mm at 1 m, more than any error a calibration corrects
NOISE_FLOOR = 10e-6  # m per coordinate: the least noise a registration's points are taken to have (a laser
# tracker's; the base-frame points, from the nominal robot, carry its inaccuracy too), so that points that fit
# exactly (typed, noise-free) do not make a rotation about their line look exact
MIRROR_P = 1e-3  # a reflection that explains the points this much better than a rotation is not chance (F-test)
RIGID = 0.1  # relative difference of the two point sets' sizes beyond which no rigid motion maps one on the other
SPREAD = (0.01, 50.0)  # m: the RMS distance of taught registration points from their centre, a workspace's; metre
# points read as mm spread 0.25 "mm" (and registered without a word), mm points read as m 250 "m"


def read_registration(path, L: float, unit_from: str = "--unit") -> tuple[list[str], np.ndarray, np.ndarray]:
    """Paired points ``point,x_base,y_base,z_base,x,y,z``: (labels, base (n, 3) m, measured (n, 3) m); n >= 3,
    labels unique, every point within ``MAX_DISTANCE`` of its frame's origin, and the two sets of one size
    (their RMS distances from their centroids within ``RIGID`` of each other: a rigid motion keeps distances).
    L: the file's length unit (m per unit), as ``unit_from`` (what errors name) gives it."""
    path = Path(path)
    header, rows = read_table(path)
    require_columns(path, header, REGISTRATION)
    if len(rows) < 3:
        raise InputError(f"{path}: {len(rows)} points; a rigid registration needs at least 3 (the paper uses 4)")
    labels = list(text_column(path, header, rows, "point"))
    check_unique(path, labels, "point")
    hint = (f"not a position in the length unit {unit_from} gives "
            f"({'m' if L == 1.0 else 'mm' if L == 1e-3 else f'{L:g} m'})")
    base = positions(path, header, rows, REGISTRATION[1:4], L, "the robot base", hint)
    meas = positions(path, header, rows, REGISTRATION[4:], L, "the instrument", hint)
    pairs = np.hstack([base, meas])
    _, first, count = np.unique(pairs, axis=0, return_index=True, return_counts=True)
    if (count > 1).any():  # a taught point measured again reads otherwise: an identical row is a copy
        k = int(first[count > 1].min())
        again = next(i for i in range(k + 1, len(pairs)) if np.array_equal(pairs[i], pairs[k]))
        raise InputError(f"{path}: rows {k + 2} and {again + 2} (points {labels[k]!r}, {labels[again]!r}) repeat "
                         f"each other to the last digit in both frames: a row copied? (no instrument reads a point "
                         f"twice to the last digit; the copy would count as a second measurement)")
    centred = base - base.mean(axis=0)
    if np.linalg.svd(centred, compute_uv=False)[1] < 1e-6 * max(np.abs(centred).max(), 1e-12):
        raise InputError(f"{path}: the base-frame points are collinear: the rotation about their line is undefined")
    size = lambda p: np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))  # noqa: E731
    if not SPREAD[0] <= size(base) <= SPREAD[1]:
        raise InputError(f"{path}: the base-frame points lie {size(base) / L:.4g} (in the file's unit) from their "
                         f"centre (RMS): taught points span a robot's workspace, {SPREAD[0] / L:g} to "
                         f"{SPREAD[1] / L:g} in that unit: are they in another length unit ({unit_from})?")
    ratio = size(meas) / size(base)
    if abs(ratio - 1) > RIGID:
        raise InputError(f"{path}: the measured points spread {ratio:.4g} times as far as the base-frame points: no "
                         f"rigid motion maps one set on the other (are both in one length unit?)")
    from scipy.special import fdtri  # 0.2 s to import: only where points are registered

    left = apply_transform(register_points(base, meas), base) - meas  # (n, 3) residuals, m
    mirror = np.diag([-1.0, 1.0, 1.0])
    mirrored = apply_transform(register_points(base @ mirror, meas), base @ mirror) - meas
    ss, ss_mirrored, dof = float(np.sum(left ** 2)), float(np.sum(mirrored ** 2)), 3 * len(base) - 6
    if ss_mirrored * fdtri(dof, dof, 1 - MIRROR_P) < ss:  # F-test: a reflection explains them, not chance
        raise InputError(f"{path}: a mirrored (left-handed) frame maps the base-frame points on the measured ones "
                         f"far better than any rigid motion ({np.sqrt(ss_mirrored / len(base)) * 1e3:.3g} against "
                         f"{np.sqrt(ss / len(base)) * 1e3:.3g} mm RMS): is an axis of one frame flipped (the "
                         f"instrument export's handedness), or are points swapped (a swap can mirror them)?")
    res = np.linalg.norm(left, axis=1)
    if np.sqrt(np.mean(res ** 2)) > RIGID * size(base):
        worst = int(np.argmax(res))
        raise InputError(f"{path}: no rigid motion maps the base-frame points on the measured ones: "
                         f"{np.sqrt(np.mean(res ** 2)) * 1e3:.4g} mm RMS left, the points being "
                         f"{size(base) * 1e3:.4g} mm (RMS) from their centre, {res[worst] * 1e3:.4g} mm at point "
                         f"{labels[worst]!r} (row {worst + 2}): "
                         f"points swapped or mislabelled, or one frame mirrored?")
    turns = registration_rotation_sigmas(base, left, NOISE_FLOOR)
    if turns[0] > ROTATION_UNDETERMINED:
        raise InputError(_undetermined_rotation(path, labels, base, meas, left, turns))
    return labels, base, meas


def _undetermined_rotation(path, labels, base, meas, left, turns) -> str:
    """Why a registration's rotation is known no better than ``ROTATION_UNDETERMINED``, told apart by its
    1-sigma about its best-determined axis (turns: rad about the principal axes, weakest first, see
    ``registration_rotation_sigmas``): within the limit, the points nearly lie on one line (spread off it as far
    as along it, they would fix the rotation); beyond it, even that axis is lost: the residuals are too large for
    any spread of points of this size (base, meas, left: (n, 3) m; the worst point named by leaving each out)."""
    sigma = (f"{np.degrees(turns[0]):.3g} deg (1 sigma, from the residuals, at least {NOISE_FLOOR * 1e3:g} mm per "
             f"coordinate), more than {np.degrees(ROTATION_UNDETERMINED):g} deg")
    if turns[-1] <= ROTATION_UNDETERMINED:
        return f"{path}: the points nearly lie on one line: the rotation about it is known to {sigma}: teach " \
               f"points farther off that line"
    c = base - base.mean(axis=0)
    off_line = np.sqrt(np.sum(np.linalg.svd(c, compute_uv=False)[1:] ** 2) / len(base))  # RMS from their line
    res = np.linalg.norm(left, axis=1)
    worst = int(np.argmax(res))
    text = (f"{path}: the rotation is known to {sigma}, the points lying {off_line * 1e3:.4g} mm (RMS) off "
            f"their line but missing a rigid motion by {np.sqrt(np.mean(res ** 2)) * 1e3:.3g} mm RMS "
            f"({3 * len(base) - 6} degrees of freedom), {res[worst] * 1e3:.3g} mm at point {labels[worst]!r} "
            f"(row {worst + 2})")
    miss, rest = left_out_misses(base, meas) if len(base) >= 4 else (np.array([np.inf]),) * 2
    if np.isfinite(rest).any():
        k = int(np.argmin(rest))
        text += (f"; left out in turn, the others fit best without {labels[k]!r} (row {k + 2}): to "
                 f"{rest[k] * 1e3:.3g} mm RMS, and put it {miss[k] * 1e3:.3g} mm from where it was measured")
    return text + (": residuals too large for points spread this far: a point taught or measured wrongly, or "
                   "mislabelled? (measure it again, or teach the points farther apart)")
