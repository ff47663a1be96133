"""Candidate poses for a calibration campaign: joint vectors the instrument can measure.

Candidates are quasi-random joint vectors (scrambled Sobol) within the joint limits that the instrument can
measure: every target inside a workspace box (measurement frame) and above the robot's mounting plane,
within the instrument's range, facing the instrument (the angle between the SMR's axis and the line of sight
to the instrument at the measurement-frame origin within the acceptance cone), the flange away from
singularities, and, given a URDF with collision geometry, no self-collision (:mod:`calib.robots.collision`).
Occlusion of the line of sight by the robot is not checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from calib.errors import InputError
from calib.robots.chain import Chain, parameter_values
from calib.robots.kinematics import fk, fk_symbolic, joint_axes
from calib.robots.model import RobotModel
from calib.robots.predict import effective_joints, target_transforms
from calib.robots.collision import SelfCollision


@dataclass(frozen=True)
class Workspace:
    """Where a pose can be measured (SI: m, rad).

    box_min, box_max: (3,) every target inside this box of the measurement frame; floor: every target, and
    the arm (its joint axes' points from the third joint on, the elbow and wrist, and the flange), this far
    above the robot's mounting plane (base-frame z); min_distance, max_distance: the instrument's range;
    acceptance: half-angle of the SMR's acceptance cone; axis: the SMR's axis in the target frame (the flange
    frame for position-only targets); min_singular: smallest singular value of the flange's geometric
    Jacobian with its linear rows divided by the robot's reach (dimensionless; 0 at a singularity);
    collision: the robot's self-collision model (:mod:`calib.robots.collision`), or None for no test.
    """

    box_min: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    box_max: tuple[float, float, float] = (math.inf, math.inf, math.inf)
    floor: float = 0.05
    min_distance: float = 1.0
    max_distance: float = 30.0
    acceptance: float = math.radians(30.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    min_singular: float = 0.05
    collision: SelfCollision | None = None


def joint_box(chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (dof,) joint limits; unbounded joints are taken over [-pi, pi] (rad, or m for a prismatic
    one: a loader refuses values beyond 100)."""
    lo = np.where(np.isfinite(chain.lower), chain.lower, -math.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, math.pi)
    return lo, hi


@lru_cache(maxsize=8)
def _flange_jacobian(chain: Chain) -> ca.Function:
    """CasADi function q (dof,) -> geometric Jacobian (6, dof) of the flange: linear rows (m/rad), angular."""
    q = ca.SX.sym("q", chain.dof)
    T = fk_symbolic(chain, q, ca.DM(parameter_values(chain)))
    R = T[:3, :3]
    dR = ca.jacobian(ca.vec(R), q)
    w = []
    for i in range(chain.dof):
        W = ca.mtimes(ca.reshape(dR[:, i], 3, 3), R.T)  # skew(omega_i)
        w.append(ca.vertcat(W[2, 1], W[0, 2], W[1, 0]))
    return ca.Function("flange_jacobian", [q], [ca.vertcat(ca.jacobian(T[:3, 3], q), ca.horzcat(*w))])


def flange_jacobians(chain: Chain, q: np.ndarray) -> np.ndarray:
    """(n, 6, dof) geometric Jacobians of the flange (base frame; linear velocity of the flange origin)."""
    out = np.array(_flange_jacobian(chain).map(len(q))(q.T))
    return out.reshape(6, len(q), chain.dof).transpose(1, 0, 2)


def min_singular_values(chain: Chain, q: np.ndarray) -> np.ndarray:
    """(n,) smallest singular value of each flange Jacobian, linear rows divided by the chain's reach."""
    J = flange_jacobians(chain, q)
    J[:, :3] /= chain.reach
    return np.linalg.svd(J, compute_uv=False)[:, -1]


def measurable(model: RobotModel, q: np.ndarray, ws: Workspace) -> dict[str, np.ndarray]:
    """Which poses q (n, dof) pass each test of ``ws``: name -> (n,) bool, for every target of ``model``
    (whose ``measurement_to_base`` places the robot). The singularity test runs on the poses passing the others."""
    T_bf = fk(model.chain, effective_joints(model, q))
    T_ft = target_transforms(model, list(model.targets))  # (k, 4, 4)
    p_base = np.einsum("nij,kj->nki", T_bf[:, :3, :3], T_ft[:, :3, 3]) + T_bf[:, None, :3, 3]
    R_mb, t_mb = model.measurement_to_base[:3, :3], model.measurement_to_base[:3, 3]
    p = p_base @ R_mb.T + t_mb  # (n, k, 3) measurement frame
    dist = np.linalg.norm(p, axis=2)
    a_flange = np.einsum("kij,j->ki", T_ft[:, :3, :3], np.asarray(ws.axis, float) / np.linalg.norm(ws.axis))
    axis = np.einsum("ij,njl,kl->nki", R_mb, T_bf[:, :3, :3], a_flange)
    cos_view = -np.einsum("nki,nki->nk", axis, p) / dist  # line of sight: target -> instrument at the origin
    tests = {
        "box": np.all((p >= ws.box_min) & (p <= ws.box_max), axis=(1, 2)),
        "floor": np.all(p_base[:, :, 2] > ws.floor, axis=1) & (T_bf[:, 2, 3] > ws.floor),
        "range": np.all((dist >= ws.min_distance) & (dist <= ws.max_distance), axis=1),
        "cone": np.all(cos_view >= math.cos(ws.acceptance), axis=1),
    }
    ok = np.logical_and.reduce(list(tests.values()))
    if ok.any():  # the arm too, on the poses the cheap tests pass (0.1 s a batch): an elbow under the table is no
        # pose a robot can take; the joints that move up and down (the first two stand where the robot is built)
        arm = joint_axes(model.chain, effective_joints(model, q[ok]))[0][:, 2:, 2]
        tests["floor"][np.flatnonzero(ok)[~np.all(arm > ws.floor, axis=1)]] = False
        ok = np.logical_and.reduce(list(tests.values()))
    singular = np.zeros(len(q), bool)
    if ok.any():
        singular[ok] = min_singular_values(model.chain, effective_joints(model, q[ok])) >= ws.min_singular
    tests["singularity"] = singular | ~ok
    if ws.collision is not None:
        ok &= singular
        free = np.zeros(len(q), bool)
        if ok.any():
            free[ok] = ws.collision.free(q[ok])
        tests["collision"] = free | ~ok
    return tests


TEST_OPTIONS = {"box": "--box-mm", "floor": "--floor-mm", "range": "--range-m",
                "cone": "--acceptance-angle, --smr-axis", "singularity": "--min-singular",
                "collision": "--collision-margin-mm"}  # calib design's option for each test


def candidate_poses(model: RobotModel, ws: Workspace, n: int, seed: int, batch: int = 2 ** 14,
                    max_draws: int = 2 ** 23) -> tuple[np.ndarray, dict]:
    """n measurable joint vectors (n, dof) from a scrambled Sobol sequence (seeded) over the joint limits.

    Returns (q, report): report counts the points drawn and those each test rejected (a point can fail
    several). Raises InputError when fewer than n pass within ``max_draws`` points.
    """
    lo, hi = joint_box(model.chain)
    from scipy.stats import qmc  # scipy.stats takes a second to import: only where candidates are drawn

    sobol = qmc.Sobol(model.chain.dof, scramble=True, rng=np.random.default_rng(seed))
    kept, drawn, rejected, alone = [], 0, {}, {}
    while sum(map(len, kept)) < n:
        # none passing yet: fewer than 3 in ``drawn`` pass (95 %), so that n would need more than max_draws
        hopeless = drawn and not sum(map(len, kept)) and n * drawn / 3 > max_draws
        if drawn >= max_draws or hopeless:  # the tests that turn away poses every other test lets through
            gates = ", ".join(f"'{k}' ({TEST_OPTIONS[k]}) {v}" for k, v in sorted(alone.items(), key=lambda kv: -kv[1])
                              if v)
            raise InputError(f"only {sum(map(len, kept))} of {drawn} candidate poses are measurable, {n} asked "
                             f"for; the poses only one test rejects, by test: {gates or 'none'}: widen those")
        q = lo + sobol.random(batch) * (hi - lo)
        tests = measurable(model, q, ws)
        drawn += batch
        fails = np.sum([~passed for passed in tests.values()], axis=0)  # (batch,) tests each pose fails
        for name, passed in tests.items():
            rejected[name] = rejected.get(name, 0) + int(np.count_nonzero(~passed))
            alone[name] = alone.get(name, 0) + int(np.count_nonzero(~passed & (fails == 1)))
        kept.append(q[np.logical_and.reduce(list(tests.values()))])
    return np.concatenate(kept)[:n], {"drawn": drawn, "rejected": rejected}
