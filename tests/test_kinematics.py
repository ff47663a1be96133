"""Forward kinematics (calib.robots.kinematics) against independent references.

- Pinocchio models built here from a Chain's numbers, joint by joint (DH, MDH, URDF conventions);
- Pinocchio's own URDF parser (TIAGo, AUBO-i5);
- CasADi expressions (SX, MX) against the numpy evaluation;
- facts the built-in models must reproduce (AUBO's URDF, the IRB 120 POE model, UR5's DH numbers).
"""

import math
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from calib.frames import apply_transform, invert_transform, register_points, rot_x, rot_y, rot_z, \
    transform_from_xyz_rpy
from calib.robots.chain import JOINT_PARAMETERS, PRISMATIC, REVOLUTE, Chain, Joint, parameter_names, \
    parameter_values, with_parameters
from calib.robots.kinematics import fk, fk_symbolic
from calib.robots.model_file import builtin_names, load_model
from calib.robots.urdf import load_urdf_chain

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
TIAGO_URDF = DATASETS / "tiago_qualisys_figaroh" / "tiago_48_schunk.urdf"
AUBO_URDF = DATASETS / "aubo_i5_official" / "aubo_i5.urdf"
IRB120_SOURCE = DATASETS / "abb_irb120_wu2015" / "SOURCE.md"
BUILTINS = ("aubo_i5", "aubo_i5_paper", "abb_irb120", "ur5")
N_CONFIGS = 50
TOL = 1e-9  # m and rad


# --- helpers ------------------------------------------------------------------------------------------------------

