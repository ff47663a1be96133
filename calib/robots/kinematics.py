"""Forward kinematics from one definition, evaluated with numpy (batched) or as CasADi expressions.

The chain's transforms are written once, in :func:`joint_transform`, against a tiny set of operations
(``sin``, ``cos``, ``mat``, ``mul``). :class:`NumpyOps` evaluates them on arrays of poses, :class:`CasadiOps`
builds SX/MX expressions of the joint values and of every kinematic parameter, so the model that is fitted is
the model that is reported. :func:`joint_placements` splits the same transforms into fixed placements and
joint motions, the form URDF, Pinocchio and the compliance model need.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from calib.frames import make_transform, rot_x, rot_y, rot_z, rpy_to_matrix, so3_exp
from calib.robots.chain import JOINT_PARAMETERS, PRISMATIC, Chain, parameter_values


class NumpyOps:
    """The operations on numpy arrays (batched over leading axes)."""

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)

    @staticmethod
    def mat(rows):
        shape = np.broadcast_shapes(*(np.shape(e) for row in rows for e in row))
        out = np.empty(shape + (4, 4))
        for i, row in enumerate(rows):
            for j, e in enumerate(row):
                out[..., i, j] = e
        return out

    @staticmethod
    def mul(A, B):
        return A @ B


class CasadiOps:
    """The operations on CasADi SX/MX expressions."""

    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)

    @staticmethod
    def mat(rows):
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])

    @staticmethod
    def mul(A, B):
        return ca.mtimes(A, B)


def _ry(o, t):
    c, s = o.cos(t), o.sin(t)
    return o.mat([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]])


def _rz_tz(o, t, d):
    """Rz(t) Tz(d): the two commute, one matrix."""
    c, s = o.cos(t), o.sin(t)
    return o.mat([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, d], [0, 0, 0, 1]])


def _rx_tx(o, t, a):
    """Tx(a) Rx(t) = Rx(t) Tx(a): the two commute, one matrix."""
    c, s = o.cos(t), o.sin(t)
    return o.mat([[1, 0, 0, a], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def _xyz_rpy(o, x, y, z, roll, pitch, yaw):
    """Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = o.cos(roll), o.sin(roll), o.cos(pitch), o.sin(pitch), o.cos(yaw), o.sin(yaw)
    return o.mat([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y],
        [-sp, cp * sr, cp * cr, z],
        [0, 0, 0, 1],
    ])


def _axis_motion(o, axis, value, prismatic):
    """Motion along/about a unit axis (fixed numbers) by ``value`` (m or rad)."""
    ux, uy, uz = axis
    if prismatic:
        return o.mat([[1, 0, 0, ux * value], [0, 1, 0, uy * value], [0, 0, 1, uz * value], [0, 0, 0, 1]])
    c, s = o.cos(value), o.sin(value)
    v = 1 - c
    return o.mat([
        [c + ux * ux * v, ux * uy * v - uz * s, ux * uz * v + uy * s, 0],
        [uy * ux * v + uz * s, c + uy * uy * v, uy * uz * v - ux * s, 0],
        [uz * ux * v - uy * s, uz * uy * v + ux * s, c + uz * uz * v, 0],
        [0, 0, 0, 1],
    ])


def joint_transform(o, convention, joint, p, q):
    """T(i-1, i) of one joint; ``p`` its parameters (JOINT_PARAMETERS order), ``q`` its controller value."""
    prismatic = joint.kind == PRISMATIC
    if convention == "urdf":
        x, y, z, roll, pitch, yaw, offset = p
        placement = o.mul(_xyz_rpy(o, x, y, z, *joint.origin[3:]), _xyz_rpy(o, 0, 0, 0, roll, pitch, yaw))
        return o.mul(placement, _axis_motion(o, joint.axis, joint.sign * q + offset, prismatic))
    alpha, a, d, theta, beta = p
    if prismatic:
        d = joint.sign * q + d
    else:
        theta = joint.sign * q + theta
    if convention == "mdh":
        return o.mul(o.mul(_rx_tx(o, alpha, a), _ry(o, beta)), _rz_tz(o, theta, d))
    return o.mul(o.mul(_rz_tz(o, theta, d), _rx_tx(o, alpha, a)), _ry(o, beta))


def _chain_transform(o, chain: Chain, q, p):
    """Base-to-flange transform; ``q`` indexable per joint, ``p`` indexable over the full parameter vector."""
    k = len(JOINT_PARAMETERS[chain.convention])
    T = None
    for i, joint in enumerate(chain.joints):
        Ti = joint_transform(o, chain.convention, joint, [p[i * k + m] for m in range(k)], q[i])
        T = Ti if T is None else o.mul(T, Ti)
    f0 = chain.dof * k
    return o.mul(T, _xyz_rpy(o, *[p[f0 + m] for m in range(6)]))


def fk(chain: Chain, q, params=None) -> np.ndarray:
    """Flange poses in the base frame.

    q: (n, dof) or (dof,) controller joint values (rad / m). params: optional full parameter vector
    (see :func:`calib.robots.chain.parameter_names`), default the chain's own.
    Returns (n, 4, 4) or (4, 4).
    """
    q = np.asarray(q, dtype=float)
    p = parameter_values(chain) if params is None else np.asarray(params, dtype=float)
    cols = [q[..., i] for i in range(chain.dof)]
    return _chain_transform(NumpyOps, chain, cols, list(p))


