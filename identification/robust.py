"""A start that gross errors in a minority of the rows cannot capture: least trimmed squares registration.

A least-squares registration lets every row pull the instrument frame and the targets; when a large share of
the rows are gross errors (mis-tracked marker bodies, a reflector swapped, a beam break), they pull it until
no row stands out and the outlier rule finds nothing. Least trimmed squares (Rousseeuw 1984) fits the frame
and the targets to the h rows it fits best, h just over half of them, so that a minority of gross errors,
whatever their size, cannot move it. It is computed the FAST-LTS way (Rousseeuw & Van Driessen 2006): frames
from random triples of rows (current targets, Kabsch) and from the plain least-squares start, concentration
steps (refit on the h best rows, repeat) from each, ranked on a subsample of the rows when there are many, the
best few carried to convergence.

Rows whose error norm exceeds ``threshold`` robust sigmas of that fit start excluded; the robust sigma of a
coordinate is the median error norm / 1.538 (the median of the norm of an isotropic normal 3-vector). The
outlier rounds of :func:`identification.solver.identify` re-admit a row once the fitted model explains it.
Only positions enter: an orientation row of a 6-DoF probe is flagged by those rounds.
"""

from __future__ import annotations

import numpy as np

from calib.frames import apply_transform, register_points
from identification.problem import Problem, State
from identification.start import flange_poses, initial_state, predicted_base_points

TRIALS = 40  # random triples of rows
KEEP = 3  # best candidates carried to convergence
STEPS = 1  # concentration steps per trial before ranking
MAX_STEPS = 20
SUBSET = 600  # rows the trials are ranked on (FAST-LTS's subsample): the cost does not grow with the set
NORM_MEDIAN = 1.538  # median of |z| for z ~ N(0, I_3)
SEED = 0  # the trials are reproducible


def robust_start(problem: Problem, state: State, weights, threshold: float) -> tuple[State, np.ndarray]:
    """(start state, row weights (m,)) for the frame and targets from the current kinematics, the rows beyond
    ``threshold`` robust sigmas of the least-trimmed-squares registration weighted 0 (see the module
    docstring); rows of weight 0 in ``weights`` stay out. The trials are ranked on a seeded subsample of at most
    ``SUBSET`` rows, the best carried to convergence on every row."""
    d = problem.data
    active = problem.row_weights(weights) > 0
    idx = np.flatnonzero(active)
    flange = flange_poses(problem, state.x)
    p = 6 + problem.ps.target_dim * len(problem.ps.targets)  # frame and target parameters
    coverage = lambda n: (n + int(np.ceil(p / 3)) + 1) // 2  # noqa: E731 - LTS: just over half of the rows
    plain = initial_state(problem, state, active, flange=flange)
    if coverage(len(idx)) >= len(idx):
        return plain, problem.row_weights(active)
    rng = np.random.default_rng(SEED)

    def error(st: State, rows: np.ndarray) -> np.ndarray:  # error norm / sigma of the rows
        pts = predicted_base_points(problem, flange[rows], st.x, d.target[rows])
        return np.linalg.norm(apply_transform(st.base_transform(problem.ps), pts) - d.xyz[rows], axis=1) / d.sigma[rows]

    def concentrate(st: State, rows: np.ndarray, steps: int) -> tuple[float, State]:
        h, kept = coverage(len(rows)), None
        for _ in range(steps):
            best = np.sort(rows[np.argsort(error(st, rows), kind="stable")[:h]])
            if kept is not None and np.array_equal(best, kept):
                break
            kept = best
            w = np.zeros(problem.m)
            w[kept] = 1.0
            st = initial_state(problem, st, w, rounds=2, flange=flange)
        e = np.sort(error(st, rows))[:h]
        return float(e @ e), st

    sub = np.sort(rng.choice(idx, SUBSET, replace=False)) if len(idx) > SUBSET else idx
    points = predicted_base_points(problem, flange[sub], state.x, d.target[sub])
    candidates = [concentrate(plain, sub, STEPS)]
    for _ in range(TRIALS):
        three = rng.choice(len(sub), 3, replace=False)
        P = points[three]
        if np.linalg.norm(np.cross(P[1] - P[0], P[2] - P[0])) < 1e-6:  # collinear: the frame is undefined
            continue
        T = register_points(P, d.xyz[sub[three]])
        x = state.x.copy()
        x[problem.ps.base] = np.concatenate([T[:3, 3], np.zeros(3)])
        candidates.append(concentrate(State(x, T[:3, :3], state.R0t), sub, STEPS))
    candidates.sort(key=lambda c: c[0])
    if len(sub) < len(idx):  # the best of the subsample refined on the subsample, then on every row
        candidates = [concentrate(st, sub, MAX_STEPS) for _, st in candidates[:KEEP]]
        candidates.sort(key=lambda c: c[0])
        _, best = concentrate(candidates[0][1], idx, MAX_STEPS)
    else:
        _, best = min((concentrate(st, idx, MAX_STEPS) for _, st in candidates[:KEEP]), key=lambda c: c[0])
    e = error(best, np.arange(problem.m))
    sigma = np.median(e[idx]) / NORM_MEDIAN
    keep = active & (e <= threshold * max(sigma, 1e-300))
    return initial_state(problem, best, keep, flange=flange), problem.row_weights(keep)
