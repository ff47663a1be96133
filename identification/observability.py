"""Observability indices and optimality criteria of a calibration design.

Everything here works on the scaled identification Jacobian ``J`` (m, p) of :mod:`identification.problem`
(rows divided by their sigma, columns multiplied by the parameter scales of 1 mm / 1 mrad, so that
``M = J^T J`` is the information matrix, and ``M^-1`` the covariance, in those scaled units) or on ``M``.

The calibration estimates the base frame and the targets along with the kinematic parameters; they are
nuisance parameters. The criteria below are taken on the information that is left for the parameters of
interest after marginalising the nuisance ones, the Schur complement ``S = M_kk - M_kn M_nn^+ M_nk`` (the
information of ``J_k`` projected off the span of ``J_n``): its inverse is the kinematic block of ``M^-1``, so
a criterion of ``S`` speaks of the uncertainty of the kinematic estimates, not of the frames. With singular
values ``s_1 >= ... >= s_p`` of the marginalised Jacobian (``s_i^2`` the eigenvalues of ``S``) and m rows:

- O1 = (s_1 ... s_p)^(1/p) / sqrt(m)  (Borm and Menq 1991)
- O2 = s_p / s_1  (inverse condition number; Driels and Pathre 1990)
- O3 = s_p  (minimum singular value; Nahvi et al. 1994)
- O4 = s_p^2 / s_1  (noise amplification index; Nahvi and Hollerbach 1996)
- O5 = 1 / sum(1 / s_i^2) = 1 / trace(S^-1), the reciprocal of the A-criterion: the form under which
  Sun and Hollerbach (2008) relate their O5 to A-optimality.
- D = det(S)^(1/p) (the geometric mean of the eigenvalues, so that ratios are D-efficiencies),
  A = trace(S^-1), E = lambda_min(S).
- I = trace(J_task M^-1 J_task^T) / n_task (m^2): the mean squared position error, over the task points, that
  the parameter uncertainty leaves in the calibrated robot's predictions (the test-pose or I-optimality
  criterion of Klimchik et al. and Jost et al.). ``J_task`` (3 n_task, p) is the unweighted position Jacobian
  (m per scaled unit) of the task points as the instrument sees them, so the uncertainty of the frame and the
  targets counts here: it is what a validation measures.
- I with repeatability: the same, the rows' errors being the instrument's noise (unit weight) and the robot's
  repeatability, an error ``u_k`` (t per coordinate, isotropic) that the rows of pose k share, the least-squares
  estimate's covariance then ``M^-1 + t^2 M^-1 Q M^-1`` with ``Q = sum_k K_k^T K_k``, K_k the sum of pose k's
  rows each divided once more by its sigma (:func:`identification.design.shared_information`): the covariance
  :func:`identification.solver.covariance` reports for the same error model.

A parameter that the design cannot see makes ``S`` singular: O1..O5, D and E are then 0, A and I infinite.
"""

from __future__ import annotations

import numpy as np

CRITERIA = ("O1", "O2", "O3", "O4", "O5", "D", "A", "E", "I")


def marginal_information(M: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Schur complement (k, k) of the nuisance block: information of ``keep`` (p,) bool after marginalising
    the other parameters (a pseudo-inverse, so that unseen nuisance directions drop out)."""
    k, n = np.flatnonzero(keep), np.flatnonzero(~keep)
    Mkk = M[np.ix_(k, k)]
    if len(n) == 0:
        return Mkk
    Mkn = M[np.ix_(k, n)]
    S = Mkk - Mkn @ np.linalg.pinv(M[np.ix_(n, n)], hermitian=True) @ Mkn.T
    return 0.5 * (S + S.T)


def eigenvalues(S: np.ndarray) -> np.ndarray:
    """Eigenvalues of a symmetric PSD matrix, descending, with those below numerical rank set to 0."""
    lam = np.linalg.eigvalsh(S)[::-1]
    tol = max(S.shape[0], 1) * np.finfo(float).eps * max(lam[0], 0.0) if len(lam) else 0.0
    return np.where(lam > tol, lam, 0.0)


def indices(s: np.ndarray, m: int) -> dict[str, float]:
    """O1..O5 from singular values ``s`` (p,) (descending) of a Jacobian with ``m`` rows."""
    s = np.asarray(s, float)
    s1, sp = s[0], s[-1]
    seen = sp > 0
    return {
        "O1": float(np.exp(np.mean(np.log(s))) / np.sqrt(m)) if seen else 0.0,
        "O2": float(sp / s1) if s1 > 0 else 0.0,
        "O3": float(sp),
        "O4": float(sp ** 2 / s1) if s1 > 0 else 0.0,
        "O5": float(1.0 / np.sum(1.0 / s ** 2)) if seen else 0.0,
    }


def information_criteria(lam: np.ndarray) -> dict[str, float]:
    """D = det^(1/p), A = trace of the inverse, E = smallest eigenvalue, from eigenvalues ``lam`` (p,)."""
    lam = np.asarray(lam, float)
    seen = lam.min() > 0
    return {"D": float(np.exp(np.mean(np.log(lam)))) if seen else 0.0,
            "A": float(np.sum(1.0 / lam)) if seen else float("inf"),
            "E": float(lam.min())}


def task_variance(M: np.ndarray, J_task: np.ndarray, Q: np.ndarray | None = None, shared: float = 0.0) -> float:
    """I (m^2): ``trace(J_task C J_task^T) / n_task`` for J_task (3 n_task, p), M (p, p), with C = M^-1, or
    ``M^-1 + shared^2 M^-1 Q M^-1`` for an error of ``shared`` (m per coordinate) each pose's rows share, Q (p, p)
    its information (module docstring); inf if M is singular."""
    try:
        c = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return float("inf")
    X = np.linalg.solve(c, J_task.T)
    total = float(np.sum(X ** 2))
    if Q is not None and shared > 0:
        Y = np.linalg.solve(c.T, X)  # M^-1 J_task^T
        total += shared ** 2 * float(np.sum(Y * (Q @ Y)))
    return total / (len(J_task) / 3)


def criteria(M: np.ndarray, keep: np.ndarray, m: int, J_task: np.ndarray | None = None) -> dict[str, float]:
    """Every criterion of a design: information M (p, p) of its m rows, parameters of interest ``keep`` (p,)
    bool, task Jacobian (3 n_task, p) for I (omitted when None)."""
    lam = eigenvalues(marginal_information(M, keep))
    out = indices(np.sqrt(lam), m) | information_criteria(lam)
    if J_task is not None:
        out["I"] = task_variance(M, J_task)
    return out


def jacobian_criteria(J: np.ndarray, keep: np.ndarray | None = None, J_task: np.ndarray | None = None) -> dict:
    """:func:`criteria` of a Jacobian J (m, p); ``keep`` defaults to every parameter."""
    keep = np.ones(J.shape[1], bool) if keep is None else keep
    return criteria(J.T @ J, keep, len(J), J_task)