def fk_symbolic(chain: Chain, q, params):
    """Flange pose as a CasADi 4x4 expression of ``q`` (dof,) and ``params`` (full parameter vector), SX or MX."""
    return _chain_transform(CasadiOps, chain, [q[i] for i in range(chain.dof)], [params[i] for i in range(params.shape[0])])


@dataclass(frozen=True, eq=False)
class Placements:
    """A chain as fixed placements and joint motions (SI):
    ``fk(q) = prod_i origins[i] Motion(axes[i], q_i) @ flange``.

    origins: (dof, 4, 4) from the previous joint's motion frame (the base for the first) to this joint's,
    before its motion, the joint zero folded in; axes: (dof, 3) unit motion axes in the joint's frame, the
    joint's sign included (``Motion`` turns about / slides along it by the controller value ``q``); links:
    (dof, 4, 4) from each motion frame to the joint's own link frame (DH/MDH frame i; identity except for
    standard DH, whose ``Tx(a) Rx(alpha) Ry(beta)`` follows the motion); flange: (4, 4) from the last motion
    frame to the flange.
    """

    origins: np.ndarray
    axes: np.ndarray
    links: np.ndarray
    flange: np.ndarray


def _T(R=None, p=None) -> np.ndarray:
    return make_transform(np.eye(3) if R is None else R, np.zeros(3) if p is None else p)


def motion(axis, value: float, prismatic: bool) -> np.ndarray:
    """(4, 4) motion along (prismatic) or about a unit axis by ``value`` (m or rad)."""
    axis = np.asarray(axis, dtype=float)
    return _T(p=axis * value) if prismatic else _T(R=so3_exp(axis * value))


@functools.lru_cache(maxsize=64)
def joint_placements(chain: Chain) -> Placements:
    """The chain's joints split into fixed placements and motions (see :class:`Placements`); once per chain,
    the arrays read-only."""
    origins, axes, links = [], [], []
    tail = np.eye(4)  # standard DH: the fixed part after the previous joint's motion
    for j in chain.joints:
        prismatic = j.kind == PRISMATIC
        link = np.eye(4)
        if chain.convention == "urdf":
            origin = _T(rpy_to_matrix(j.origin[3:]), j.origin[:3]) @ motion(j.axis, j.offset, prismatic)
            axis = j.sign * np.asarray(j.axis, dtype=float)
        else:
            zero = _T(R=rot_z(j.theta)) @ _T(p=[0, 0, j.d])  # Rz(theta) Tz(d) commutes with the motion
            axis = np.array([0.0, 0.0, float(j.sign)])
            if chain.convention == "mdh":
                origin = _T(R=rot_x(j.alpha)) @ _T(p=[j.a, 0, 0]) @ _T(R=rot_y(j.beta)) @ zero
            else:
                origin = tail @ zero
                link = tail = _T(p=[j.a, 0, 0]) @ _T(R=rot_x(j.alpha)) @ _T(R=rot_y(j.beta))
        origins.append(origin)
        axes.append(axis)
        links.append(link)
    flange = tail @ _T(rpy_to_matrix(chain.flange[3:]), chain.flange[:3])
    arrays = [np.array(origins), np.array(axes), np.array(links), flange]
    for a in arrays:
        a.flags.writeable = False
    return Placements(*arrays)


def joint_axes_symbolic(chain: Chain, q) -> tuple[list, list]:
    """(points, directions): two lists of dof CasADi 3-vectors, a point of each joint axis and its direction
    (the sign with which the joint turns) at joint values q (an SX or DM (dof,)), base frame: each joint's
    fixed placement, then its motion (a rotation about its axis, Rodrigues' formula; a prismatic joint's
    translation does not turn the frames after it)."""
    pl = joint_placements(chain)
    R, p = ca.DM.eye(3), ca.DM.zeros(3)  # the motion frame of the previous joint
    points, dirs = [], []
    for i, (axis, kind) in enumerate(zip(pl.axes, [j.kind for j in chain.joints])):
        p = p + R @ ca.DM(pl.origins[i, :3, 3])
        R = R @ ca.DM(pl.origins[i, :3, :3])
        points.append(p)
        dirs.append(R @ ca.DM(axis))
        if kind == PRISMATIC:
            p = p + R @ ca.DM(axis) * q[i]
        else:
            K = ca.DM([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R = R @ (ca.DM.eye(3) + ca.sin(q[i]) * K + (1 - ca.cos(q[i])) * (K @ K))
    return points, dirs


@functools.lru_cache(maxsize=32)
def _axis_points_function(chain: Chain) -> ca.Function:
    q = ca.SX.sym("q", chain.dof)
    points, dirs = joint_axes_symbolic(chain, q)
    return ca.Function("joint_axes", [q], [ca.horzcat(*points), ca.horzcat(*dirs)])


def joint_axes(chain: Chain, q=None) -> tuple[np.ndarray, np.ndarray]:
    """(points, unit directions) of the joint axes, base frame, m: (dof, 3) each at q = 0 (default), or
    (n, dof, 3) at joint values q (n, dof) (rad / m). The angle and distance between consecutive axes do not
    depend on q: they are what a model and a URDF of one robot must share."""
    if q is None:
        P, D = _axis_points_function(chain)(np.zeros(chain.dof))
        return np.asarray(P).T, np.asarray(D).T
    q = np.atleast_2d(np.asarray(q, dtype=float))
    P, D = (np.asarray(a).reshape(3, len(q), chain.dof).transpose(1, 2, 0) for a in _axis_points_function(chain)(q.T))
    return P, D
