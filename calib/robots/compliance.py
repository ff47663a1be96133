"""Joint compliance: gravity torques from Pinocchio for a chain with a link mass model.

The deflection model is ``q_eff = q + k * tau``, ``tau`` the torque gravity exerts on each joint (N m, the
negative of Pinocchio's generalized gravity, which is the torque that holds the arm), ``k`` in rad/(N m)
(m/N for prismatic joints). Gravity is -9.81 m/s^2 along the base z axis. The Pinocchio model is built from
the chain's placements (:func:`calib.robots.kinematics.joint_placements`), the same kinematics the fit uses.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pinocchio as pin

from calib.errors import ModelError
from calib.robots.chain import PRISMATIC, Chain
from calib.robots.kinematics import joint_placements
from calib.robots.model import RobotModel


def _se3(T: np.ndarray) -> pin.SE3:
    return pin.SE3(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


@lru_cache(maxsize=16)
def _pinocchio_model(chain: Chain, masses: tuple) -> pin.Model:
    model = pin.Model()
    parent = 0
    mass_of = dict(masses)
    pl = joint_placements(chain)
    for j, origin, axis, link in zip(chain.joints, pl.origins, pl.axes, pl.links):
        joint = pin.JointModelPrismaticUnaligned(axis) if j.kind == PRISMATIC else pin.JointModelRevoluteUnaligned(axis)
        parent = model.addJoint(parent, joint, _se3(origin), j.name)
        if j.name in mass_of:
            mass, com = mass_of[j.name]
            c = link[:3, :3] @ np.array(com) + link[:3, 3]  # link frame -> the joint's motion frame
            model.appendBodyToJoint(parent, pin.Inertia(mass, c, np.eye(3) * 1e-6 * max(mass, 1e-9)), pin.SE3.Identity())
    return model


def gravity_torques(model: RobotModel, q) -> np.ndarray:
    """(n, dof) torques (N m) that gravity exerts on each joint at joint values q (n, dof)."""
    if not model.masses:
        raise ModelError(f"{model.chain.name}: joint compliance needs a mass model (mass, com per joint)")
    masses = tuple(sorted((k, (v.mass, tuple(v.com))) for k, v in model.masses.items()))
    pm = _pinocchio_model(model.chain, masses)
    data = pm.createData()
    q = np.atleast_2d(np.asarray(q, dtype=float))
    return -np.array([pin.computeGeneralizedGravity(pm, data, qi).copy() for qi in q])
