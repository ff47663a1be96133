"""The virtual cell: a "true" robot with known errors, seen through a laser tracker's noise.

The true robot is the nominal model plus random geometric errors (link lengths, twists, joint zeros, Hayati
twists on nominally parallel axes), an arbitrary measurement frame metres away, target (SMR) offsets off by
about a millimetre and optionally joint compliance. A measurement is the true target position plus tracker
noise of a manufacturer-style ``a + b * distance`` (1 sigma = MPE / 2) and robot repeatability noise (joint
jitter). Files are written with fixed formatting so that the same seed gives byte-identical sets.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.fileio import write_folder
from calib.inputs import closest, toml_string
from calib.frames import transform_from_xyz_rpy, xyz_rpy_from_transform
from calib.robots.chain import (GEOMETRIC, PRISMATIC, ZERO, length_parameters, parameter_names, parameter_roles,
                                parameter_values, with_parameters)
from calib.robots.model import RobotModel
from calib.robots.model_file import builtin_names, load_model, model_to_toml, resolve_model_path
from calib.robots.predict import predict_positions

DEG = math.pi / 180
COMPENSATED = "iso_compensated"  # a re-run of the ISO test with compensated commands
CONTROLLER = "controller.toml"  # in it, the model whose commands the re-run used
MAX_POSES = 1_000_000  # beyond, hours of work and GBs
MAX_ROWS = 1_000_000  # rows a set holds, every target and reading counted: 300 000 took 2.6 GB and 45 s to write


@dataclass(frozen=True)
class ErrorSizes:
    """1-sigma sizes of the true robot's departures from nominal (SI: m, rad, rad/(N m))."""

    length: float = 0.3e-3
    angle: float = 0.05 * DEG
    joint_zero: float = 0.05 * DEG
    beta: float = 0.05 * DEG
    target: float = 1.0e-3
    compliance: float = 0.0


@dataclass(frozen=True)
class Tracker:
    """Laser tracker noise: 1-sigma ``a + b * distance`` per coordinate (m, m/m); minimum range (m)."""

    kind: str = "laser_tracker (virtual FARO Vantage: MPE 16 um + 0.8 um/m)"
    a: float = 8e-6
    b: float = 0.4e-6
    min_distance: float = 1.0


@dataclass(frozen=True)
class Preset:
    """A named virtual-cell configuration."""

    model: str
    errors: ErrorSizes
    tracker: Tracker
    repeatability: float  # 1-sigma joint jitter per pose, rad
    targets: dict


DEFAULT_TARGETS = {"T1": (0.0, 0.0, 0.060), "T2": (0.050, 0.0, 0.040), "T3": (0.0, 0.050, 0.040)}

PRESETS = {
    "default": Preset("", ErrorSizes(), Tracker(), 1e-5, DEFAULT_TARGETS),
    # Sized after the reference paper's ISO test of its AUBO-i5: pose accuracy AP_p about 1 mm, repeatability
    # about 0.04 mm, yet distance accuracy |AD_p| < 0.1 mm over the cube. So its error was mostly rigid over the
    # cube: here a tool (TCP) offset off by 1.5 mm per coordinate, which a 4-point registration taught at four
    # tool headings cannot absorb, on top of small geometric errors (0.3 mm RMS over the workspace after
    # registration). Larger link errors bend the 300 mm cube: 0.33 mm lengths give |AD_p| about 0.35 mm.
    "aubo_i5_paper": Preset("aubo_i5", ErrorSizes(length=0.1e-3, angle=0.01 * DEG, joint_zero=0.015 * DEG,
                                                  beta=0.01 * DEG, target=1.5e-3),
                            Tracker(), 1.5e-5, DEFAULT_TARGETS),
}


@dataclass(frozen=True, eq=False)
class VirtualCell:
    """The truth behind a simulated set: the true model (with frames and targets) and the noise settings."""

    nominal: RobotModel
    truth: RobotModel
    tracker: Tracker
    repeatability: float


