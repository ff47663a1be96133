"""The closed-form start of a fit: the base frame and the targets registered for the current kinematics."""

from __future__ import annotations

import numpy as np

from calib.frames import apply_transform, invert_transform, register_points
from calib.robots.kinematics import fk
from identification.problem import Problem, State


def flange_poses(problem: Problem, x: np.ndarray) -> np.ndarray:
    """(m, 4, 4) flange poses of every row in the base frame at parameters ``x`` (the compliance included)."""
    ps, d = problem.ps, problem.data
    return fk(problem.chain, d.q + x[ps.compliance] * problem.tau, x[ps.kin])


def initial_state(problem: Problem, state: State, weights=None, rounds: int = 5, flange=None) -> State:
    """Closed-form start for the base frame and the target positions from the current kinematics.

    Alternates a Kabsch registration of the predicted base-frame target positions onto the measured ones with a
    linear least-squares update of each target in the flange frame, over the rows of nonzero weight (weights
    (m,), None for all); the kinematic parameters are untouched. flange: the rows' :func:`flange_poses` at
    ``state`` when the caller has them.
    """
    ps, d = problem.ps, problem.data
    x = state.x.copy()
    flange = flange_poses(problem, x) if flange is None else flange
    rows = np.flatnonzero(problem.row_weights(weights) > 0)  # the work is over these rows only
    F, y, target = flange[rows], d.xyz[rows], d.target[rows]
    for _ in range(rounds):
        T = register_points(predicted_base_points(problem, F, x, target), y)
        local = np.einsum("nji,nj->ni", F[:, :3, :3], apply_transform(invert_transform(T), y) - F[:, :3, 3])
        for i in range(len(ps.targets)):
            mine = target == i
            if mine.any():
                x[ps.target(i).start:ps.target(i).start + 3] = local[mine].mean(axis=0)
    x[ps.base] = np.concatenate([T[:3, 3], np.zeros(3)])
    R0t = state.R0t
    if ps.target_dim == 6:
        R_loc = np.einsum("nji,njk->nik", F[:, :3, :3], T[:3, :3].T @ d.R[rows])  # probe orientation, flange
        R0t = []
        for i in range(len(ps.targets)):
            U, _, Vt = np.linalg.svd(R_loc[target == i].sum(axis=0))  # chordal mean of rotations
            R0t.append(U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt)
            x[ps.target(i).start + 3:ps.target(i).stop] = 0.0
        R0t = tuple(R0t)
    return State(x, T[:3, :3], R0t)


def predicted_base_points(problem: Problem, flange: np.ndarray, x: np.ndarray, target=None) -> np.ndarray:
    """(n, 3) target positions in the base frame of rows with flange poses (n, 4, 4) and target indices ``target``
    (n,) (default: every row of the problem), the targets taken from ``x``."""
    ps = problem.ps
    target = problem.data.target if target is None else target
    tg = np.stack([x[ps.target(i)][:3] for i in range(len(ps.targets))])[target]
    return flange[:, :3, 3] + np.einsum("nij,nj->ni", flange[:, :3, :3], tg)
