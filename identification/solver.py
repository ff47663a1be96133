"""Least-squares identification: robust start, identifiability, Levenberg-Marquardt, outliers, statistics.

The solver works on the weighted residuals of :class:`identification.problem.Problem` (each coordinate
divided by its sigma), in scaled variables (parameter / scale), with Marquardt's diagonal damping. Priors
add rows ``(x - mean) / sigma``; bounds clip the steps. After convergence, rows whose normalised residual
exceeds a threshold are excluded and the fit repeated; the fitted angles are reported within half a turn of
nominal. The covariance of the estimates is ``sigma_hat^2 (J^T J)^-1`` with ``sigma_hat^2 = weighted RSS /
(m - p)`` when every pose has one row, and the least-squares estimate's under an error each pose's rows share
when poses have several (:func:`covariance`).

Every function is a pure function of its arguments: row weights (m,) (0 excludes a row) are passed in and
returned in the :class:`Fit`, never stored on the problem.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from calib.errors import FitError
from identification.identifiability import Identifiability, analyse
from identification.joint_noise import CHUNK_POSES, JitterSums, jitter_columns, jitter_sums, moment_rows, pose_chunks
from identification.joint_noise import solve as joint_solve
from identification.problem import Problem, State
from identification.robust import robust_start, weighted_median
from identification.start import initial_state
from identification.parameters import within_half_a_turn

OUTLIER_THRESHOLD = 5.0
MIN_OUTLIER_THRESHOLD = 3.0  # robust sigmas: a clean 3-coordinate row exceeds 3 one time in 120 (2: one in 8)
MAX_OUTLIER_THRESHOLD = 1e6  # robust sigmas: beyond, no row is ever an outlier (--keep-outliers says so)
MAX_OUTLIER_SHARE = 0.2  # more rows than this over the threshold in one round means the model is wrong (rows
# counted by configuration, :func:`beyond_share`)
RETRY_LEFT = 0.5  # a retry's excluded rows are gross errors when a fit of them alone leaves at least this share
# of the error random errors would leave it (sqrt(1 - k / n) of their RMS): a model's error is smooth in the joints,
# a fit of the rows where it shows absorbs it
RETRY_REDUNDANCY = 3  # coordinates per estimated parameter the excluded rows need for that test
CONCENTRATED = 0.8  # of a retry's excluded rows on one target: said to be that target's error (random ones spread)
REDUNDANCY = 3  # measured coordinates per estimated parameter below which a fit rests on little redundancy
LAMBDA_INITIAL = 1e-3  # Marquardt damping, relative to the diagonal of J^T J
LAMBDA_DOWN = 10  # divides the damping after an accepted step
LAMBDA_UP = 4  # multiplies it after a rejected one


@dataclass(frozen=True)
class Priors:
    """Gaussian priors on parameters: indices (k,), means (k,) and sigmas (k,), SI."""

    index: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray


@dataclass(frozen=True)
class LMResult:
    state: State
    iterations: int
    status: str  # "converged" | "max_iterations" | "stalled"
    message: str
    cost_initial: float
    cost_final: float


@dataclass(frozen=True, eq=False)
class Fit:
    """Everything a caller needs from one identification."""

    state: State
    estimated: np.ndarray  # indices into the parameter vector
    cov: np.ndarray | None  # (k, k) covariance of the estimated parameters, SI (None: not asked for)
    sigma_hat: float  # a posteriori standard deviation of unit weight
    identifiability: Identifiability
    outliers: np.ndarray  # row indices excluded from the fit
    weights: np.ndarray  # (m,) row weights of the final round (0 for the outliers)
    iterations: int
    status: str
    message: str
    cost_initial: float
    cost_final: float
    dof: int  # m - p
    history: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    pose_noise: PoseNoise | None = None  # the residuals split into a pose's shared error and the rest
    unexplained: int = 0  # rows beyond the outlier threshold when the rounds stopped at more than their share

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


def prior_rows(x: np.ndarray, cols: np.ndarray, priors: Priors | None) -> tuple[np.ndarray, np.ndarray]:
    """Prior residuals ``(x - mean) / sigma`` (k,) and their Jacobian (k, len(cols)) w.r.t. x[cols]."""
    if priors is None:
        return np.zeros(0), np.zeros((0, len(cols)))
    pr = (x[priors.index] - priors.mean) / priors.sigma
    return pr, (priors.index[:, None] == cols[None, :]) / priors.sigma[:, None]


def _cost(r: np.ndarray, x: np.ndarray, cols: np.ndarray, priors: Priors | None) -> float:
    """0.5 |r|^2 of the data rows r and the prior rows at x."""
    pr = prior_rows(x, cols, priors)[0]
    return 0.5 * (float(r @ r) + float(pr @ pr))


def levenberg_marquardt(problem: Problem, state: State, cols: np.ndarray, weights=None,
                        priors: Priors | None = None, bounds: tuple[np.ndarray, np.ndarray] | None = None,
                        max_iter: int = 100, ftol: float = 1e-12, xtol: float = 1e-10,
                        progress: Callable[[int, float, float], None] | None = None) -> LMResult:
    """Minimise 0.5 |r|^2 (the priors' rows included) over the parameters ``cols`` (an index array), from
    ``state``, with row ``weights`` (m,) (None: ones).

    Converged when the relative cost decrease of an accepted step is below ``ftol``, when the undamped
    Gauss-Newton model predicts a relative decrease below ``ftol`` (no trial step is evaluated then: near the
    minimum such steps only probe round-off), or when the scaled step is below ``xtol``;
    ``progress(iteration, cost, lambda)`` is called after each accepted step.
    """
    ps = problem.ps
    cols = np.asarray(cols, dtype=int)
    scale = ps.scale[cols]
    scale2 = np.outer(scale, scale)
    state = state.folded(ps)
    weights = problem.row_weights(weights)
    kinematic = problem.moves_joints(cols)  # else a registration: no flange Jacobian to evaluate
    ev = problem.evaluate(state, weights, jacobian=kinematic)
    cost0 = cost = _cost(ev.r, state.x, cols, priors)
    lam = LAMBDA_INITIAL
    D = None
    status, message, it = "max_iterations", f"stopped after {max_iter} iterations", 0
    for it in range(1, max_iter + 1):
        A, g = ev.normal_equations(cols)  # J^T J, J^T r of the data rows
        if priors is not None:
            pr, Jp = prior_rows(state.x, cols, priors)
            A, g = A + Jp.T @ Jp, g + Jp.T @ pr
        A, g = A * scale2, g * scale  # scaled variables: A = S J^T J S, g = S J^T r
        D = np.maximum(np.diag(A), D if D is not None else 0.0)
        try:  # the largest decrease the Gauss-Newton model allows: below ftol, no step is worth trying
            predicted = 0.5 * float(g @ np.linalg.solve(A, g))
        except np.linalg.LinAlgError:
            predicted = np.inf
        if predicted <= ftol * cost:
            it -= 1
            status, message = "converged", "predicted cost change below ftol"
            break
        improved, first = False, True
        while lam < 1e16:
            try:
                step = -np.linalg.solve(A + lam * np.diag(D), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x = state.x.copy()
            x[cols] += step * scale
            if bounds is not None:
                x[cols] = np.clip(x[cols], bounds[0][cols], bounds[1][cols])
            # the first trial of an iteration is evaluated with its Jacobian: steps are mostly accepted, and an
            # accepted one then needs no second evaluation; after a rejection, the residuals first
            trial = replace(state, x=x).folded(ps)
            ev_t = problem.evaluate(trial, weights, jacobian=first and kinematic)
            cost_t = _cost(ev_t.r, x, cols, priors)
            if cost_t <= cost:
                improved = True
                break
            lam *= LAMBDA_UP
            first = False
        if not improved:
            status, message = "stalled", "no step reduces the cost (damping exhausted); at a minimum to precision"
            break
        decrease = (cost - cost_t) / max(cost, 1e-300)
        small_step = np.linalg.norm(step) <= xtol * (np.linalg.norm(state.x[cols] / scale) + xtol)
        state, ev, cost = trial, ev_t, cost_t
        lam = max(lam / LAMBDA_DOWN, 1e-12)
        if progress:
            progress(it, cost, lam)
        if decrease < ftol or small_step:
            status, message = "converged", ("cost change below ftol" if decrease < ftol else "step below xtol")
            break
    return LMResult(state, it, status, message, cost0, cost)


def robust_scores(r: np.ndarray, active: np.ndarray | None = None, shares: np.ndarray | None = None) -> np.ndarray:
    """(m,) largest |coordinate| of each row of r (m, k) in robust sigmas: divided by 1.4826 x the median
    |coordinate| over the ``active`` rows ((m,) mask; None: every row), the scale of a normal variable's median
    absolute value, so that 5 means "5 robust sigmas". shares: (m,) the rows' weights in that median (None:
    equal; :attr:`~identification.problem.Problem.repeat_shares`)."""
    r = np.abs(r)
    active = np.ones(len(r), bool) if active is None else active
    w = np.ones(len(r)) if shares is None else shares
    s = 1.4826 * weighted_median(r[active], np.repeat(w[active], r.shape[1])) if active.any() else 1.0
    return r.max(axis=1) / max(s, 1e-300)


def beyond_share(shares: np.ndarray, flagged: np.ndarray, among: np.ndarray) -> bool:
    """Whether the ``flagged`` rows (mask) are more than ``MAX_OUTLIER_SHARE`` of the rows ``among`` (mask) with
    their ``shares`` (:attr:`~identification.problem.Problem.repeat_shares`): counted by configuration, as the
    robust scale is, so that a configuration measured thirty times and wrong is one bad configuration, not thirty
    rows that make the model look wrong."""
    return bool(shares[flagged].sum() > MAX_OUTLIER_SHARE * shares[among].sum() + 1e-9)


def normalised_residuals(problem: Problem, state: State, weights=None) -> np.ndarray:
    """(m,) :func:`robust_scores` of each row's normalised residuals, the largest of its channels (position;
    orientation for 6-DoF rows), each scaled over the active rows (nonzero ``weights``; None: every row), a
    configuration's repeated readings counted once."""
    r = problem.residuals(state).reshape(problem.m, problem.n_res)
    active = problem.row_weights(weights) > 0
    channels = [r[:, :3]] + ([r[:, 3:]] if problem.n_res > 3 else [])
    return np.max([robust_scores(block, active, problem.repeat_shares) for block in channels], axis=0)