def perturbed_parameters(model: RobotModel, sizes: ErrorSizes, rng: np.random.Generator) -> np.ndarray:
    """Kinematic parameter vector of a true robot: nominal + Gaussian errors of the given sizes on the
    parameters the error model has (:func:`calib.robots.chain.parameter_roles`, the ones the identification
    frees): joint zeros, and every other geometric parameter (Hayati twists on parallel axes)."""
    chain = model.chain
    kinds = {j.name: j.kind for j in chain.joints}
    out = parameter_values(chain)
    for k, (name, role, length) in enumerate(zip(parameter_names(chain), parameter_roles(chain),
                                                 length_parameters(chain))):
        owner = name.rsplit(".", 1)[0]
        if owner == "flange":
            continue
        if role == ZERO:
            size = sizes.length if kinds[owner] == PRISMATIC else sizes.joint_zero
        elif role == GEOMETRIC:
            size = sizes.beta if name.endswith(".beta") else sizes.length if length else sizes.angle
        else:
            size = 0.0  # held, drawn all the same: one draw per joint parameter keeps the cells of a seed
        out[k] += size * rng.standard_normal()
    return out


def random_frame(rng: np.random.Generator) -> np.ndarray:
    """Pose of the robot base in the tracker frame: 2.5-4 m away, any heading, tilted by < 0.5 deg."""
    heading = rng.uniform(0, 2 * math.pi)
    dist = rng.uniform(2.5, 4.0)
    xyz = np.array([dist * math.cos(heading), dist * math.sin(heading), rng.uniform(-0.6, 0.2)])
    rpy = np.array([rng.normal(0, 0.3 * DEG), rng.normal(0, 0.3 * DEG), rng.uniform(-math.pi, math.pi)])
    return transform_from_xyz_rpy(xyz, rpy)


def make_cell(model: RobotModel, rng: np.random.Generator, preset: Preset, compliance: bool = False) -> VirtualCell:
    """Draw a true robot, a measurement frame and true targets for a nominal model."""
    targets = {k: np.array(v, float) for k, v in preset.targets.items()}
    nominal = replace(model, targets=targets, measurement_to_base=None, compliance={})
    chain = with_parameters(model.chain, perturbed_parameters(model, preset.errors, rng))
    true_targets = {k: v + preset.errors.target * rng.standard_normal(3) for k, v in targets.items()}
    comp = {}
    if compliance:
        size = preset.errors.compliance or 2e-5
        comp = {j.name: float(abs(size * (1 + 0.3 * rng.standard_normal()))) for j in model.chain.joints}
    truth = replace(nominal, chain=chain, measurement_to_base=random_frame(rng), targets=true_targets, compliance=comp)
    return VirtualCell(nominal, truth, preset.tracker, preset.repeatability)


def random_poses(cell: VirtualCell, n: int, rng: np.random.Generator, floor: float = 0.05) -> np.ndarray:
    """(n, dof) joint values within limits whose targets stay above ``floor`` (m, base z) and far enough from
    the tracker. Revolute joints with unbounded limits are drawn in [-pi, pi]."""
    chain = cell.nominal.chain
    lo = np.where(np.isfinite(chain.lower), chain.lower, -math.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, math.pi)
    names = list(cell.truth.targets)
    k = len(names)
    out = np.zeros((0, chain.dof))
    while len(out) < n:
        q = rng.uniform(lo, hi, size=(4 * (n - len(out)) + 8, chain.dof))
        rows, tn = np.repeat(q, k, axis=0), np.tile(names, len(q))
        base = predict_positions(replace(cell.truth, measurement_to_base=None), rows, tn).reshape(len(q), k, 3)
        meas = predict_positions(cell.truth, rows, tn).reshape(len(q), k, 3)
        ok = (base[:, :, 2].min(axis=1) > floor) & (np.linalg.norm(meas, axis=2).min(axis=1) > cell.tracker.min_distance)
        out = np.vstack([out, q[ok][:n - len(out)]])
    return out


def measure(cell: VirtualCell, q: np.ndarray, rng: np.random.Generator, samples: int = 1):
    """Measured positions (n_poses * n_targets * samples, 3) (m) of every target at every pose, with the row
    labels: ``samples`` readings of each target at each pose (a tracker's repeated readings at rest), rows in
    the order pose, target, sample.

    Returns (pose_index, target_names, xyz): the robot's repeatability jitter is drawn once per pose (the
    samples of a pose share it), the tracker noise once per coordinate of every sample.
    """
    names = list(cell.truth.targets)
    jitter = cell.repeatability * rng.standard_normal(q.shape)
    q_true = np.repeat(q + jitter, len(names) * samples, axis=0)
    tnames = np.tile(np.repeat(names, samples), len(q))
    xyz = predict_positions(cell.truth, q_true, tnames)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    xyz = xyz + sigma[:, None] * rng.standard_normal(xyz.shape)
    return np.repeat(np.arange(len(q)), len(names) * samples), tnames, xyz


