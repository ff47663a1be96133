"""``calib compensate``: joint commands that make the calibrated robot reach Cartesian targets, and "filtered"
targets (the files: :mod:`calib.pose_lists`).

A target is a TCP position (and optionally an orientation) in the robot BASE frame of the calibrated model
(or in the measurement frame, mapped through the calibrated ``measurement_to_base``). For each target:

1. the nominal solution: inverse kinematics of the nominal model (what the controller would do by itself),
   seeded from the target's reference joints, or from the previous target's solution;
2. the command ``q``: inverse kinematics of the calibrated model seeded with the nominal solution, within the
   joint limits (every target at once, :func:`calib.robots.ik.solve_ik_batch`). With joint compliances
   (``q_eff = q + k * tau(q)``) the deflected robot must reach the target: the IK gives the effective joints ``q_eff*`` and ``q = q_eff* - k * tau(q)`` is iterated to its
   fixed point (``k * tau`` is ~1e-4 rad and varies slowly, so a few iterations reach 1e-15 rad);
3. the filtered target: the nominal forward kinematics of ``q`` (no compliance: the controller's model), the
   Cartesian command that a controller knowing only its nominal model turns into ``q``;
4. the residual: the calibrated model's remaining error at ``q`` (deflection included), ~0.

The tool (TCP) is one of the calibrated model's ``[targets]`` (its flange-frame position, orientation identity
for 3-vectors, or ``"flange"``). The nominal model gets the same TCP offset: the controller is assumed to be
configured with the calibrated tool on its nominal chain. Both models share the one base frame in which the
targets are given (the controller's base frame is the calibrated model's base frame).

Angles a, b, c are the ISO 9283 convention of :mod:`calib.frames`: ``R = Rz(c) Ry(b) Rx(a)`` of the tool.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from calib.errors import InputError, ReachError
from calib.frames import so3_log
from calib.pose_lists import CartesianTargets
from calib.robots.branches import flag_tuple, require_flags
from calib.robots.chain import Chain
from calib.robots.ik import ON_LIMIT, solve_ik, solve_ik_batch
from calib.robots.kinematics import fk
from calib.robots.model import RobotModel
from calib.robots.predict import commanded_joints, effective_joints, tcp_transform
from calib.units import angle_factor, length_factor

#: Largest joint change from the nominal controller's solution a calibrated command may make: calibrations
#: correct tenths of a degree; more means a singularity is near, where a small error turns a joint far. A revolute
#: joint's (rad), and a prismatic one's (m: a calibration changes a slide's zero by tenths of a mm; 20 mm is as
#: generous as 5 deg are a quarter of a metre from an axis).
MAX_CORRECTION = np.radians(5.0)
MAX_CORRECTION_LENGTH = 0.02


@dataclass(frozen=True, eq=False)
class Compensation:
    """The outcome of :func:`compensate` (SI: m, rad).

    names: (n,) target names; q: (n, dof) joint commands for the calibrated robot; q_nominal: (n, dof) the
    nominal model's own IK solutions (the seeds); filtered: (n, 4, 4) nominal FK (TCP, base frame) of ``q``;
    residual_m, residual_rad: (n,) calibrated model's remaining TCP position / rotation error at ``q``
    (rotation 0-filled in position-only mode); tcp: the TCP's name; tool: (4, 4) flange-to-TCP transform;
    position_only: whether the orientation was free; nominal_reached: (n,) whether the nominal model reaches the
    target (else ``q_nominal`` is no solution, only the seed the command started from).
    """

    names: list[str]
    q: np.ndarray
    q_nominal: np.ndarray
    filtered: np.ndarray
    residual_m: np.ndarray
    residual_rad: np.ndarray
    tcp: str
    tool: np.ndarray
    position_only: bool
    nominal_reached: np.ndarray

    def corrections(self, factors: np.ndarray) -> np.ndarray:
        """(n,) largest joint change of each command from the nominal controller's solution, in joint units
        (``factors``: SI per unit, per joint); NaN where the nominal model does not reach the target."""
        dq = np.max(np.abs(self.q - self.q_nominal) / factors, axis=1)
        return np.where(self.nominal_reached, dq, np.nan)


def _tcp_errors(T: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error (n,) m, rotation angle (n,) rad) of TCP poses T (n, 4, 4) against targets (n, 4, 4)."""
    R = np.einsum("nji,njk->nik", targets[:, :3, :3], T[:, :3, :3])
    return np.linalg.norm(T[:, :3, 3] - targets[:, :3, 3], axis=1), np.linalg.norm(so3_log(R), axis=-1)


