"""The identification problem (identification/problem.py): residuals, their CasADi Jacobian, parameter sets.

- the residuals against an independent numpy model (calib.robots.kinematics.fk + frames, compliance q + k tau);
- the Jacobian against central finite differences of ``Problem.residuals`` for 3-DoF and 6-DoF data, MDH
  (AUBO-i5), DH (UR5, IRB 120) and a URDF chain with a prismatic joint (TIAGo), compliance columns with
  nonzero torques, nonzero base/target rotation increments;
- 6-DoF orientation rows: exact at zero residual, first order (Gauss-Newton) near it;
- the normal equations summed per pose against J^T J, J^T r of the stacked Jacobian (repeated poses, row
  weights, any set and order of columns), and an evaluation of the residuals alone completing itself.
"""

import itertools
from pathlib import Path

import numpy as np
import pytest

from calib.frames import rpy_to_matrix, so3_exp
from calib.robots.chain import parameter_names
from calib.robots.kinematics import fk
from calib.robots.model_file import load_model
from calib.robots.urdf import load_urdf_chain
from identification.flange import Mapped, flange_functions
from identification.parameters import LEVELS, free_mask, parameter_set
from identification.problem import Data, Evaluation, Problem, State

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
TIAGO_URDF = DATASETS / "tiago_qualisys_figaroh" / "tiago_48_schunk.urdf"
TIAGO_JOINTS = ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]
TARGETS = {"T1": np.array([0.0, 0.0, 0.06]), "T2": np.array([0.05, 0.0, 0.04])}
N_ROWS = 12


def _chain(name):
    if name == "tiago":
        if not TIAGO_URDF.is_file():
            pytest.skip(f"TIAGo URDF not available at {TIAGO_URDF}")
        return load_urdf_chain(TIAGO_URDF, "base_link", "wrist_ft_tool_link", TIAGO_JOINTS)
    return load_model(name).chain


def _joints(chain, rng, n):
    lo = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    return rng.uniform(lo, hi, (n, chain.dof))


def _true_state(ps, rng, target_dim):
    """A state away from nominal: kinematic errors, base far away with rotation increments, compliances."""
    x = ps.nominal.copy()
    x[ps.kin] += rng.normal(0, 1e-3, ps.n_kin)
    x[ps.base] = np.concatenate([rng.uniform(-3, 3, 3), rng.normal(0, 0.05, 3)])
    for i in range(len(ps.targets)):
        s = ps.target(i)
        x[s.start:s.start + 3] += rng.normal(0, 1e-3, 3)
        if target_dim == 6:
            x[s.start + 3:s.stop] = rng.normal(0, 0.05, 3)
    x[ps.compliance] = rng.uniform(1e-5, 5e-5, ps.compliance.stop - ps.compliance.start)
    R0 = so3_exp(rng.normal(0, 1.0, 3))
    R0t = tuple(so3_exp(rng.normal(0, 1.0, 3)) for _ in ps.targets) if target_dim == 6 else ()
    return State(x, R0, R0t)


def _problem(name, target_dim, seed=0, consistent=True):
    """Problem whose measurements are the model's own predictions at a random state (zero residual there)."""
    rng = np.random.default_rng(seed)
    chain = _chain(name)
    ps = parameter_set(chain, TARGETS, target_dim)
    st = _true_state(ps, rng, target_dim)
    q = _joints(chain, rng, N_ROWS)
    tau = rng.normal(0, 30.0, q.shape)
    target = np.arange(N_ROWS) % len(TARGETS)
    sigma = rng.uniform(5e-6, 2e-5, N_ROWS)
    fun = flange_functions(chain)
    tmp = Problem(chain, ps, Data(q, np.zeros((N_ROWS, 3)), sigma, target, tau), fun)
    p, R = tmp.predict(st)
    if not consistent:
        p = p + rng.normal(0, 1e-4, p.shape)
    data = Data(q, p, sigma, target, tau, R if target_dim == 6 else None, angle_sigma=2e-4)
    return Problem(chain, ps, data, fun), st, rng


