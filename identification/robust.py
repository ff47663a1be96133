"""A start that gross errors in a minority of the rows cannot capture: least trimmed squares registration.

A least-squares registration lets every row pull the instrument frame and the targets; when a large share of
the rows are gross errors (mis-tracked marker bodies, a reflector swapped, a beam break), they pull it until
no row stands out and the outlier rule finds nothing. Least trimmed squares (Rousseeuw 1984) fits the frame
and the targets to the rows it fits best, just over half of them, so that a minority of gross errors,
whatever their size, cannot move it (at the kinematics it is given: gross errors no larger than those
kinematics' own error, about 1 mm for a nominal model, are not told from it: a fit retries it at its fitted
kinematics, :func:`identification.solver.identify`). It is
computed the FAST-LTS way (Rousseeuw & Van Driessen 2006): frames
from random triples of rows (current targets, Kabsch) and from the plain least-squares start, concentration
steps (refit on the h best rows, repeat) from each, ranked on a subsample of the rows when there are many, the
best few carried to convergence: until the trimmed cost falls by less than the noise of the scale it sets (a
tenth of the robust sigma's standard error; with kinematic errors not yet fitted it falls slowly for many
steps, the rows it trims already chosen). All trials are concentrated together, as stacks of frames. On a set
of more than ``SUBSET`` rows, the trials and their convergence use a seeded subsample of that many, and every
row is then judged by the best (that frame only decides which rows start excluded, at ``threshold`` robust
sigmas; the start is then registered on every row kept); a target with fewer than ``FEW`` rows in the subsample,
which the trials could not place, is first placed by the median of its rows brought into the flange frame by
that frame (a sparse target kept its start value, and every row of it was excluded).

Rows are counted by configuration (:attr:`~identification.problem.Problem.repeat_shares`: a target's readings
at a posture commanded again share one count), in the half that is fitted (a weighted trim and weighted
registrations) and in the robust sigma (a weighted median), so that a configuration measured many times cannot
outvote the others. Rows whose error norm exceeds ``threshold`` robust sigmas of that fit start excluded; the
robust sigma of a coordinate is the median error norm / 1.538 (the median of the norm of an isotropic normal
3-vector). The outlier rounds of :func:`identification.solver.identify` re-admit a row once the fitted model
explains it.
Only positions enter the registration; a 6-DoF probe's orientation rows are then judged by the same rule, their
angle to the targets' start rotation (a robust mean, :func:`calib.frames.rotation_mean`) in robust sigmas of
that angle (3 of 40 rows turned 90 deg pulled a plain mean 7 deg, and the registration with it).
"""

from __future__ import annotations

import numpy as np
from numpy.random import default_rng

from calib.frames import NORM_MEDIAN, register_points, so3_log
from identification.problem import Problem, State
from identification.registration import MOMENTS, register, row_products
from identification.start import flange_poses, initial_state, predicted_base_points

TRIALS = 40  # random triples of rows
KEEP = 3  # best candidates carried to convergence
STEPS = 1  # concentration steps per trial before ranking
MAX_STEPS = 20
ROUNDS = 2  # registration rounds of a concentration step
CONVERGED = 0.2  # a concentration has converged when the robust sigma it sets falls by less than a tenth of
# its own standard error, 1 / sqrt(2 h) of itself for h rows (the trimmed cost then by 0.2 / sqrt(2 h))
SUBSET = 300  # rows the trials are ranked on (FAST-LTS's subsample, Rousseeuw & Van Driessen's size): the cost does
# not grow with the set
SEED = 0  # the trials are reproducible
FEW = 3  # rows of a target in the subsample below which the trials cannot place it (3 coordinates each)


