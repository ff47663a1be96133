"""The closed-form registration of targets carried by a moving flange: numpy only (no model functions), for the
fits' starts (:mod:`identification.start`, :mod:`identification.robust`) and ``calib info``'s check of a set."""

from __future__ import annotations

import numpy as np

from calib.frames import kabsch

MOMENTS = 55  # the row products whose sums per target a registration needs (:func:`row_products`)


def row_products(FR: np.ndarray, Fp: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., MOMENTS, h) the products of each row that :func:`alternate` sums per target, for rows of flange
    rotations FR (..., h, 3, 3), positions Fp (..., h, 3) and measured points y (..., h, 3): FR_i (9), FR_i (x)
    y_i (27), FR_i^T Fp_i (3), Fp_i (3), Fp_i y_i^T (9), y_i (3) and 1 (its weight's count), a column per row
    (the products then run along the rows: over 3-vectors they cost several times more). Their weighted sums per
    target are all a registration needs of its rows (:func:`register`): for another set of weights the rows
    need not be gathered and multiplied again."""
    lead, h = y.shape[:-2], y.shape[-2]
    X = np.empty(lead + (MOMENTS, h))
    X[..., :9, :] = np.swapaxes(FR.reshape(lead + (h, 9)), -1, -2)
    X[..., 39:42, :] = np.swapaxes(Fp, -1, -2)
    X[..., 51:54, :] = np.swapaxes(y, -1, -2)
    X[..., 54, :] = 1.0
    R, p, q = X[..., :9, :], X[..., 39:42, :], X[..., 51:54, :]
    np.multiply(R[..., :, None, :], q[..., None, :, :], out=X[..., 9:36, :].reshape(lead + (9, 3, h)))
    X[..., 36:39, :] = (R.reshape(lead + (3, 3, h)) * p[..., :, None, :]).sum(axis=-3)
    np.multiply(p[..., :, None, :], q[..., None, :, :], out=X[..., 42:51, :].reshape(lead + (3, 3, h)))
    return X


def alternate(FR: np.ndarray, Fp: np.ndarray, y: np.ndarray, target: np.ndarray, tg: np.ndarray,
              rounds: int, tol: float = 0.0, weights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rounds`` of the closed-form registration for B stacks of h rows at once: a Kabsch registration of the
    rows' predicted base-frame points ``p_i = Fp_i + FR_i t_j`` onto the measured ones ``y`` (B, h, 3), then each
    target's position in the flange frame as the mean of its rows' measured points brought there,
    ``FR_i^T (R^T (y_i - t) - Fp_i)`` (a target without rows keeps its value). FR (B, h, 3, 3), Fp (B, h, 3): the
    rows' flange rotations and positions; target (B, h) target indices; tg (B, n_targets, 3) the targets.
    Returns the frames of the last round (R (B, 3, 3), t (B, 3)) and the targets updated after it; with ``tol``
    > 0 (m), the rounds stop early once no target moves by more than that in a round (block coordinate descent
    converges linearly: from targets far off, such as an import's zeros, it takes a hundred rounds or more).
    weights: (B, h) row weights >= 0 of a weighted registration (None: ones), each stack's summing to more than 0.
    (:func:`register` of the rows' weighted :func:`row_products` summed per target.)"""
    B, h, nt = len(y), y.shape[1], tg.shape[1]
    w = np.ones((B, h)) if weights is None else np.asarray(weights, dtype=float)
    onehot = np.swapaxes((target[..., None] == np.arange(nt)) * w[..., None], 1, 2)  # (B, n_targets, h), weighted
    return register(onehot @ np.swapaxes(row_products(FR, Fp, y), 1, 2), tg, rounds, tol)


def register(S: np.ndarray, tg: np.ndarray, rounds: int, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`alternate` from the sums S (B, n_targets, MOMENTS) of its rows' weighted :func:`row_products` per
    target, from the targets tg (B, n_targets, 3).

    Both steps are linear in the targets and in R: the rows enter only through their sums per target (of FR,
    Fp, FR^T Fp and of the products FR_i (x) y_i, Fp_i y_i^T); a round then costs the same for any number of
    rows."""
    B, nt = len(S), S.shape[1]
    count = S[..., 54]  # (B, n_targets): the targets' weights
    W = count.sum(axis=1)[:, None]  # (B, 1)
    s_FR = S[..., :9].reshape(B, nt, 3, 3)  # sum_i w_i FR_i per target
    s_FRy = S[..., 9:36].reshape(B, nt, 3, 3, 3)  # sum_i w_i FR_i (x) y_i per target
    s_FRtFp = S[..., 36:39].reshape(B, 3 * nt, 1)  # sum_i w_i FR_i^T Fp_i per target
    s_Fp = S[..., 39:42].sum(axis=1)
    s_Fpy = S[..., 42:51].sum(axis=1).reshape(B, 3, 3)  # sum_i w_i Fp_i y_i^T
    cq = S[..., 51:54].sum(axis=1) / W
    # the sums as matrices of the rounds' products: with the targets (index pairs target, coordinate) and with R
    by_tg = s_FR.transpose(0, 2, 1, 3).reshape(B, 3, 3 * nt), s_FRy.transpose(0, 2, 4, 1, 3).reshape(B, 9, 3 * nt)
    by_R = s_FRy.transpose(0, 1, 3, 2, 4).reshape(B, 3 * nt, 9), s_FR.transpose(0, 1, 3, 2).reshape(B, 3 * nt, 3)
    W3, seen = W[..., None], count[..., None] > 0  # loop-invariant: formed once
    per = np.where(count > 0, count, 1.0)[..., None]
    for _ in range(rounds):
        v = tg.reshape(B, 3 * nt, 1)
        cp = (s_Fp + (by_tg[0] @ v)[..., 0]) / W
        H = (s_Fpy + (by_tg[1] @ v).reshape(B, 3, 3)) / W3 - cp[:, :, None] * cq[:, None, :]
        T = kabsch(H, cp, cq)
        R, t = T[:, :3, :3], T[:, :3, 3]
        # sum_i FR_i^T R^T (y_i - t) - FR_i^T Fp_i, per target
        moved = (by_R[0] @ np.swapaxes(R, 1, 2).reshape(B, 9, 1) - by_R[1] @ (t[:, None, :] @ R).reshape(B, 3, 1)
                 - s_FRtFp).reshape(B, nt, 3)
        tg, last = np.where(seen, moved / per, tg), tg
        if tol > 0 and np.abs(tg - last).max(initial=0.0) <= tol:
            break
    return R, t, tg


def carried(flange: np.ndarray, tg: np.ndarray) -> np.ndarray:
    """(n, 3) base-frame positions of the targets ``tg`` (n, 3), flange frame, carried by the flange poses
    ``flange`` (n, 4, 4)."""
    return flange[:, :3, 3] + np.einsum("nij,nj->ni", flange[:, :3, :3], tg)