def _reference_prediction(problem, st):
    """Target poses from numpy forward kinematics, composed by hand (independent of CasADi)."""
    ps, d = problem.ps, problem.data
    x = st.x
    qeff = d.q + x[ps.compliance] * d.tau
    F = fk(problem.chain, qeff, x[ps.kin])
    T_mb = st.base_transform(ps)
    out_p, out_R = [], []
    for n in range(len(d)):
        tv = x[ps.target(d.target[n])]
        Rt = st.R0t[d.target[n]] @ rpy_to_matrix(tv[3:]) if ps.target_dim == 6 else np.eye(3)
        T = T_mb @ F[n]
        out_p.append(T[:3, :3] @ tv[:3] + T[:3, 3])
        out_R.append(T[:3, :3] @ Rt)
    return np.array(out_p), np.array(out_R)


def _fd_jacobian(problem, st, h_rel=1e-4):
    ps = problem.ps
    J = np.zeros((problem.m * problem.n_res, ps.size))
    for j in range(ps.size):
        h = h_rel * ps.scale[j]
        xp, xm = st.x.copy(), st.x.copy()
        xp[j] += h
        xm[j] -= h
        J[:, j] = (problem.residuals(State(xp, st.R0, st.R0t)) - problem.residuals(State(xm, st.R0, st.R0t))) / (2 * h)
    return J


CASES = [("aubo_i5", 3), ("aubo_i5", 6), ("ur5", 3), ("ur5", 6), ("abb_irb120", 3), ("tiago", 3), ("tiago", 6)]


@pytest.mark.parametrize("name,target_dim", CASES)
def test_prediction_matches_numpy_model(name, target_dim):
    problem, st, _ = _problem(name, target_dim)
    p, R = problem.predict(st)
    p_ref, R_ref = _reference_prediction(problem, st)
    np.testing.assert_allclose(p, p_ref, atol=1e-12)
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    assert np.abs(problem.residuals(st)).max() < 1e-6  # measurements are the model's own predictions


@pytest.mark.parametrize("name,target_dim", CASES)
def test_jacobian_matches_finite_differences_at_zero_residual(name, target_dim):
    problem, st, _ = _problem(name, target_dim)
    r, J = problem.residuals_and_jacobian(st)
    np.testing.assert_allclose(r, problem.residuals(st), atol=1e-9)
    scale = problem.ps.scale
    Jfd = _fd_jacobian(problem, st) * scale
    Js = J * scale
    assert np.abs(Js).max() > 0
    # compliance columns are exercised (nonzero torques): every joint's k has an effect
    assert np.all(np.linalg.norm(Js[:, problem.ps.compliance], axis=0) > 1e-3)
    err = np.abs(Js - Jfd).max() / np.abs(Jfd).max()
    assert err < 1e-6, err


@pytest.mark.parametrize("name,target_dim", CASES)
def test_jacobian_near_solution(name, target_dim):
    """Away from zero residual: position rows stay exact; orientation rows are first order in the residual."""
    problem, st, rng = _problem(name, target_dim, seed=1)
    x = st.x + rng.normal(0, 1.0, st.x.size) * problem.ps.scale * 0.1  # ~0.1 mm, 0.1 mrad
    st2 = State(x, st.R0, st.R0t)
    r, J = problem.residuals_and_jacobian(st2)
    assert np.abs(r).max() > 1.0  # really away from the solution
    Jfd = _fd_jacobian(problem, st2) * problem.ps.scale
    Js = (J * problem.ps.scale).reshape(problem.m, problem.n_res, -1)
    Jfd = Jfd.reshape(problem.m, problem.n_res, -1)
    pos_err = np.abs(Js[:, :3] - Jfd[:, :3]).max() / np.abs(Jfd[:, :3]).max()
    assert pos_err < 1e-6, pos_err
    if target_dim == 6:
        # orientation residuals of ~1e-4 rad: the first-order Jacobian is off by O(|residual|)
        ang = np.linalg.norm(r.reshape(problem.m, 6)[:, 3:], axis=1).max() * problem.data.angle_sigma
        ori_err = np.abs(Js[:, 3:] - Jfd[:, 3:]).max() / np.abs(Jfd[:, 3:]).max()
        assert ori_err < 10 * ang + 1e-6, (ori_err, ang)


