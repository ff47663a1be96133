"""Kinematic chains: frozen descriptions of serial robots (SI units: metres, radians).

Three conventions share one joint type:

- ``"mdh"`` (Craig's modified DH with the Hayati twist):
  ``T(i-1,i) = Rx(alpha_{i-1}) Tx(a_{i-1}) Ry(beta_i) Rz(theta_i) Tz(d_i)``; joint i stores
  ``alpha = alpha_{i-1}`` and ``a = a_{i-1}``.
- ``"dh"`` (standard DH with the Hayati twist): ``T(i-1,i) = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i) Ry(beta_i)``.
- ``"urdf"``: ``T(i-1,i) = Trans(origin xyz) Rot(origin rpy) Motion(axis, value)``, the placement
  (6 parameters) folding every fixed or held joint between two calibrated joints. In the parameter vector its
  rotation is ``roll, pitch, yaw`` *about the placement's own axes after* ``Rot(origin rpy)`` (0 at the
  stored origin): a URDF placement often has pitch = +-90 deg, where increments of the origin's own rpy span
  only two rotations (gimbal lock) and an identification would lose a direction there.

Joint values: ``theta_i = sign_i q_i + theta_i`` (revolute) or ``d_i = sign_i q_i + d_i`` (prismatic) for DH/MDH;
``value = sign_i q_i + offset_i`` for URDF joints. ``lower``/``upper`` bound the controller value ``q``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from calib.frames import matrix_to_rpy, rpy_to_matrix

REVOLUTE = "revolute"
PRISMATIC = "prismatic"
CONVENTIONS = ("mdh", "dh", "urdf")

#: Parameter names of one joint, per convention, in vector order.
JOINT_PARAMETERS = {
    "mdh": ("alpha", "a", "d", "theta", "beta"),
    "dh": ("alpha", "a", "d", "theta", "beta"),
    "urdf": ("x", "y", "z", "roll", "pitch", "yaw", "offset"),
}
FLANGE_PARAMETERS = ("x", "y", "z", "roll", "pitch", "yaw")
LENGTH_PARAMETERS = {"a", "d", "x", "y", "z"}


@dataclass(frozen=True)
class Joint:
    """One joint of a chain; lengths in m, angles in rad."""

    name: str
    kind: str = REVOLUTE
    alpha: float = 0.0
    a: float = 0.0
    d: float = 0.0
    theta: float = 0.0
    beta: float = 0.0
    sign: int = 1
    lower: float = -math.inf
    upper: float = math.inf
    origin: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0


@dataclass(frozen=True)
class Chain:
    """A serial chain, base to tip, with a fixed flange transform (xyz m, rpy rad) after the last joint."""

    name: str
    convention: str
    joints: tuple[Joint, ...]
    flange: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    source: str = field(default="", compare=False)

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints])

    @property
    def is_revolute(self) -> np.ndarray:
        return np.array([j.kind == REVOLUTE for j in self.joints])

    def same_robot(self, other: Chain) -> bool:
        """Whether ``other`` is a chain of the same robot: the same name and joints (a calibrated model of it
        included, whatever its parameters)."""
        return self.name == other.name and self.joint_names == other.joint_names

    @property
    def reach(self) -> float:
        """An upper bound (m) of the distance from the base to the flange: the sum of the link lengths and of the
        prismatic joints' strokes (the larger end of a finite travel: a gantry's reach is its axes'; a prismatic
        joint without limits adds nothing, an underestimate)."""
        stroke = sum(max(abs(j.lower), abs(j.upper)) for j in self.joints
                     if j.kind == PRISMATIC and np.isfinite(j.lower) and np.isfinite(j.upper))
        return float(sum(abs(j.a) + abs(j.d) + np.linalg.norm(j.origin[:3]) for j in self.joints)
                     + np.linalg.norm(self.flange[:3]) + stroke)


FAR_FROM_MODEL = 0.02  # of the reach: a robot is never this far (RMS) from its model; data that are come from
# another robot, frame, unit or column (1 mm on a 1 m arm is a large calibration error)
FAR_FROM_MODEL_TURN = math.radians(10.0)  # nor is its orientation this far off: another angle unit or convention
LENGTH_CHANGE_FAIL = 0.1  # of the reach: no link of a robot is this far from its nominal length (real data: 1 %)


def parameter_names(chain: Chain) -> list[str]:
    """Names of every kinematic parameter of the chain, in vector order: ``j1.alpha, ..., flange.yaw``."""
    names = [f"{j.name}.{p}" for j in chain.joints for p in JOINT_PARAMETERS[chain.convention]]
    return names + [f"flange.{p}" for p in FLANGE_PARAMETERS]


def parameter_values(chain: Chain, reference: Chain | None = None) -> np.ndarray:
    """The chain's kinematic parameters as a vector (m, rad), ordered as :func:`parameter_names`. URDF
    placements give ``x, y, z, roll, pitch, yaw, offset``, the rotation an increment about the placement's own
    axes (module docstring) from ``reference``'s placement (a chain of the same joints; default the chain
    itself: 0, 0, 0), so that ``with_parameters(reference, parameter_values(chain, reference))`` is the chain."""
    vals = []
    for i, j in enumerate(chain.joints):
        if chain.convention == "urdf":
            turn = np.zeros(3) if reference is None else matrix_to_rpy(
                rpy_to_matrix(reference.joints[i].origin[3:]).T @ rpy_to_matrix(j.origin[3:]))
            vals += [*j.origin[:3], *turn, j.offset]
        else:
            vals += [getattr(j, p) for p in JOINT_PARAMETERS[chain.convention]]
    return np.array(vals + list(chain.flange), dtype=float)


def length_parameters(chain: Chain) -> np.ndarray:
    """(n_kin,) mask of the kinematic parameters (:func:`parameter_names`) that are lengths (m) rather than
    angles (rad): a, d, x, y, z, and a prismatic URDF joint's offset (its zero, a length)."""
    prismatic = {j.name for j in chain.joints if j.kind == PRISMATIC}
    return np.array([(par := name.rsplit(".", 1))[1] in LENGTH_PARAMETERS
                     or (par[1] == "offset" and par[0] in prismatic) for name in parameter_names(chain)])


