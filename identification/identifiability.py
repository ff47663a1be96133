"""Which parameters the data can identify: scaled Jacobian, pivoted QR, correlations.

Columns of the weighted Jacobian are scaled by each parameter's scale (1 mm, 1 mrad, ...), so that a column
says how many sigmas of residual a typical error of that parameter makes. The base frame and the targets
are estimated first (a calibration needs them; only a degenerate design, e.g. every pose at one
configuration, drops some of them, by the same pivoted QR); the kinematic candidates are first projected onto the
orthogonal complement of their span, then chosen by a QR with column pivoting written out here so that ties
break by parameter order on every machine. A candidate whose projected column keeps less than ``tol`` of
its own norm (``sin`` of its angle to the span of the columns chosen before it) is unidentifiable: it is
fixed at its current value, and the parameters its column is nearly a combination of are named as the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TOLERANCE = 1e-5
CORRELATION_LIMIT = 0.95
TIE = 1e-9  # relative: column norms this close count as equal, the earlier parameter wins
ZERO = 1e-9  # relative to the largest scaled column: a column this small has no effect on the measurements


@dataclass(frozen=True)
class Identifiability:
    """Result of the analysis (indices into the full parameter vector)."""

    estimated: np.ndarray  # (k,) indices, in parameter order
    unidentifiable: list[tuple[int, str]]  # (index, reason)
    condition_number: float
    tolerance: float


def _pivoted_qr_order(A: np.ndarray, norms0: np.ndarray, tol: float) -> tuple[list[int], list[int]]:
    """Greedy column selection (modified Gram-Schmidt with re-orthogonalisation) on columns A (m, n).

    Returns (kept, dropped): at each step the column with the largest residual norm is taken (ties within
    ``TIE`` go to the lowest index); columns whose residual falls below ``tol`` times ``norms0`` (their norm
    before any projection) are dropped.
    """
    R = A.copy()
    live = norms0 > ZERO * max(norms0.max(initial=0.0), 1e-300)  # the columns neither taken nor dropped
    dropped = np.flatnonzero(~live).tolist()
    kept = []
    floor = tol * norms0
    left = int(np.count_nonzero(live))
    while left:  # (masks over every column rather than lists of the remaining: fewer passes per step)
        res = np.sqrt(np.add.reduce(R * R, axis=0))  # np.linalg.norm(R, axis=0) without its checks: the same values
        low = live & (res < floor)
        if low.any():
            dropped += np.flatnonzero(low).tolist()
            live &= ~low
            left = int(np.count_nonzero(live))
            if not left:
                break
        res[~live] = -np.inf
        pick = int(np.argmax(res >= res.max() * (1 - TIE)))  # the first within TIE of the largest
        c = R[:, pick].copy()
        v = c / np.sqrt(c.dot(c))  # np.linalg.norm of the column (a contiguous copy's dot product): the same value
        for _ in range(2):
            R -= v[:, None] * (v @ R)
        kept.append(pick)
        live[pick] = False
        left -= 1
    return kept, sorted(dropped)


def _triangular_factor(A: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """R (n, n) of A = QR (m, n), m >= n, by QRs of row blocks then of the stacked R factors (TSQR)."""
    if len(A) > 2 * chunk:
        A = np.vstack([np.linalg.qr(A[s:s + chunk], mode="r") for s in range(0, len(A), chunk)])
    return np.linalg.qr(A, mode="r")


def _reasons(cols: np.ndarray, basis: np.ndarray, names: list[str]) -> list[str]:
    """For each column of ``cols`` (n, k), the parameters whose columns of ``basis`` (n, b) explain most of it
    (least-squares coefficients x column norms; one solve for all k)."""
    norms = np.linalg.norm(basis, axis=0)
    coef = (np.linalg.lstsq(basis, cols, rcond=None)[0] if cols.shape[1] and basis.shape[1]
            else np.zeros((basis.shape[1], cols.shape[1])))
    out = []
    for col, c in zip(cols.T, coef.T):
        if np.linalg.norm(col) <= ZERO * norms.max(initial=0.0):
            out.append("no effect on the measurements")
            continue
        contrib = np.abs(c) * norms
        order = np.argsort(-contrib, kind="stable")
        share = contrib[order] / contrib.sum()
        top = [names[k] for k, s in zip(order[:3], share[:3]) if s > 0.15] or [names[order[0]]]
        out.append("not separable from " + ", ".join(top))
    return out


def analyse(J: np.ndarray, scale: np.ndarray, names, free: np.ndarray, always: np.ndarray,
            tol: float = TOLERANCE) -> Identifiability:
    """Identifiable subset of the ``free`` parameters.

    J: (n_res, p) weighted Jacobian; scale: (p,) parameter scales; free: (p,) mask of candidates;
    always: (p,) mask of candidates that must be estimated (frames and targets).
    """
    names = list(names)
    Js = J * scale
    if Js.shape[0] > Js.shape[1]:
        # only the geometry of the columns matters (norms, angles, least-squares fits, singular values): the
        # triangular factor of a QR has the same (R^T R = Js^T Js) in p rows instead of m
        Js = _triangular_factor(Js)
    forced_all = np.flatnonzero(free & always)
    cand = np.flatnonzero(free & ~always)
    # frames and targets are wanted first, but a degenerate design (every pose at one configuration, ...)
    # cannot determine them all: the same pivoted QR keeps their independent subset
    kept_f, dropped_f = _pivoted_qr_order(Js[:, forced_all], np.linalg.norm(Js[:, forced_all], axis=0), tol)
    forced = np.sort(forced_all[np.array(kept_f, dtype=int)])
    Qf = np.linalg.qr(Js[:, forced])[0] if len(forced) else np.zeros((Js.shape[0], 0))
    proj = Js[:, cand] - Qf @ (Qf.T @ Js[:, cand])
    kept_local, dropped_local = _pivoted_qr_order(proj, np.linalg.norm(Js[:, cand], axis=0), tol)
    kept = [int(cand[k]) for k in kept_local]
    unident = []
    for dropped, basis in ((forced_all[np.array(dropped_f, dtype=int)], list(forced)),
                           (cand[np.array(dropped_local, dtype=int)], list(forced) + kept)):
        why = _reasons(Js[:, dropped], Js[:, basis], [names[i] for i in basis])
        unident += [(int(j), w) for j, w in zip(dropped, why)]
    estimated = np.array(sorted(list(forced) + kept), dtype=int)
    s = np.linalg.svd(Js[:, estimated], compute_uv=False) if len(estimated) else np.array([1.0])
    return Identifiability(estimated, sorted(unident), float(s[0] / s[-1]) if s[-1] > 0 else np.inf, tol)


def correlation(cov: np.ndarray) -> np.ndarray:
    """The correlation matrix of a covariance (k, k): NaN in the rows and columns of an estimate without
    uncertainty (its standard deviation 0)."""
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.outer(std, std) > 0, cov / np.outer(std, std), np.nan)


def correlated_pairs(cov: np.ndarray, names, limit: float = CORRELATION_LIMIT) -> list[tuple[str, str, float]]:
    """Pairs (a, b, rho) of estimates with |correlation| > limit, strongest first."""
    corr = correlation(cov)
    out = [(names[i], names[j], float(corr[i, j])) for i in range(len(names)) for j in range(i + 1, len(names))
           if abs(corr[i, j]) > limit]
    return sorted(out, key=lambda t: -abs(t[2]))