def _poses_csv(prefix: str, pose_idx, tnames, q, xyz, L: float, qf: np.ndarray, samples: int = 1) -> str:
    dof = q.shape[1]
    lines = ["pose,target," + ",".join(f"q{k + 1}" for k in range(dof)) + ",x,y,z" + (",sample" if samples > 1 else "")]
    for n, (i, t, p) in enumerate(zip(pose_idx, tnames, xyz)):
        joints = ",".join(f"{v:.8f}" for v in q[i] / qf)
        lines.append(f"{prefix}{i + 1:03d},{t},{joints}," + ",".join(f"{v:.6f}" for v in p / L)
                     + (f",{n % samples + 1}" if samples > 1 else ""))
    return "\n".join(lines) + "\n"


def _spec_from(model_spec: str, folder: Path) -> str:
    """The model as the set's cell.toml names it: a built-in by its name, a model file by its path relative to
    the set ``folder`` (cell.toml's paths are read from there, not from where the command ran)."""
    if model_spec in builtin_names():
        return model_spec
    return Path(os.path.relpath(resolve_model_path(model_spec).resolve(), folder.resolve())).as_posix()


def _cell_toml(model_spec: str, cell: VirtualCell, L: float) -> str:
    tr = cell.tracker
    targets = "\n".join(f"{k} = [{', '.join(f'{x / L:.3f}' for x in v)}]" for k, v in cell.nominal.targets.items())
    return (f"# Virtual cell made by calib.virtual_cell (see README.md for the command)\n"
            f"[robot]\nmodel = {toml_string(model_spec)}\n\n[units]\nlength = \"mm\"\nangle = \"deg\"\n\n"
            f"[instrument]\nkind = \"{tr.kind}\"\nsigma = {tr.a / L:.6f}\nsigma_per_m = {tr.b / L:.7f}\n\n"
            f"[targets]\n{targets}\n\n[frames]\nmeasurement_to_base = \"estimate\"\n")