def _deflected_limits(model: RobotModel, q: np.ndarray) -> Chain:
    """The model's chain with each joint's limits widened by twice its largest gravity deflection ``|k * tau|``
    at the joints ``q`` (n, dof), the starts of the IK: the effective joints ``q + k * tau`` it solves for lie
    beyond the command's limits by the deflection where a command at a limit is deflected outwards (a correction
    of a few degrees from the start changes tau by a few percent). The commands' own limits are checked after
    (:func:`calib.robots.predict.commanded_joints`). The chain itself without compliances."""
    if not model.compliance:
        return model.chain
    d = 2.0 * np.abs(effective_joints(model, q) - q).max(axis=0, initial=0.0)
    return replace(model.chain, joints=tuple(replace(j, lower=j.lower - e, upper=j.upper + e)
                                             for j, e in zip(model.chain.joints, d)))


def compensate(calibrated: RobotModel, nominal: RobotModel, targets: CartesianTargets, *, tcp: str | None = None,
               q_ref=None, branch=None, tol_pos: float = 1e-10, tol_rot: float = 1e-10,
               max_correction: float = MAX_CORRECTION,
               max_correction_length: float = MAX_CORRECTION_LENGTH) -> Compensation:
    """Joint commands for the calibrated robot and filtered targets for the nominal controller (module docstring).

    calibrated, nominal: the models (same joints); targets: see :func:`calib.pose_lists.read_cartesian_targets`;
    tcp: the TCP (see :func:`calib.robots.predict.tcp_transform`); q_ref: (dof,) reference of the first target when
    ``targets.q_ref`` is None (default zeros clipped into the limits); branch: the flags (shoulder, elbow, wrist) of
    every target (:mod:`calib.robots.branches`; default: the branch of the first target's nominal solution, or each
    target's own ``targets.config`` or the branch of its ``targets.q_ref``). Every target is solved on its branch,
    from the previous nominal solution (the shortest move there); the command stays on the nominal solution's branch
    and within ``max_correction`` (rad; ``max_correction_length``, m, for a prismatic joint) of it. Raises
    :class:`ReachError` naming the
    first target that cannot be reached so, and why.
    """
    tcp, tool = tcp_transform(calibrated, tcp)
    if targets.target is not None and (off := [i for i, t in enumerate(targets.target) if t != tcp]):
        i = off[0]
        where = f"{targets.source}: row {i + 2}" if targets.source is not None else f"target {targets.names[i]!r}"
        raise InputError(f"{where}: column 'target' says {targets.target[i]!r}, the TCP reached is {tcp!r}: each run "
                         f"reaches one TCP (--tcp {targets.target[i]} for that target's rows)")
    cal_chain, nom_chain = calibrated.chain, nominal.chain
    if nom_chain.dof != cal_chain.dof:
        raise InputError(f"nominal model {nom_chain.name}: {nom_chain.dof} joints, the calibrated model has {cal_chain.dof}")
    position_only = targets.position_only
    if targets.config is not None or branch is not None:
        require_flags(cal_chain, "branch" if targets.config is None else
                      f"{targets.source or 'targets'}: columns shoulder, elbow, wrist")
    ref = np.zeros(cal_chain.dof) if q_ref is None else np.asarray(q_ref, dtype=float)
    fixed = None if branch is None else tuple(branch)
    options = {"tool": tool, "position_only": position_only, "tol_pos": tol_pos, "tol_rot": tol_rot}
    labels = [f"target {name!r}" if targets.source is None else f"{targets.source}: row {i + 2}, target {name!r}"
              for i, name in enumerate(targets.names)]
    limit = np.where(cal_chain.is_revolute, max_correction, max_correction_length)  # (dof,)
    # a target's own reference joints are its configuration: a solution that near them is on it, whatever the
    # flags say a hair from a singularity surface (the UR5 0.01 deg from its wrist singularity: 9 of 22 commands
    # more than 30 deg from their references, up to 704, on restarts' far solutions)
    near = None if targets.q_ref is None else limit
    q_nom, starts, wants, solved = [], [], [], []  # the nominal solutions one after the other, each the next seed
    for i, (label, target) in enumerate(zip(labels, targets.poses)):
        seed = targets.q_ref[i] if targets.q_ref is not None else ref
        want = fixed
        if targets.config is not None:
            want = tuple(int(v) for v in targets.config[i])
        elif targets.q_ref is not None:
            want = flag_tuple(nom_chain, targets.q_ref[i])
        nominal_solution = solve_ik(nom_chain, target, seed, raise_on_failure=False, branch=want, label=label,
                                    near=near, **options)
        if fixed is None and want is None and i == 0 and nominal_solution.success:
            fixed = flag_tuple(nom_chain, nominal_solution.q)  # the whole list stays on the first target's branch
        q_nom.append(nominal_solution.q)
        starts.append(nominal_solution.q if nominal_solution.success else seed)
        wants.append(fixed if want is None else want)
        solved.append(nominal_solution.success)
        ref = nominal_solution.q if nominal_solution.success else seed
    n = len(targets.names)
    q_nom = np.array(q_nom).reshape(n, cal_chain.dof)
    # the commands: every target at once, each from its nominal solution; one within max_correction of it is its
    # configuration, whatever the flags say a hair from a singularity surface
    starts = np.array(starts).reshape(n, cal_chain.dof)
    q_eff = solve_ik_batch(_deflected_limits(calibrated, starts), targets.poses, starts, branches=wants,
                           labels=labels, near=np.where(np.array(solved, bool)[:, None], limit, -1.0), **options)
    q_eff = np.array([r.q for r in q_eff]).reshape(n, cal_chain.dof)
    q_out = commanded_joints(calibrated, q_eff, labels)
    change = np.where(np.array(solved, bool)[:, None], np.abs(q_out - q_nom), 0.0)
    if np.any(change > limit):
        i = int(np.argmax(np.any(change > limit, axis=1)))  # the first such target, its largest change (of limit)
        k = int(np.argmax(change[i] / limit))
        deflection = abs(q_out[i, k] - q_eff[i, k])  # the part the compliance correction k * tau makes
        if cal_chain.is_revolute[k]:
            by, most = f"{np.degrees(change[i, k]):.3g} deg", f"{np.degrees(max_correction):.3g} deg"
            why = "a singularity near?"
            if deflection > 0.5 * change[i, k]:
                why = (f"{np.degrees(deflection):.3g} deg of it the model's gravity deflection k * tau: are its "
                       f"compliances plausible?")
        else:  # a slide's travel does not blow up near a singularity as an angle does
            L = length_factor(calibrated.length_unit, "model units")
            by = f"{change[i, k] / L:.4g} {calibrated.length_unit}"
            most = f"{max_correction_length / L:.4g} {calibrated.length_unit}"
            why = "the calibrated model far from the nominal one, or a singularity near?"
        raise ReachError(f"{labels[i]}: the calibrated command moves {cal_chain.joints[k].name} by {by} from the "
                         f"nominal controller's solution, more than the {most} a calibration corrects ({why})")
    res_p, res_r = _tcp_errors(fk(cal_chain, effective_joints(calibrated, q_out)) @ tool, targets.poses)
    return Compensation(list(targets.names), q_out, q_nom, fk(nom_chain, q_out) @ tool, res_p,
                        np.zeros(len(q_out)) if position_only else res_r, tcp, tool, position_only,
                        np.array(solved, bool))


