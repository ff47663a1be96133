"""Numerical inverse kinematics within joint limits, on the nominal or on a perturbed (calibrated) model.

The residual of the tool centre point (TCP) pose ``T(q) = fk(q; params) @ tool`` against a target,

    e(q) = [ p(q) - p_target ;  log(R_target^T R(q)) ]        (3 rows in m, 3 rows in rad),

is a CasADi expression built once per chain, with the kinematic parameters, the tool and the target as
function inputs: one compiled residual and its exact Jacobian serve every target, tool and parameter vector.
The rotation rows are the SO(3) logarithm (a rotation vector in the target frame, its norm the angle error),
so large initial orientation errors converge too; only at an angle of pi is the log not differentiable (a
seed there may fail, and the restarts take over). Position-only mode keeps the first three rows.

From a seed, ``e`` is first driven to zero by damped Gauss-Newton steps, ``dq = -J^T (J J^T + mu I)^-1 e``
(Newton's step for the square pose problem, the minimum-norm step for the underdetermined position problem),
a few evaluations of one compiled function per target: the seed of a list of nearby targets is the previous
solution, and this local solve is what a long list costs. When it does not reach the tolerance in
``NEWTON_ITERATIONS`` steps, or a step would leave the joint limits, the same seed goes to bounded least
squares (:func:`scipy.optimize.least_squares`: trust-region reflective for the pose, dogbox for the position;
every iterate stays within the joint limits; needs SciPy >= 1.16 for the stop at tolerance; an end point short
of the tolerance, as on a joint limit where trust-region reflective stalls, is polished by Gauss-Newton steps
cut back to the limits). The first seed is
the reference configuration ``q_ref``, which lands on the solution of ``q_ref``'s branch (the nearest one for
any reasonable seed). Only when that fails are ``restarts`` further seeds tried, drawn uniformly within the
limits by a fixed generator (reproducible); the converged solution nearest to ``q_ref`` (Euclidean norm in joint
space) is returned. Restart seeds start far from any solution, where Gauss-Newton steps leave the limits and the
bounded solver costs a Python-level iteration per seed: they go all at once through a projected
Levenberg-Marquardt (:func:`_lm_batch`, one mapped evaluation per iteration), which ends most of them, at a
solution or stalled at a local minimum above tolerance; the few it leaves undecided go on to the bounded solver,
and when none reaches the pose, the seeds whose end points came nearest go to it from their start. On 48 random
poses of the UR5, AUBO-i5 and IRB 120, :func:`solve_ik_branches` found the same 244 branches as with the bounded
solver from every seed, in 0.4-0.6 of the time. :func:`solve_ik_batch` takes the Gauss-Newton steps
of many targets, each from its own seed, in one mapped evaluation per step, and hands the ones that do not
converge to :func:`solve_ik`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import NamedTuple

import casadi as ca
import numpy as np

from calib.errors import ReachError
from calib.robots.branches import Branch, flag_tuple, flags, same_flags, unwrap
from calib.robots.chain import Chain, parameter_values, with_parameters
from calib.robots.kinematics import fk, fk_symbolic

#: Below this sin^2 of the angle error (angles < pi/2), the log uses theta / sin(theta) ~ 1 + sin^2 / 6.
_SMALL_SIN2 = 1e-8
#: Half-width (rad, or m for a prismatic joint) of the restart window around q_ref where a limit is infinite.
_UNBOUNDED_HALF_WIDTH = np.pi
#: Seeds tried before a pose is declared unreachable on a required branch.
BRANCH_RESTARTS = 64
#: Seeds tried at least for a chain with more joints than a pose has coordinates (TIAGo's 8 joints: 25 of 300
#: random seeds reached a pose inside its limits; 8 restarts declared it out of reach; 15 to 34 of 300
#: target-nearest seeds, 1 of the first 64, whose batched end point came nearest: the second chance finds it).
REDUNDANT_RESTARTS = 64
#: Restart seeds are the best of this many uniform draws per seed.
_POOL = 32
#: Damped Gauss-Newton steps tried from a seed before bounded least squares takes over.
NEWTON_ITERATIONS = 12
#: Damping of the Gauss-Newton step (mu, relative to the largest diagonal entry of J J^T).
_DAMPING = 1e-12
#: A joint this near a limit (rad / m) is on it: the solves clip to the limits.
ON_LIMIT = 1e-9


@dataclass(frozen=True)
class IKResult:
    """A joint configuration and how well it reaches its target.

    q: (dof,) controller joint values (rad / m), within the chain's limits.
    position_error_m: TCP position error |p(q) - p_target| (m).
    rotation_error_rad: angle of R_target^T R(q) (rad, in [0, pi]); not constrained in position-only mode.
    iterations: residual evaluations of the solve that produced ``q`` (rejected trust-region steps included).
    success: whether the errors are within tolerance (the rotation error only when it is constrained).
    """

    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    success: bool


class _PoseFunctions(NamedTuple):
    """CasADi functions of ``(q (dof,), params (n_params,), tool (4, 4), target (4, 4))``."""

    linearised: ca.Function  # -> e (6,): position (m), rotation vector (rad); de/dq (6, dof); errors (2,):
    #                            |position error| (m), rotation angle (rad), finite everywhere


class _Evaluation:
    """The pose functions of one chain at fixed params, tool and target, evaluated at joint values q on numpy
    buffers in place (CasADi's FunctionBuffer: a quarter of the cost of a Python call with converted arguments,
    which is most of a small solve's time; the outputs are dense, a buffer holds nonzeros only).
    ``evaluation(q)`` -> (e (6,), J (6, dof), errors (2,)), copies."""

    def __init__(self, fns: _PoseFunctions, params: np.ndarray, tool: np.ndarray, target: np.ndarray):
        f = fns.linearised
        self._fixed = [np.ascontiguousarray(a, dtype=float) for a in (params, tool.T, target.T)]  # column-major
        self._q = np.empty(f.size1_in(0))
        self._e, self._J, self._errors = np.empty(6), np.empty((len(self._q), 6)), np.empty(2)
        self._buffer, self._evaluate = f.buffer()
        for i, a in enumerate([self._q, *self._fixed]):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate((self._e, self._J, self._errors)):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._q[:] = q
        self._evaluate()
        if self._buffer.ret() != 0:
            raise RuntimeError("evaluation of the IK residual failed")
        return self._e.copy(), self._J.T.copy(), self._errors.copy()


def _so3_log_symbolic(R):
    """Rotation vector (3,) (rad) of a CasADi 3x3 rotation; returns (log, angle)."""
    v = 0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])  # sin(angle) * axis
    cos_angle = 0.5 * (ca.trace(R) - 1.0)
    sin2 = ca.dot(v, v)
    angle = ca.atan2(ca.sqrt(sin2), cos_angle)
    small = ca.logic_and(sin2 < _SMALL_SIN2, cos_angle > 0)
    log = ca.if_else(small, v * (1.0 + sin2 / 6.0), v * (angle / ca.sqrt(sin2)))
    return log, angle


def _build_pose_functions(chain: Chain) -> _PoseFunctions:
    """Compile the TCP pose residual of ``chain``, its Jacobian and its error norms (see module docstring)."""
    q = ca.SX.sym("q", chain.dof)
    params = ca.SX.sym("params", len(parameter_values(chain)))
    tool = ca.SX.sym("tool", 4, 4)
    target = ca.SX.sym("target", 4, 4)
    T = ca.mtimes(fk_symbolic(chain, q, params), tool)
    dp = T[:3, 3] - target[:3, 3]
    log, angle = _so3_log_symbolic(ca.mtimes(target[:3, :3].T, T[:3, :3]))
    e = ca.vertcat(dp, log)
    inputs, names = [q, params, tool, target], ["q", "params", "tool", "target"]
    errors = ca.vertcat(ca.norm_2(dp), angle)
    return _PoseFunctions(
        linearised=ca.Function("ik_linearised", inputs, [e, ca.densify(ca.jacobian(e, q)), errors], names,
                               ["e", "de_dq", "errors"]),
    )


@functools.lru_cache(maxsize=32)
def _pose_functions(chain: Chain) -> _PoseFunctions:
    """:func:`_build_pose_functions`, once per chain."""
    return _build_pose_functions(chain)


def _within(e: np.ndarray, rows: int, tol_pos: float, tol_rot: float) -> np.ndarray:
    """Whether residuals e (..., rows) are within tolerance: position norm, and rotation norm unless rows == 3."""
    ok = np.linalg.norm(e[..., :3], axis=-1) <= tol_pos
    return ok if rows == 3 else ok & (np.linalg.norm(e[..., 3:], axis=-1) <= tol_rot)


def _step(J: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Damped Gauss-Newton steps ``-J^T (J J^T + mu I)^-1 e`` (k, dof) of Jacobians J (k, rows, dof) and residuals
    e (k, rows), mu ``_DAMPING`` times the largest diagonal entry of J J^T (at least 1); LinAlgError if singular."""
    JJ = J @ J.transpose(0, 2, 1)
    mu = _DAMPING * np.maximum(np.max(np.diagonal(JJ, axis1=1, axis2=2), axis=1), 1.0)
    y = np.linalg.solve(JJ + mu[:, None, None] * np.eye(J.shape[1]), e[:, :, None])
    return -(J.transpose(0, 2, 1) @ y)[:, :, 0]


def _outside(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Whether joint vectors q (..., dof) leave the limits or are not finite."""
    return np.any(q < lower, axis=-1) | np.any(q > upper, axis=-1) | ~np.all(np.isfinite(q), axis=-1)


def _newton_from(evaluation: _Evaluation, seed: np.ndarray, bounds, rows: int, tol_pos: float, tol_rot: float,
                 clip: bool = False):
    """Damped Gauss-Newton from ``seed`` (module docstring): (q, evaluations) once the first ``rows`` residuals
    are within tolerance, or None (not there in ``NEWTON_ITERATIONS`` steps, a step leaving the limits, a
    residual not finite). ``clip``: a step leaving the limits is cut back to them instead (the polish of a
    bounded least-squares end point on a limit)."""
    lower, upper = bounds
    if rows > len(seed):
        return None  # more equations than joints: a least-squares problem, not a root
    q = seed
    for k in range(NEWTON_ITERATIONS + 1):
        e, J, _ = evaluation(q)
        e, J = e[:rows], J[:rows]
        if not np.all(np.isfinite(e)):
            return None
        if _within(e, rows, tol_pos, tol_rot):
            return q, k + 1
        if k == NEWTON_ITERATIONS:
            return None
        try:
            q = q + _step(J[None], e[None])[0]
        except np.linalg.LinAlgError:
            return None
        if clip:
            q = np.clip(q, lower, upper)
        if _outside(q, lower, upper):
            return None
    return None


def _solve_from(evaluation: _Evaluation, seed, bounds, rows: int, tol_pos: float, tol_rot: float, max_iter: int):
    """The first ``rows`` residuals driven within tolerance from ``seed`` (dof,): :func:`_newton_from`, else
    bounded least squares stopped as soon as the residual is within tolerance; (q, evaluations), or None when
    the residual is not finite at the seed.

    The 6-row pose problem uses the trust-region reflective method, the most robust from far seeds; the
    underdetermined 3-row position problem uses dogbox, whose steps stay close to the minimum-norm ones
    (trust-region reflective converges only linearly there).
    """
    def residual(q):
        return evaluation(q)[0][:rows]

    def jacobian(q):
        return evaluation(q)[1][:rows]

    def stop_within_tolerance(intermediate_result):
        if _within(intermediate_result.fun, rows, tol_pos, tol_rot):
            raise StopIteration

    fast = _newton_from(evaluation, seed, bounds, rows, tol_pos, tol_rot)
    if fast is not None:
        return fast
    if not np.all(np.isfinite(residual(seed))):
        return None
    # 0.7 s to import: only when the local solve did not do
    from scipy.optimize import least_squares
    sol = least_squares(residual, seed, jac=jacobian, bounds=bounds, method="dogbox" if rows == 3 else "trf",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=max_iter, callback=stop_within_tolerance)
    if not _within(sol.fun, rows, tol_pos, tol_rot):  # a solution on a limit, where trf stalls (6e-9 m left)
        polished = _newton_from(evaluation, sol.x, bounds, rows, tol_pos, tol_rot, clip=True)
        if polished is not None:
            return polished[0], sol.nfev + polished[1]
    return sol.x, sol.nfev


#: Iterations of the batched Levenberg-Marquardt stage of the restart seeds (:func:`_lm_batch`).
LM_ITERATIONS = 60
#: Seeds solved at once when one solution is enough (a branch's: its nearest seeds usually reach it).
_CHUNK = 8
#: Seeds given to the bounded solver from their start when the batch reached no solution: those whose LM end
#: point came nearest (the LM stalls short of some solutions on a joint limit the bounded solver reaches).
_SECOND = 8
#: A seed whose accepted step lowers the squared residual by less than this share of it has stalled at a
#: local minimum (the residual above tolerance: a failure; scipy's ftol criterion).
_STALL = 1e-10


def _lm_batch(fns: _PoseFunctions, seeds: np.ndarray, bounds, params: np.ndarray, tool: np.ndarray,
              target: np.ndarray, rows: int, tol_pos: float, tol_rot: float):
    """Projected Levenberg-Marquardt from every seed (n, dof) at once towards one ``target`` (4, 4), one mapped
    evaluation of the pose functions per iteration: the step ``-(J^T J + lambda diag(J^T J))^-1 J^T e`` over the
    joints not held on a limit their gradient presses them against (an active set), clipped to the limits, kept
    when it lowers |e|^2 (lambda / 3) and refused otherwise (lambda * 2), for ``LM_ITERATIONS`` iterations.
    Restart seeds are far from the solution, where Gauss-Newton steps leave the limits and scipy's bounded solver
    costs a Python-level iteration per seed; here n seeds cost about what one does.

    Returns (q (n, dof), state (n,): 1 within tolerance, -1 stalled above it at a local minimum (or not finite),
    0 undecided (for the bounded solver), evaluations (n,))."""
    lower, upper = bounds
    n, dof = seeds.shape
    fixed = (ca.DM(params), ca.DM(tool), ca.DM(target))

    def evaluate(q):  # (m, dof) -> e (m, rows), J (m, rows, dof)
        e, J, _ = (m.full() for m in fns.linearised.map(len(q))(q.T, *fixed))
        return e.T[:, :rows], J.reshape(6, len(q), dof).transpose(1, 0, 2)[:, :rows]

    q = seeds.copy()
    e, J = evaluate(q)
    cost = np.einsum("ni,ni->n", e, e)
    state = np.where(np.isfinite(cost), 0, -1)
    state[(state == 0) & _within(e, rows, tol_pos, tol_rot)] = 1
    evaluations = np.ones(n, int)
    lam = np.full(n, 1e-3)
    eye = np.eye(dof)
    for _ in range(LM_ITERATIONS):
        a = np.flatnonzero(state == 0)
        if not len(a):
            break
        qa, ea, Ja, la = q[a], e[a], J[a], lam[a]
        g = np.einsum("nij,ni->nj", Ja, ea)
        free = ~(((qa <= lower) & (g > 0)) | ((qa >= upper) & (g < 0)))  # a joint held on the limit it presses on
        H = (Ja.transpose(0, 2, 1) @ Ja) * (free[:, :, None] & free[:, None, :])
        d = np.diagonal(H, axis1=1, axis2=2)
        scale = np.where(free, np.maximum(d, 1e-12 * np.maximum(d.max(axis=1, keepdims=True), 1.0)), 1.0)
        try:
            step = -np.linalg.solve(H + (np.where(free, la[:, None], 1.0) * scale)[:, :, None] * eye,
                                    (g * free)[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break  # left undecided: the bounded solver takes them
        trial = np.clip(qa + step, lower, upper)
        e_t, J_t = evaluate(trial)
        cost_t = np.einsum("ni,ni->n", e_t, e_t)
        evaluations[a] += 1
        better = np.isfinite(cost_t) & (cost_t < cost[a])
        stalled = better & (cost[a] - cost_t <= _STALL * cost[a])
        k = a[better]
        q[k], e[k], J[k], cost[k] = trial[better], e_t[better], J_t[better], cost_t[better]
        lam[a] = np.where(better, np.maximum(la / 3.0, 1e-12), la * 2.0)
        state[k[_within(e[k], rows, tol_pos, tol_rot)]] = 1
        state[a[stalled & (state[a] == 0)]] = -1
        state[a[(lam[a] > 1e12) & (state[a] == 0)]] = -1  # no step of any length lowers the residual: a minimum
    return q, state, evaluations


def _restart_seeds(chain: Chain, q_ref: np.ndarray, n: int, branch=None, target=None, tool=None,
                   params=None) -> np.ndarray:
    """(n, dof) seeds within the limits (q_ref +- pi where a limit is infinite), reproducible: from a uniform pool,
    those on ``branch`` (when given: a seed on the branch seldom leaves it, crossing to another needs a
    singularity) whose tool pose is nearest to ``target`` (when given; position error plus 0.1 m per rad of
    rotation), else uniform draws."""
    lo = np.where(np.isfinite(chain.lower), chain.lower, q_ref - _UNBOUNDED_HALF_WIDTH)
    hi = np.where(np.isfinite(chain.upper), chain.upper, q_ref + _UNBOUNDED_HALF_WIDTH)
    rng = np.random.default_rng(0)
    if target is None and (branch is None or flags(chain, q_ref) is None):
        return rng.uniform(lo, hi, size=(n, chain.dof))
    pool = rng.uniform(lo, hi, size=(_POOL * n, chain.dof))
    if branch is not None and flags(chain, q_ref) is not None:
        pool = pool[(flags(chain, pool) == np.asarray(branch)).all(axis=1)]
    if target is not None and len(pool):
        T = fk(chain, pool, params) @ (np.eye(4) if tool is None else tool)
        target = np.asarray(target, dtype=float)
        cos = np.clip((np.einsum("nij,ij->n", T[:, :3, :3], target[:3, :3]) - 1) / 2, -1, 1)
        distance = np.linalg.norm(T[:, :3, 3] - target[:3, 3], axis=1) + 0.1 * np.arccos(cos)
        pool = pool[np.argsort(distance, kind="stable")]
    return np.vstack([pool[:n], rng.uniform(lo, hi, size=(max(0, n - len(pool)), chain.dof))])


def _beyond_reach(chain: Chain, params: np.ndarray, tool, target: np.ndarray) -> tuple[float, float] | None:
    """(distance of the target from the base, the links' and the tool's span) (m) when the target (4, 4) is
    certainly out of reach, else None. The sum of the link lengths bounds the reach of revolute joints only (a
    slide's zero offset and a travel without limits are not in :attr:`Chain.reach` as a bound): None for a chain
    with a prismatic joint."""
    if not chain.is_revolute.all():
        return None
    span = with_parameters(chain, params).reach + (0.0 if tool is None else float(np.linalg.norm(tool[:3, 3])))
    distance = float(np.linalg.norm(target[:3, 3]))
    return (distance, span) if distance > span * (1 + 1e-9) else None


class _Problem:
    """One IK problem: a chain at fixed parameters, tool and target, with its tolerances (see :func:`solve_ik`)."""

    def __init__(self, chain: Chain, target, tool=None, params=None, position_only: bool = False,
                 tol_pos: float = 1e-10, tol_rot: float = 1e-10, max_iter: int = 100):
        self.chain, self.position_only = chain, position_only
        self.fns = _pose_functions(chain)
        self.params = parameter_values(chain) if params is None else np.asarray(params, dtype=float)
        self.tool = None if tool is None else np.asarray(tool, dtype=float)
        self.target = np.asarray(target, dtype=float)
        self.evaluation = _Evaluation(self.fns, self.params, np.eye(4) if tool is None else self.tool, self.target)
        self.bounds = (chain.lower, chain.upper)
        self.rows = 3 if position_only else 6
        self.tol_pos, self.tol_rot, self.max_iter = tol_pos, tol_rot, max_iter

    def result(self, q: np.ndarray, evaluations: int) -> IKResult:
        pos_err, rot_err = self.evaluation(q)[2]
        success = pos_err <= self.tol_pos and (self.position_only or rot_err <= self.tol_rot)
        return IKResult(q, float(pos_err), float(rot_err), int(evaluations), bool(success))

    def attempt(self, seed) -> IKResult | None:
        """From one seed (:func:`_solve_from`); None when the residual is not finite there."""
        solved = _solve_from(self.evaluation, seed, self.bounds, self.rows, self.tol_pos, self.tol_rot, self.max_iter)
        return None if solved is None else self.result(*solved)

    def from_seeds(self, seeds: np.ndarray, enough=None) -> list[IKResult]:
        """The end points of ``seeds`` (n, dof) not lost to a non-finite residual: by :func:`_lm_batch`, the ones
        it leaves undecided by :func:`_solve_from` from its end point. With ``enough`` (a predicate of an
        IKResult), in order until it holds for one found: the first seed alone by :func:`_solve_from` (the
        nearest one of a branch usually reaches it), then ``_CHUNK`` seeds at a time. When none reaches the
        target, the ``_SECOND`` seeds whose end points came nearest go to :func:`_solve_from` from their start
        (the LM's basins are not the bounded solver's: it stalls short of some solutions on a joint limit)."""
        seeds = np.asarray(seeds, dtype=float)
        if enough is None:
            out, missed = self._batch(seeds)
        else:
            out, missed = ([] if not len(seeds) or (r := self.attempt(seeds[0])) is None else [r]), []
            for start in range(1, len(seeds), _CHUNK):
                if any(enough(r) for r in out):
                    break
                found, near = self._batch(seeds[start:start + _CHUNK], enough)
                out, missed = out + found, missed + [(e, start + k) for e, k in near]
        if not any(r.success for r in out):
            for _, k in sorted(missed)[:_SECOND]:
                if (r := self.attempt(seeds[k])) is not None:
                    out.append(r)
                    if r.success and (enough is None or enough(r)):
                        break
        return out

    def _batch(self, seeds: np.ndarray, enough=None) -> tuple[list[IKResult], list[tuple[float, int]]]:
        """:func:`_lm_batch` of ``seeds``, then the bounded solver for the undecided (until ``enough``): (the
        results, (error sum, index) of the seeds that reached no solution)."""
        if not len(seeds):
            return [], []
        q, state, used = _lm_batch(self.fns, seeds, self.bounds, self.params,
                                   np.eye(4) if self.tool is None else self.tool, self.target, self.rows,
                                   self.tol_pos, self.tol_rot)
        ended = {k: self.result(q[k], used[k]) for k in np.flatnonzero(state != 0) if np.all(np.isfinite(q[k]))}
        for k in np.flatnonzero(state == 0):
            if enough is not None and any(enough(r) for r in ended.values()):
                break
            r = self.attempt(q[k])
            if r is not None:
                ended[k] = replace(r, iterations=r.iterations + int(used[k]))
        kept = {k: r for k, r in ended.items() if np.isfinite(r.position_error_m) and np.isfinite(r.rotation_error_rad)}
        missed = [(r.position_error_m + r.rotation_error_rad, int(k)) for k, r in kept.items() if not r.success]
        return list(kept.values()), missed


def solve_ik(chain: Chain, target, q_ref, *, tool=None, position_only: bool = False, params=None,
             tol_pos: float = 1e-10, tol_rot: float = 1e-10, max_iter: int = 100, restarts: int = 8,
             label: str = "target", raise_on_failure: bool = True, branch=None, near=None) -> IKResult:
    """Joint values placing the TCP at ``target``, within the joint limits, nearest to ``q_ref``.

    chain: the robot; target: (4, 4) TCP pose in the base frame (m); q_ref: (dof,) reference and first seed
    (rad / m), clipped into the limits; tool: (4, 4) flange-to-TCP transform, default identity;
    position_only: reach the TCP position only (orientation free); params: full kinematic parameter vector
    (:func:`calib.robots.chain.parameter_names`), default the chain's own; tol_pos (m), tol_rot (rad): success
    tolerances on the position error norm and on the rotation angle; max_iter: residual evaluations per seed;
    restarts: extra seeds tried when ``q_ref`` fails (see module docstring); label: names the pose in errors;
    branch: the flags (shoulder, elbow, wrist) the solution must have (:mod:`calib.robots.branches`; None: any):
    a solution on another branch counts as a failure, and at least ``BRANCH_RESTARTS`` seeds are tried before
    the error names the branches the pose is reachable on; near (rad / m, or None): a solution with every joint
    within it of ``q_ref`` counts as on the branch whatever its flags (:func:`solve_ik_batch`). Joints of more
    than one turn of travel come back at the value nearest to ``q_ref`` (the shortest move on the branch).

    Raises :class:`ReachError` naming ``label`` when no seed reaches the tolerance on the branch, unless
    ``raise_on_failure`` is False: the best attempt (smallest sum of position and rotation errors; one that
    reached the pose on another branch only where no attempt failed) is then returned with success False.
    """
    q_ref = np.asarray(q_ref, dtype=float)
    problem = _Problem(chain, target, tool, params, position_only, tol_pos, tol_rot, max_iter)

    def on_branch(r: IKResult | None) -> bool:
        if r is None or not r.success:
            return False
        if branch is None or same_flags(flag_tuple(chain, r.q), branch):
            return True
        return near is not None and bool(np.all(np.abs(unwrap(chain, r.q, q_ref) - q_ref) <= near))

    def unwrapped(r: IKResult) -> IKResult:
        return replace(r, q=unwrap(chain, r.q, q_ref))

    first = problem.attempt(np.clip(q_ref, chain.lower, chain.upper))
    if on_branch(first):
        return unwrapped(first)
    beyond = _beyond_reach(chain, problem.params, problem.tool, problem.target)
    if beyond is not None and (raise_on_failure or first is not None):  # no seed can do better
        if raise_on_failure:
            raise ReachError(f"{label}: {chain.name} cannot reach it: {beyond[0] * 1e3:.4g} mm from the base, "
                             f"beyond the {beyond[1] * 1e3:.4g} mm its links and tool span")
        return first
    n = restarts if branch is None else max(restarts, BRANCH_RESTARTS)
    if chain.dof > 6 and restarts:  # a redundant arm: a limits-bound solution set few random seeds find
        n = max(n, REDUNDANT_RESTARTS)
    seeds = _restart_seeds(chain, q_ref, n, branch, target, problem.tool, problem.params)
    # with a branch, a 6R arm's solution on it is unique up to whole turns: one found, no need to look further
    tried = ([first] if first is not None else []) + problem.from_seeds(
        seeds, enough=None if branch is None else on_branch)
    solved = [unwrapped(r) for r in tried if on_branch(r)]
    if solved:
        return min(solved, key=lambda r: np.linalg.norm(r.q - q_ref))
    elsewhere = sorted({Branch(flag_tuple(chain, r.q), ()).label() for r in tried if r.success})
    if elsewhere and branch is not None and raise_on_failure:
        raise ReachError(f"{label}: {chain.name} reaches it within its joint limits only on other branches "
                         f"(shoulder, elbow, wrist {', '.join(elsewhere)}), not on {Branch(tuple(branch), ()).label()}")
    if not tried:
        raise ReachError(f"{label}: the pose residual of {chain.name} is not finite at any of {1 + n} seeds")
    off = [r for r in tried if not r.success]  # where every attempt landed on another branch, the best of those
    best = min(off or tried, key=lambda r: r.position_error_m + (0.0 if position_only else r.rotation_error_rad))
    if not raise_on_failure:
        return replace(best, success=False)
    what = "position" if position_only else "pose"
    rotation = "" if position_only else f", rotation error {np.degrees(best.rotation_error_rad):.4g} deg"
    held = best.position_error_m <= 1e-3 * chain.reach  # the position nearly reached: the orientation fails
    few = ("" if position_only or chain.dof >= 6 or not held else
           f"; {chain.dof} joints hold {chain.dof} of a pose's 6 coordinates: only the orientations their axes "
           f"allow there can be reached")
    pressed = [j.name for j, v in zip(chain.joints, best.q) if min(abs(v - j.lower), abs(v - j.upper)) <= ON_LIMIT]
    where = (f"within its joint limits ({', '.join(pressed)} on a limit at the best attempt)" if pressed else
             "(no joint on a limit at the best attempt: a singularity, or a pose out of the workspace?)")
    raise ReachError(
        f"{label}: {chain.name} cannot reach the {what} {where}: best position error "
        f"{best.position_error_m * 1e3:.4g} mm{rotation} (tolerances {tol_pos:.3g} m"
        f"{'' if position_only else f', {tol_rot:.3g} rad'}; {1 + n} seeds){few}")


def solve_ik_branches(chain: Chain, target, q_ref, **options) -> list[IKResult]:
    """One solution of ``target`` per branch reachable within the limits (:func:`solve_ik` options), each the
    nearest to ``q_ref`` of its branch, nearest first; [] when none is found. From ``q_ref`` and
    ``BRANCH_RESTARTS`` random seeds; for a 6R arm then each of the 8 flag triples none of them reached, sought
    by :func:`solve_ik` on that branch (random seeds left a branch of small basin unfound: 16 of 160 on a PUMA-like
    arm, 7 of 56 on the AUBO-i5)."""
    options = {k: v for k, v in options.items() if k not in ("branch", "raise_on_failure", "restarts")}
    first = solve_ik(chain, target, q_ref, raise_on_failure=False, restarts=0, **options)
    found = [first] if first.success else []
    problem = _Problem(chain, target, **{k: v for k, v in options.items() if k not in ("label", "near")})
    q_ref = np.asarray(q_ref, dtype=float)
    found += [replace(r, q=unwrap(chain, r.q, q_ref))
              for r in problem.from_seeds(_restart_seeds(chain, q_ref, BRANCH_RESTARTS)) if r.success]
    if flag_tuple(chain, q_ref) is not None:
        seen = [flag_tuple(chain, r.q) for r in found]
        for f in ((a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)):
            if any(same_flags(f, g) for g in seen):
                continue
            r = solve_ik(chain, target, q_ref, raise_on_failure=False, branch=f, **options)
            if r.success and same_flags(flag_tuple(chain, r.q), f):
                found.append(r)
    best = {}
    for r in found:
        key = flag_tuple(chain, r.q)
        if key not in best or np.linalg.norm(r.q - q_ref) < np.linalg.norm(best[key].q - q_ref):
            best[key] = r
    return sorted(best.values(), key=lambda r: np.linalg.norm(r.q - q_ref))


def _newton_batch(fns: _PoseFunctions, seeds: np.ndarray, bounds, params: np.ndarray, tool: np.ndarray,
                  targets: np.ndarray, rows: int, tol_pos: float, tol_rot: float):
    """:func:`_newton_from` of n problems at once, the targets (n, 4, 4), the function evaluated over all of
    them in one mapped call per step. Returns (q (n, dof), converged (n,), evaluations (n,) until converged,
    errors (2, n): position error (m) and rotation angle (rad) at q)."""
    lower, upper = bounds
    n, dof = seeds.shape
    linearised = fns.linearised.map(n)
    fixed = (ca.DM(params), ca.DM(tool), ca.DM(np.concatenate(list(targets), axis=1)))
    q, active, done, evaluations = seeds.copy(), np.ones(n, bool), np.zeros(n, bool), np.zeros(n, int)
    for k in range(NEWTON_ITERATIONS + 1):
        e, J, errors = (m.full() for m in linearised(q.T, *fixed))  # at q, which does not move once converged
        e, J = e.T[:, :rows], J.reshape(6, n, dof).transpose(1, 0, 2)[:, :rows]
        active &= np.all(np.isfinite(e), axis=1)
        within = active & _within(e, rows, tol_pos, tol_rot)
        done |= within
        evaluations[within] = k + 1
        active &= ~within
        if k == NEWTON_ITERATIONS or not active.any() or rows > dof:  # rows > dof: least squares, not a root
            break
        a = np.flatnonzero(active)
        try:
            q[a] = q[a] + _step(J[a], e[a])
        except np.linalg.LinAlgError:
            break  # one singular system: the rest go the one-by-one way
        active[a[_outside(q[a], lower, upper)]] = False
    return q, done, evaluations, errors


def solve_ik_batch(chain: Chain, targets, seeds, *, branches=None, labels=None, tool=None,
                   position_only: bool = False, params=None, tol_pos: float = 1e-10, tol_rot: float = 1e-10,
                   near=None, **options) -> list[IKResult]:
    """:func:`solve_ik` of each of ``targets`` (n, 4, 4) from its own seed ``seeds[k]`` (n, dof) on its branch
    ``branches[k]`` (None: any), with the local solves of all targets at once (one mapped evaluation per
    Gauss-Newton step): for a list of targets whose seeds are near (a calibrated model seeded with the nominal
    solutions), the per-target cost of a Python loop is gone. A target not solved so (not converged, a step
    leaving the limits, landed off its branch) goes through :func:`solve_ik` with its restarts.

    labels: n names for errors (default ``"target k"``); near: (n,), (n, dof) (each joint its own) or one value: a
    local solution with every joint within this (rad / m) of its seed is kept whatever its flags (None, or
    negative: never): near a
    singularity surface a move of hundredths of a degree changes them, and a solution that close is the seed's
    own configuration, no flip (a calibrated command from the nominal solution: the nominal wrist point 0.1 mm
    from the shoulder plane had its command sought on the far side of the branch, j4 turned by 185 deg);
    options: further keyword arguments of :func:`solve_ik` (max_iter, restarts, raise_on_failure). Raises
    :class:`ReachError` as :func:`solve_ik`, at the first target in order that cannot be reached.
    """
    targets = np.asarray(targets, dtype=float)
    n = len(targets)
    if n == 0:
        return []
    refs = np.asarray(seeds, dtype=float).reshape(n, chain.dof)
    seeds = np.clip(refs, chain.lower, chain.upper)
    branches = [None] * n if branches is None else list(branches)
    labels = [f"target {k}" for k in range(n)] if labels is None else list(labels)
    if near is not None:  # (n, dof): a radius per target and joint
        near = np.asarray(near, dtype=float)
        near = np.broadcast_to(near[:, None] if near.ndim == 1 else near, (n, chain.dof))
    else:
        near = [None] * n
    fns = _pose_functions(chain)
    p = parameter_values(chain) if params is None else np.asarray(params, dtype=float)
    tool_m = np.eye(4) if tool is None else np.asarray(tool, dtype=float)
    rows = 3 if position_only else 6
    q, done, evaluations, errors = _newton_batch(fns, seeds, (chain.lower, chain.upper), p, tool_m, targets, rows,
                                                 tol_pos, tol_rot)
    f = flags(chain, q)
    if f is not None:
        close = [near[k] is not None and bool(np.all(np.abs(q[k] - seeds[k]) <= near[k])) for k in range(n)]
        done &= np.array([close[k] or same_flags(tuple(int(v) for v in f[k]), b) for k, b in enumerate(branches)])
    results = []
    for k in range(n):
        if done[k]:
            results.append(IKResult(unwrap(chain, q[k], refs[k]), float(errors[0, k]), float(errors[1, k]),
                                    int(evaluations[k]), True))
        else:
            results.append(solve_ik(chain, targets[k], refs[k], tool=tool, position_only=position_only,
                                    params=params, tol_pos=tol_pos, tol_rot=tol_rot, label=labels[k],
                                    branch=branches[k], near=near[k], **options))
    return results


def solve_ik_many(chain: Chain, targets, q_ref, *, labels=None, **options) -> list[IKResult]:
    """:func:`solve_ik` for each of ``targets`` (n, 4, 4) in order, each seeded from the previous solution.

    q_ref: (dof,) reference of the first target; labels: n names for errors, default ``"pose k"``;
    options: keyword arguments of :func:`solve_ik` (tool, position_only, params, tolerances, ...).
    Returns n results; raises :class:`ReachError` at the first unreachable target.
    """
    targets = np.asarray(targets, dtype=float)
    labels = [f"pose {k}" for k in range(len(targets))] if labels is None else list(labels)
    results, q = [], np.asarray(q_ref, dtype=float)
    for target, label in zip(targets, labels, strict=True):
        results.append(solve_ik(chain, target, q, label=label, **options))
        q = results[-1].q
    return results
