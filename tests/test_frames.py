"""calib.frames against scipy.spatial.transform.Rotation and direct computations."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.frames import (
    apply_transform,
    invert_transform,
    make_transform,
    matrix_to_quat,
    matrix_to_rpy,
    quat_to_matrix,
    register_points,
    registration_rotation_sigma,
    rot_x,
    rot_y,
    rot_z,
    rpy_to_matrix,
    so3_exp,
    so3_log,
    transform_from_xyz_rpy,
    xyz_rpy_from_transform,
)

RNG_SEED = 20240611


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


def random_rotations(rng, n):
    return Rotation.random(n, random_state=rng)


def random_transforms(rng, n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = random_rotations(rng, n).as_matrix()
    T[:, :3, 3] = rng.uniform(-2, 2, size=(n, 3))
    return T


def angle_between(Ra, Rb):
    """Rotation angle (rad) of Ra^T Rb, computed by scipy."""
    return Rotation.from_matrix(np.swapaxes(Ra, -1, -2) @ Rb).magnitude()


# --- elementary rotations -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fn, axis", [(rot_x, "x"), (rot_y, "y"), (rot_z, "z")])
def test_elementary_rotations(fn, axis, rng):
    for a in rng.uniform(-4, 4, 10):
        np.testing.assert_allclose(fn(a), Rotation.from_euler(axis, a).as_matrix(), atol=1e-15)


# --- RPY ------------------------------------------------------------------------------------------------------------

def test_rpy_to_matrix_matches_scipy(rng):
    rpy = rng.uniform(-np.pi, np.pi, size=(200, 3))
    ref = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_matrix()  # intrinsic ZYX(yaw, pitch, roll) = Rz Ry Rx
    np.testing.assert_allclose(rpy_to_matrix(rpy), ref, atol=1e-14)
    # same as the product of elementary rotations
    r, p, y = rpy[0]
    np.testing.assert_allclose(rpy_to_matrix(rpy[0]), rot_z(y) @ rot_y(p) @ rot_x(r), atol=1e-15)


def test_rpy_to_matrix_batched_shape(rng):
    rpy = rng.uniform(-3, 3, size=(4, 5, 3))
    R = rpy_to_matrix(rpy)
    assert R.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(R[2, 3], rpy_to_matrix(rpy[2, 3]), atol=0)


def test_matrix_to_rpy_round_trip(rng):
    rpy = np.column_stack([rng.uniform(-np.pi, np.pi, 300), rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 300),
                           rng.uniform(-np.pi, np.pi, 300)])
    back = matrix_to_rpy(rpy_to_matrix(rpy))
    np.testing.assert_allclose(back, rpy, atol=1e-12)
    ref = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_euler("ZYX")[:, ::-1]
    np.testing.assert_allclose(back, ref, atol=1e-12)


def test_matrix_to_rpy_any_rotation_and_gimbal_lock(rng):
    R = random_rotations(rng, 300).as_matrix()
    rpy = matrix_to_rpy(R)
    assert np.all(np.abs(rpy[:, 1]) <= np.pi / 2 + 1e-15)
    np.testing.assert_allclose(rpy_to_matrix(rpy), R, atol=1e-12)
    for pitch in (np.pi / 2, -np.pi / 2):  # gimbal lock: angles are not unique, the matrix must be
        R0 = rpy_to_matrix([0.3, pitch, -1.1])
        np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(R0)), R0, atol=1e-12)


def test_xyz_rpy_transform_round_trip(rng):
    xyz, rpy = rng.normal(size=3), np.array([0.4, -0.7, 2.5])
    T = transform_from_xyz_rpy(xyz, rpy)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler("ZYX", rpy[::-1]).as_matrix(), atol=1e-15)
    np.testing.assert_array_equal(T[:3, 3], xyz)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    xyz2, rpy2 = xyz_rpy_from_transform(T)
    np.testing.assert_array_equal(xyz2, xyz)
    np.testing.assert_allclose(rpy2, rpy, atol=1e-14)


# --- quaternions ----------------------------------------------------------------------------------------------------

def test_quat_to_matrix_matches_scipy(rng):
    rot = random_rotations(rng, 200)
    xyzw = rot.as_quat()
    wxyz = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    np.testing.assert_allclose(quat_to_matrix(wxyz), rot.as_matrix(), atol=1e-14)
    # not normalised on input: normalised first
    np.testing.assert_allclose(quat_to_matrix(3.7 * wxyz), rot.as_matrix(), atol=1e-14)


def test_matrix_to_quat_matches_scipy(rng):
    rot = random_rotations(rng, 300)
    q = matrix_to_quat(rot.as_matrix())
    assert q.shape == (300, 4)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    xyzw = rot.as_quat()
    ref = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    ref *= np.where(ref[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(q, ref, atol=1e-14)


@pytest.mark.parametrize("rotvec", [
    [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi],  # w = 0: every Shepperd branch but the trace one
    [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0], [0, 0, 0], [1e-9, 0, 0], [0, -2.5, 0], [2, 2, -1]])
def test_matrix_to_quat_branches(rotvec):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    q = matrix_to_quat(R)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-14)
    xyzw = Rotation.from_matrix(R).as_quat()
    ref = np.r_[xyzw[3], xyzw[:3]]
    # equal up to the sign of the quaternion (w = 0 leaves the sign free)
    assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-14


def test_matrix_to_quat_batched_shape(rng):
    R = random_rotations(rng, 6).as_matrix().reshape(2, 3, 3, 3)
    assert matrix_to_quat(R).shape == (2, 3, 4)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-14)


# --- so(3) exp / log ------------------------------------------------------------------------------------------------

def _random_axes(rng, n):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


@pytest.mark.parametrize("angle", [0.0, 1e-14, 1e-10, 1e-7, 1e-4, 0.3, 1.0, 2.0, 3.0,
                                   np.pi - 0.1, np.pi - 0.04, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-10, np.pi])
def test_so3_exp_and_log_match_scipy(angle, rng):
    for u in _random_axes(rng, 40):
        w = angle * u
        R_ref = Rotation.from_rotvec(w).as_matrix()
        R = so3_exp(w)
        np.testing.assert_allclose(R, R_ref, atol=1e-14)
        w_back = so3_log(R_ref)
        # the matrix is always recovered
        np.testing.assert_allclose(Rotation.from_rotvec(w_back).as_matrix(), R_ref, atol=1e-13)
        assert np.linalg.norm(w_back) <= np.pi + 1e-15
        if angle < np.pi - 1e-6:  # the rotation vector itself is unique below pi; limited by conditioning near pi
            np.testing.assert_allclose(w_back, w, atol=1e-12 if angle < np.pi - 1e-3 else 1e-9)
        elif angle == np.pi:  # at pi either sign of the axis is valid
            assert min(np.abs(w_back - w).max(), np.abs(w_back + w).max()) < 1e-7


def test_so3_log_batched_matches_scipy(rng):
    rot = random_rotations(rng, 500)
    w = so3_log(rot.as_matrix())
    assert w.shape == (500, 3)
    np.testing.assert_allclose(w, rot.as_rotvec(), atol=1e-12)
    assert so3_log(rot.as_matrix().reshape(5, 100, 3, 3)).shape == (5, 100, 3)


def test_so3_log_identity_and_half_turns():
    np.testing.assert_array_equal(so3_log(np.eye(3)), np.zeros(3))
    for R, axis in ((np.diag([1.0, -1, -1]), 0), (np.diag([-1.0, 1, -1]), 1), (np.diag([-1.0, -1, 1]), 2)):
        w = so3_log(R)
        assert abs(np.linalg.norm(w) - np.pi) < 1e-15
        assert abs(abs(w[axis]) - np.pi) < 1e-15


# --- transforms -----------------------------------------------------------------------------------------------------

def test_make_transform():
    R = rot_z(0.3)
    T = make_transform(R, [1, 2, 3])
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    stack = make_transform(np.stack([R, R.T]), [[1, 2, 3], [4, 5, 6]])  # stacks: each its own transform
    np.testing.assert_array_equal(stack[1], make_transform(R.T, [4, 5, 6]))


def test_invert_transform(rng):
    T = random_transforms(rng, 50)
    Ti = invert_transform(T)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-14)
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-14)
    np.testing.assert_allclose(invert_transform(T[7]), np.linalg.inv(T[7]), atol=1e-14)
    np.testing.assert_allclose(invert_transform(T.reshape(5, 10, 4, 4)), np.linalg.inv(T).reshape(5, 10, 4, 4),
                               atol=1e-14)


def test_apply_transform(rng):
    T = random_transforms(rng, 1)[0]
    pts = rng.normal(size=(30, 3))
    ref = (T @ np.column_stack([pts, np.ones(30)]).T).T[:, :3]
    np.testing.assert_allclose(apply_transform(T, pts), ref, atol=1e-14)
    np.testing.assert_allclose(apply_transform(T, pts[3]), ref[3], atol=1e-14)
    np.testing.assert_allclose(apply_transform(T, pts.reshape(3, 10, 3)), ref.reshape(3, 10, 3), atol=1e-14)
    np.testing.assert_allclose(apply_transform(invert_transform(T), apply_transform(T, pts)), pts, atol=1e-14)


# --- registration ---------------------------------------------------------------------------------------------------

def test_register_points_recovers_known_transform(rng):
    for _ in range(20):
        T = random_transforms(rng, 1)[0]
        src = rng.uniform(-1, 1, size=(int(rng.integers(3, 40)), 3))
        dst = apply_transform(T, src)
        T_fit = register_points(src, dst)
        np.testing.assert_allclose(T_fit, T, atol=1e-12)
        assert abs(np.linalg.det(T_fit[:3, :3]) - 1) < 1e-12


def test_register_points_coplanar(rng):
    T = random_transforms(rng, 1)[0]
    src = np.column_stack([rng.uniform(-1, 1, size=(10, 2)), np.zeros(10)])  # rank-2 cross-covariance
    np.testing.assert_allclose(register_points(src, apply_transform(T, src)), T, atol=1e-12)


def _naive_kabsch_rotation(P, Q):
    H = (P - P.mean(0)).T @ (Q - Q.mean(0))
    U, _, Vt = np.linalg.svd(H)
    return Vt.T @ U.T


def test_register_points_reflection_guard(rng):
    src = rng.uniform(-1, 1, size=(12, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    R0 = random_rotations(rng, 1).as_matrix()[0]
    dst = src @ (R0 @ mirror).T + [0.5, -0.2, 1.0]  # a mirrored copy: no proper rotation fits it exactly
    assert np.linalg.det(_naive_kabsch_rotation(src, dst)) < 0  # the naive SVD solution is a reflection
    T = register_points(src, dst)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    # the optimum over proper rotations, from scipy (Kabsch/Markley with the determinant constraint)
    cs, cd = src.mean(0), dst.mean(0)
    R_ref, _ = Rotation.align_vectors(dst - cd, src - cs)
    np.testing.assert_allclose(R, R_ref.as_matrix(), atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], cd - R @ cs, atol=1e-10)
    # and no random proper rotation does better
    best = np.sum((apply_transform(T, src) - dst) ** 2)
    for Rr in random_rotations(rng, 200).as_matrix():
        assert np.sum(((src - cs) @ Rr.T - (dst - cd)) ** 2) >= best - 1e-12


def test_register_points_weighted(rng):
    T_true = random_transforms(rng, 1)[0]
    src = rng.uniform(-1, 1, size=(25, 3))
    dst = apply_transform(T_true, src) + rng.normal(scale=0.01, size=(25, 3))
    w = rng.uniform(0.1, 5.0, 25)
    T = register_points(src, dst, w)
    # independent weighted solution: weighted centroids + scipy's weighted rotation fit
    wn = w / w.sum()
    cs, cd = wn @ src, wn @ dst
    R_ref, _ = Rotation.align_vectors(dst - cd, src - cs, weights=w)
    np.testing.assert_allclose(T[:3, :3], R_ref.as_matrix(), atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], cd - R_ref.as_matrix() @ cs, atol=1e-10)
    # weights scale-invariant, and differ from the unweighted fit
    np.testing.assert_allclose(register_points(src, dst, 7.0 * w), T, atol=1e-12)
    assert np.abs(register_points(src, dst) - T).max() > 1e-6
    # noiseless weighted data: exact recovery
    np.testing.assert_allclose(register_points(src, apply_transform(T_true, src), w), T_true, atol=1e-12)


def test_register_points_weight_zero_ignores_outlier(rng):
    T_true = random_transforms(rng, 1)[0]
    src = rng.uniform(-1, 1, size=(10, 3))
    dst = apply_transform(T_true, src)
    dst[4] += [0.5, -0.3, 0.2]  # an outlier
    w = np.ones(10)
    w[4] = 0.0
    np.testing.assert_allclose(register_points(src, dst, w), T_true, atol=1e-12)


def test_register_points_stacked_equals_one_at_a_time():
    # a stack of registrations (the robust start's trials) gives each registration's own transform
    rng = np.random.default_rng(11)
    P = rng.normal(size=(6, 9, 3))
    R = np.stack([rpy_to_matrix(rng.uniform(-3, 3, 3)) for _ in range(6)])
    Q = np.einsum("bij,bnj->bni", R, P) + rng.normal(size=(6, 1, 3)) + 1e-4 * rng.normal(size=P.shape)
    w = rng.uniform(0.5, 2.0, size=(6, 9))
    T = register_points(P, Q, w)
    assert T.shape == (6, 4, 4)
    for b in range(6):
        assert np.allclose(T[b], register_points(P[b], Q[b], w[b]), atol=1e-12)
        assert np.linalg.det(T[b, :3, :3]) == pytest.approx(1.0)


@pytest.mark.parametrize("off_line", [0.3, 0.002])
def test_registration_rotation_sigma_matches_the_scatter_of_noisy_registrations(off_line):
    # 4 points, well spread or nearly on a line (0.3 or 0.002 m off it), 50 um noise: the predicted 1-sigma of
    # the rotation about the weakest axis against the spread of 4000 registrations (Monte Carlo)
    rng = np.random.default_rng(0)
    src = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, off_line], [0.6, off_line, 0.0], [0.9, 0.0, 0.0]])
    sigma, n = 5e-5, 4000
    noisy = src + rng.normal(0.0, sigma, (n, 4, 3))
    T = register_points(np.broadcast_to(src, noisy.shape), noisy)
    p = src - src.mean(axis=0)
    axis = np.linalg.eigh(np.sum(p * p) * np.eye(3) - p.T @ p)[1][:, 0]  # the weakest axis
    turns = np.array([so3_log(R) @ axis for R in T[:, :3, :3]])
    predicted = [registration_rotation_sigma(src, apply_transform(t, src) - q) for t, q in zip(T[:400], noisy)]
    # the estimate from each registration's own residuals (3 degrees of freedom) scatters; its RMS is sigma's
    ratio = np.std(turns) / np.sqrt(np.mean(np.square(predicted)))
    assert 0.9 < ratio < 1.1


def test_rpy_nearest_is_the_same_rotation_nearest_the_reference():
    from calib.frames import matrix_to_rpy, rpy_nearest, rpy_to_matrix

    rng = np.random.default_rng(7)
    ref = rng.uniform(-np.pi, np.pi, (200, 3))
    ref[:, 1] = rng.uniform(-np.pi, np.pi, 200)  # pitches beyond +-90 deg too
    attained = ref + rng.normal(0, 0.01, ref.shape)
    got = rpy_nearest(matrix_to_rpy(rpy_to_matrix(attained)), ref)
    np.testing.assert_allclose(rpy_to_matrix(got), rpy_to_matrix(attained), atol=1e-12)  # the same rotations
    far = np.abs(np.cos(ref[:, 1])) > 0.1  # away from gimbal lock: the triple written as the reference is
    np.testing.assert_allclose(got[far], attained[far], atol=1e-9)


def test_odd_point_names_the_one_point_the_others_do_not_explain():
    # sweep 10: one of 6 taught points 25 mm off was registered at 8.3 mm RMS without a word
    from calib.frames import apply_transform, make_transform, odd_point, rpy_to_matrix

    rng = np.random.default_rng(11)
    T = make_transform(rpy_to_matrix([0.2, -0.3, 2.4]), np.array([2.5, -1.2, 0.3]))
    alarms = 0
    for _ in range(100):  # clean points: a false alarm at most about 6 x 1e-3 of the time
        base = rng.uniform(-0.5, 0.5, (6, 3))
        meas = apply_transform(T, base) + rng.normal(0, 1e-5, (6, 3))
        alarms += odd_point(base, meas) is not None
    assert alarms <= 3
    meas[2] += [0.025, 0.0, 0.0]
    k, miss, rest = odd_point(base, meas)
    assert k == 2 and miss == pytest.approx(0.025, rel=0.05) and rest < 1e-4
    assert odd_point(base[:4], meas[:4]) is None  # any 3 register exactly: which of 4 is off cannot be told


def test_odd_point_false_alarms_and_its_left_out_residual():
    # sweep 17A: 4-5 % of clean registrations of 5-10 points were flagged (each point at p = 1e-3, the others'
    # registration's own uncertainty at it left out), and n re-registrations took 23 s for 10 000 points
    from calib.frames import apply_transform, make_transform, odd_point, register_points, rpy_to_matrix

    rng = np.random.default_rng(5)
    T = make_transform(rpy_to_matrix([0.2, -0.3, 2.4]), np.array([2.5, -1.2, 0.3]))
    alarms = 0
    for n in (5, 6, 8, 10):
        for _ in range(300):
            base = rng.uniform(-0.5, 0.5, (n, 3))
            alarms += odd_point(base, apply_transform(T, base) + rng.normal(0, 1e-5, (n, 3))) is not None
    assert alarms <= 6  # 1e-3 of 1200 expected; the old test flagged about 60
    base = rng.uniform(-0.5, 0.5, (7, 3))
    meas = apply_transform(T, base) + rng.normal(0, 1e-5, (7, 3))
    meas[3] += [3e-4, 0.0, 0.0]
    k, miss, rest = odd_point(base, meas)
    others = np.arange(7) != k
    Tk = register_points(base[others], meas[others])  # the registration of the others, done again
    assert k == 3 and miss == pytest.approx(np.linalg.norm(apply_transform(Tk, base[k]) - meas[k]), rel=1e-4)
    left = apply_transform(Tk, base[others]) - meas[others]
    assert rest == pytest.approx(np.sqrt(np.mean(np.sum(left ** 2, axis=1))), rel=1e-4)
    # typed points, exact but for a 1 um rounding of one: flagged against a scatter of 1e-16, not against the
    # noise any instrument has (review of stop 26)
    exact = apply_transform(T, base)
    exact[2] += 1e-6
    assert odd_point(base, exact) is not None and odd_point(base, exact, noise_floor=1e-5) is None


def test_rotation_mean_ignores_a_minority_of_wrong_rotations():
    from calib.frames import rotation_mean, so3_exp, so3_log

    def rotation_angle(R):
        return np.linalg.norm(so3_log(R), axis=-1)

    rng = np.random.default_rng(3)
    M = so3_exp(np.array([0.3, -1.2, 2.0]))
    R = np.array([M @ so3_exp(1e-3 * rng.standard_normal(3)) for _ in range(50)])
    U, _, Vt = np.linalg.svd(R.sum(axis=0))
    plain = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    assert rotation_angle(plain.T @ M) < 5e-4  # the chordal mean of clean rotations: the mean
    wrong = R.copy()
    wrong[:15] = wrong[:15] @ so3_exp(np.array([np.pi / 2, 0, 0]))  # 30 % turned 90 deg
    wrong[15:20] = [so3_exp(v) for v in rng.normal(0, 2, (5, 3))]  # and 10 % anywhere
    assert rotation_angle(rotation_mean(wrong).T @ M) < 1e-3
    assert np.allclose(rotation_angle(np.array([np.eye(3), so3_exp(np.array([0, 0, 0.5]))])), [0, 0.5])


def test_left_out_misses_by_hand_and_others_on_a_line_place_nothing():
    from calib.frames import left_out_misses

    base = np.array([[0.0, 0, 0], [100, 0, 0], [200, 0, 0], [50, 80, 30], [120, -40, 90]])
    meas = base + [10.0, -5.0, 2.0]  # a translation
    meas[4] += [0.0, 3.0, 4.0]  # the last point 5 off
    miss, rest = left_out_misses(base, meas)
    assert miss[4] == pytest.approx(5.0, abs=1e-9) and rest[4] == pytest.approx(0.0, abs=1e-9)
    assert np.all(rest[:4] > 0.1) and np.isfinite(rest).all()
    miss, rest = left_out_misses(base[:4], meas[:4])  # without point 4 the first three lie on one line
    assert np.isinf(miss[3]) and np.isinf(rest[3]) and np.isfinite(rest[:3]).all()


def test_registration_rotation_sigmas_of_a_regular_tetrahedron_are_equal_by_hand():
    from calib.frames import registration_rotation_sigmas

    base = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * 0.15  # centred, +-0.15 m per axis
    res = np.array([[1e-3, 0, 0], [0, -2e-3, 0], [0, 0, 1e-3], [-1e-3, 2e-3, -1e-3]])
    s2 = np.sum(res ** 2) / (3 * 4 - 6)
    info = 2 * 4 * 0.15 ** 2  # about any axis: the sum of squared distances from it, 4 points x 2 x 0.15^2
    np.testing.assert_allclose(registration_rotation_sigmas(base, res), np.sqrt(s2 / info), rtol=1e-12)
