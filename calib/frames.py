"""Rigid transforms, rotation conventions and point-set registration (numpy, SI units).

Conventions
- A transform is a (4, 4) homogeneous matrix (or a stack (..., 4, 4)); ``T_ab`` maps coordinates
  in frame b to frame a: ``x_a = T_ab @ x_b``.
- RPY: ``rpy = [roll, pitch, yaw]`` (rad), ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
  The ISO 9283 angles a, b, c are the same convention: ``R = Rz(c) Ry(b) Rx(a)``.
- Quaternions are scalar-first ``[w, x, y, z]``.
"""

from __future__ import annotations

import numpy as np

NORM_MEDIAN = 1.538  # median of |z| for z ~ N(0, I_3): a 3-D error norm's median is 1.538 sigma per coordinate


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about x by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about y by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about z by ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(rpy) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` from ``rpy`` (..., 3) in rad; returns (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=float)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_rpy(R) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix`: (..., 3, 3) -> (..., 3) rad, pitch in [-pi/2, pi/2].

    Pitch from the first column, yaw from it (0 where it is undefined, at pitch = +-pi/2), then roll from
    ``(Rz(yaw) Ry(pitch))^T R``, so that an inexact yaw near the singularity is absorbed by the roll and
    ``rpy_to_matrix(matrix_to_rpy(R)) == R`` to rounding everywhere.
    """
    R = np.asarray(R, dtype=float)
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    zero = np.zeros_like(pitch)
    M = np.einsum("...ji,...jk->...ik", rpy_to_matrix(np.stack([zero, pitch, yaw], axis=-1)), R)
    roll = np.arctan2(M[..., 2, 1], M[..., 1, 1])
    return np.stack([roll, pitch, yaw], axis=-1)


def wrap_angle(a):
    """Angles ``a`` (rad, scalar or array) wrapped to the interval (-pi, pi]; same shape."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def rpy_nearest(rpy, ref) -> np.ndarray:
    """The angles (..., 3) rad of the same rotations as ``rpy`` that are nearest to ``ref`` (..., 3): of a
    rotation's two triples, ``(a, b, c)`` and ``(a + pi, pi - b, c + pi)``, the one whose wrapped differences
    from ``ref`` are smaller (a commanded pitch beyond +-90 deg, written as commanded, against attained angles
    that :func:`matrix_to_rpy` gives with the pitch within +-90 deg)."""
    rpy = np.asarray(rpy, dtype=float)
    other = np.stack([rpy[..., 0] + np.pi, np.pi - rpy[..., 1], rpy[..., 2] + np.pi], axis=-1)
    ref = np.broadcast_to(np.asarray(ref, dtype=float), rpy.shape)
    far = lambda v: np.sum(wrap_angle(v - ref) ** 2, axis=-1)  # noqa: E731
    out = np.where((far(other) < far(rpy))[..., None], other, rpy)
    return ref + wrap_angle(out - ref)  # each angle within half a turn of ref


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions ``[w, x, y, z]`` (..., 4), normalised first."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternions ``[w, x, y, z]`` with w >= 0 from rotation matrices (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, m in enumerate(flat):
        tr = np.trace(m)
        candidates = np.array([tr, m[0, 0], m[1, 1], m[2, 2]])
        i = int(np.argmax(candidates))
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        out[k] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def skew(v) -> np.ndarray:
    """Cross-product matrix (3, 3) of a 3-vector."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector ``w`` (rad), Rodrigues' formula."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w)
    K = skew(w)
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * K @ K


def so3_log(R) -> np.ndarray:
    """Rotation vectors (..., 3) (rad) of rotation matrices (..., 3, 3); the angle is in [0, pi]."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    v = 0.5 * np.stack([flat[:, 2, 1] - flat[:, 1, 2], flat[:, 0, 2] - flat[:, 2, 0], flat[:, 1, 0] - flat[:, 0, 1]], -1)
    s = np.linalg.norm(v, axis=-1)
    c = np.clip(0.5 * (np.trace(flat, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    theta = np.arctan2(s, c)
    w = v * np.where(s > 1e-12, theta / np.maximum(s, 1e-300), 1.0)[:, None]
    for k in np.nonzero(c < -0.999)[0]:  # sin(theta) ~ 0 near pi: take the axis from the symmetric part
        B = (0.5 * (flat[k] + flat[k].T) - c[k] * np.eye(3)) / (1.0 - c[k])  # = u u^T exactly
        axis = B[np.argmax(np.diag(B))]
        axis = axis / np.linalg.norm(axis)
        w[k] = axis * theta[k] * (1.0 if np.dot(axis, v[k]) >= 0 else -1.0)
    return w.reshape(R.shape[:-2] + (3,))


def rotation_mean(R: np.ndarray, trials: int = 10, steps: int = 20, weights=None) -> np.ndarray:
    """(3, 3) a mean of rotations R (n, 3, 3) that a minority of wrong ones cannot move: the chordal mean (the
    rotation nearest the sum, by SVD) of the half of them nearest it, by the concentration steps of least
    trimmed squares on the chordal distance (keep the nearest half, re-average, until the half no longer
    changes), from the chordal mean of all and from ``trials`` of the rotations themselves (seeded); the one
    whose half is nearest wins. One or two rotations: their chordal mean. weights: (n,) > 0, each rotation
    counted as if given that many times (None: once each), in the half and in the means."""
    R = np.asarray(R, dtype=float)
    n = len(R)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    half = 0.5 * w.sum()

    def chordal(S):
        U, _, Vt = np.linalg.svd(S)
        return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt

    M = chordal(np.einsum("n,nij->ij", w, R))
    if n <= 2:
        return M
    rng = np.random.default_rng(0)
    starts = [M] + list(R[rng.choice(n, min(trials, n), replace=False)])
    best, best_cost = M, np.inf
    for M in starts:
        near = None
        for _ in range(steps):
            d = 3.0 - np.einsum("ij,nij->n", M, R)  # half the squared chordal distance: 1 - cos(angle), x2
            order = np.argsort(d, kind="stable")  # the nearest, until their weight passes half of the total
            new = np.sort(order[:int(np.searchsorted(np.cumsum(w[order]), half + 1e-12 * half, side="right")) + 1])
            if near is not None and np.array_equal(new, near):
                break
            near, M = new, chordal(np.einsum("n,nij->ij", w[new], R[new]))
        cost = float(np.sum(w[near] * (3.0 - np.einsum("ij,nij->n", M, R[near]))))
        if cost < best_cost:
            best, best_cost = M, cost
    return best


def make_transform(R, p) -> np.ndarray:
    """Homogeneous transform (4, 4) from a rotation (3, 3) and a translation (3,), or a stack (..., 4, 4) from
    stacks (..., 3, 3) and (..., 3)."""
    R = np.asarray(R, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def transform_from_xyz_rpy(xyz, rpy) -> np.ndarray:
    """Transform (4, 4) from a translation (m) and RPY angles (rad)."""
    return make_transform(rpy_to_matrix(rpy), xyz)


def xyz_rpy_from_transform(T) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, rpy) of a transform (4, 4): translation and RPY angles (rad)."""
    T = np.asarray(T, dtype=float)
    return T[:3, 3].copy(), matrix_to_rpy(T[:3, :3])


def invert_transform(T) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply_transform(T, points) -> np.ndarray:
    """Points (..., 3) mapped by the transform T (4, 4): ``R p + t``."""
    T = np.asarray(T, dtype=float)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def _registration_jacobian(q: np.ndarray) -> np.ndarray:
    """(n, 3, 6) each point's Jacobian ``[I, -[q]x]`` of a rigid registration (a translation, a small rotation)
    at its registered position q (n, 3) about the origin."""
    J = np.zeros((len(q), 3, 6))
    J[:, :, :3] = np.eye(3)
    J[:, :, 3:] = -np.swapaxes(np.cross(q[:, None, :], np.eye(3)), 1, 2)  # -[q]x: column j is q x e_j
    return J


def odd_point(source: np.ndarray, target: np.ndarray, p: float = 1e-3,
              noise_floor: float = 0.0) -> tuple[int, float, float] | None:
    """The one paired point a rigid registration of the others does not explain: (index, its distance from
    where the registration of the others puts it, those others' RMS residual), when clean points would show so
    large a distance at some point with probability below ``p``; None otherwise, and with fewer than 5 points
    (any 3 register exactly: which of 4 is off cannot be told). Any length unit, the same for both (n, 3)
    arrays; ``noise_floor``: the least noise per coordinate the points are taken to have (typed points that fit
    exactly but for a rounding are not flagged for it).

    The candidate is the point of largest left-out residual, from the registration of every point linearised
    (the residual left out ``(I - H_kk)^-1 e_k``, H_kk its 3 x 3 block of the hat matrix: n points in one pass).
    It is then tested against the registration of the others, done again: its distance ``d`` from where they put
    it, of covariance ``s^2 (I + J_k A^-1 J_k^T)`` (A: the others' information, s^2 their scatter, 3 (n - 1) - 6
    degrees of freedom), in an F-test of 3 against those at ``p / n`` (the largest of n; a fixed p per point,
    the registration's own uncertainty at the point left out, flagged 4-5 % of clean registrations)."""
    from scipy.special import fdtri  # 0.2 s to import: only where points are registered

    n = len(source)
    if n < 5:
        return None
    T = register_points(source, target)
    q = source @ T[:3, :3].T
    e = q + T[:3, 3] - target
    J = _registration_jacobian(q)
    H = np.einsum("nij,jk,nlk->nil", J, np.linalg.pinv(np.einsum("nij,nik->jk", J, J)), J)
    left_out = np.einsum("nij,nj->ni", np.linalg.pinv(np.eye(3) - H), e)
    k = int(np.argmax(np.einsum("ni,ni->n", e, left_out)))  # e_k^T (I - H_kk)^-1 e_k: what leaving it out saves
    others = np.arange(n) != k
    Tk = register_points(source[others], target[others])
    qk = source @ Tk[:3, :3].T
    left = qk[others] + Tk[:3, 3] - target[others]
    miss = qk[k] + Tk[:3, 3] - target[k]
    dof = 3 * (n - 1) - 6
    s2 = max(float(np.sum(left ** 2)) / dof, noise_floor ** 2, 1e-300)
    Jo = _registration_jacobian(qk[others])
    Jk = _registration_jacobian(qk[k:k + 1])[0]
    V = np.eye(3) + Jk @ np.linalg.pinv(np.einsum("nij,nik->jk", Jo, Jo)) @ Jk.T
    if float(miss @ np.linalg.solve(V, miss)) / 3 / s2 <= fdtri(3, dof, 1 - p / n):
        return None
    return k, float(np.linalg.norm(miss)), float(np.sqrt(np.sum(left ** 2) / (n - 1)))


def registration_rotation_sigmas(source: np.ndarray, residuals: np.ndarray, noise_floor: float = 0.0) -> np.ndarray:
    """The 1-sigma (rad) of the rotation of a rigid registration of n >= 3 points ``source`` (n, 3) with
    ``residuals`` (n, 3) (any length unit, the same for both) about the principal axes of its information, largest
    first: the noise per coordinate estimated from the residuals (3n - 6 degrees of freedom), at least
    ``noise_floor`` (points that fit exactly, typed or noise-free, do not make a rotation exact), over the
    information of a small rotation of the centred points, ``sum_i |p_i|^2 I - p_i p_i^T`` (its eigenvalue about
    an axis: the points' sum of squared distances from that axis through their centre). The first is about the
    weakest axis (the points' line, when they nearly lie on one), the last about the best-determined one."""
    p = source - source.mean(axis=0)
    info = np.sum(p * p) * np.eye(3) - p.T @ p
    dof = 3 * len(p) - 6
    s2 = max(float(np.sum(residuals ** 2)) / dof if dof > 0 else 0.0, noise_floor ** 2)
    eig = np.linalg.eigvalsh(info)  # ascending
    with np.errstate(divide="ignore"):
        return np.where(eig > 0, np.sqrt(s2 / np.where(eig > 0, eig, 1.0)), np.inf)


def registration_rotation_sigma(source: np.ndarray, residuals: np.ndarray, noise_floor: float = 0.0) -> float:
    """Largest 1-sigma (rad) of the rotation of a rigid registration (see ``registration_rotation_sigmas``):
    about its weakest axis (the points' line, when they nearly lie on one)."""
    return float(registration_rotation_sigmas(source, residuals, noise_floor)[0])


def left_out_misses(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each of n >= 4 paired points left out in turn: (n,) its distance from where the rigid registration of the
    others puts it, (n,) those others' RMS residual (distance per point). Any length unit, the same for both
    (n, 3) arrays. Others that lie on one line (to 1e-6 of their extent) do not place it: both inf there."""
    n = len(source)
    miss, rest = np.full(n, np.inf), np.full(n, np.inf)
    for k in range(n):
        others = np.arange(n) != k
        c = source[others] - source[others].mean(axis=0)
        if np.linalg.svd(c, compute_uv=False)[1] < 1e-6 * max(np.abs(c).max(), 1e-300):
            continue
        e = np.linalg.norm(apply_transform(register_points(source[others], target[others]), source) - target, axis=1)
        miss[k], rest[k] = e[k], np.sqrt(np.mean(e[others] ** 2))
    return miss, rest


def register_points(source, target, weights=None) -> np.ndarray:
    """Least-squares rigid transform T (4, 4) with ``target ~= R source + t`` (Kabsch / Horn).

    source, target: (n, 3) paired points, n >= 3 not all collinear, or (..., n, 3) for a stack of
    registrations (T then (..., 4, 4)); weights: (n,) or (..., n) optional. The reflection guard keeps
    det(R) = +1.
    """
    P = np.asarray(source, dtype=float)
    Q = np.asarray(target, dtype=float)
    w = np.ones(P.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), P.shape[:-1])
    w = w / w.sum(axis=-1, keepdims=True)
    cp = (w[..., None, :] @ P)[..., 0, :]  # weighted centroids (matmul: several times einsum's speed on stacks)
    cq = (w[..., None, :] @ Q)[..., 0, :]
    H = np.swapaxes(P - cp[..., None, :], -1, -2) @ ((Q - cq[..., None, :]) * w[..., None])
    return kabsch(H, cp, cq)


def kabsch(H, cp, cq) -> np.ndarray:
    """The rigid transform T (..., 4, 4) of a registration ``q ~= R p + t`` from its moments: the
    cross-covariance H = sum_i w_i (p_i - cp)(q_i - cq)^T (..., 3, 3) (weights summing to 1) and the weighted
    centroids cp, cq (..., 3); the reflection guard keeps det(R) = +1."""
    U, _, Vt = np.linalg.svd(H)
    R = np.swapaxes(U @ Vt, -1, -2)  # V U^T
    flip = np.linalg.det(R) < 0  # a reflection: V diag(1, 1, -1) U^T = V U^T - 2 v3 u3^T
    if np.any(flip):
        R = np.where(flip[..., None, None], R - 2 * Vt[..., 2, :, None] * U[..., None, :, 2], R)
    return make_transform(R, cq - (R @ np.asarray(cp, dtype=float)[..., None])[..., 0])