def simulate_set(model_spec: str, out: Path, n_poses: int, n_validation: int, seed: int,
                 preset: str = "default", compliance: bool = False, command: str = "",
                 force: bool = False, iso: bool = False, iso_controller: RobotModel | str | None = None,
                 inputs=(), samples: int = 1) -> VirtualCell:
    """Write a measurement set (cell.toml, poses.csv, validation.csv, truth.toml, README.md) into ``out``.

    Lengths are written in mm and angles in degrees; ``samples`` readings of each target at each pose (a
    ``sample`` column when more than 1). With ``iso``, also the ISO 9283 recordings ``iso/``
    (:func:`calib.iso.virtual.simulate_iso`, from a generator of its own), and with ``iso_controller`` (a model
    of the same robot, or its name or file) their re-run with that model's commands. ``inputs``: further files
    no output may replace (the model's own files and the controller's are added). Returns the virtual cell
    (the truth).
    """
    if preset not in PRESETS:
        raise InputError(f"--preset {preset!r}: unknown; one of {', '.join(PRESETS)}{closest(preset, PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"--seed {seed!r}: expected a whole number >= 0")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or not 1 <= samples <= 1000:
        raise InputError(f"--samples {samples!r}: expected a whole number from 1 to 1000")
    for option, n, least in (("--poses", n_poses, 1), ("--validation", n_validation, 0)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not least <= n <= MAX_POSES:
            raise InputError(f"{option} {n!r}: expected a whole number from {least} to {MAX_POSES}")
    rng = np.random.default_rng(seed)
    p = PRESETS[preset]
    model = load_model(model_spec)
    inputs = [*inputs, resolve_model_path(str(model_spec)), *model.files]
    if iso_controller is not None:
        if not iso:
            raise InputError("--iso-controller: needs --iso (it re-runs the ISO test with that model's commands)")
        named = "" if isinstance(iso_controller, RobotModel) else f" {iso_controller}"
        if not isinstance(iso_controller, RobotModel):
            iso_controller = load_model(iso_controller, where="--iso-controller")
        inputs += iso_controller.files
        if not iso_controller.chain.same_robot(model.chain):
            raise InputError(f"--iso-controller{named}: a model of robot {iso_controller.chain.name!r} "
                             f"({', '.join(iso_controller.chain.joint_names)}), the cell's robot is "
                             f"{model.chain.name!r}")
    if compliance:
        from calib.robots.compliance import has_mass_model

        if not has_mass_model(model):
            raise InputError(f"--compliance: model {model_spec} has no mass model (mass, com per joint in the "
                             f"model file, or a URDF with inertials) to give gravity its deflection")
    cell = make_cell(model, rng, p, compliance=compliance)
    rows = (n_poses + n_validation) * len(cell.nominal.targets) * samples
    if rows > MAX_ROWS:
        raise InputError(f"--poses {n_poses} and --validation {n_validation}, {len(cell.nominal.targets)} targets, "
                         f"--samples {samples}: {rows:,} rows; a set holds at most {MAX_ROWS:,} (beyond, hours of "
                         f"work and GBs)")
    L, A = 1e-3, DEG
    qf = np.array([L if j.kind == PRISMATIC else A for j in model.chain.joints])
    files = {"cell.toml": _cell_toml(_spec_from(model_spec, Path(out)), cell, L)}
    for name, n, prefix in (("poses.csv", n_poses, "P"), ("validation.csv", n_validation, "V")):
        if n == 0:
            continue
        q = np.round(random_poses(cell, n, rng) / qf, 8) * qf  # what the file can hold
        pose_idx, tnames, xyz = measure(cell, q, rng, samples)
        files[name] = _poses_csv(prefix, pose_idx, tnames, q, xyz, L, qf, samples)
    truth = replace(cell.truth, length_unit="mm", angle_unit="deg")
    files["truth.toml"] = "# The true robot of this virtual cell: never give it to the identification.\n" + model_to_toml(truth)
    files["README.md"] = _readme(model_spec, n_poses, n_validation, seed, preset, compliance, command, cell, samples)
    if iso:
        from calib.iso.virtual import simulate_iso

        for name, text in simulate_iso(cell, seed).items():
            files[name] = files.get(name, "") + text
        if iso_controller is not None:
            for name, text in simulate_iso(cell, seed, controller=iso_controller, folder=COMPENSATED).items():
                files[name] = files.get(name, "") + text
            files[f"{COMPENSATED}/{CONTROLLER}"] = model_to_toml(iso_controller)
    write_folder(out, files, force=force, inputs=inputs)
    return cell


def _readme(model_spec, n_poses, n_validation, seed, preset, compliance, command, cell, samples=1) -> str:
    p = PRESETS[preset]
    e = p.errors
    cmd = command or (f"calib simulate {model_spec} --out <SET> --poses {n_poses} --validation {n_validation} "
                      f"--seed {seed}" + (f" --preset {preset}" if preset != "default" else "")
                      + (" --compliance" if compliance else "") + (f" --samples {samples}" if samples > 1 else ""))
    xyz, rpy = xyz_rpy_from_transform(cell.truth.measurement_to_base)
    return (f"# Virtual measurement set ({model_spec})\n\nMade by the virtual cell of calib, with:\n\n    {cmd}\n\n"
            f"- {n_poses} calibration poses, {n_validation} validation poses, {len(cell.truth.targets)} targets each"
            + (f", {samples} readings of each (the robot's jitter shared, the tracker's noise their own)" if samples > 1
               else "") + ".\n"
            f"- True robot: nominal + Gaussian errors, 1 sigma: lengths {e.length * 1e3:.3g} mm, angles "
            f"{e.angle / DEG:.3g} deg, joint zeros {e.joint_zero / DEG:.3g} deg, Hayati twists on parallel axes "
            f"{e.beta / DEG:.3g} deg; targets off by {e.target * 1e3:.3g} mm"
            + ("; joint compliance" if compliance else "") + ".\n"
            f"- Tracker at {np.linalg.norm(xyz):.2f} m from the base; noise 1 sigma = {cell.tracker.a * 1e6:.1f} um + "
            f"{cell.tracker.b * 1e6:.2f} um/m per coordinate; robot joint jitter {p.repeatability:.2g} rad per pose.\n"
            f"- `truth.toml` holds the true model, frames and targets (for tests and studies only).\n")
