"""What a robot model predicts the instrument will see: target poses in the measurement frame (SI)."""

from __future__ import annotations

import numpy as np

from calib.errors import InputError, ReachError
from calib.frames import transform_from_xyz_rpy
from calib.robots.kinematics import fk
from calib.robots.model import RobotModel


def effective_joints(model: RobotModel, q) -> np.ndarray:
    """Joint values (n, dof) after gravity deflection ``q + k * tau_g(q)`` when the model has compliances."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if not model.compliance:
        return q
    from calib.robots.compliance import gravity_torques

    k = np.array([model.compliance.get(n, 0.0) for n in model.chain.joint_names])
    return q + k * gravity_torques(model, q)


#: Fixed-point iterations of :func:`commanded_joints`, and its stop (rad / m).
COMMAND_ITERATIONS = 50
COMMAND_TOL = 1e-14
COMMAND_ACCEPT = 1e-9  # rad / m: the deflected command's largest miss accepted


def commanded_joints(model: RobotModel, q_eff, labels) -> np.ndarray:
    """Joint commands q (n, dof) whose deflected joints are ``q_eff`` (n, dof): ``q + k * tau_g(q) = q_eff``
    (fixed point, every row at once; ``k * tau`` is ~1e-4 rad and varies slowly, so a few iterations reach
    1e-15 rad); ``q_eff`` itself without compliances. Checked to converge and within the joint limits: the
    ReachError names the first row of ``labels`` (n names) that does not."""
    q_eff = np.atleast_2d(np.asarray(q_eff, dtype=float))
    if not model.compliance:
        return q_eff
    q = q_eff.copy()
    for _ in range(COMMAND_ITERATIONS):
        q_new = q_eff - (effective_joints(model, q) - q)
        step = np.max(np.abs(q_new - q), initial=0.0)
        q = q_new
        if step < COMMAND_TOL:
            break
    c = model.chain
    left = np.abs(effective_joints(model, q) - q_eff).max(axis=1)
    if np.any(left > COMMAND_ACCEPT):  # compliances so large that the deflection has no fixed point near q_eff
        i = int(np.argmax(left > COMMAND_ACCEPT))
        raise ReachError(f"{labels[i]}: no joint command deflects onto it (the compliance correction does not "
                         f"converge: {left[i]:.3g} rad / m left after {COMMAND_ITERATIONS} iterations; are the "
                         f"model's compliances, rad/(N m), plausible?)")
    beyond = np.maximum(c.lower - q, q - c.upper)
    if np.any(beyond > 1e-12):
        i, k = np.unravel_index(int(np.argmax(beyond > 1e-12)), q.shape)
        raise ReachError(f"{labels[i]}: {c.name} reaches it only with {c.joints[k].name} beyond its limits "
                         f"once the compliance deflection is compensated")
    return np.clip(q, c.lower, c.upper)


def target_transforms(model: RobotModel, target_names) -> np.ndarray:
    """(n, 4, 4) flange-to-target transforms for a list of target names (orientation identity for 3-vectors)."""
    out = []
    cache = {}
    for name in target_names:
        if name not in cache:
            if name not in model.targets:
                raise InputError(f"target {name!r} is not defined in the model ({', '.join(model.targets) or 'none'})")
            v = model.targets[name]
            cache[name] = transform_from_xyz_rpy(v[:3], v[3:6] if len(v) == 6 else np.zeros(3))
        out.append(cache[name])
    return np.array(out).reshape(-1, 4, 4)


def predict_poses(model: RobotModel, q, target_names) -> np.ndarray:
    """(n, 4, 4) target poses in the measurement frame for joints q (n, dof) (rad / m) and target names (n,).

    Uses the model's ``measurement_to_base`` (identity when absent: predictions are then in the base frame).
    """
    T_mb = np.eye(4) if model.measurement_to_base is None else model.measurement_to_base
    return T_mb @ fk(model.chain, effective_joints(model, q)) @ target_transforms(model, target_names)


def predict_positions(model: RobotModel, q, target_names) -> np.ndarray:
    """(n, 3) target positions (m) in the measurement frame; see :func:`predict_poses`."""
    return predict_poses(model, q, target_names)[:, :3, 3]


FLANGE = "flange"  # the TCP name of the flange itself


def tcp_transform(model: RobotModel, tcp: str | None = None) -> tuple[str, np.ndarray]:
    """(name, (4, 4) flange-to-TCP transform) of the TCP: a target of the model (default the first), or
    ``"flange"`` (identity; also the default when the model has no targets)."""
    if tcp is None:
        tcp = next(iter(model.targets), FLANGE)
    if tcp == FLANGE and FLANGE not in model.targets:
        return FLANGE, np.eye(4)
    if tcp not in model.targets:
        raise InputError(f"--tcp {tcp!r}: not a target of the model ({', '.join(model.targets) or 'none'}) "
                         f"nor 'flange'")
    return tcp, target_transforms(model, [tcp])[0]
