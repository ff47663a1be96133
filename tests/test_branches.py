"""IK branches (calib/robots/branches.py) and the programs calib hands to a robot: one branch per program,
continuity, compensation on the nominal controller's branch, and ISO traces checked before they are scored."""

from dataclasses import replace

import numpy as np
import pytest

from calib.errors import ReachError
from calib.iso.virtual import IsoSettings, _path_joints, _program, default_cube
from calib.pose_lists import CartesianTargets
from calib.robots import branches as br
from calib.robots.ik import solve_ik, solve_ik_branches
from calib.robots.kinematics import fk
from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, random_poses
from calib.robots.predict import tcp_transform
from calib.workflows.compensate import MAX_CORRECTION, compensate
from identification.candidates import min_singular_values

ROBOTS = ("aubo_i5", "aubo_i5_paper", "abb_irb120", "ur5")
SEEDS = range(10)


@pytest.mark.parametrize("name", ["ur5", "aubo_i5", "abb_irb120"])
def test_the_flags_tell_every_solution_of_a_pose_apart(name):
    chain = load_model(name).chain
    rng = np.random.default_rng(0)
    lo, hi = np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi)
    for q in rng.uniform(lo, hi, (3, 6)):
        sols = solve_ik_branches(chain, fk(chain, q), q)
        assert len(sols) >= 2
        labels = [br.branch(chain, s.q).flags for s in sols]
        assert len(set(labels)) == len(sols)  # one solution per branch, each its own flags
        assert br.branch(chain, q).flags in labels  # the pose's own configuration among them
        for s in sols:
            assert np.allclose(fk(chain, s.q), fk(chain, q), atol=1e-8)


def test_flags_do_not_change_along_a_smooth_motion_away_from_singularities():
    chain = load_model("ur5").chain
    a, b = np.radians([20, -80, 90, -90, 70, 10]), np.radians([60, -60, 60, -120, 50, 40])
    path = a + np.linspace(0, 1, 200)[:, None] * (b - a)
    f = br.flags(chain, path)
    assert (f == f[0]).all() and (f != 0).all()
    assert br.branch_changes(chain, path) == []


def test_a_hand_built_ur5_joint_list_with_a_flip_is_detected():
    chain = load_model("ur5").chain
    q = np.radians([[16.3, -74.8, -100.4, -94.8, 90.0, -73.7], [-1.6, -60.6, -125.9, -83.5, 90.0, -91.6]])
    flipped = next(s.q for s in solve_ik_branches(chain, fk(chain, q[1]), q[1])
                   if br.branch(chain, s.q).flags[2] != br.branch(chain, q[1]).flags[2])  # the wrist turned over
    changes = br.branch_changes(chain, np.vstack([q, flipped]))
    assert [k for k, *_ in changes] == [2] and changes[0][1] != changes[0][2]
    assert br.branch_changes(chain, q) == []


def test_a_pose_off_the_required_branch_is_an_error_naming_it():
    model = load_model("ur5")
    cell = make_cell(model, np.random.default_rng(0), PRESETS["default"])
    program = _program(cell.nominal, default_cube(cell.nominal), IsoSettings())
    _, tool = tcp_transform(cell.nominal)
    target = program.target(3) @ np.linalg.inv(tool) @ tool  # P4, the pose a UR reaches on some branches only
    tool = np.eye(4)
    tool[:3, 3] = program.tcp
    reachable = {br.branch(model.chain, s.q).flags for s in solve_ik_branches(model.chain, target, program.q[3],
                                                                               tool=tool)}
    missing = [f for f in [(a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)] if f not in reachable]
    assert missing  # a UR reaches this pose on half its branches
    with pytest.raises(ReachError, match="target X: ur5 reaches it within its joint limits only on other branches"):
        solve_ik(model.chain, target, program.q[3], tool=tool, branch=missing[0], label="target X")


def _one_branch(chain, q):
    """The flags of q (n, dof) are constant and no joint moves by more than half a turn between rows."""
    f = br.flags(chain, q)
    assert (f == f[0]).all(), f
    assert np.abs(np.diff(q, axis=0)).max(initial=0.0) <= np.pi


