"""The closed-form start of a fit: the base frame and the targets registered for the current kinematics."""

from __future__ import annotations

import numpy as np

from calib.frames import kabsch, make_transform, rotation_mean
from identification.problem import Problem, State


def flange_poses(problem: Problem, x: np.ndarray) -> np.ndarray:
    """(m, 4, 4) flange poses of every row in the base frame at parameters ``x`` (the compliance included;
    the problem's flange functions, once per distinct pose)."""
    R, p = problem.flange_rows(x)
    return make_transform(R, p)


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
        for i in range(len(ps.targets)):  # a few wrong probe orientations must not turn every row's start
            R0t.append(rotation_mean(R_loc[target == i]) if (target == i).any()
                       else state.R0t[i] if i < len(state.R0t) else np.eye(3))
            x[ps.target(i).start + 3:ps.target(i).stop] = 0.0
        R0t = tuple(R0t)
    return State(x, T[:3, :3], R0t)


def alternate(FR: np.ndarray, Fp: np.ndarray, y: np.ndarray, target: np.ndarray, tg: np.ndarray,
              rounds: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rounds`` of the closed-form registration for B stacks of h rows at once: a Kabsch registration of the
    rows' predicted base-frame points ``p_i = Fp_i + FR_i t_j`` onto the measured ones ``y`` (B, h, 3), then each
    target's position in the flange frame as the mean of its rows' measured points brought there,
    ``FR_i^T (R^T (y_i - t) - Fp_i)`` (a target without rows keeps its value). FR (B, h, 3, 3), Fp (B, h, 3): the
    rows' flange rotations and positions; target (B, h) target indices; tg (B, n_targets, 3) the targets.
    Returns the frames of the last round (R (B, 3, 3), t (B, 3)) and the targets updated after it.

    Both steps are linear in the targets and in R: the rows enter only through their sums per target (of FR,
    Fp, FR^T Fp and of the products FR_i (x) y_i, Fp_i y_i^T), formed once; a round then costs the same for
    any number of rows."""
    B, h, nt = len(y), y.shape[1], tg.shape[1]
    onehot = np.swapaxes((target[..., None] == np.arange(nt)).astype(float), 1, 2)  # (B, n_targets, h)
    count = onehot.sum(axis=2)  # (B, n_targets)
    FR9 = FR.reshape(B, h, 9)
    s_FR = (onehot @ FR9).reshape(B, nt, 3, 3)  # sum_i FR_i per target
    s_Fp = Fp.sum(axis=1)
    s_FRtFp = onehot @ np.einsum("bnji,bnj->bni", FR, Fp)  # sum_i FR_i^T Fp_i per target
    s_FRy = np.stack([np.swapaxes(FR9 * onehot[:, j, :, None], 1, 2) @ y for j in range(nt)],
                     axis=1).reshape(B, nt, 3, 3, 3)  # sum_i FR_i (x) y_i per target
    s_Fpy = np.swapaxes(Fp, 1, 2) @ y  # sum_i Fp_i y_i^T
    cq = y.mean(axis=1)
    for _ in range(rounds):
        cp = (s_Fp + np.einsum("bjac,bjc->ba", s_FR, tg)) / h
        H = (s_Fpy + np.einsum("bjack,bjc->bak", s_FRy, tg)) / h - cp[:, :, None] * cq[:, None, :]
        T = kabsch(H, cp, cq)
        R, t = T[:, :3, :3], T[:, :3, 3]
        # sum_i FR_i^T R^T (y_i - t) - FR_i^T Fp_i, per target
        moved = (np.einsum("bjcak,bkc->bja", s_FRy, R) - np.einsum("bjca,bkc,bk->bja", s_FR, R, t) - s_FRtFp)
        tg = np.where(count[..., None] > 0, moved / np.maximum(count, 1)[..., None], tg)
    return R, t, tg


def predicted_base_points(problem: Problem, flange: np.ndarray, x: np.ndarray, target=None) -> np.ndarray:
    """(n, 3) target positions in the base frame of rows with flange poses (n, 4, 4) and target indices ``target``
    (n,) (default: every row of the problem), the targets taken from ``x``."""
    ps = problem.ps
    target = problem.data.target if target is None else target
    tg = np.stack([x[ps.target(i)][:3] for i in range(len(ps.targets))])[target]
    return flange[:, :3, 3] + np.einsum("nij,nj->ni", flange[:, :3, :3], tg)