def test_residual_weighting_and_layout():
    problem, st, _ = _problem("aubo_i5", 6, consistent=False)
    d = problem.data
    r = problem.residuals(st).reshape(problem.m, 6)
    p, _ = problem.predict(st)
    np.testing.assert_allclose(r[:, :3], (p - d.xyz) / d.sigma[:, None], rtol=1e-12)
    assert np.abs(r[:, 3:]).max() < 1e-6  # the orientations were left consistent
    # perturb one measured orientation by a known rotation: residual = angle / angle_sigma
    Rm = d.R.copy()
    w = np.array([1e-3, -2e-3, 0.5e-3])
    Rm[3] = Rm[3] @ so3_exp(w)
    pb = Problem(problem.chain, problem.ps, Data(d.q, d.xyz, d.sigma, d.target, d.tau, Rm, d.angle_sigma), problem.fun)
    r2 = pb.residuals(st).reshape(problem.m, 6)
    np.testing.assert_allclose(r2[3, 3:], -w / d.angle_sigma, rtol=1e-6)
    # row weights multiply whole rows
    w = np.ones(pb.m)
    w[2] = 0.0
    r3 = pb.residuals(st, w).reshape(problem.m, 6)
    assert np.all(r3[2] == 0) and np.allclose(r3[3], r2[3])
    _, J3 = pb.residuals_and_jacobian(st, w)
    assert np.all(J3.reshape(pb.m, 6, -1)[2] == 0)


def test_parameter_set_layout():
    chain = _chain("aubo_i5")
    ps = parameter_set(chain, TARGETS, 3)
    assert ps.names[:ps.n_kin] == tuple(parameter_names(chain))
    assert ps.names[ps.base] == ("base.tx", "base.ty", "base.tz", "base.rx", "base.ry", "base.rz")
    assert ps.names[ps.target(1)] == ("T2.x", "T2.y", "T2.z")
    assert ps.names[ps.compliance] == tuple(f"j{i}.k" for i in range(1, 7))
    assert ps.size == ps.n_kin + 6 + 6 + 6
    ps6 = parameter_set(chain, TARGETS, 6)
    assert ps6.names[ps6.target(0)] == ("T1.x", "T1.y", "T1.z", "T1.rx", "T1.ry", "T1.rz")
    masks = [free_mask(chain, ps, lv) for lv in LEVELS]
    for a, b in itertools.pairwise(masks):
        assert np.all(b >= a)  # levels are nested
    geo = masks[2]
    assert not geo[[ps.index(n) for n in ps.names if n.startswith("flange.")]].any()
    assert not geo[ps.compliance].any() and masks[3][ps.compliance].all()
    # Hayati: AUBO j3, j4 have nominally parallel axes (alpha 0): beta free, d fixed
    for j in ("j3", "j4"):
        assert geo[ps.index(f"{j}.beta")] and not geo[ps.index(f"{j}.d")]
    assert not geo[ps.index("j2.beta")]
    with pytest.raises(ValueError):
        free_mask(chain, ps, "everything")


