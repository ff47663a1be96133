"""The calibrated model's uncertainty anywhere: the covariance of the estimates propagated, to first order, to
the target positions it predicts.

For a row at joints q, ``C = J Cov J^T`` (3 x 3, m^2), J the Jacobian of the predicted position with respect to
the estimated parameters at the solution and Cov their covariance (the fit's, :func:`identification.solver.
covariance`: ``sigma_hat^2 (J^T J)^-1`` with one row per pose, so that a fit worse than its declared noise widens
it, and the error a pose's rows share allowed for with several). This is the model's uncertainty, without the instrument's
noise; ``sqrt(trace C)`` is the expected RMS of the 3-D position error.
"""

from __future__ import annotations

import numpy as np

from identification.problem import Data, Problem, State

CHUNK = 4096  # rows per Jacobian evaluation: memory stays bounded for any number of rows


def position_covariances(problem: Problem, state: State, estimated, cov: np.ndarray) -> np.ndarray:
    """(m, 3, 3) covariances (m^2) of the predicted positions of every row of ``problem`` at ``state``, from the
    covariance ``cov`` (k, k) of the parameters ``estimated`` (k,) (indices into the parameter vector). The
    problem's sigmas are ignored (its Jacobian is unweighted here)."""
    est = np.asarray(estimated, dtype=int)
    d = problem.data
    out = np.empty((problem.m, 3, 3))
    for start in range(0, problem.m, CHUNK):
        rows = slice(start, min(start + CHUNK, problem.m))
        part = Data(d.q[rows], d.xyz[rows], np.ones(len(d.q[rows])), d.target[rows],
                    None if d.tau is None else d.tau[rows])
        pb = Problem(problem.chain, problem.ps, part, problem.fun)
        _, J = pb.residuals_and_jacobian(state)
        Jr = J[:, est].reshape(pb.m, 3, len(est))
        out[rows] = (Jr @ cov) @ Jr.transpose(0, 2, 1)
    return out


def sigma_of(covariances: np.ndarray) -> np.ndarray:
    """(m,) sqrt(trace C) of (m, 3, 3) covariances: the RMS 3-D error they predict (m)."""
    return np.sqrt(np.maximum(np.einsum("mii->m", covariances), 0.0))


def within_bound(errors: np.ndarray, covariances: np.ndarray, noise_sigma, chi2: float = 7.8147) -> np.ndarray:
    """(m,) whether each 3-D error (m, 3) lies inside the ellipsoid of ``chi2`` (the 95 % point of chi-square
    with 3 degrees of freedom) of the model's covariance plus isotropic instrument noise ``noise_sigma``
    ((m,) or scalar, m per coordinate)."""
    s2 = np.broadcast_to(np.asarray(noise_sigma, dtype=float) ** 2, (len(errors),))
    C = covariances + s2[:, None, None] * np.eye(3)
    d2 = np.einsum("mi,mi->m", errors, np.linalg.solve(C, errors[..., None])[..., 0])
    return d2 <= chi2
