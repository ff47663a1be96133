"""Model selection: which of the identifiable kinematic parameters the data can estimate without overfitting,
chosen by cross-validation by pose along a nested path, from the training data alone.

Every identifiable parameter can be estimated, yet with few poses the estimates of the weakly seen ones follow
the noise and the robot's unmodelled errors, and the calibrated model predicts other poses worse than a
smaller one. The selection:

1. the **path**: the frames and targets always estimated, the kinematic (and compliance) candidates added one
   at a time in the order a pivoted QR of the scaled Jacobian takes them (each next the one the data see best
   once the ones before are estimated), the others held at nominal;
2. the **criterion**: the held-out error of cross-validation by pose (leave-one-pose-out up to
   ``LOPO_MAX`` poses, else ``FOLDS``-fold with poses assigned by a seeded shuffle): every row of a pose is held
   out together. Up to ``LOPO_MAX`` poses the model of each step is linearised at the solution of the step
   before (one parameter fewer); beyond, where every parameter is well determined and the path stays near the
   full fit, once at the full fit (the cost then does not grow with the path). One evaluation of the model
   gives the per-fold sums (summed per pose, no Jacobian formed) ``A_f = J_f^T J_f``,
   ``g_f = J_f^T r_f``, ``c_f = r_f^T r_f``; each fold is re-solved without its rows and the whole set with
   them by one Gauss-Newton step (small solves of the normal equations), and the latter is where the next
   step starts;
3. the **choice**: the set of least cross-validated error. On virtual cells (three robots, six seeds each,
   noiseless hidden poses) it predicts better than the full set with few poses and a few parameters in error
   (12 poses: 0.0154 -> 0.0125 mm on the AUBO-i5, 0.0163 -> 0.0140 on the UR5, 0.0129 -> 0.0110 on the IRB 120)
   and as well with many (100 poses: 0.0033, 0.0030, 0.0035 mm either way); the one-standard-error rule (the
   smallest set within one standard error of the least) gained a little more with 12 poses but lost 6-17 % with
   100, dropping small real errors.

Why this method: it measures the quantity the user takes away (the error away from the training poses) on the
training data alone, it costs one fit and one model evaluation per step, and it needs no prior width to be
chosen. A Gaussian prior on the candidates with one width chosen by the marginal likelihood was tried on the
same virtual cells and gained nothing there (it was removed). Its limit: held-out poses of the training session
measure interpolation; on TIAGo (README, "Model selection") the smaller model it picks interpolates better but
predicts another day's postures, outside the training range, worse than the full set. Folds of whole regions of
the joint space (``grouping="workspace"``: k-means clusters, each predicted from the poses elsewhere, a measure
of extrapolation) were compared on the same virtual cells and on cells trained in the middle half of every
joint range with an unmodelled once-per-revolution joint error, hidden poses over the whole ranges
(experiments/selection_study.py, 7 cases x 3 robots x 6 seeds): hidden-pose RMS / full set 0.966 on average
by regions, 0.964 by pose, and neither gains on the unmodelled error (1.00-1.02 by regions, 0.99-1.01 by pose):
no selection recovers what the model lacks. The default stays leave-one-pose-out. Nor does keeping the full set
unless the least-error step beats it by a standard error of their paired fold differences (``rule=
"significant"``, a guard against choosing on the criterion's noise) predict better there: 0.9651 against 0.9637
on average (its worst case 1.001 against 1.008): the default stays the step of least error.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.random import default_rng

from identification.problem import Problem
from identification.solver import REDUNDANCY, Fit, Priors, levenberg_marquardt

LOPO_MAX = 100  # poses: leave-one-pose-out up to this, k-fold beyond
FOLDS = 10


def _visibility_order(A: np.ndarray, scale: np.ndarray, cand: np.ndarray) -> list[int]:
    """The candidates (indices into A's columns) in the order a pivoted QR of the scaled Jacobian takes them,
    after the always-kept columns: each next the one whose column keeps the most norm once projected off the
    columns before it (from the information matrix A = J^T J: the Schur complement's diagonal)."""
    M = A * np.outer(scale, scale)
    kept, rest = np.flatnonzero(~cand), np.flatnonzero(cand)
    S = M[np.ix_(rest, rest)]  # the Schur complement of the columns chosen so far: its diagonal is what is left
    if len(kept):
        B = M[np.ix_(kept, rest)]
        S = S - B.T @ np.linalg.lstsq(M[np.ix_(kept, kept)], B, rcond=None)[0]
    order, live = [], np.ones(len(rest), bool)
    least = 1e-12 * M.diagonal().max() if len(rest) else 0.0  # the rounding a column's norm left can be
    for _ in range(len(rest)):
        j = int(np.argmax(np.where(live, np.diag(S), -np.inf)))  # the first largest of the candidates left
        order.append(int(rest[j]))
        live[j] = False
        if S[j, j] > least:  # its part taken out of the others (one with no norm left, a rounding, takes nothing
            S = S - np.outer(S[:, j], S[j]) / S[j, j]  # out)
    return order


@dataclass(frozen=True)
class Step:
    """One point of the path: the parameters estimated (k candidates added so far, the last one named), the
    cross-validated RMS position error (m, per 3-D point) and its standard error over the folds. With 6-DoF
    rows the criterion counts every coordinate in its own sigmas, and this figure is its RMS over all six times
    the position sigma: an orientation residual of one angle sigma counts as one position sigma."""

    k: int
    added: str | None
    cv_rms: float
    cv_se: float


@dataclass(frozen=True, eq=False)
class ModelSelection:
    """The outcome: ``keep`` (p,) mask of the parameters to estimate, the ``path``, the chosen step, the folds."""

    keep: np.ndarray
    path: tuple[Step, ...]
    chosen: int
    folds: int
    kept: tuple[str, ...]
    fixed: tuple[str, ...]


def _workspace_clusters(q: np.ndarray, k: int, seed: int = 0, rounds: int = 50) -> np.ndarray:
    """(n,) cluster index in 0..k-1 of the joint vectors ``q`` (n, dof): k-means (k-means++ seeds from a seeded
    generator, Lloyd rounds) on the joints scaled by their range over ``q`` (joints that do not move left out),
    so that a cluster is a region of the joint space the poses span."""
    span = np.ptp(q, axis=0)
    z = q[:, span > 0] / span[span > 0]
    rng = default_rng(seed)
    centres = [z[rng.integers(len(z))]]
    for _ in range(1, k):  # k-means++: each next seed far from the ones before
        d2 = np.min([np.sum((z - c) ** 2, axis=1) for c in centres], axis=0)
        centres.append(z[rng.choice(len(z), p=d2 / d2.sum())] if d2.sum() > 0 else z[rng.integers(len(z))])
    centres = np.array(centres)
    label = None
    for _ in range(rounds):
        new = np.argmin(((z[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
        if label is not None and np.array_equal(new, label):
            break
        label = new
        centres = np.array([z[label == j].mean(axis=0) if np.any(label == j) else centres[j] for j in range(k)])
    return label


def _folds(problem: Problem, active: np.ndarray, grouping: str = "pose") -> list[tuple[np.ndarray, np.ndarray]]:
    """The folds: (distinct poses of ``problem.pose``, row mask of their active rows), every row of a
    configuration (:attr:`~identification.problem.Problem.configuration`: a posture commanded again, or read
    again with its joints a hair apart, held out with its repeats, not predicted from them) in one fold.
    ``grouping`` "workspace": ``FOLDS`` clusters of the configurations in joint space (fewer with fewer of them),
    each held out whole, so that a fold's poses are predicted from poses elsewhere; "pose": leave one
    configuration out up to ``LOPO_MAX`` of them, beyond ``FOLDS`` folds of them assigned by a seeded shuffle."""
    poses = np.unique(problem.pose[active])
    config = np.zeros(problem.n_poses, dtype=int)
    config[problem.pose] = problem.configuration  # the rows of one pose share their joints, so their configuration
    lowest = np.full(config.max(initial=0) + 1, problem.n_poses)
    np.minimum.at(lowest, config[poses], poses)
    configs = np.flatnonzero(lowest < problem.n_poses)
    configs = configs[np.argsort(lowest[configs], kind="stable")]  # in the order of their poses (each one: as poses)
    if grouping == "workspace":
        rows = np.flatnonzero(active)
        seen, at = np.unique(problem.configuration[rows], return_index=True)  # each configuration's first row
        first = rows[at[np.searchsorted(seen, configs)]]
        label = _workspace_clusters(problem.data.q[first], min(FOLDS, len(configs)))
        groups = [configs[label == j] for j in range(label.max() + 1) if np.any(label == j)]
    elif grouping == "pose":
        if len(configs) <= LOPO_MAX:
            groups = [np.array([c]) for c in configs]
        else:
            order = default_rng(0).permutation(configs)
            groups = [np.sort(order[f::FOLDS]) for f in range(FOLDS)]
    else:
        raise ValueError(f"grouping: 'workspace' or 'pose', got {grouping!r}")
    fold = np.full(config.max(initial=0) + 1, -1)
    for f, g in enumerate(groups):
        fold[g] = f
    of_pose = fold[config]
    of_row = of_pose[problem.pose]
    return [(poses[of_pose[poses] == f], (of_row == f) & active) for f in range(len(groups))]


def _fold_sums(problem: Problem, state, weights: np.ndarray, cols: np.ndarray, folds) -> tuple:
    """The folds' sums as stacks (A (F, n, n), g (F, n), c (F,), n (F,)): the normal equations of each fold's rows
    on ``cols``, their squared residual and coordinate count, from one evaluation of the model (sums per pose,
    no Jacobian formed; folds of one pose each, as one stack of every pose's equations)."""
    ev = problem.evaluate(state, weights)
    if all(len(poses) == 1 for poses, _ in folds):
        A, g = ev.normal_equations(cols, np.array([poses[0] for poses, _ in folds]), each=True)
    else:
        A, g = ev.normal_equations(cols, groups=[poses for poses, _ in folds])
    which = np.full(problem.m, -1)  # each row's fold
    for f, (_, mask) in enumerate(folds):
        which[mask] = f
    r = ev.r.reshape(problem.m, problem.n_res)[which >= 0]
    c = np.bincount(which[which >= 0], np.einsum("ij,ij->i", r, r), minlength=len(folds))
    n = np.bincount(which[which >= 0], minlength=len(folds)).astype(float) * problem.n_res
    return A, g, c, n


def _cross_validation(sums: tuple, scale: np.ndarray, prior: np.ndarray, keep: np.ndarray | None = None) -> tuple:
    """(mean, standard error) of the held-out squared residual per coordinate (in sigmas^2) of a model, its
    Gauss-Newton step on all the rows (SI), and the held-out squared residual of each fold, from the fold sums
    (:func:`_fold_sums`) at a state near its solution: each fold's parameters re-solved without it (one
    Gauss-Newton step, exact for the linearised model; the folds' systems solved as one stack), its rows
    predicted with them. prior: (n,) the prior rows' information on each column (1 / sigma^2, 0 without).

    ``keep`` (K, n): K models at once, each estimating its columns of ``keep``, the others held (their steps
    zero), from sums with a leading model axis (:func:`_held_at_nominal`): the results then have one too. The
    models are nested (each estimates the columns of the one before it, and more), and with their columns in the
    order they enter, each model's system is a leading block of the largest: one Cholesky factor ``L`` per
    system serves them all (the leading blocks of L and of L^-1 are the factor of the leading block and its
    inverse), each model's step ``L_k^-T L_k^-1 g_k`` formed with L^-1's leading block."""
    A_f, g_f, c_f, n_f = sums  # A_f (F, n, n), g_f (..., F, n), c_f (..., F), n_f (F,)
    A_all, g_all = A_f.sum(axis=-3), g_f.sum(axis=-2)
    S = np.outer(scale, scale)
    models = np.ones((1, len(scale)), bool) if keep is None else keep
    first = np.where(models.any(axis=0), np.argmax(models, axis=0), len(models))  # the model each column enters
    order = np.argsort(first, kind="stable")
    lead = np.arange(len(scale)) < models.sum(axis=1)[:, None]  # (K, n) each model's columns, in that order
    if not np.array_equal(models[:, order], lead):
        raise ValueError("keep: nested models expected (each estimating the columns of the one before it, and more)")

    def solve(A, g):  # A (..., n, n), g (K, ..., n) with ``keep``, else (..., n): the steps, g's shape, SI
        A_s = ((A + np.diag(prior)) * S)[..., order[:, None], order]
        g_s = (g * scale)[..., order]
        G = np.moveaxis(g_s, 0, -1) if keep is not None else g_s[..., None]  # (..., n, K)
        try:
            Li = np.linalg.inv(np.linalg.cholesky(A_s))
            X = lead.T * (np.swapaxes(Li, -1, -2) @ (lead.T * (Li @ G)))  # a held column's step: 0
        except np.linalg.LinAlgError:  # a singular system among them: least squares, one system and model at a time
            A_s, X = np.broadcast_to(A_s, G.shape[:-2] + A_s.shape[-2:]), np.zeros(G.shape)
            for i in np.ndindex(G.shape[:-2]):
                for k, m in enumerate(lead.sum(axis=1)):
                    X[i][:m, k] = np.linalg.lstsq(A_s[i][:m, :m], G[i][:m, k], rcond=None)[0]
        X = np.moveaxis(X, -1, 0) if keep is not None else X[..., 0]
        out = np.empty(X.shape)
        out[..., order] = X
        return -out * scale

    d = solve(A_all - A_f, g_all[..., None, :] - g_f)  # (..., F, n): each fold's parameters without its rows
    ss = np.maximum(c_f + 2 * np.einsum("...fi,...fi->...f", d, g_f)
                    + np.einsum("...fi,...fij,...fj->...f", d, A_f, d), 0.0)
    per = ss / np.maximum(n_f, 1)
    se = np.std(per, axis=-1, ddof=1) / np.sqrt(per.shape[-1]) if per.shape[-1] > 1 else np.zeros(per.shape[:-1])
    return ss.sum(axis=-1) / n_f.sum(), se, solve(A_all, g_all), ss


def _held_at_nominal(sums: tuple, keep: np.ndarray, delta: np.ndarray) -> tuple:
    """The folds' sums (:func:`_fold_sums`) over the full fit's columns, linearised there, turned into those of
    the K models estimating the columns of ``keep`` (K, n) with the others moved by ``delta`` (K, n) (to their
    nominal values): exact for the linearised model, r = r* + J_keep d + J_held delta. A is unchanged (the models'
    columns are picked by :func:`_cross_validation`); g (K, F, n) and c (K, F) gain a model axis."""
    A, g, c, n = sums
    delta = np.where(keep, 0.0, delta)
    Ad = np.einsum("fij,kj->kfi", A, delta)  # (K, F, n)
    return A, g + Ad, c + 2 * np.einsum("fi,ki->kf", g, delta) + np.einsum("ki,kfi->kf", delta, Ad), n


def unjudged(problem: Problem, fit: Fit, priors: Priors | None = None) -> str | None:
    """Why cross-validation by pose cannot judge ``fit``'s full set of parameters, or None: fewer than
    ``REDUNDANCY`` measured coordinates (and prior rows) per parameter. The held-out error of a fold is that of
    a model fitted without the fold's poses; with so little redundancy, removing a pose degrades the larger
    models far more than it would degrade the fit of every pose, and the criterion prefers models smaller than
    the data support (virtual cells of 6 poses, 1.6 coordinates per parameter: the selected model predicted
    hidden poses 3-4 times worse than the full set)."""
    coords = problem.distinct_coordinates(fit.weights)
    coords += 0 if priors is None else int(np.isin(priors.index, fit.estimated).sum())
    if coords >= REDUNDANCY * len(fit.estimated):
        return None
    return (f"{coords} measured coordinates for {len(fit.estimated)} parameters, fewer than {REDUNDANCY} per "
            f"parameter: too few for cross-validation by pose to judge the full set")


def select_parameters(problem: Problem, fit: Fit, nominal: np.ndarray, candidates: np.ndarray,
                      priors: Priors | None = None, bounds=None, grouping: str = "pose",
                      rule: str = "least") -> ModelSelection:
    """The parameters to estimate (see the module docstring).

    problem, fit: the full fit (every identifiable parameter) and its problem; nominal: (p,) the values the
    candidates are held at when left out; candidates: (p,) mask of the estimated parameters the selection may
    leave out (the kinematic and compliance ones; frames and targets are always kept); priors, bounds: the
    fit's (bounds hold in the final fit, not along the path); grouping: how poses are held out (see
    :func:`_folds`); rule: "least" (the step of least cross-validated error) or "significant" (that step only
    when its held-out error is below the full set's by more than the standard error of their paired
    difference over the folds, else the full set).
    """
    if rule not in ("least", "significant"):
        raise ValueError(f"rule: 'least' or 'significant', got {rule!r}")
    ps, est = problem.ps, fit.estimated
    weights = fit.weights
    active = weights > 0
    folds = _folds(problem, active, grouping)
    cand = candidates[est]
    sums = _fold_sums(problem, fit.state, weights, est, folds)
    order = _visibility_order(sums[0].sum(axis=0), ps.scale[est], cand)
    sigma = float(np.median(problem.data.sigma[active])) if active.any() else 1.0
    to_m = lambda v: float(np.sqrt(max(v, 0.0) * problem.n_res) * sigma)  # noqa: E731 - per 3-D point, m
    once = len(np.unique(problem.configuration[active])) > LOPO_MAX  # many configurations: one linearisation
    if not once:
        x0 = fit.state.x.copy()
        x0[est[cand]] = nominal[est[cand]]
        state = levenberg_marquardt(problem, replace(fit.state, x=x0), est[~cand], weights, priors=priors,
                                    bounds=bounds).state  # frames and targets alone: the path's first point
    shift = nominal[est] - fit.state.x[est]  # from the full fit to a left-out candidate's nominal value
    prior = np.zeros(len(est))  # the prior rows' information on each estimated column
    if priors is not None:
        for idx, sig in zip(priors.index, priors.sigma):
            prior[est == idx] += 1.0 / sig ** 2
    keeps = np.tile(~cand, (len(order) + 1, 1))  # the path's models: k candidates added, in ``order``
    for k in range(1, len(order) + 1):
        keeps[k:, order[k - 1]] = True
    if once:  # every model from the full fit's sums, as one stack
        means, ses, _, held = _cross_validation(_held_at_nominal(sums, keeps, shift), ps.scale[est], prior, keeps)
    else:
        means, ses, held = [], [], []
        for keep in keeps:
            cols = est[keep]
            mean, se, step, fold_ss = _cross_validation(_fold_sums(problem, state, weights, cols, folds),
                                                        ps.scale[cols], prior[keep])
            means.append(mean)
            ses.append(se)
            held.append(fold_ss)
            x = state.x.copy()
            x[cols] += step  # the Gauss-Newton step to this model's solution: the next one starts there
            state = replace(state, x=x)
    steps = [Step(k, None if k == 0 else ps.names[est[order[k - 1]]], to_m(m), to_m(m + e) - to_m(m))
             for k, (m, e) in enumerate(zip(means, ses))]
    chosen = int(np.argmin([s.cv_rms for s in steps]))
    if rule == "significant" and chosen < len(steps) - 1:
        n = sums[3]
        d = (held[chosen] - held[-1]) / n  # per fold: the smaller model's held-out error less the full set's
        se = np.std(d, ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.inf
        if not (held[chosen] - held[-1]).sum() / n.sum() + se < 0:  # not better by a standard error: all kept
            chosen = len(steps) - 1
    keep = np.zeros(ps.size, bool)
    keep[est] = ~cand
    keep[est[order[:chosen]]] = True
    kept = tuple(ps.names[i] for i in est if keep[i] and candidates[i])
    fixed = tuple(ps.names[i] for i in est if not keep[i])
    return ModelSelection(keep, tuple(steps), chosen, len(folds), kept, fixed)