def with_parameters(chain: Chain, values) -> Chain:
    """A copy of the chain with every kinematic parameter taken from ``values`` (see :func:`parameter_names`;
    a URDF placement's rotation increments are folded into its origin rpy)."""
    values = np.asarray(values, dtype=float)
    per = JOINT_PARAMETERS[chain.convention]
    k = len(per)
    joints = []
    for i, j in enumerate(chain.joints):
        v = dict(zip(per, map(float, values[i * k:(i + 1) * k])))
        if chain.convention == "urdf":
            turn = [v["roll"], v["pitch"], v["yaw"]]
            rpy = j.origin[3:] if not any(turn) else map(float, matrix_to_rpy(rpy_to_matrix(j.origin[3:]) @ rpy_to_matrix(turn)))
            origin = (v["x"], v["y"], v["z"], *rpy)
            joints.append(replace(j, origin=origin, offset=v["offset"]))
        else:
            joints.append(replace(j, **v))
    flange = tuple(map(float, values[len(joints) * k:]))
    return replace(chain, joints=tuple(joints), flange=flange)


#: Roles of the kinematic parameters in the error model (:func:`parameter_roles`).
ZERO, GEOMETRIC, HELD = "zero", "geometric", "held"


def parameter_roles(chain: Chain) -> list[str]:
    """The error model of the chain: per kinematic parameter (:func:`parameter_names` order), its role.

    ``"zero"``: a joint zero (``theta`` of a revolute DH/MDH joint, ``d`` of a prismatic one, a URDF joint's
    ``offset``); ``"geometric"``: any other parameter with a geometric error (every DH/MDH parameter, with the
    Hayati twist ``beta`` instead of ``d`` on nominally parallel axes; the 6 placement parameters of a URDF
    joint); ``"held"``: never in error (``beta`` on non-parallel axes, ``d`` on parallel ones, the flange,
    which the targets absorb). The identification frees the zeros at level ``offsets`` and both at level
    ``geometric``; the virtual cell perturbs the same parameters.
    """
    parallel = hayati_joints(chain)
    roles = []
    for i, j in enumerate(chain.joints):
        prismatic = j.kind == PRISMATIC
        for par in JOINT_PARAMETERS[chain.convention]:
            if par == "offset" or (par == "theta" and not prismatic) or (par == "d" and prismatic):
                roles.append(ZERO)
            elif par == "beta":
                roles.append(GEOMETRIC if parallel[i] else HELD)
            elif par == "d" and parallel[i]:
                roles.append(HELD)
            else:
                roles.append(GEOMETRIC)
    return roles + [HELD] * len(FLANGE_PARAMETERS)


#: Consecutive axes within this angle (deg) of parallel are a Hayati pair: a calibrated model's twists, off
#: parallel by hundredths of a degree, keep the nominal model's parameters (with 1e-6 rad, a calibrated IRB 120
#: taken as the nominal of a new campaign estimated d on its near-parallel axes, and lost j2.beta).
PARALLEL_DEG = 1.0


def hayati_joints(chain: Chain, tol: float = math.sin(math.radians(PARALLEL_DEG))) -> list[bool]:
    """For each joint, whether its twist ``beta`` is the Hayati parameter of a nominally parallel axis pair
    (``|sin alpha| < tol``: within :data:`PARALLEL_DEG` of parallel or anti-parallel).

    MDH joint i (i > 1) carries ``alpha_{i-1}``: when it is 0 (mod pi), axes i-1 and i are parallel and
    ``beta_i`` takes the misalignment while ``d_i`` (redundant with ``d_{i-1}`` along the common axis
    direction) stays nominal. DH joint i (i < n) carries ``alpha_i``: when it is 0 (mod pi), axes i and i+1
    are parallel and ``beta_i`` takes the misalignment while ``d_i`` stays nominal. URDF chains report False:
    their placements carry 6 parameters and no such degeneracy.
    """
    n = chain.dof
    if chain.convention == "urdf":
        return [False] * n
    if chain.convention == "mdh":
        return [i > 0 and abs(math.sin(j.alpha)) < tol for i, j in enumerate(chain.joints)]
    return [i < n - 1 and abs(math.sin(j.alpha)) < tol for i, j in enumerate(chain.joints)]
