"""The closed-form start of a fit: the base frame and the targets registered for the current kinematics."""

from __future__ import annotations

import numpy as np

from calib.frames import make_transform, register_points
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
    F, target = flange[rows], d.target[rows]
    tg = np.stack([x[ps.target(i)][:3] for i in range(len(ps.targets))])
    R, t, tg = alternate(F[None, :, :3, :3], F[None, :, :3, 3], d.xyz[rows][None], target[None], tg[None], rounds)
    T = make_transform(R[0], t[0])
    for i in range(len(ps.targets)):
        x[ps.target(i).start:ps.target(i).start + 3] = tg[0, i]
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


def alternate(FR: np.ndarray, Fp: np.ndarray, y: np.ndarray, target: np.ndarray, tg: np.ndarray,
              rounds: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rounds`` of the closed-form registration for B stacks of h rows at once: a Kabsch registration of the
    rows' predicted base-frame points onto the measured ones ``y`` (B, h, 3), then each target's position in the
    flange frame as the mean of its rows' measured points brought there (a target without rows keeps its
    value). FR (B, h, 3, 3), Fp (B, h, 3): the rows' flange rotations and positions; target (B, h) target
    indices; tg (B, n_targets, 3) the targets. Returns the frames of the last round (R (B, 3, 3), t (B, 3)) and
    the targets updated after it."""
    onehot = (target[..., None] == np.arange(tg.shape[1])).astype(float)  # (B, h, n_targets)
    count = onehot.sum(axis=1)[..., None]
    for _ in range(rounds):
        T = register_points(Fp + np.einsum("bnij,bnj->bni", FR, np.take_along_axis(tg, target[..., None], 1)), y)
        back = (y - T[:, None, :3, 3]) @ T[:, :3, :3]  # measured, in the base frame (matmul: 40x einsum's speed)
        local = np.einsum("bnji,bnj->bni", FR, back - Fp)  # in the flange frame
        tg = np.where(count > 0, (np.swapaxes(onehot, 1, 2) @ local) / np.maximum(count, 1), tg)
    return T[:, :3, :3], T[:, :3, 3], tg


def predicted_base_points(problem: Problem, flange: np.ndarray, x: np.ndarray, target=None) -> np.ndarray:
    """(n, 3) target positions in the base frame of rows with flange poses (n, 4, 4) and target indices ``target``
    (n,) (default: every row of the problem), the targets taken from ``x``."""
    ps = problem.ps
    target = problem.data.target if target is None else target
    tg = np.stack([x[ps.target(i)][:3] for i in range(len(ps.targets))])[target]
    return flange[:, :3, 3] + np.einsum("nij,nj->ni", flange[:, :3, :3], tg)