def summary(result: Compensation, model: RobotModel, targets: CartesianTargets) -> list[str]:
    """Lines for the console: TCP, count, the commands that hold a joint on a limit, largest joint correction,
    Cartesian shift of the filtered targets, largest residual."""
    L = length_factor(model.length_unit, "model units")
    A = angle_factor(model.angle_unit, "model units")
    rev = model.chain.is_revolute
    change = np.abs(result.q - result.q_nominal)[result.nominal_reached]  # SI, the targets with a nominal solution
    parts = [f"{change[:, k].max() / f:.4g} {unit}" for k, f, unit in ((rev, A, model.angle_unit),
                                                                       (~rev, L, model.length_unit))
             if k.any() and len(change)]
    shift = np.linalg.norm(result.filtered[:, :3, 3] - targets.poses[:, :3, 3], axis=1)
    unreached = int(np.count_nonzero(~result.nominal_reached))
    largest = (f"largest joint correction from the nominal solution {' and '.join(parts)}"
               + (" (revolute, prismatic)" if len(parts) > 1 else "") if len(change) else
               "no target the nominal model reaches")
    if unreached:
        largest += (f"; {unreached} target{'s' if unreached > 1 else ''} the nominal model does not reach (only the "
                    f"calibrated one: no nominal solution to compare, dq_max empty)")
    c = model.chain
    pinned = (np.abs(result.q - c.lower) <= ON_LIMIT) | (np.abs(result.q - c.upper) <= ON_LIMIT)  # (n, dof)
    held = "".join(f"; {np.count_nonzero(pinned[:, k])} command{'s' if np.count_nonzero(pinned[:, k]) > 1 else ''} "
                   f"with {c.joints[k].name} at its limit" for k in np.flatnonzero(pinned.any(axis=0)))
    return [f"TCP {result.tcp}; {len(result.names)} targets"
            + (" (position only)" if result.position_only else " (position and orientation)") + held,
            f"{largest}; filtered targets shifted by up to {shift.max() * 1e3:.4g} mm",
            f"calibrated-model residual at the commands: max {result.residual_m.max() * 1e3:.3g} mm"
            + ("" if result.position_only else f", {np.degrees(result.residual_rad.max()):.3g} deg")]