@pytest.mark.parametrize("name", ROBOTS)
def test_iso_programs_and_virtual_motions_stay_on_one_branch(name):
    model = load_model(name)
    settings = IsoSettings(spline_step=0.02)  # knots every 20 mm: continuity checked at a coarser step
    nominal_program = None
    for seed in SEEDS:
        cell = make_cell(model, np.random.default_rng(seed), PRESETS["default"])
        cube = default_cube(cell.nominal)
        nominal_program = nominal_program or _program(cell.nominal, cube, settings)
        _one_branch(model.chain, nominal_program.q)
        # a controller with the true robot's kinematics (a calibrated model), seeded from the nominal program
        controller = replace(cell.truth, compliance={})
        program = _program(controller, cube, settings, seeds=nominal_program.q)
        _one_branch(model.chain, program.q)
        assert (br.flags(model.chain, program.q) == br.flags(model.chain, nominal_program.q)).all()
        assert np.abs(program.q - nominal_program.q).max() < MAX_CORRECTION
        if seed < 2:  # the interpolated path commands, every 20 mm
            for path in program.paths:
                spline, length = _path_joints(replace(cell, nominal=controller), program, path, settings)
                knots = spline(np.linspace(0, length, 30))
                _one_branch(model.chain, knots)
                assert np.abs(np.diff(knots, axis=0)).max() < 0.2


@pytest.mark.parametrize("name", ROBOTS)
def test_compensation_keeps_the_nominal_controllers_branch(name):
    model = load_model(name)
    cell = make_cell(model, np.random.default_rng(3), PRESETS["default"])
    calibrated = replace(cell.truth, measurement_to_base=None)
    nominal = replace(model, targets=cell.nominal.targets)
    _, tool = tcp_transform(calibrated)
    program = _program(cell.nominal, default_cube(cell.nominal), IsoSettings())
    cube = CartesianTargets(program.labels, np.array([program.target(k) for k in range(5)]), False)
    res = compensate(calibrated, nominal, cube, q_ref=program.q[0])
    _one_branch(model.chain, res.q)
    assert (br.flags(model.chain, res.q) == br.flags(model.chain, res.q_nominal)).all()
    assert np.abs(res.q - res.q_nominal).max() < MAX_CORRECTION
    # 200 random reachable targets of one branch (the first's), each from the previous: one branch throughout
    q = random_poses(cell, 4000, np.random.default_rng(4))
    q = q[min_singular_values(model.chain, q) > 0.05]  # away from singularities, where compensation is refused
    margin = np.radians(2.0)  # and from the joint limits, which the calibrated commands may need to pass
    q = q[np.all((q > model.chain.lower + margin) & (q < model.chain.upper - margin), axis=1)]
    first = br.flags(model.chain, q[:1])[0]
    q = q[(br.flags(model.chain, q) == first).all(axis=1)][:200]
    assert len(q) == 200
    poses = fk(nominal.chain, q) @ tool
    res = compensate(calibrated, nominal, CartesianTargets([f"R{k}" for k in range(len(q))], poses, False),
                     q_ref=q[0])
    assert (br.flags(model.chain, res.q) == first).all()
    assert np.abs(res.q - res.q_nominal).max() < MAX_CORRECTION


def test_compensation_refuses_a_target_off_the_given_branch():
    model = load_model("abb_irb120")
    cell = make_cell(model, np.random.default_rng(3), PRESETS["default"])
    calibrated, nominal = replace(cell.truth, measurement_to_base=None), replace(model, targets=cell.nominal.targets)
    _, tool = tcp_transform(calibrated)
    q = np.radians([[10, 20, 10, 30, 40, 50], [10, 20, 10, 30 + 180, -40, 50 + 180]])  # the second: wrist flipped
    targets = CartesianTargets(["A", "B"], fk(nominal.chain, q) @ tool, False, config=br.flags(model.chain, q))
    res = compensate(calibrated, nominal, targets)  # each on its own given branch
    assert (br.flags(model.chain, res.q) == br.flags(model.chain, q)).all()
    with pytest.raises(ReachError, match="target 'A'"):  # the wrist-flipped pose is not A's pose on A's branch
        compensate(calibrated, nominal, CartesianTargets(["A"], fk(nominal.chain, q[1:]) @ tool, False,
                                                         config=br.flags(model.chain, q[:1])), max_correction=1e-3)