@dataclass(frozen=True)
class PoseNoise:
    """The residuals of a set with several rows per pose (several targets, repeated samples) split into two
    components, in unit weight (multiples of the declared sigma): ``shared``, the error every row of a pose has
    in common (the robot's repeatability between poses and the errors the model lacks move the flange, and all
    its targets with it), which more rows per pose do not average out; and ``within``, the rest (the
    instrument's noise, the parts of the pose's error that differ between its targets). The shared part is one
    vector per pose in the rows' residual frames: a translation for position rows; for 6-DoF rows of several
    targets, whose orientation residuals are each in its target's frame, an approximation. Where a pose's rows
    see several targets or orientations, a third component may be split off the two: ``joints``, the robot's
    joint jitter from pose to pose (:mod:`identification.joint_noise`), which moves each target its own way."""

    within: float
    shared: float
    rows: int  # the rows at poses with more than one
    poses: int
    joints: float = 0.0  # rad: the joint jitter per revolute joint (identification.joint_noise), 0 when not split


CHUNK_ROWS = 20000  # Jacobian rows formed at once for the pose groups' sums


def _pose_sums_by_rows(problem: Problem, ev, estimated: np.ndarray, rows: np.ndarray, starts: np.ndarray,
                       A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, Qn) of :func:`_pose_noise` from the Jacobian rows of the poses with several rows, a chunk of them at a
    time (any data; :meth:`~identification.problem.Evaluation.pose_information` computes them from sums for
    position rows)."""
    nr, k = problem.n_res, len(estimated)
    counts = np.diff(np.append(starts, len(rows)))
    Q, Qn = A.copy(), A.copy()  # the single-row poses' K^T K are their rows' J^T J, in A already
    bounds = np.append(starts, len(rows))  # chunks of whole poses, about CHUNK_ROWS rows each
    for a, b in pose_chunks(bounds, CHUNK_ROWS):
        lo, hi = bounds[a], bounds[b]
        J = ev.jacobian_rows(rows[lo:hi])[:, estimated].reshape(hi - lo, nr, k)
        K = np.add.reduceat(J, starts[a:b] - lo, axis=0)  # (poses, nr, k)
        Jf = J.reshape(-1, k)
        JJ = Jf.T @ Jf
        Q += K.reshape(-1, k).T @ K.reshape(-1, k) - JJ
        Kn = K / np.sqrt(counts[a:b])[:, None, None]
        Qn += Kn.reshape(-1, k).T @ Kn.reshape(-1, k) - JJ
    return Q, Qn


def _pose_noise(problem: Problem, ev, estimated: np.ndarray, A: np.ndarray, rss: float, m: int):
    """(PoseNoise, C) when some pose has more than one row of nonzero weight, else (None, None); a pose here is a
    configuration (:meth:`~identification.problem.Problem.pose_groups`: readings of a posture whose joints
    differ by a hair share its error too). C = J^T V J: the covariance V of the errors the rows of a pose share,
    as the estimates see it (``t^2 Q``, and ``+ tau^2 G`` with the joints' component, :func:`_joint_split`).

    Row errors ``e_i = u_k + eps_i`` in unit weight: u_k shared by the rows of pose k (variance t^2 per
    coordinate), eps_i their own (s^2). With K_k the sum of pose k's Jacobian rows, ``Q = sum_k K_k^T K_k`` and
    ``Qn = sum_k K_k^T K_k / n_k``, the least-squares residuals give (moments, A = J^T J):
    ``E[W] = s^2 (n_w - p + tr(A^-1 Qn)) + t^2 tr(A^-1 (A - Qn) A^-1 Q)`` for the scatter W of the rows about
    their pose's mean residual (n_w coordinates less one row per pose), and ``E[RSS] = s^2 (m - p) + t^2 (m -
    tr(A^-1 Q))``; solved for s^2 and t >= 0. (None, None) also when the poses cannot separate the two."""
    rows, starts = problem.pose_groups(ev.weights)
    if not len(rows):
        return None, None
    nr, k = problem.n_res, len(estimated)
    counts = np.diff(np.append(starts, len(rows)))
    R = ev.r.reshape(problem.m, nr)[rows]
    dev = R - np.repeat(np.add.reduceat(R, starts, axis=0) / counts[:, None], counts, axis=0)
    W, n_w = float(np.sum(dev * dev)), nr * (len(rows) - len(starts))
    if problem.six_dof or problem.merges_poses:  # the sums per pose serve when each configuration is one pose
        Q, Qn = _pose_sums_by_rows(problem, ev, estimated, rows, starts, A)
    else:
        n_k = np.bincount(problem.pose[ev.weights > 0], minlength=problem.n_poses)
        Q, Qn = ev.pose_information(estimated, np.stack([np.ones(problem.n_poses), 1.0 / np.maximum(n_k, 1)]))
    AiQ, AiQn = np.linalg.solve(A, Q), np.linalg.solve(A, Qn)
    M = np.array([[n_w - k + np.trace(AiQn), np.trace((np.eye(k) - AiQn) @ AiQ)],
                  [m - k, m - np.trace(AiQ)]])
    try:
        s2, t2 = np.linalg.solve(M, [W, rss])
    except np.linalg.LinAlgError:
        return None, None
    if not (np.isfinite(s2) and np.isfinite(t2)) or M[1, 1] <= 0:
        return None, None
    split = _joint_split(problem, ev, estimated, A, AiQ, AiQn, M, np.array([W, rss]), rows, starts)
    if split is not None:
        (s2, t2, tau2), G = split
        return (PoseNoise(float(np.sqrt(s2)), float(np.sqrt(t2)), len(rows), len(starts), float(np.sqrt(tau2))),
                t2 * Q + tau2 * G)
    if t2 < 0:  # no shared error: every coordinate its own
        s2, t2 = rss / (m - k), 0.0
    elif s2 < 0:  # all of it shared
        s2, t2 = 0.0, rss / M[1, 1]
    return PoseNoise(float(np.sqrt(s2)), float(np.sqrt(t2)), len(rows), len(starts)), t2 * Q


def _joint_split(problem: Problem, ev, estimated: np.ndarray, A: np.ndarray, AiQ: np.ndarray, AiQn: np.ndarray,
                 M: np.ndarray, y: np.ndarray, rows: np.ndarray, starts: np.ndarray):
    """((s^2, t^2, tau^2), G) of the three-component split (:mod:`identification.joint_noise`) when the chain
    has revolute joints, some pose's rows see two targets or orientations (else a joint's jitter is one more
    shift) and the joint component comes out positive; None otherwise. AiQ, AiQn, M, y: the two-component
    split's ``A^-1 Q``, ``A^-1 Qn`` and moments (W, RSS); rows, starts:
    :meth:`~identification.problem.Problem.pose_groups`."""
    joints = jitter_columns(problem.chain)
    t = problem.target[rows]
    several = problem.six_dof or np.any(np.maximum.reduceat(t, starts) > np.minimum.reduceat(t, starts))
    if not len(joints) or not several:
        return None
    A_inv = np.linalg.inv(A)
    if problem.six_dof or problem.merges_poses:
        every, first = problem.pose_groups(ev.weights, single=True)
        sums = jitter_sums(ev.jacobian_rows, ev.r.reshape(problem.m, problem.n_res), every, first, estimated,
                           joints, problem.n_res, A_inv)
    else:  # each configuration one pose: from the sums per (pose, target)
        sums = _jitter_sums_of_cells(problem, ev, estimated, joints, A_inv)
    M3 = moment_rows(sums, A_inv, AiQ, AiQn)
    M3[:2, :2] = M
    theta = joint_solve(M3, np.append(y, sums.form))
    return None if theta is None else (theta, sums.G)


def _jitter_sums_of_cells(problem: Problem, ev, estimated: np.ndarray, joints: np.ndarray,
                          A_inv: np.ndarray) -> JitterSums:
    """:class:`~identification.joint_noise.JitterSums` of a set of position rows from the sums per (pose, target)
    (:meth:`~identification.problem.Evaluation.joint_blocks`), a chunk of poses at a time."""
    n = np.bincount(problem.pose[ev.weights > 0], minlength=problem.n_poses).astype(float)
    total = None
    for lo in range(0, problem.n_poses, CHUNK_POSES):
        at = slice(lo, lo + CHUNK_POSES)
        part = JitterSums.of(*ev.joint_blocks(estimated, joints, at), n[at], A_inv)
        total = part if total is None else total + part
    return total


def covariance(problem: Problem, state: State, estimated: np.ndarray, weights=None,
               priors: Priors | None = None):
    """(cov (k, k), sigma_hat, dof, pose_noise) of the estimated parameters at ``state`` with row ``weights``.

    ``sigma_hat^2 = RSS / (m - p)`` over the data rows; with one row per pose it scales the data's information,
    prior rows keep their stated sigmas: ``cov = (J_d^T J_d / sigma_hat^2 + J_p^T J_p)^-1``. When poses have
    several rows (targets, samples), the rows of a pose share its error, and counting them as independent makes
    the estimates look up to sqrt(rows per pose) times better than they are: the residuals are split
    (:class:`PoseNoise`, s within, t shared, tau the joints') and the covariance is that of the least-squares
    estimate under that error model, ``H^-1 (H + (t^2 Q + tau^2 G) / s^4) H^-1`` with ``H = J_d^T J_d / s^2 +
    J_p^T J_p`` (s^2 A^-1 + A^-1 (t^2 Q + tau^2 G) A^-1 without priors; rows given twice, s = 0, count once);
    ``pose_noise`` is None otherwise.
    """
    weights = problem.row_weights(weights)
    ev = problem.evaluate(state, weights, jacobian=problem.moves_joints(estimated))
    info, _ = ev.normal_equations(estimated)
    m = int(np.count_nonzero(weights)) * problem.n_res
    dof = m - len(estimated)
    rss = float(ev.r @ ev.r)
    sigma_hat = float(np.sqrt(rss / dof)) if dof > 0 else float("nan")
    _, Jp = prior_rows(state.x, np.asarray(estimated, dtype=int), priors)
    P = Jp.T @ Jp
    try:
        noise, C = _pose_noise(problem, ev, np.asarray(estimated, dtype=int), info, rss, m) if dof > 0 else (None, None)
        if noise is None:  # (A / s^2 + P)^-1 multiplied through by s^2: exact rows (s = 0) give 0, not NaN
            s2 = sigma_hat ** 2 if dof > 0 else 1.0
            cov = s2 * np.linalg.inv(info + s2 * P)
        else:  # H^-1 (...) H^-1 multiplied through by s^4: no division by s
            s2 = noise.within ** 2
            H_inv = np.linalg.inv(info + s2 * P)
            cov = H_inv @ (s2 * info + s2 ** 2 * P + C) @ H_inv
            cov = 0.5 * (cov + cov.T)
    except np.linalg.LinAlgError:
        raise FitError("the information matrix of the estimated parameters is singular at the solution "
                       "(too few rows left, or a degenerate pose set)") from None
    return cov, sigma_hat, dof, noise


def identifiability(problem: Problem, state: State, free: np.ndarray, weights=None) -> Identifiability:
    """Which of the ``free`` (p,) mask's parameters the rows of nonzero weight identify at ``state``
    (:func:`identification.identifiability.analyse`; frames and targets always kept)."""
    cols = np.flatnonzero(free)
    R = problem.evaluate(state, weights, jacobian=problem.moves_joints(cols)).gram_factor(problem.ps.scale, cols)
    return analyse(R, np.ones(problem.ps.size), problem.ps.names, free, problem.ps.is_frame())


def _every_row(problem: Problem, starts: tuple[State, State], est: np.ndarray, est_every: np.ndarray,
               weights: np.ndarray, priors: Priors | None, bounds, threshold: float) -> LMResult | None:
    """The fit of every row (of the parameters ``est_every`` they identify), from the fit of the rows of
    ``weights`` (of the parameters ``est``) or else from the state that fit started from (``starts``), when it
    explains each row within ``threshold`` times the noise the fit without the excluded ones found (its
    sigma_hat, in units of the declared sigmas, at least 1); None otherwise.

    The outlier rounds judge an excluded row by a fit without it; with few rows per parameter that fit follows
    its own rows and predicts the others badly (and the robust start judges them by the nominal model), so
    clean rows can stay out. Rows with gross errors cannot pass: a fit that takes them in leaves them, or the
    rows they pull, far beyond the noise of the rows without them. Where configurations were measured unequally
    often, the fit must also explain every row with each configuration weighed once
    (:attr:`~identification.problem.Problem.repeat_shares`): a wrong configuration read four times pulls a plain
    fit of every row four times as hard, until its rows pass."""
    ev = problem.evaluate(starts[0], weights, jacobian=False)
    dof = int(np.count_nonzero(weights)) * problem.n_res - len(est)
    scale = max(1.0, float(np.sqrt(ev.r @ ev.r / dof))) if dof > 0 else 1.0
    explains = lambda fit: np.abs(problem.residuals(fit.state)).max(initial=0.0) <= threshold * scale  # noqa: E731
    shares = problem.repeat_shares  # row weights scale residuals: sqrt(shares), each configuration's cost once
    for state in starts:
        res = levenberg_marquardt(problem, state, est_every, None, priors=priors, bounds=bounds)
        if explains(res) and (np.ptp(shares) == 0 or explains(levenberg_marquardt(
                problem, res.state, est_every, np.sqrt(shares), priors=priors, bounds=bounds))):
            return res
    return None


def _targets_held_at_nominal(ps, state: State, free: np.ndarray, estimated: np.ndarray) -> State:
    """``state`` with the target coordinates that are free but not identified (a SCARA's target heights along
    its parallel axes, which the base's height takes up) at their nominal values: the start's registration left
    them wherever its rounds stopped, and an unidentified parameter is held at nominal."""
    held = np.setdiff1d(np.flatnonzero(free & ps.is_target_position()), estimated)  # (a rotation's reference: R0t)
    if not len(held) or np.array_equal(state.x[held], ps.nominal[held]):
        return state
    x = state.x.copy()
    x[held] = ps.nominal[held]
    return replace(state, x=x)


def _retry_start(problem: Problem, state: State, est: np.ndarray, priors: Priors | None, bounds,
                 threshold: float) -> tuple[tuple[State, np.ndarray] | None, str]:
    """The robust start again, at the fitted kinematics ``state``, on every row, when a round flags more than
    ``MAX_OUTLIER_SHARE`` of the rows (gross errors about the size of the nominal model's error pass the first
    start, at nominal kinematics, and the kinematic fit then shows them all at once): (start state, row
    weights), or None when the rows it would exclude are not told from a model error, and a note either way.

    The rows it excludes are taken for gross errors only when a fit of them alone, of the same parameters,
    leaves at least ``RETRY_LEFT`` of the error that random errors would leave (sqrt(1 - k / n) of their RMS for
    n coordinates and k parameters): an error the model lacks is a smooth function of the joints, and a fit of
    the rows where it shows absorbs most of it. With fewer than ``RETRY_REDUNDANCY`` coordinates per parameter
    in those rows the test cannot tell, and they are not excluded."""
    start, w = robust_start(problem, state, problem.row_weights(), threshold)
    excl = w == 0
    if not excl.any():
        return None, ""
    kept = levenberg_marquardt(problem, start, est, w, priors=priors, bounds=bounds)
    # the parameters those rows identify (not a target they do not see: its zero columns stall the fit)
    mine = np.zeros(problem.ps.size, bool)
    mine[est] = True
    own_est = identifiability(problem, kept.state, mine, excl.astype(float)).estimated
    n, k = int(np.count_nonzero(excl)) * problem.n_res, len(own_est)
    if n < RETRY_REDUNDANCY * k:
        return None, (f"the robust start run again at the fitted kinematics would exclude {int(excl.sum())} rows, "
                      f"too few ({n} coordinates for the {k} parameters they identify) to tell gross errors from an "
                      f"error the model lacks")
    r = problem.residuals(kept.state).reshape(problem.m, -1)[excl]
    own = levenberg_marquardt(problem, kept.state, own_est, problem.row_weights(excl.astype(float)), bounds=bounds)
    r_own = problem.residuals(own.state).reshape(problem.m, -1)[excl]
    left = float(np.sqrt(np.sum(r_own ** 2) / max(np.sum(r ** 2), 1e-300)))
    random = float(np.sqrt(1 - k / n))
    what = (f"a fit of those rows alone leaves {left:.2f} of their RMS error, where random errors would leave "
            f"{random:.2f}")
    if left < RETRY_LEFT * random:
        return None, (f"the robust start run again at the fitted kinematics would exclude {int(excl.sum())} rows, "
                      f"but {what}: their errors are smooth in the joints, the model's, not gross errors")
    count, total = kept_rows_per_target(problem, excl.astype(float))
    j = int(np.argmax(count))
    mostly = (f"; {count[j]} of them are target {problem.ps.targets[j]}'s, of its {total[j]} rows: an error of that "
              f"target (its reflector, its nest) more than of the robot"
              if len(count) > 1 and count[j] >= CONCENTRATED * excl.sum() else "")
    return (start, w), (f"{int(excl.sum())} rows excluded by the robust start run again at the fitted kinematics "
                        f"(a round flagged more than {MAX_OUTLIER_SHARE:.0%} of the rows: gross errors the size of "
                        f"the nominal model's error pass the first start): {what}{mostly}")


def _left_out(ps, empty: list[str]) -> str:
    """The note for the targets ``empty`` every row of which the outlier rounds excluded ("" for none)."""
    if not empty:
        return ""
    if len(ps.targets) == 2 and len(empty) == 1:  # either target's rows would disagree with the other's
        other = next(t for t in ps.targets if t not in empty)
        cause = f"its rows and {other}'s disagree: with two targets the rows cannot tell which of them errs"
    elif len(ps.targets) > 2:
        cause = "rows that all disagree with the model and the other targets: a faulty reflector or nest?"
    else:
        cause = "rows that all disagree with the model"
    what = "position and orientation" if ps.target_dim == 6 else "position"
    held = "held at nominal: elsewhere (validation, predictions) its rows are off by what its nominal is"
    if len(empty) == 1:
        return f"every row of target {empty[0]} was excluded: its {what} is not estimated ({cause}), {held}"
    return (f"every row of targets {', '.join(empty)} was excluded: their {what} are not estimated ({cause}), "
            f"{held.replace('its rows', 'their rows').replace('its nominal is', 'their nominals are')}")


def kept_rows_per_target(problem: Problem, weights) -> tuple[np.ndarray, np.ndarray]:
    """(rows of nonzero weight, rows) of each of the problem's targets, (n_targets,) each; weights (m,) or None."""
    nt, target = len(problem.ps.targets), problem.data.target
    return (np.bincount(target[problem.row_weights(weights) > 0], minlength=nt), np.bincount(target, minlength=nt))


def _thin_targets(problem: Problem, est: np.ndarray, weights: np.ndarray) -> list[str]:
    """Notes for the estimated targets the outlier rounds left fewer than half of their rows: the estimate and
    its 1-sigma are those rows' alone, and rows like the excluded ones may be among them (sweep 21B: a faulty
    reflector's target kept by 1-4 of its 60 rows, its sigma 10 times below its error)."""
    ps, out = problem.ps, []
    for j, (t, k, n) in enumerate(zip(ps.targets, *kept_rows_per_target(problem, weights))):
        if 0 < k < n / 2 and np.isin(np.arange(ps.size)[ps.target(j)], est).any():
            out.append(f"target {t} rests on {k} of its {n} rows, the others excluded as outliers: its estimate and "
                       f"1-sigma are those rows' alone, and if its reflector or nest is at fault they may share the "
                       f"excluded rows' error")
    return out


def _kept_rows_identify(problem: Problem, state: State, free: np.ndarray, est: np.ndarray, weights: np.ndarray,
                        priors: Priors | None, bounds):
    """When the rows the outlier rounds kept no longer identify every parameter of ``est`` (every row of a
    target excluded, or of a region of poses): (their identifiability, the parameters they identify, the fit of
    those, a note naming the others, not estimated); None when they identify them all."""
    ident = identifiability(problem, state, free, weights)
    lost = np.setdiff1d(est, ident.estimated)
    if not lost.size:
        return None
    ps = problem.ps
    empty = [t for t, k in zip(ps.targets, kept_rows_per_target(problem, weights)[0]) if k == 0]
    of_empty = {i: t for j, t in enumerate(ps.targets) if t in empty for i in range(ps.size)[ps.target(j)]}
    said = _left_out(ps, empty)
    rest = [ps.names[i] for i in lost if i not in of_empty]
    if rest:
        said += ("; " if said else "") + (f"the rows left after the outlier rounds do not identify "
                                          f"{', '.join(rest)}: not estimated")
    why = {i: f"every row of {of_empty[i]} excluded as an outlier" if i in of_empty
           else "not identified by the rows the outlier rounds kept" for i in lost}
    ident = replace(ident, unidentifiable=sorted((i, why.get(i, r)) for i, r in ident.unidentifiable))
    state = _targets_held_at_nominal(ps, state, free, ident.estimated)  # as any target the rows do not identify
    res = levenberg_marquardt(problem, state, ident.estimated, weights, priors=priors, bounds=bounds)
    return ident, ident.estimated, res, said


def identify(problem: Problem, state: State, free: np.ndarray, weights=None, priors: Priors | None = None,
             bounds=None, outlier_threshold: float | None = OUTLIER_THRESHOLD, max_rounds: int = 5,
             progress=None, start: bool = True, uncertainty: bool = True) -> Fit:
    """Identify the parameters of the ``free`` (p,) mask: start (``start``: robust when there are outlier rounds,
    :mod:`identification.robust`), identifiability at the start, LM, outlier rounds (a round flagging more than
    ``MAX_OUTLIER_SHARE`` retries the robust start once at the fitted kinematics, :func:`_retry_start`; after
    them, the fit of every row when it explains them all, :func:`_every_row`, else of the parameters the kept
    rows identify, :func:`_kept_rows_identify`), statistics. weights: (m,) initial row weights (None:
    ones; rows of weight 0 start excluded; with outlier rounds every row is judged again after each fit).
    uncertainty: False for a fit wanted for its state and its judgement of the rows only (the registration-only
    "before" fit of a calibration): no covariance (``cov`` and ``pose_noise`` None; sigma_hat and dof given).
    FitError when the identifiable parameters outnumber the measured coordinates."""
    given = weights
    weights = problem.row_weights(weights)
    m = int(np.count_nonzero(weights)) * problem.n_res
    if start and outlier_threshold is not None:
        state, weights = robust_start(problem, state, weights, outlier_threshold)
    elif start:
        state = initial_state(problem, state, weights)
    ident = identifiability(problem, state, free, weights)
    est = ident.estimated
    state = _targets_held_at_nominal(problem.ps, state, free, est)
    if m <= len(est):
        out = problem.m - int(np.count_nonzero(problem.row_weights(given)))
        why = (f"; {out} of the {problem.m} rows were excluded before this fit, as outliers of the fit before it "
               f"(--keep-outliers keeps them)" if out else "")
        raise FitError(f"{m} measured coordinates for {len(est)} identifiable parameters: the problem is "
                       f"underdetermined (at least {len(est) + 1} are needed, to estimate the noise too){why}")
    outliers = weights == 0
    total_it = 0
    history = []
    notes = []
    first_cost, first_state = None, state
    retried, unexplained = False, 0
    for _ in range(max_rounds):
        res = levenberg_marquardt(problem, state, est, weights, priors=priors, bounds=bounds, progress=progress)
        state, total_it = res.state, total_it + res.iterations
        first_cost = res.cost_initial if first_cost is None else first_cost
        history.append(res)
        if outlier_threshold is None:
            break
        # every row is judged again: one the fitted model now explains is re-admitted
        flagged = normalised_residuals(problem, state, weights) > outlier_threshold
        new = flagged & ~outliers
        if beyond_share(problem.repeat_shares, new, ~outliers) and not retried:
            retried = True
            retry, note = _retry_start(problem, state, est, priors, bounds, outlier_threshold)
            if note:
                notes.append(note)
            if retry is not None:
                state, weights = retry
                outliers = weights == 0
                continue
        if beyond_share(problem.repeat_shares, new, ~outliers):
            notes.append(f"{new.sum()} of {np.count_nonzero(~outliers)} rows exceed the outlier threshold: that is "
                         f"a model or data problem, not outliers; none excluded in this round")
            unexplained = int(new.sum())
            break
        if np.array_equal(flagged, outliers):
            break
        outliers = flagged
        weights = problem.row_weights(~outliers)
    if outlier_threshold is not None and outliers.any():
        every = identifiability(problem, state, free)  # more rows may identify more parameters
        readmitted = _every_row(problem, (state, first_state), est, every.estimated, weights, priors, bounds,
                                outlier_threshold)
        if readmitted is not None:
            ident, est = every, every.estimated
            notes.append(f"{np.count_nonzero(outliers)} rows excluded on the way (the start's model, or a fit "
                         f"without them, did not explain them) are explained by the fit of every row: none excluded")
            history.append(readmitted)
            state, weights, outliers = readmitted.state, problem.row_weights(), np.zeros(problem.m, bool)
            total_it += readmitted.iterations
            unexplained = 0
        else:
            kept = _kept_rows_identify(problem, state, free, est, weights, priors, bounds)
            if kept is not None:
                ident, est, res, note = kept
                state, total_it = res.state, total_it + res.iterations
                history.append(res)
                notes.append(note)
            notes += _thin_targets(problem, est, weights)
    x = within_half_a_turn(problem.ps, state.x)
    if bounds is not None:  # a turn away only where the bounds allow it
        x = np.where((x >= bounds[0]) & (x <= bounds[1]), x, state.x)
    if not np.array_equal(x, state.x):
        state = replace(state, x=x)
    if uncertainty:
        cov, sigma_hat, dof, pose_noise = covariance(problem, state, est, weights, priors)
    else:
        r = problem.evaluate(state, weights, jacobian=False).r
        dof = int(np.count_nonzero(weights)) * problem.n_res - len(est)
        cov, sigma_hat, pose_noise = None, float(np.sqrt(r @ r / dof)) if dof > 0 else float("nan"), None
    last = history[-1]
    return Fit(state, est, cov, sigma_hat, ident, np.flatnonzero(outliers), weights, total_it, last.status,
               last.message, first_cost, last.cost_final, dof, history, notes, pose_noise, unexplained)