def test_compiled_and_virtual_machine_agree_across_chunks():
    """More rows than one evaluation chunk; the compiled functions and CasADi's VM give the same numbers."""
    rng = np.random.default_rng(5)
    chain = _chain("ur5")
    ps = parameter_set(chain, TARGETS, 3)
    st = _true_state(ps, rng, 3)
    m = 2 * Mapped.CHUNK + 37
    q = _joints(chain, rng, m)
    data = Data(q, rng.normal(0, 1, (m, 3)), rng.uniform(5e-6, 2e-5, m), rng.integers(0, len(TARGETS), m),
                rng.normal(0, 30.0, q.shape))
    pb = Problem(chain, ps, data, flange_functions(chain))
    vm = Problem(chain, ps, data, flange_functions(chain, compile=False))
    r, J = pb.residuals_and_jacobian(st)
    r_vm, J_vm = vm.residuals_and_jacobian(st)
    np.testing.assert_allclose(r, r_vm, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(J, J_vm, rtol=1e-12, atol=1e-9 * np.abs(J).max())
    np.testing.assert_allclose(pb.residuals(st), r, rtol=1e-12, atol=1e-9)
    p_ref, _ = _reference_prediction(pb, st)
    np.testing.assert_allclose(pb.predict(st)[0], p_ref, atol=1e-12)
    # rows of the last chunk equal those of a problem made of them alone
    tail = slice(m - 50, m)
    sub = Problem(chain, ps, Data(q[tail], data.xyz[tail], data.sigma[tail], data.target[tail], data.tau[tail]),
                  pb.fun)
    _, J_sub = sub.residuals_and_jacobian(st)
    np.testing.assert_allclose(J.reshape(m, 3, -1)[tail].reshape(-1, ps.size), J_sub, rtol=1e-14, atol=0)
    # the Jacobian is kept for the same state and weights, read-only, and recomputed when they change
    assert pb.residuals_and_jacobian(st)[1] is J and not J.flags.writeable
    w = np.ones(m)
    w[3] = 0.0
    _, J2 = pb.residuals_and_jacobian(st, w)
    assert J2 is not J and np.all(J2.reshape(m, 3, -1)[3] == 0)


@pytest.mark.parametrize("name,target_dim", [("aubo_i5", 3), ("aubo_i5", 6), ("tiago", 3)])
def test_normal_equations_match_the_jacobian(name, target_dim):
    """J^T J and J^T r summed per pose equal those of the stacked Jacobian, for any subset and order of
    columns (robot, base, targets, compliances), with repeated poses, row weights and a zero weight."""
    problem, st, rng = _problem(name, target_dim, seed=2, consistent=False)
    d = problem.data
    rep = np.r_[np.arange(problem.m), [0, 3, 3]]  # rows measured again at the same pose and target
    target = d.target[rep].copy()
    target[-1] = (target[-1] + 1) % len(TARGETS)  # and one at the same pose with the other target
    pb = Problem(problem.chain, problem.ps, Data(d.q[rep], d.xyz[rep] + 1e-4, d.sigma[rep], target, d.tau[rep],
                                                 None if d.R is None else d.R[rep], d.angle_sigma), problem.fun)
    assert pb.n_poses == N_ROWS
    w = rng.uniform(0.5, 2.0, pb.m)
    w[4] = 0.0
    x = st.x + rng.normal(0, 1.0, st.x.size) * problem.ps.scale  # increments away from zero
    st2 = State(x, st.R0, st.R0t)
    r, J = pb.residuals_and_jacobian(st2, w)
    ev = pb.evaluate(st2, w)
    assert ev.r is r
    ps = pb.ps
    targets = np.arange(ps.n_kin + 6, ps.compliance.start)
    for cols in (np.arange(ps.size), rng.permutation(ps.size)[: ps.size // 2],
                 np.array([ps.base.start + 4, 2, ps.size - 1]), targets, np.r_[ps.compliance, targets[::-1]],
                 np.arange(ps.n_kin)):
        A, g = ev.normal_equations(cols)
        Jc = J[:, cols]
        np.testing.assert_allclose(A, Jc.T @ Jc, rtol=1e-10, atol=1e-10 * np.abs(Jc.T @ Jc).max())
        np.testing.assert_allclose(g, Jc.T @ r, rtol=1e-10, atol=1e-10 * np.abs(Jc.T @ r).max())
        assert np.array_equal(A, A.T)
        # summed over some poses only: the rows of those poses
        poses = np.array([0, 3, 5])
        rows = np.flatnonzero(np.repeat(np.isin(pb.pose, poses), pb.n_res))
        A, g = ev.normal_equations(cols, poses)
        Jp = Jc[rows]
        np.testing.assert_allclose(A, Jp.T @ Jp, rtol=1e-10, atol=1e-10 * np.abs(Jc.T @ Jc).max())
        np.testing.assert_allclose(g, Jp.T @ r[rows], rtol=1e-10, atol=1e-10 * np.abs(Jc.T @ r).max())
        # each pose's apart (leave-one-pose-out's folds): its own rows
        A, g = ev.normal_equations(cols, poses, each=True)
        for k, pose in enumerate(poses):
            own = np.flatnonzero(np.repeat(pb.pose == pose, pb.n_res))
            np.testing.assert_allclose(A[k], Jc[own].T @ Jc[own], rtol=1e-10, atol=1e-10 * np.abs(Jc.T @ Jc).max())
            np.testing.assert_allclose(g[k], Jc[own].T @ r[own], rtol=1e-10, atol=1e-10 * np.abs(Jc.T @ r).max())
        # groups of poses apart (k-fold's folds), in one pass: each group's sums over its poses, exactly
        groups = [np.array([1, 4]), poses, np.array([2])]
        A, g = ev.normal_equations(cols, groups=groups)
        for k, group in enumerate(groups):
            assert all(np.array_equal(a, b) for a, b in zip((A[k], g[k]), ev.normal_equations(cols, group)))
    # a registration's columns from an evaluation without the flange Jacobians: the base's twists formed from
    # the flange poses (Evaluation.twists), the same equations
    cols = np.r_[ps.base, targets]
    bare = Evaluation(pb, st2, pb.row_weights(w), jacobian=False)
    A, g = bare.normal_equations(cols)
    assert bare._F is None
    np.testing.assert_allclose(A, J[:, cols].T @ J[:, cols], rtol=1e-10, atol=1e-10 * np.abs(A).max())
    np.testing.assert_allclose(g, J[:, cols].T @ r, rtol=1e-10, atol=1e-10 * np.abs(g).max())


def test_evaluation_without_jacobian_gets_it_on_demand():
    """An evaluation of the residuals alone computes the flange Jacobians when its normal equations or its
    Jacobian are asked for: the same numbers as an evaluation with them; the last evaluation is kept."""
    problem, st, _ = _problem("aubo_i5", 6, seed=3, consistent=False)
    cols = np.flatnonzero(free_mask(problem.chain, problem.ps, "compliance"))
    eager = Evaluation(problem, st, problem.row_weights())
    lazy = problem.evaluate(st, jacobian=False)
    assert problem.evaluate(st) is lazy
    np.testing.assert_array_equal(lazy.r, eager.r)
    np.testing.assert_array_equal(lazy.r, problem.residuals(st))
    for a, b in zip(lazy.normal_equations(cols), eager.normal_equations(cols)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(lazy.jacobian(), eager.jacobian())


def test_data_is_a_read_only_copy():
    """Data copies its arrays and freezes them: the caller's later changes do not reach a problem."""
    q = np.zeros((3, 6))
    xyz = np.ones((3, 3))
    d = Data(q, xyz, np.full(3, 1e-5), np.zeros(3, int))
    q[0, 0] = 1.0
    assert d.q[0, 0] == 0.0
    for a in (d.q, d.xyz, d.sigma, d.target):
        assert not a.flags.writeable
    with pytest.raises(ValueError):
        d.xyz[0, 0] = 2.0
    with pytest.raises(ValueError, match="rows"):
        Data(q, xyz[:2], np.full(3, 1e-5), np.zeros(3, int))


def test_weights_are_arguments_not_state():
    """Evaluations with other weights leave no trace: the same call gives the same numbers afterwards."""
    problem, st, rng = _problem("ur5", 3, seed=7, consistent=False)
    r0 = problem.residuals(st).copy()
    w = rng.uniform(0, 2, problem.m)
    problem.residuals_and_jacobian(st, w)
    np.testing.assert_array_equal(problem.residuals(st), r0)
    np.testing.assert_array_equal(problem.evaluate(st).weights, np.ones(problem.m))
    with pytest.raises(ValueError, match="shape"):
        problem.evaluate(st, np.ones(problem.m + 1))


def test_rows_with_orientations_need_target_orientations():
    problem = _problem("aubo_i5", 6)[0]
    with pytest.raises(ValueError, match="target_dim 6"):
        Problem(problem.chain, parameter_set(problem.chain, TARGETS, 3), problem.data, problem.fun)


def test_a_prismatic_joints_offset_is_a_length():
    # sweep 7: TIAGo's torso_lift_joint.offset was labelled deg in result.json and the report
    chain = _chain("tiago")
    ps = parameter_set(chain, TARGETS, 3)
    units = dict(zip(ps.names, ps.units))
    assert units["torso_lift_joint.offset"] == "m" and units["arm_1_joint.offset"] == "rad"
    assert units["torso_lift_joint.z"] == "m" and units["torso_lift_joint.roll"] == "rad"