@pytest.mark.parametrize("name", ["ur5", "aubo_i5", "abb_irb120"])
def test_flag_quantities_against_the_joint_axes_of_fk(name):
    # independent: each joint's axis from the flange's motion when that joint alone turns (central differences
    # of fk): direction = the angular velocity, point = the flange position + z x v (the axis point nearest it)
    chain = load_model(name).chain
    q = np.random.default_rng(3).uniform(-2.5, 2.5, (5, 6))
    quantities = br._flag_quantities(chain)
    h = 1e-6
    for qk in q:
        T = fk(chain, qk)
        o, z = [], []
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            dT = (fk(chain, qk + dq) - fk(chain, qk - dq)) / (2 * h)
            W = dT[:3, :3] @ T[:3, :3].T
            zi = np.array([W[2, 1], W[0, 2], W[1, 0]])
            o.append(T[:3, 3] + np.cross(zi, dT[:3, 3]))
            z.append(zi)

        def closest(p1, d1, p2, d2):
            w = p1 - p2
            a, b, c, d, e = d1 @ d1, d1 @ d2, d2 @ d2, d1 @ w, d2 @ w
            return p1 + (b * e - c * d) / (a * c - b * b) * d1

        c, e = closest(o[4], z[4], o[5], z[5]), closest(o[3], z[3], o[4], z[4])
        expected = [np.cross(z[0], z[1]) @ (c - o[0]), np.cross(o[2] - o[1], e - o[2]) @ z[1],
                    np.cross(z[3], z[5]) @ z[4]]
        np.testing.assert_allclose(quantities(qk[None])[0], expected, atol=1e-7)
        np.testing.assert_allclose(quantities(np.vstack([qk, qk]))[1], expected, atol=1e-7)  # the batched call


def test_flags_of_no_configuration_and_from_threads():
    # sweep 10: the in-place buffer of one configuration's flags was shared by threads (9 wrong of 4000 under 4
    # threads), and no configuration at all raised a reshape error
    from concurrent.futures import ThreadPoolExecutor

    chain = load_model("ur5").chain
    assert br.flags(chain, np.zeros((0, 6))).shape == (0, 3)
    q = np.random.default_rng(1).uniform(-3, 3, (2000, 6))
    with ThreadPoolExecutor(4) as pool:
        one_by_one = list(pool.map(lambda row: br.flags(chain, row[None])[0], q))
    assert np.array_equal(np.array(one_by_one), br.flags(chain, q))


def test_branch_flags_are_refused_for_an_arm_that_has_none():
    # sweep 11: --config 1,1,1 on TIAGo's 8-joint chain was taken (no flags: every solution on the branch), and
    # the first restart that reached the target replaced the one nearest the reference (P1's torso 81 -> 245 mm)
    from calib.errors import InputError
    from calib.iso.program import make_program

    model = load_model("ur5")
    five = replace(model, chain=replace(model.chain, joints=model.chain.joints[:5]))
    with pytest.raises(InputError, match="--config: ur5 is not a 6-axis arm of revolute joints"):
        br.parse_flags("+1,+1,+1", "--config", five.chain)
    assert br.parse_flags("+1,-1,+1", "--config", model.chain) == (1, -1, 1)
    with pytest.raises(InputError, match="branch: ur5 is not a 6-axis arm"):
        make_program(five, np.array([0.3, 0.0, 0.3]), 0.1, branch=(1, 1, 1))
    targets = CartesianTargets(["A"], fk(five.chain, np.zeros((1, 5))), True)
    with pytest.raises(InputError, match="branch: ur5 is not a 6-axis arm"):
        compensate(five, five, targets, branch=(1, 1, 1))


def test_every_branch_reachable_within_the_limits_is_found():
    """sweep 15C: random seeds alone left branches of small basin unfound (AUBO-i5: 7 of 56 on 10 poses, 6 poses
    incomplete): every flag triple that solve_ik reaches on that branch is among solve_ik_branches' solutions."""
    chain = load_model("aubo_i5").chain
    rng = np.random.default_rng(3)
    lo, hi = np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi)
    triples = [(a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)]
    for q in rng.uniform(lo, hi, (4, 6)):
        T = fk(chain, q)
        found = {br.branch(chain, s.q).flags for s in solve_ik_branches(chain, T, q)}
        reachable = set()
        for f in triples:
            try:
                r = solve_ik(chain, T, q, branch=f, raise_on_failure=False)
            except ReachError:
                continue
            if r.success and np.allclose(fk(chain, r.q), T, atol=1e-8):
                reachable.add(br.branch(chain, r.q).flags)
        assert reachable <= found, (np.round(q, 3), reachable - found)
