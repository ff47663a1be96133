"""Observability indices and criteria against direct formulas and cases worked by hand."""

import math

import numpy as np
import pytest

from identification.design import shared_information
from identification.observability import (criteria, eigenvalues, indices, information_criteria, jacobian_criteria,
                                          marginal_information, task_variance)


def diagonal_jacobian() -> np.ndarray:
    """J (5, 3) with singular values 4, 2, 1 (two zero rows)."""
    J = np.zeros((5, 3))
    J[0, 0], J[1, 1], J[2, 2] = 4.0, 2.0, 1.0
    return J


def test_indices_of_a_diagonal_jacobian_by_hand():
    c = jacobian_criteria(diagonal_jacobian())
    assert c["O1"] == pytest.approx(2.0 / math.sqrt(5))  # (4 * 2 * 1)^(1/3) / sqrt(5 rows)
    assert c["O2"] == pytest.approx(1 / 4)
    assert c["O3"] == pytest.approx(1.0)
    assert c["O4"] == pytest.approx(1 / 4)
    assert c["O5"] == pytest.approx(1 / (1 / 16 + 1 / 4 + 1))
    assert c["D"] == pytest.approx(4.0)  # (16 * 4 * 1)^(1/3)
    assert c["A"] == pytest.approx(1 / 16 + 1 / 4 + 1)
    assert c["E"] == pytest.approx(1.0)


def test_indices_equal_the_singular_value_formulas():
    J = np.random.default_rng(0).standard_normal((40, 6)) * np.array([1, 3, 0.2, 5, 1, 2])
    s = np.linalg.svd(J, compute_uv=False)
    c = jacobian_criteria(J)
    assert c["O1"] == pytest.approx(np.prod(s) ** (1 / 6) / math.sqrt(40))
    assert c["O2"] == pytest.approx(s[-1] / s[0])
    assert c["O3"] == pytest.approx(s[-1])
    assert c["O4"] == pytest.approx(s[-1] ** 2 / s[0])
    assert c["O5"] == pytest.approx(1 / np.sum(s ** -2.0))
    assert c["D"] == pytest.approx(np.linalg.det(J.T @ J) ** (1 / 6))
    assert c["A"] == pytest.approx(np.trace(np.linalg.inv(J.T @ J)))
    assert c["E"] == pytest.approx(np.linalg.eigvalsh(J.T @ J).min())
    assert indices(s, 40) == pytest.approx({k: c[k] for k in ("O1", "O2", "O3", "O4", "O5")})


def test_an_unobservable_parameter_zeroes_the_indices():
    J = diagonal_jacobian()
    J[:, 1] = 0.0
    c = jacobian_criteria(J)
    assert c["O3"] == 0.0 and c["O1"] == 0.0 and c["O2"] == 0.0 and c["O4"] == 0.0 and c["O5"] == 0.0
    assert c["D"] == 0.0 and c["E"] == 0.0 and c["A"] == math.inf


def test_a_kinematic_column_that_copies_a_nuisance_one_is_unobservable_after_marginalising():
    J = np.random.default_rng(1).standard_normal((30, 4))
    J[:, 1] = 2 * J[:, 3]  # parameter 1 of interest, parameter 3 a nuisance (e.g. a target offset)
    keep = np.array([True, True, True, False])
    assert criteria(J.T @ J, keep, 30)["O3"] == 0.0
    assert jacobian_criteria(J[:, :3])["O3"] > 0  # seen when the nuisance parameter is known


def test_criteria_do_not_depend_on_the_row_order():
    rng = np.random.default_rng(2)
    J = rng.standard_normal((60, 7))
    keep = np.array([1, 1, 1, 1, 0, 0, 1], bool)
    a = criteria(J.T @ J, keep, 60, J[:9])
    Jp = J[rng.permutation(60)]
    b = criteria(Jp.T @ Jp, keep, 60, J[:9])
    assert a == pytest.approx(b, rel=1e-12)


def test_marginal_information_is_the_inverse_of_the_covariance_block():
    rng = np.random.default_rng(3)
    J = rng.standard_normal((50, 6))
    keep = np.array([1, 0, 1, 1, 0, 1], bool)
    M = J.T @ J
    S = marginal_information(M, keep)
    cov = np.linalg.inv(M)[np.ix_(keep, keep)]
    assert np.linalg.inv(S) == pytest.approx(cov, rel=1e-10)
    # and the information of the kept columns projected off the span of the others
    Jn = J[:, ~keep]
    proj = J[:, keep] - Jn @ np.linalg.lstsq(Jn, J[:, keep], rcond=None)[0]
    assert S == pytest.approx(proj.T @ proj, rel=1e-10)


def test_task_variance_is_the_mean_predicted_position_variance():
    rng = np.random.default_rng(4)
    J = rng.standard_normal((40, 5))
    J_task = rng.standard_normal((3 * 7, 5))  # 7 task points
    cov = np.linalg.inv(J.T @ J)
    per_point = [np.trace(J_task[3 * i:3 * i + 3] @ cov @ J_task[3 * i:3 * i + 3].T) for i in range(7)]
    assert task_variance(J.T @ J, J_task) == pytest.approx(np.mean(per_point))
    assert task_variance(np.zeros((5, 5)), J_task) == math.inf


def test_task_variance_with_an_error_each_pose_shares_is_the_sandwich_of_the_dense_covariance():
    """The least-squares estimate's covariance (J^T J)^-1 J^T Sigma J (J^T J)^-1, Sigma formed whole: unit
    weight for each coordinate's own noise, plus t^2 / (sigma_i sigma_j) between coordinates of rows i, j of one
    pose (a displacement u of the pose, t per coordinate, seen by each row divided by its sigma)."""
    rng = np.random.default_rng(5)
    poses, k, p, t = 12, 3, 6, 2e-5  # 3 targets per pose; t in m
    J = rng.standard_normal((poses, k, 3, p))  # rows already divided by their sigma
    sigma = rng.uniform(5e-6, 2e-5, (poses, k))
    J_task = rng.standard_normal((3 * 7, p))
    Jd = J.reshape(-1, p)
    B = np.zeros((poses * k * 3, poses, 3))  # d(weighted residuals) / d(u_k)
    for a in range(poses):
        for b in range(k):
            B[(a * k + b) * 3:(a * k + b) * 3 + 3, a] = np.eye(3) / sigma[a, b]
    B = B.reshape(len(Jd), -1)
    Sigma = np.eye(len(Jd)) + t ** 2 * B @ B.T
    Ai = np.linalg.inv(Jd.T @ Jd)
    cov = Ai @ Jd.T @ Sigma @ Jd @ Ai
    dense = np.mean([np.trace(J_task[3 * i:3 * i + 3] @ cov @ J_task[3 * i:3 * i + 3].T) for i in range(7)])
    Q = shared_information(J.reshape(-1, 3, p), sigma.ravel(), np.repeat(np.arange(poses), k))
    assert task_variance(Jd.T @ Jd, J_task, Q, t) == pytest.approx(dense, rel=1e-10)
    assert task_variance(Jd.T @ Jd, J_task, Q, t) > task_variance(Jd.T @ Jd, J_task)
    assert task_variance(Jd.T @ Jd, J_task, Q, 0.0) == pytest.approx(task_variance(Jd.T @ Jd, J_task), rel=1e-12)


def test_eigenvalues_below_numerical_rank_are_zero():
    v = np.array([[1.0, 1.0, 0.0]])
    lam = eigenvalues(v.T @ v * 1e6)
    assert lam[0] == pytest.approx(2e6) and np.all(lam[1:] == 0.0)
    assert information_criteria(lam)["D"] == 0.0
