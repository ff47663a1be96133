"""The robot's joint jitter as a third component of the pose noise.

A robot that goes to a pose again does not reach it exactly: its joints land a little off (the
repeatability), and every target of the pose moves by that joint error, each along its own direction (a wrist
joint turns the targets about its axis, a shoulder joint moves them all nearly alike). The two-component split
of :func:`identification.solver._pose_noise` (a shift every row of a pose shares, and each row's own error)
sees the part the targets share as a shift and the rest as each row's own noise; the fit averages a pose's
rows as if that rest were independent, and the covariance claims more than the data hold (virtual cells,
three targets, jitter 6e-5 rad, 20 seeds: hidden-pose error 1.10-1.14 times the predicted RMS; with the joints
split off 1.04-1.09; experiments/results/pose_noise.md).

Here the row errors of pose k are ``e = Jq_k d_k + u_k + eps``: ``d_k`` the joint errors (variance tau^2 per
revolute joint, rad; ``Jq_k`` the weighted rows' derivatives by the joint values, the columns of the joints'
zero parameters), ``u_k`` the shared shift (t^2, unit weight), ``eps`` each row's own (s^2). Each quadratic form
``r^T B r`` of the least-squares residuals ``r = M e`` (``M = I - J A^-1 J^T``) has the expectation
``sum_c theta_c tr(B M V_c M)`` over the components' covariances V_c; the forms are the scatter of the rows about
their pose's mean (W), the residual sum of squares (RSS) and the residuals' projection on the joint directions
``sum_k |Jq_k^T r_k|^2``. Everything is formed from per-pose sums of the Jacobian rows, a chunk of poses at a
time.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from calib.robots.chain import JOINT_PARAMETERS, REVOLUTE, ZERO, Chain, parameter_roles

CHUNK_ROWS = 4000  # rows whose Jacobian is formed at once
CHUNK_POSES = 2000  # poses whose cells' Jacobians are formed at once


def jitter_columns(chain: Chain) -> np.ndarray:
    """Indices of the zero parameters of the chain's revolute joints (``theta`` of a DH / MDH joint, a URDF
    joint's ``offset``): a joint value's error moves the targets as its zero does. A prismatic joint's zero, a
    length, is left out: its jitter is not in radians."""
    per = len(JOINT_PARAMETERS[chain.convention])
    roles = np.array(parameter_roles(chain)[:per * chain.dof])
    revolute = np.repeat([j.kind == REVOLUTE for j in chain.joints], per)
    return np.flatnonzero((roles == ZERO) & revolute)


@dataclass(frozen=True)
class JitterSums:
    """Sums over the poses k of the weighted Jacobian rows ``J_k`` (estimated columns), their joint columns
    ``Jq_k``, their sums ``K_k = S_k J_k`` and ``Kq_k = S_k Jq_k`` over the pose's rows (S_k: per coordinate),
    ``X_k = Jq_k^T J_k``, ``Y_k = Jq_k^T Jq_k`` and the pose's rows n_k: what the moments of the joint component
    need, the traces with ``A^-1 = (J^T J)^-1`` accumulated as numbers (:meth:`of`)."""

    G: np.ndarray  # sum X_k^T X_k: J^T Vq J, (k, k)
    trace_q: float  # tr(Vq) = sum |Jq_k|^2
    trace_qu: float  # tr(Vq Vu) = sum |Kq_k|^2
    trace_qq: float  # tr(Vq Vq) = sum |Y_k|^2
    trace_qw: float  # tr(Vq (I - B_W)) = sum |Kq_k|^2 / n_k
    form: float  # r^T Vq r = sum |Jq_k^T r_k|^2
    a_uq: float  # tr(A^-1 J^T Vu Vq J) = sum tr(X_k A^-1 K_k^T Kq_k)
    a_qq: float  # tr(A^-1 J^T Vq Vq J) = sum tr(X_k A^-1 X_k^T Y_k)
    a_wq: float  # tr(A^-1 J^T Vq (I - B_W) J) = sum tr(X_k A^-1 K_k^T Kq_k) / n_k

    @classmethod
    def of(cls, X: np.ndarray, Y: np.ndarray, K: np.ndarray, Kq: np.ndarray, v: np.ndarray, n: np.ndarray,
           A_inv: np.ndarray) -> JitterSums:
        """The sums over a block of P poses from their X (P, nq, k), Y (P, nq, nq), K (P, d, k), Kq (P, d, nq)
        (the row sums in any frame of the pose's own: only K^T Kq enters), ``Jq_k^T r_k`` v (P, nq), rows n
        (P,) (0 for a pose without rows of nonzero weight, whose sums are all 0) and A_inv (k, k); the traces
        with A^-1 as ``tr(A^-1 sum_k B_k^T C_k) = sum(A^-1 * B^T C)`` of stacked products (C-ordered X and K)."""
        k = X.shape[2]
        Xf, Kf = X.reshape(-1, k), K.reshape(-1, k)
        Z = Kq @ X  # (P, d, k)
        t = np.sum((Kf @ A_inv).reshape(K.shape) * Z, axis=(1, 2))  # tr(X_k A^-1 K_k^T Kq_k)
        n1 = np.maximum(n, 1)
        kq2 = np.sum(Kq * Kq, axis=(1, 2))
        return cls(Xf.T @ Xf, float(np.einsum("pqq->", Y)), float(kq2.sum()), float(np.sum(Y * Y)),
                   float(np.sum(kq2 / n1)), float(np.sum(v * v)), float(t.sum()),
                   float(np.sum(A_inv * (Xf.T @ (Y @ X).reshape(-1, k)))), float(np.sum(t / n1)))

    def __add__(self, other: JitterSums) -> JitterSums:
        return JitterSums(*(getattr(self, f.name) + getattr(other, f.name) for f in fields(self)))


def pose_chunks(bounds: np.ndarray, size: int) -> list[tuple[int, int]]:
    """(a, b) ranges of the groups that start at ``bounds[:-1]`` (and end at ``bounds[1:]``), about ``size`` of
    their items each, whole groups."""
    cut = [0]
    for g in range(1, len(bounds)):
        if bounds[g] - bounds[cut[-1]] >= size or g == len(bounds) - 1:
            cut.append(g)
    return list(zip(cut[:-1], cut[1:]))


def jitter_sums(jacobian_rows, r: np.ndarray, rows: np.ndarray, starts: np.ndarray, estimated: np.ndarray,
                joints: np.ndarray, n_res: int, A_inv: np.ndarray) -> JitterSums:
    """:class:`JitterSums` of the ``rows`` (indices, grouped by pose; ``starts`` where each pose's group starts,
    every pose of nonzero weight, one row or more), from ``jacobian_rows(rows)`` ((len(rows) n_res, p), the
    weighted Jacobian rows) and the weighted residuals ``r`` (m, n_res), the columns ``estimated`` and
    ``joints`` (parameter indices), A_inv = (J^T J)^-1: any rows (6-DoF, a configuration of several distinct
    poses)."""
    k, nq = len(estimated), len(joints)
    total = JitterSums.of(np.zeros((0, nq, k)), np.zeros((0, nq, nq)), np.zeros((0, n_res, k)),
                          np.zeros((0, n_res, nq)), np.zeros((0, nq)), np.zeros(0), A_inv)
    bounds = np.append(starts, len(rows))
    for a, b in pose_chunks(bounds, CHUNK_ROWS):
        lo, hi = bounds[a], bounds[b]
        Jf = jacobian_rows(rows[lo:hi]).reshape(hi - lo, n_res, -1)
        J, Jq, rr = Jf[:, :, estimated], Jf[:, :, joints], r[rows[lo:hi]]
        at = starts[a:b] - lo
        sum_rows = lambda X: np.add.reduceat(X, at, axis=0)  # noqa: E731 - per pose
        JqT = np.ascontiguousarray(np.swapaxes(Jq, 1, 2))
        total += JitterSums.of(sum_rows(JqT @ J), sum_rows(JqT @ Jq), sum_rows(J), sum_rows(Jq),
                               sum_rows(np.einsum("ica,ic->ia", Jq, rr)), np.diff(np.append(at, hi - lo)).astype(float),
                               A_inv)
    return total


def moment_rows(sums: JitterSums, A_inv: np.ndarray, AiQ: np.ndarray, AiQn: np.ndarray) -> np.ndarray:
    """(3, 3): the expectations of the forms W, RSS and ``r^T Vq r`` (rows) per unit of the components s^2,
    t^2, tau^2 (columns) that the joint component adds to the two-component system (:func:`solve`): the column
    of tau^2 in the first two rows, the whole third row (the first two columns of the first two rows zero).
    A_inv: (J^T J)^-1; AiQ, AiQn: ``A^-1 Q`` and ``A^-1 Qn`` of the pose sums of
    :func:`identification.solver._pose_noise`. With ``M = I - J A^-1 J^T``, ``E[r^T B r] = tr(B M V M) = tr(B V)
    - 2 tr(A^-1 J^T V B J) + tr(A^-1 J^T V J A^-1 J^T B J)``."""
    AiG = A_inv @ sums.G
    tr_g = float(np.trace(AiG))
    rss_q = sums.trace_q - tr_g
    W_q = (sums.trace_q - sums.trace_qw) - 2 * (tr_g - sums.a_wq) + tr_g - float(np.sum(AiG.T * AiQn))
    q_u = sums.trace_qu - 2 * sums.a_uq + float(np.sum(AiQ.T * AiG))
    q_q = sums.trace_qq - 2 * sums.a_qq + float(np.sum(AiG.T * AiG))
    return np.array([[0.0, 0.0, W_q], [0.0, 0.0, rss_q], [rss_q, q_u, q_q]])


def solve(M: np.ndarray, y: np.ndarray) -> tuple[float, float, float] | None:
    """(s^2, t^2, tau^2) from the moment equations ``M theta = y`` (rows W, RSS, joint form; columns s^2, t^2,
    tau^2), every component >= 0, or None when the joint component is not positive (the two-component split
    stands). The RSS is always matched: a component whose solution is negative is set to 0 and the other two
    taken from the RSS and the form that separates them (s and tau: the rows' scatter W, which the joint form
    and the RSS, both mostly tau's, do not; t and tau: the joint form); both negative: tau^2 from the RSS."""
    try:
        theta = np.linalg.solve(M, y)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(theta)) or theta[2] <= 0:
        return None
    if np.all(theta >= 0):
        return tuple(float(v) for v in theta)
    kept = [c for c in (0, 1) if theta[c] >= 0] + [2]
    if len(kept) == 2:
        rows = [0, 1] if kept[0] == 0 else [1, 2]
        try:
            sub = np.linalg.solve(M[np.ix_(rows, kept)], y[rows])
        except np.linalg.LinAlgError:
            return None
    else:
        sub = np.array([y[1] / M[1, 2]])
    if not np.all(np.isfinite(sub)) or np.any(sub < 0) or sub[-1] <= 0:
        return None
    out = np.zeros(3)
    out[kept] = sub
    return tuple(float(v) for v in out)