def robust_start(problem: Problem, state: State, weights, threshold: float) -> tuple[State, np.ndarray]:
    """(start state, row weights (m,)) for the frame and targets from the current kinematics, the rows beyond
    ``threshold`` robust sigmas of the least-trimmed-squares registration weighted 0 (see the module
    docstring); rows of weight 0 in ``weights`` stay out. The trials are ranked and carried to convergence on a
    seeded subsample of at most ``SUBSET`` rows, every row then judged by the best; all trials are concentrated
    together, as stacks of frames and targets."""
    ps, d, share = problem.ps, problem.data, problem.repeat_shares
    active = problem.row_weights(weights) > 0
    idx = np.flatnonzero(active)
    flange = flange_poses(problem, state.x)
    p = 6 + ps.target_dim * len(ps.targets)  # frame and target parameters
    # LTS: just over half of the rows, a configuration's repeated readings counted as one
    coverage = lambda rows: (round(float(share[rows].sum()), 9) + int(np.ceil(p / 3)) + 1) // 2  # noqa: E731
    if coverage(idx) >= round(float(share[idx].sum()), 9):
        return initial_state(problem, state, active, flange=flange), problem.row_weights(active)
    rng = default_rng(SEED)
    FR, Fp, nt = flange[:, :3, :3], flange[:, :3, 3], len(ps.targets)
    targets = lambda st: np.stack([st.x[ps.target(i)][:3] for i in range(nt)])  # noqa: E731 - (nt, 3), m

    def gathered(rows):  # what error() needs of the rows (indices), gathered once for every stack it judges
        tr, FRr = d.target[rows], FR[rows]
        mine = [np.flatnonzero(tr == j) for j in range(nt)]
        return d.xyz[rows], Fp[rows][:, :, None], [(i, FRr[i].reshape(-1, 3)) for i in mine], d.sigma[rows]

    def error(R, t, tg, rows):  # (B, rows) error norms / sigma of the rows (gathered()) for B frames and target sets
        # |R p + t - y| = |R^T (y - t) - p|, formed in the layout (row, coordinate, stack) so that every
        # product is one matrix product over the B stacks
        y, p_rows, by_target, sigma = rows
        B = len(R)
        E = (y @ R.transpose(1, 2, 0).reshape(3, 3 * B)).reshape(len(y), 3, B)  # R^T y
        E -= np.einsum("bki,bk->ib", R, t)
        E -= p_rows
        for j, (mine, FRj) in enumerate(by_target):  # the rows of a target against its B positions: one product
            E[mine] -= (FRj @ tg[:, j].T).reshape(-1, 3, B)
        return np.sqrt(np.einsum("nib,nib->bn", E, E)) / sigma

    sub = np.sort(rng.choice(idx, SUBSET, replace=False)) if len(idx) > SUBSET else idx
    products = row_products(FR[sub], Fp[sub], d.xyz[sub]).T  # (rows, MOMENTS): summed per stack, formed once
    of_target = d.target[sub] == np.arange(nt)[:, None]  # (n_targets, rows)
    sub_rows, sub_share = gathered(sub), share[sub]

    # (trimmed costs (B,), the subsample's row weights (B, rows): the shares of the rows of least error whose
    # shares reach h, 0 for the rows beyond a stack's own)
    def trimmed(R, t, tg, h):
        E = error(R, t, tg, sub_rows)
        order = np.argsort(E, axis=1)
        w = sub_share[order]
        w[np.cumsum(w, axis=1) - w >= h] = 0.0
        k = int(np.count_nonzero(w, axis=1).max())
        stack = np.arange(len(E))[:, None]
        e, kept = E[stack, order[:, :k]], np.zeros_like(E)
        kept[stack, order] = w  # the weights in the rows' order
        return (w[:, :k] * e * e).sum(axis=1), kept

    def concentrate(R, t, tg, steps):  # (trimmed costs (B,), R, t, tg) after up to ``steps`` steps
        h, live = coverage(sub), np.ones(len(R), bool)
        R, t, tg = R.copy(), t.copy(), tg.copy()
        cost, w = trimmed(R, t, tg, h)
        for _ in range(steps):
            # initial_state's rounds on the rows each live stack keeps: their products summed per target, one
            # matrix product for every stack
            S = ((w[live][:, None, :] * of_target).reshape(-1, len(sub)) @ products).reshape(-1, nt, MOMENTS)
            R[live], t[live], tg[live] = register(S, tg[live], ROUNDS)
            new, w = trimmed(R, t, tg, h)
            live &= cost - new > CONVERGED * cost / np.sqrt(2 * h)  # its fall is in the noise: converged
            cost = new
            if not live.any():
                break
        return cost, R, t, tg

    plain = initial_state(problem, state, np.isin(np.arange(problem.m), sub), flange=flange)  # the trials' rows
    points = predicted_base_points(problem, flange[sub], state.x, d.target[sub])
    triples = np.argpartition(rng.random((TRIALS, len(sub))), 2, axis=1)[:, :3]  # TRIALS uniform random triples
    edges = points[triples[:, 1:]] - points[triples[:, :1]]
    triples = triples[np.linalg.norm(np.cross(edges[:, 0], edges[:, 1]), axis=1) >= 1e-6]  # collinear: no frame
    T = plain.base_transform(ps)[None]
    if len(triples):
        T = np.concatenate([T, register_points(points[triples], d.xyz[sub[triples]])])
    tg = np.concatenate([targets(plain)[None], np.repeat(targets(state)[None], len(triples), axis=0)])
    cost, R, t, tg = concentrate(T[:, :3, :3], T[:, :3, 3], tg, STEPS)
    top = np.argsort(cost, kind="stable")[:KEEP]
    cost, R, t, tg = concentrate(R[top], t[top], tg[top], MAX_STEPS)  # every row is judged by the best
    b = int(np.argmin(cost))
    tg_b = tg[b].copy()
    for j in range(nt):  # a target the subsample barely saw: placed by the median of its rows under that frame
        if np.count_nonzero(d.target[sub] == j) < FEW and len(rows := idx[d.target[idx] == j]):
            tg_b[j] = np.median(np.einsum("nji,nj->ni", FR[rows], (d.xyz[rows] - t[b]) @ R[b] - Fp[rows]), axis=0)
    e = error(R[b:b + 1], t[b:b + 1], tg_b[None], gathered(np.arange(problem.m)))[0]
    sigma = weighted_median(e[idx], share[idx]) / NORM_MEDIAN
    keep = active & (e <= threshold * max(sigma, 1e-300))
    x = state.x.copy()
    x[ps.base] = np.concatenate([t[b], np.zeros(3)])
    for i in range(nt):
        x[ps.target(i).start:ps.target(i).start + 3] = tg_b[i]
    start = initial_state(problem, State(x, R[b], state.R0t), keep, flange=flange)
    if problem.six_dof:  # the probe's orientation rows by the same rule, about the targets' robust mean rotation
        angle = np.linalg.norm(so3_log(np.swapaxes(problem.predict(start)[1], 1, 2) @ d.R), axis=-1)
        keep &= angle <= threshold * max(weighted_median(angle[keep], share[keep]) / NORM_MEDIAN, 1e-300)
    return start, problem.row_weights(keep)


def weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    """The median of the values v (n,), n >= 1, with the weights w (n,) > 0, each value counted as if repeated its
    weight times: the value where the sorted values' cumulative weight passes half of the total (the mean of the two
    values either side where it meets it exactly; ``np.median`` for equal weights)."""
    v, w = np.asarray(v, dtype=float).ravel(), np.asarray(w, dtype=float).ravel()
    if np.ptp(w) == 0:
        return float(np.median(v))
    order = np.argsort(v, kind="stable")
    c, half = np.cumsum(w[order]), 0.5 * w.sum()
    tol = 1e-9 * half
    lo, hi = np.searchsorted(c, half - tol, side="left"), np.searchsorted(c, half + tol, side="right")
    return float(0.5 * (v[order][lo] + v[order][min(hi, len(v) - 1)]))