def H(R=None, p=None):
    """Homogeneous transform from a rotation and a translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def tz(d):
    return H(p=[0.0, 0.0, d])


def tx(a):
    return H(p=[a, 0.0, 0.0])


def se3(T):
    return pin.SE3(np.array(T[:3, :3]), np.array(T[:3, 3]))


def axis_rotation(axis, angle):
    return Rotation.from_rotvec(np.asarray(axis, dtype=float) * angle).as_matrix()


def pin_joint(kind, axis):
    """A Pinocchio joint moving by +q about/along ``axis``."""
    axis = np.asarray(axis, dtype=float)
    if kind == PRISMATIC:
        if np.allclose(axis, [0, 0, 1]):
            return pin.JointModelPZ()
        return pin.JointModelPrismaticUnaligned(axis)
    if np.allclose(axis, [0, 0, 1]):
        return pin.JointModelRZ()
    return pin.JointModelRevoluteUnaligned(axis)


def pinocchio_model(chain: Chain):
    """Pinocchio model of a chain, built independently of calib.robots.kinematics.

    Each joint's fixed part ahead of the motion becomes the joint placement (after the previous joint's tail), the
    motion is a Pinocchio revolute/prismatic joint about/along +-z (the sign folded into the axis), and the fixed part
    behind the motion is kept as the tail; the flange is an operational frame on the last joint.
    Returns (model, flange frame id).
    """
    model = pin.Model()
    parent = 0
    tail = np.eye(4)
    for j in chain.joints:
        if chain.convention == "mdh":
            # Rx(alpha) Tx(a) Ry(beta) Rz(theta) Tz(d); the motion (about or along z) commutes with Rz and Tz
            head = H(rot_x(j.alpha)) @ tx(j.a) @ H(rot_y(j.beta)) @ H(rot_z(j.theta))
            after = tz(j.d)
            axis = (0.0, 0.0, float(j.sign))
        elif chain.convention == "dh":
            # Rz(theta) Tz(d) Tx(a) Rx(alpha) Ry(beta)
            head = H(rot_z(j.theta))
            after = tz(j.d) @ tx(j.a) @ H(rot_x(j.alpha)) @ H(rot_y(j.beta))
            axis = (0.0, 0.0, float(j.sign))
        else:  # urdf: Trans(xyz) Rot(rpy) Motion(axis, sign q + offset)
            head = transform_from_xyz_rpy(j.origin[:3], j.origin[3:])
            u = np.asarray(j.axis, dtype=float)
            if j.kind == REVOLUTE:
                head = head @ H(axis_rotation(u, j.offset))
            else:
                head = head @ H(p=u * j.offset)
            after = np.eye(4)
            axis = tuple(j.sign * u)
        parent = model.addJoint(parent, pin_joint(j.kind, axis), se3(tail @ head), j.name)
        tail = after
    flange = transform_from_xyz_rpy(chain.flange[:3], chain.flange[3:])
    fid = model.addFrame(pin.Frame("flange", parent, se3(tail @ flange), pin.FrameType.OP_FRAME))
    return model, fid


def pinocchio_fk(model, fid, Q):
    data = model.createData()
    out = []
    for q in Q:
        pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
        out.append(data.oMf[fid].homogeneous.copy())
    return np.array(out)


def assert_poses_close(T, T_ref, tol=TOL):
    dp = np.linalg.norm(T[:, :3, 3] - T_ref[:, :3, 3], axis=1).max()
    dr = Rotation.from_matrix(np.swapaxes(T[:, :3, :3], -1, -2) @ T_ref[:, :3, :3]).magnitude().max()
    assert dp < tol and dr < tol, f"max position error {dp:.3g} m, max rotation error {dr:.3g} rad"
    return dp, dr


def random_joint(rng, convention, i, kind=None, sign=None):
    kind = kind or (PRISMATIC if rng.random() < 0.3 else REVOLUTE)
    sign = sign or int(rng.choice([-1, 1]))
    if convention == "urdf":
        axis = rng.normal(size=3)
        if rng.random() < 0.3:
            axis = np.eye(3)[rng.integers(3)] * rng.choice([-1, 1])
        axis = axis / np.linalg.norm(axis)
        origin = tuple(rng.uniform(-0.3, 0.3, 3)) + tuple(rng.uniform(-np.pi, np.pi, 3))
        return Joint(name=f"j{i + 1}", kind=kind, sign=sign, origin=origin, axis=tuple(axis),
                     offset=float(rng.uniform(-0.5, 0.5)))
    return Joint(name=f"j{i + 1}", kind=kind, sign=sign, alpha=float(rng.uniform(-np.pi, np.pi)),
                 a=float(rng.uniform(-0.5, 0.5)), d=float(rng.uniform(-0.5, 0.5)),
                 theta=float(rng.uniform(-np.pi, np.pi)), beta=float(rng.uniform(-0.5, 0.5)))


def random_chain(rng, convention, dof=None):
    dof = dof or int(rng.integers(2, 8))
    joints = [random_joint(rng, convention, i) for i in range(dof)]
    # every chain has at least one revolute and one prismatic joint, and both signs
    joints[0] = replace(joints[0], kind=REVOLUTE, sign=-1)
    joints[1] = replace(joints[1], kind=PRISMATIC, sign=-joints[0].sign if dof > 2 else 1)
    flange = tuple(rng.uniform(-0.2, 0.2, 3)) + tuple(rng.uniform(-np.pi, np.pi, 3))
    return Chain(name=f"random_{convention}", convention=convention, joints=tuple(joints), flange=flange)


def random_q(rng, chain, n=N_CONFIGS):
    lo = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    return rng.uniform(lo, hi, size=(n, chain.dof))


def builtin_chain(name):
    return load_model(name).chain


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# --- against Pinocchio models built from the chain's numbers --------------------------------------------------------

@pytest.mark.parametrize("convention", ["mdh", "dh", "urdf"])
@pytest.mark.parametrize("seed", range(6))
def test_fk_matches_pinocchio_random_chains(convention, seed):
    rng = np.random.default_rng(100 + seed)
    chain = random_chain(rng, convention)
    assert any(j.kind == PRISMATIC for j in chain.joints) and any(j.sign == -1 for j in chain.joints)
    model, fid = pinocchio_model(chain)
    Q = rng.uniform(-np.pi, np.pi, size=(N_CONFIGS, chain.dof))
    assert_poses_close(fk(chain, Q), pinocchio_fk(model, fid, Q))


@pytest.mark.parametrize("name", BUILTINS)
def test_fk_matches_pinocchio_builtin_models(name, rng):
    chain = builtin_chain(name)
    model, fid = pinocchio_model(chain)
    Q = random_q(rng, chain)
    assert_poses_close(fk(chain, Q), pinocchio_fk(model, fid, Q))


def test_builtin_names_are_the_tested_ones():
    assert set(BUILTINS) <= set(builtin_names())


def test_fk_single_configuration_shape(rng):
    chain = builtin_chain("ur5")
    q = random_q(rng, chain, 3)
    T = fk(chain, q)
    assert T.shape == (3, 4, 4)
    T0 = fk(chain, q[0])
    assert T0.shape == (4, 4)
    np.testing.assert_allclose(T0, T[0], atol=1e-15)
    np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (3, 1)), atol=0)


# --- CasADi ---------------------------------------------------------------------------------------------------------

def _chains_for_symbolic(rng):
    return [random_chain(rng, c) for c in ("mdh", "dh", "urdf")] + [builtin_chain(n) for n in BUILTINS]


@pytest.mark.parametrize("sym", [ca.SX, ca.MX], ids=["SX", "MX"])
def test_fk_symbolic_matches_numpy(sym, rng):
    for chain in _chains_for_symbolic(rng):
        p0 = parameter_values(chain)
        names = parameter_names(chain)
        assert len(names) == len(p0) == len(set(names))
        q_s = sym.sym("q", chain.dof)
        p_s = sym.sym("p", len(p0))
        F = ca.Function("fk", [q_s, p_s], [fk_symbolic(chain, q_s, p_s)])
        for _ in range(5):
            p = p0 + rng.normal(scale=0.02, size=p0.shape)
            Q = random_q(rng, chain, 4)
            T_num = fk(chain, Q, p)
            for q, T in zip(Q, T_num):
                np.testing.assert_allclose(np.array(F(q, p)), T, atol=1e-12, rtol=0)
        # the nominal parameters reproduce the chain's own fk
        q = random_q(rng, chain, 1)[0]
        np.testing.assert_allclose(np.array(F(q, p0)), fk(chain, q), atol=1e-12, rtol=0)


def test_fk_params_equals_with_parameters(rng):
    for chain in _chains_for_symbolic(rng):
        p0 = parameter_values(chain)
        p = p0 + rng.normal(scale=0.05, size=p0.shape)
        Q = random_q(rng, chain, 20)
        changed = with_parameters(chain, p)
        expected = p.copy()
        if chain.convention == "urdf":  # the rotation increments are folded into the origins' rpy
            k = len(JOINT_PARAMETERS["urdf"])
            for i in range(chain.dof):
                expected[i * k + 3:i * k + 6] = 0.0
        np.testing.assert_array_equal(parameter_values(changed), expected)
        np.testing.assert_allclose(fk(chain, Q, p), fk(changed, Q), atol=1e-14, rtol=0)
        assert with_parameters(chain, p0) == chain
        assert np.abs(fk(chain, Q, p) - fk(chain, Q)).max() > 1e-4


def test_parameter_names_order():
    chain = builtin_chain("aubo_i5")
    names = parameter_names(chain)
    assert names[:5] == ["j1.alpha", "j1.a", "j1.d", "j1.theta", "j1.beta"]
    assert names[-6:] == [f"flange.{p}" for p in ("x", "y", "z", "roll", "pitch", "yaw")]
    vals = dict(zip(names, parameter_values(chain)))
    assert vals["j3.a"] == pytest.approx(-0.408, abs=1e-15)
    assert vals["j2.theta"] == pytest.approx(-np.pi / 2, abs=1e-15)


# --- URDF: TIAGo against Pinocchio's URDF parser ---------------------------------------------------------------------

TIAGO_JOINTS = ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]
# The mocap rigid body is on the hand; the arm's chain ends past fixed joints arm_tool_joint, wrist_ft_joint and
# wrist_tool_joint at wrist_ft_tool_link (the tool frame FIGAROH's TIAGo calibration uses), to which the gripper is
# bolted rigidly (gripper_link follows through fixed joints only).
TIAGO_BASE, TIAGO_TIP = "base_link", "wrist_ft_tool_link"


def _urdf_q(model, values: dict):
    """Pinocchio configuration with the named 1-dof joints at the given values and every other joint at zero."""
    q = np.zeros(model.nq)
    for jid in range(1, model.njoints):
        jm = model.joints[jid]
        if jm.nq == 2:  # continuous (revolute unbounded): (cos, sin)
            q[jm.idx_q] = 1.0
    for name, v in values.items():
        jm = model.joints[model.getJointId(name)]
        assert jm.nq == 1, name
        q[jm.idx_q] = v
    return q


def _pinocchio_urdf_poses(urdf, joints, base, tip, Q):
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    fb, ft = model.getFrameId(base), model.getFrameId(tip)
    assert fb < len(model.frames) and ft < len(model.frames)
    out = []
    for q in Q:
        pin.framesForwardKinematics(model, data, _urdf_q(model, dict(zip(joints, q))))
        out.append((data.oMf[fb].inverse() * data.oMf[ft]).homogeneous.copy())
    return np.array(out)


def test_tiago_urdf_chain_matches_pinocchio(rng):
    if not TIAGO_URDF.is_file():
        pytest.skip(f"TIAGo URDF not found at {TIAGO_URDF} (shared datasets folder missing)")
    chain = load_urdf_chain(TIAGO_URDF, TIAGO_BASE, TIAGO_TIP, TIAGO_JOINTS)
    assert chain.convention == "urdf" and chain.joint_names == TIAGO_JOINTS
    assert chain.joints[0].kind == PRISMATIC and all(j.kind == REVOLUTE for j in chain.joints[1:])
    assert np.all(np.isfinite(chain.lower)) and np.all(np.isfinite(chain.upper))
    Q = random_q(rng, chain)
    T = fk(chain, Q)
    T_ref = _pinocchio_urdf_poses(TIAGO_URDF, TIAGO_JOINTS, TIAGO_BASE, TIAGO_TIP, Q)
    dp, dr = assert_poses_close(T, T_ref)
    print(f"TIAGo {TIAGO_BASE} -> {TIAGO_TIP} vs Pinocchio: max {dp:.2e} m, {dr:.2e} rad")
    # the parameter vector route (used by the fit) gives the same poses
    np.testing.assert_allclose(fk(chain, Q, parameter_values(chain)), T, atol=1e-15)


def test_tiago_urdf_chain_to_arm_7_link_matches_pinocchio(rng):
    """A tip right at the last calibrated joint: an identity flange."""
    if not TIAGO_URDF.is_file():
        pytest.skip(f"TIAGo URDF not found at {TIAGO_URDF} (shared datasets folder missing)")
    chain = load_urdf_chain(TIAGO_URDF, TIAGO_BASE, "arm_7_link", TIAGO_JOINTS)
    np.testing.assert_allclose(chain.flange, np.zeros(6), atol=1e-15)
    Q = random_q(rng, chain)
    assert_poses_close(fk(chain, Q), _pinocchio_urdf_poses(TIAGO_URDF, TIAGO_JOINTS, TIAGO_BASE, "arm_7_link", Q))


# --- built-in facts ------------------------------------------------------------------------------------------------

AUBO_JOINTS = ["shoulder_joint", "upperArm_joint", "foreArm_joint", "wrist1_joint", "wrist2_joint", "wrist3_joint"]
AUBO_TIP = "wrist3_Link"


def _aubo_fit(chain, n=100, seed=7):
    """One rigid fit of an AUBO model's flange to the URDF's wrist3_Link (Pinocchio's parser), over n random
    configurations within the limits, on the flange origins and the points 100 mm along the flange z axes.

    Returns (max residual in mm, URDF poses, model poses, fitted transform)."""
    rng = np.random.default_rng(seed)
    if isinstance(chain, str):
        chain = builtin_chain(chain)
    assert np.all(np.isfinite(chain.lower)) and np.all(np.isfinite(chain.upper))
    Q = rng.uniform(chain.lower, chain.upper, size=(n, chain.dof))
    T_model = fk(chain, Q)
    T_urdf = _pinocchio_urdf_poses(AUBO_URDF, AUBO_JOINTS, "base_link", AUBO_TIP, Q)

    def points(T):
        return np.concatenate([T[:, :3, 3], T[:, :3, 3] + 0.1 * T[:, :3, 2]])  # origin and 100 mm along z

    src, dst = points(T_model), points(T_urdf)
    T_fit = register_points(src, dst)
    residual_mm = 1e3 * np.linalg.norm(apply_transform(T_fit, src) - dst, axis=1).max()
    return residual_mm, T_urdf, T_model, T_fit


def _require_aubo():
    if not AUBO_URDF.is_file():
        pytest.skip(f"AUBO URDF not found at {AUBO_URDF} (shared datasets folder missing)")


def test_aubo_i5_reproduces_official_urdf():
    _require_aubo()
    residual_mm, T_urdf, T_model, T_fit = _aubo_fit("aubo_i5")
    print(f"aubo_i5 vs AUBO URDF after one rigid fit: max residual {residual_mm:.4f} mm")
    assert residual_mm < 0.01
    # the flange frames differ by one constant rotation (this pins joint 6's direction, not only its axis line)
    C = np.swapaxes(T_fit[:3, :3] @ T_model[:, :3, :3], -1, -2) @ T_urdf[:, :3, :3]
    spread = Rotation.from_matrix(np.swapaxes(C[0], -1, -2) @ C).magnitude().max()
    C_vec = Rotation.from_matrix(C[0]).as_rotvec()
    print(f"aubo_i5 flange -> wrist3_Link: constant rotation {np.degrees(C_vec)} deg, spread {spread:.2e} rad")
    assert spread < 1e-4
    # a constant rotation about the flange z axis
    np.testing.assert_allclose(C[0][:, 2], [0, 0, 1], atol=1e-4)


def test_aubo_i5_urdf_chain_matches_pinocchio(rng):
    """calib's own URDF reader on AUBO's file, against Pinocchio's."""
    _require_aubo()
    chain = load_urdf_chain(AUBO_URDF, "base_link", AUBO_TIP, AUBO_JOINTS)
    np.testing.assert_allclose(chain.lower, -3.04)
    np.testing.assert_allclose(chain.upper, 3.04)
    Q = random_q(rng, chain)
    assert_poses_close(fk(chain, Q), _pinocchio_urdf_poses(AUBO_URDF, AUBO_JOINTS, "base_link", AUBO_TIP, Q))


def test_aubo_i5_paper_does_not_reproduce_official_urdf():
    _require_aubo()
    residual_mm, *_ = _aubo_fit("aubo_i5_paper")
    print(f"aubo_i5_paper vs AUBO URDF after one rigid fit: max residual {residual_mm:.2f} mm")
    assert residual_mm > 10.0
    # its three departures, one at a time: joint 3's sign alone leaves the 19 mm lateral offset error
    paper = builtin_chain("aubo_i5_paper")
    j = list(paper.joints)
    j[2] = replace(j[2], sign=-1)
    signed = replace(paper, joints=tuple(j))
    residual_sign_mm, *_ = _aubo_fit(signed)
    j[3] = replace(j[3], d=0.1215)
    residual_d4_mm, *_ = _aubo_fit(replace(paper, joints=tuple(j)))
    j[0] = replace(j[0], d=0.122)
    fixed = replace(paper, joints=tuple(j))
    residual_fixed_mm, *_ = _aubo_fit(fixed)
    print(f"aubo_i5_paper with joint 3 sign -1: {residual_sign_mm:.2f} mm; and d4 = 121.5: {residual_d4_mm:.4f} mm; "
          f"and d1 = 122: {residual_fixed_mm:.4f} mm")
    assert residual_sign_mm > 10.0
    assert residual_d4_mm < 0.01  # d1 is absorbed by the base registration
    assert fixed.joints == builtin_chain("aubo_i5").joints


# IRB 120 nominal product-of-exponentials model (Wu et al. 2015, as given in the dataset's SOURCE.md), metres.
IRB120_W = np.array([[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=float)
IRB120_P = 1e-3 * np.array([[0, 0, 0], [0, 0, 290], [0, 0, 560], [0, 0, 630], [302, 0, 630], [0, 0, 630]], dtype=float)


def _twist_matrix(w, p):
    v = -np.cross(w, p)
    X = np.zeros((4, 4))
    X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    X[:3, 3] = v
    return X


def _poe(Q):
    """exp([S1] q1) ... exp([S6] q6) for each configuration (zero-configuration transform = identity)."""
    X = [_twist_matrix(w, p) for w, p in zip(IRB120_W, IRB120_P)]
    out = []
    for q in Q:
        T = np.eye(4)
        for Xi, qi in zip(X, q):
            T = T @ expm(Xi * qi)
        out.append(T)
    return np.array(out)


def test_irb120_matches_product_of_exponentials(rng):
    if IRB120_SOURCE.is_file():  # the numbers above are the dataset's
        text = IRB120_SOURCE.read_text()
        for frag in ("w1=[0,0,1] p1=[0,0,0]", "w2=[0,1,0] p2=[0,0,290]", "w3=[0,1,0] p3=[0,0,560]",
                     "w4=[1,0,0] p4=[0,0,630]", "w5=[0,1,0] p5=[302,0,630]", "w6=[1,0,0] p6=[0,0,630]"):
            assert frag in text, frag
    chain = builtin_chain("abb_irb120")
    Q = random_q(rng, chain)
    # physical points fixed to the last link, given in the base frame at the zero configuration
    P0 = 1e-3 * (np.array([302.0 + 72.0, 0.0, 630.0]) + rng.uniform(-100, 100, size=(4, 3)))
    T0_dh = fk(chain, np.zeros(chain.dof))
    P_flange = apply_transform(invert_transform(T0_dh), P0)  # the same points in the DH flange frame
    T_dh, T_poe = fk(chain, Q), _poe(Q)
    err = 0.0
    for p0, pf in zip(P0, P_flange):
        x_dh = np.einsum("nij,j->ni", T_dh[:, :3, :3], pf) + T_dh[:, :3, 3]
        x_poe = np.einsum("nij,j->ni", T_poe[:, :3, :3], p0) + T_poe[:, :3, 3]
        err = max(err, np.linalg.norm(x_dh - x_poe, axis=1).max())
    print(f"abb_irb120 DH vs POE: max point error {err:.2e} m")
    assert err < 1e-9
    # the whole last-link frame moves identically: T_dh(q) T_dh(0)^-1 == POE(q)
    assert_poses_close(T_dh @ invert_transform(T0_dh), T_poe)
    # zero configuration: the wrist centre at (302, 0, 630) mm, flange z along the base x axis (joint 6)
    np.testing.assert_allclose(T0_dh[:3, 3], [0.302, 0.0, 0.630], atol=1e-12)
    np.testing.assert_allclose(T0_dh[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)


def test_ur5_zero_configuration():
    chain = builtin_chain("ur5")
    j = {jt.name: jt for jt in chain.joints}
    d1, a2, a3, d4, d5, d6 = j["j1"].d, j["j2"].a, j["j3"].a, j["j4"].d, j["j5"].d, j["j6"].d
    assert (d1, a2, a3, d4, d5, d6) == pytest.approx((0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823),
                                                     abs=1e-15)
    # by hand, alpha = 90, 0, 0, 90, -90, 0 deg: x1 = x0, z1 = -y0; z4 = -z0; z5 = -y0
    expected = np.array([a2 + a3, -(d4 + d6), d1 - d5])
    T0 = fk(chain, np.zeros(6))
    np.testing.assert_allclose(T0[:3, 3], expected, atol=1e-12)
    np.testing.assert_allclose(T0[:3, 3], [-0.81725, -0.19145, -0.005491], atol=1e-12)
    # orientation: x6 = x0, y6 = z0, z6 = -y0 (columns)
    np.testing.assert_allclose(T0[:3, :3], np.column_stack([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), atol=1e-12)


def test_urdf_placement_rotations_keep_three_directions_at_pitch_90_deg():
    # increments of a placement's own rpy span only two rotations at pitch = -90 deg (gimbal lock); the
    # chain's rotation parameters are turns about the placement's axes, three independent directions anywhere
    for pitch in (-math.pi / 2, math.pi / 2, 0.3):
        joints = (Joint("a", origin=(0.1, 0.0, 0.2, 0.4, pitch, -0.7)), Joint("b", origin=(0.3, 0.0, 0.0, 0.0, 0.0, 0.0)))
        chain = Chain("gimbal", "urdf", joints, flange=(0.0, 0.0, 0.1, 0.0, 0.0, 0.0))
        p0 = parameter_values(chain)
        assert np.all(p0[3:6] == 0.0)
        q = np.array([0.3, -0.5])
        R0 = fk(chain, q)[:3, :3]
        cols = []
        for k in (3, 4, 5):  # roll, pitch, yaw of joint a: rotation vector of R0^T R(p) per unit, central differences
            h = np.zeros_like(p0)
            h[k] = 1e-6
            Rp, Rm = fk(chain, q, p0 + h)[:3, :3], fk(chain, q, p0 - h)[:3, :3]
            W = R0.T @ (Rp - Rm) / 2e-6
            cols.append([W[2, 1], W[0, 2], W[1, 0]])
        assert np.linalg.svd(np.array(cols), compute_uv=False).min() > 0.99  # three unit, orthogonal turns


def test_a_urdf_chain_is_named_after_its_robot(tmp_path):
    """The chain takes the <robot name=...> (it once took the last joint's name, 'world_joint' on AUBO's file)."""
    from calib.robots.urdf import model_to_urdf

    path = tmp_path / "arm.urdf"
    text = model_to_urdf(load_model("aubo_i5"), measurement_frame=False).replace('<robot name="aubo_i5"',
                                                                               '<robot name="my_arm"')
    path.write_text(text)
    chain = load_urdf_chain(path, "base_link", "flange", ["j1", "j2", "j3", "j4", "j5", "j6"])
    assert chain.name == "my_arm"
    assert load_urdf_chain(path, "base_link", "flange", ["j1", "j2", "j3", "j4", "j5", "j6"], name="x").name == "x"


@pytest.mark.parametrize("edit, message", [
    # a mimic joint on the path would be held at zero, its motion lost (sweep 4: 220 mm off, exit 0)
    (lambda t: t.replace('<joint name="j3" type="revolute">',
                         '<joint name="j3" type="revolute"><mimic joint="j2" multiplier="-1"/>'), "mimics joint 'j2'"),
    # numbers urdfdom refuses: an empty attribute (it was read as 0 0 0), digit separators, other scripts' digits
    (lambda t: t.replace('<origin xyz="', '<origin xyz="" data-xyz="', 1), "origin xyz: expected 3 numbers, got ''"),
    (lambda t: t.replace('<axis xyz="0 0 1.0"', '<axis xyz="0 0 1_0"', 1), "axis: not 3 numbers"),
    (lambda t: t.replace('<axis xyz="0 0 1.0"', '<axis xyz="0 0 \u0661"', 1), "axis: not 3 numbers"),
    # degrees typed where a URDF takes radians (sweep 4: accepted as +-170 rad)
    (lambda t: t.replace('lower="-3.0400144911237232" upper="3.0400144911237232"', 'lower="-170" upper="170"', 1),
     "degrees typed where a URDF takes radians"),
])
def test_urdf_chains_refuse_what_they_cannot_model(tmp_path, edit, message):
    from calib.errors import ModelError
    from calib.robots.urdf import model_to_urdf

    path = tmp_path / "arm.urdf"
    path.write_text(edit(model_to_urdf(load_model("aubo_i5"), measurement_frame=False)))
    with pytest.raises(ModelError, match=message):
        load_urdf_chain(path, "base_link", "flange", ["j1", "j2", "j4", "j5", "j6"] if "mimic" in message
                        else ["j1", "j2", "j3", "j4", "j5", "j6"])


@pytest.mark.parametrize("name", ["aubo_i5", "aubo_i5_paper", "abb_irb120", "ur5"])
def test_a_calibrated_model_keeps_the_nominal_parameters_of_its_near_parallel_axes(name):
    # sweep 12C: a calibrated IRB 120 (alpha2 -0.017 deg) taken as the nominal of a new campaign or a design was no
    # longer a Hayati pair (|sin alpha| < 1e-6): d estimated on near-parallel axes, j2.beta lost
    from calib.robots.chain import hayati_joints, parameter_roles
    from calib.virtual_cell import PRESETS, make_cell

    nominal = load_model(name)
    truth = make_cell(nominal, np.random.default_rng(0), PRESETS["default"]).truth.chain
    assert any(abs(a.alpha - b.alpha) > 1e-5 for a, b in zip(truth.joints, nominal.chain.joints))
    assert hayati_joints(truth) == hayati_joints(nominal.chain)
    assert parameter_roles(truth) == parameter_roles(nominal.chain)
    assert any(hayati_joints(nominal.chain))


def test_a_gantrys_reach_counts_its_axes_strokes():
    # sweep 13B: a P P P R gantry with 2 x 1.5 x 0.8 m of travel had a reach of 0.15 m (its wrist's d), and a
    # correct set in metres was refused as "far beyond the robot's reach"
    axes = [Joint(n, PRISMATIC, -math.pi / 2, 0.0, 0.0, t, lower=0.0, upper=u)
            for n, t, u in (("x", -math.pi / 2, 2.0), ("y", -math.pi / 2, 1.5), ("z", 0.0, 0.8))]
    wrist = Joint("c", REVOLUTE, 0.0, 0.0, 0.15, 0.0, lower=-math.pi, upper=math.pi)
    gantry = Chain("gantry", "mdh", tuple(axes + [wrist]))
    assert gantry.reach == pytest.approx(2.0 + 1.5 + 0.8 + 0.15)
    q = np.array([[2.0, 1.5, 0.8, 0.0]])
    assert np.linalg.norm(fk(gantry, q)[0, :3, 3]) <= gantry.reach
