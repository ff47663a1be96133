"""Inverse kinematics: round trips through fk on the built-in arms, tools, perturbed parameters, limits, caching."""

from dataclasses import replace

import numpy as np
import pytest

from calib.errors import ReachError
from calib.frames import so3_log, transform_from_xyz_rpy
from calib.robots import ik
from calib.robots.chain import parameter_values, with_parameters
from calib.robots.branches import flags
from calib.robots.ik import solve_ik, solve_ik_batch, solve_ik_many
from calib.robots.kinematics import fk
from calib.robots.model_file import load_model

ARMS = ("aubo_i5", "ur5", "abb_irb120")
TOOL = transform_from_xyz_rpy([0.03, -0.02, 0.15], [0.3, -0.2, 0.5])


def chain_of(name):
    return load_model(name).chain


def random_configurations(chain, n, seed, margin=0.3):
    """(n, dof) configurations uniform within the limits shrunk by ``margin`` rad (room for the seed noise)."""
    lo, hi = np.maximum(chain.lower, -np.pi) + margin, np.minimum(chain.upper, np.pi) - margin
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, chain.dof))


def noisy_seed(q, seed):
    return q + np.random.default_rng(seed).uniform(-0.2, 0.2, size=q.shape)


def pose_errors(T, target):
    """(position error m, rotation angle rad) between two poses (4, 4)."""
    return np.linalg.norm(T[:3, 3] - target[:3, 3]), np.linalg.norm(so3_log(target[:3, :3].T @ T[:3, :3]))


def assert_within_limits(chain, q):
    assert np.all(q >= chain.lower) and np.all(q <= chain.upper)


@pytest.mark.parametrize("name", ARMS)
def test_round_trip_recovers_pose_within_limits(name):
    chain = chain_of(name)
    for k, q in enumerate(random_configurations(chain, 5, seed=1)):
        target = fk(chain, q)
        res = solve_ik(chain, target, noisy_seed(q, k))
        assert res.success
        pos, rot = pose_errors(fk(chain, res.q), target)
        assert pos < 1e-9 and rot < 1e-9
        assert res.position_error_m == pytest.approx(pos, abs=1e-12)
        assert_within_limits(chain, res.q)


def test_large_initial_orientation_error_converges():
    chain = chain_of("aubo_i5")
    q = np.array([0.3, -0.4, 1.2, 0.5, -0.9, 0.7])
    seed = q + np.array([0.0, 0.0, 0.0, 0.0, 0.2, -2.8])  # flange turned by about 2.8 rad
    assert pose_errors(fk(chain, seed), fk(chain, q))[1] > 2.7
    res = solve_ik(chain, fk(chain, q), seed, restarts=0)
    assert res.success and res.rotation_error_rad < 1e-9


def test_position_only_reaches_position_from_nearby_seed():
    chain = chain_of("aubo_i5")
    q = random_configurations(chain, 1, seed=2)[0]
    target = fk(chain, q) @ transform_from_xyz_rpy([0, 0, 0], [0.4, 0.0, 0.0])  # flange turned 0.4 rad in place
    res = solve_ik(chain, target, noisy_seed(q, 0), position_only=True)
    assert res.success
    assert np.linalg.norm(fk(chain, res.q)[:3, 3] - target[:3, 3]) < 1e-9
    assert res.rotation_error_rad > 1e-3  # reported, not constrained
    assert_within_limits(chain, res.q)


@pytest.mark.parametrize("name", ["aubo_i5", "abb_irb120"])
def test_tool_transform(name):
    chain = chain_of(name)
    q = random_configurations(chain, 1, seed=3)[0]
    target = fk(chain, q) @ TOOL
    res = solve_ik(chain, target, noisy_seed(q, 1), tool=TOOL)
    pos, rot = pose_errors(fk(chain, res.q) @ TOOL, target)
    assert res.success and pos < 1e-9 and rot < 1e-9


def test_perturbed_parameters_solve_the_perturbed_model():
    chain = chain_of("aubo_i5")
    p = parameter_values(chain) + np.random.default_rng(4).normal(0.0, 1e-3, len(parameter_values(chain)))
    q = random_configurations(chain, 1, seed=4)[0]
    target = fk(chain, q, p) @ TOOL
    res = solve_ik(chain, target, noisy_seed(q, 2), tool=TOOL, params=p)
    pos, rot = pose_errors(fk(chain, res.q, p) @ TOOL, target)
    assert res.success and pos < 1e-9 and rot < 1e-9
    assert pose_errors(fk(chain, res.q) @ TOOL, target)[0] > 1e-4  # the nominal model misses it


def test_unreachable_pose_raises_naming_the_label():
    chain = chain_of("aubo_i5")
    target = fk(chain, np.zeros(chain.dof))
    target[:3, 3] += [2.0, 0.0, 0.0]
    with pytest.raises(ReachError, match="cube P3"):
        solve_ik(chain, target, np.zeros(chain.dof), label="cube P3", restarts=2)


def test_pose_reachable_only_outside_limits_raises():
    aubo = chain_of("aubo_i5")
    q0 = np.array([0.3, -0.4, 1.2, 0.5, -0.9, 0.7])
    boxed = replace(aubo, joints=tuple(replace(j, lower=v - 0.3, upper=v + 0.3) for j, v in zip(aubo.joints, q0)))
    outside = q0 + np.array([0.0, 0.6, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ReachError, match="^outside: aubo_i5 cannot reach the pose within its joint limits"):
        solve_ik(boxed, fk(aubo, outside), q0, label="outside")
    best = solve_ik(boxed, fk(aubo, outside), q0, raise_on_failure=False)
    assert not best.success and best.position_error_m > 1e-3
    assert_within_limits(boxed, best.q)


def test_restarts_recover_from_a_seed_that_fails():
    chain = chain_of("aubo_i5")
    q = np.array([1.959, -2.556, 1.259, -1.777, 1.99, 0.227])
    far = np.array([-1.218, -0.47, -2.868, -2.284, 1.037, 0.895])  # the solver stalls at the limits from here
    with pytest.raises(ReachError):
        solve_ik(chain, fk(chain, q), far, restarts=0)
    res = solve_ik(chain, fk(chain, q), far)
    assert res.success
    assert_within_limits(chain, res.q)


def test_many_follows_a_smooth_path_and_labels_failures():
    chain = chain_of("ur5")
    path = np.linspace([0.1, -1.2, 1.3, -0.5, 1.4, 0.2], [0.6, -0.9, 1.0, -0.2, 1.1, 0.5], 6)
    results = solve_ik_many(chain, fk(chain, path), path[0] + 0.05)
    assert np.allclose([r.q for r in results], path, atol=1e-8)
    targets = fk(chain, path[:2])
    targets[1, :3, 3] += [3.0, 0.0, 0.0]
    with pytest.raises(ReachError, match="P2"):
        solve_ik_many(chain, targets, path[0], labels=["P1", "P2"], restarts=1)


@pytest.mark.parametrize("position_only", [False, True])
def test_batch_gives_what_one_by_one_gives(position_only):
    """The batched local solves (one mapped evaluation per step) against solve_ik target by target: the same
    joints, near seeds and far ones (those go the one-by-one way), each on its required branch, with a tool and
    perturbed parameters; an unreachable target is named as solve_ik names it."""
    chain = chain_of("ur5")
    q = random_configurations(chain, 12, seed=4)
    params = parameter_values(chain) + np.random.default_rng(5).normal(0, 1e-3, len(parameter_values(chain)))
    targets = fk(chain, q, params) @ TOOL
    seeds = q + np.random.default_rng(6).normal(0, 0.01, q.shape)
    seeds[[2, 7]] = q[[2, 7]] + 1.5  # far: not solved locally
    branches = [tuple(int(v) for v in f) for f in flags(chain, q)]
    options = dict(tool=TOOL, params=params, position_only=position_only)
    batch = solve_ik_batch(chain, targets, seeds, branches=branches, **options)
    alone = [solve_ik(chain, targets[k], seeds[k], branch=branches[k], **options) for k in range(len(q))]
    assert all(r.success for r in batch)
    np.testing.assert_allclose([r.q for r in batch], [r.q for r in alone], atol=1e-12)
    np.testing.assert_allclose([r.position_error_m for r in batch], [r.position_error_m for r in alone], atol=1e-12)
    if not position_only:
        np.testing.assert_allclose([r.q for r in batch], q, atol=1e-8)
    assert solve_ik_batch(chain, targets[:0], seeds[:0]) == []
    targets[3, :3, 3] += [3.0, 0.0, 0.0]
    with pytest.raises(ReachError, match="far one"):
        solve_ik_batch(chain, targets, seeds, labels=[f"target {k}" if k != 3 else "far one" for k in range(12)],
                       restarts=1, **options)


@pytest.mark.parametrize("name", ARMS)
def test_buffered_evaluation_equals_the_casadi_call(name):
    """The in-place evaluation (column-major inputs, dense outputs) against CasADi's own call, on chains whose
    Jacobian has structural zeros (UR5's parallel axes) and with a tool and perturbed parameters."""
    chain = chain_of(name)
    fns = ik._pose_functions(chain)
    p = parameter_values(chain) + 1e-3
    q = random_configurations(chain, 1, seed=9)[0]
    target = fk(chain, q + 0.2) @ TOOL
    direct = [m.full() for m in fns.linearised(q, p, TOOL, target)]
    e, J, errors = ik._Evaluation(fns, p, TOOL, target)(q)
    np.testing.assert_array_equal(e, direct[0].ravel())
    np.testing.assert_array_equal(J, direct[1])
    np.testing.assert_array_equal(errors, direct[2].ravel())


def test_pose_functions_built_once_per_chain(monkeypatch):
    built = []

    def counting_builder(chain):
        built.append(chain.name)
        return build(chain)

    build = ik._build_pose_functions
    monkeypatch.setattr(ik, "_build_pose_functions", counting_builder)
    ik._pose_functions.cache_clear()
    aubo, ur5 = chain_of("aubo_i5"), chain_of("ur5")
    p = parameter_values(aubo) * 1.001
    for k, q in enumerate(random_configurations(aubo, 3, seed=5)):
        solve_ik(aubo, fk(aubo, q), noisy_seed(q, k))
        solve_ik(aubo, fk(aubo, q) @ TOOL, noisy_seed(q, k), tool=TOOL, position_only=True)
        solve_ik(aubo, fk(aubo, q, p), noisy_seed(q, k), params=p)
    assert built == ["aubo_i5"]
    solve_ik(ur5, fk(ur5, np.full(6, 0.3)), np.full(6, 0.4))
    assert built == ["aubo_i5", "ur5"]


def test_a_solution_on_a_joint_limit_is_reached():
    # sweep 9: a calibrated model's pose reached with joint 6 exactly at its limit, from the nominal model's
    # solution: the Newton step overshot the limit, bounded least squares stalled at 6e-9 m (tolerance 1e-10)
    # on the limit, and the restarts found other branches; the stalled end point is now polished (2 of 10 before)
    chain = chain_of("aubo_i5")
    rng = np.random.default_rng(1)
    solved = []
    for _ in range(20):
        params = parameter_values(chain) + rng.normal(0, 3e-4, len(parameter_values(chain)))
        q = np.radians([10, 30, 40, 20, 50, 0.0]) + rng.uniform(-0.3, 0.3, 6)
        q[5] = chain.lower[5]
        target = fk(chain, q, params) @ TOOL
        seed = solve_ik(chain, target, q, tool=TOOL, raise_on_failure=False)  # what the nominal controller does
        if seed.success and np.abs(seed.q - q).max() < np.radians(1):
            r = solve_ik(chain, target, seed.q, tool=TOOL, params=params, raise_on_failure=False, restarts=0)
            solved.append(r.success and np.allclose(r.q, q, atol=1e-7))
    assert len(solved) == 10 and all(solved)


def test_a_pose_a_four_joint_arm_cannot_hold_says_why():
    # sweep 13B: a calibrated SCARA's pose targets were "cannot reach the pose within its joint limits" (0.001 mm,
    # 0.04 deg off): 4 joints cannot hold an arbitrary orientation; a position-only failure quoted a rotation error
    from calib.robots.chain import PRISMATIC, Chain, Joint

    deg = np.pi / 180
    scara = Chain("scara", "mdh", (
        Joint("j1", alpha=0.0, a=0.0, d=0.4, lower=-160 * deg, upper=160 * deg),
        Joint("j2", alpha=0.0, a=0.4, d=0.0, lower=-145 * deg, upper=145 * deg),
        Joint("j3", kind=PRISMATIC, alpha=np.pi, a=0.25, d=0.0, lower=0.0, upper=0.2),
        Joint("j4", alpha=0.0, a=0.0, d=0.05, lower=-2 * np.pi, upper=2 * np.pi)))
    tilted = transform_from_xyz_rpy(np.array([0.4, 0.0, 0.25]), np.array([np.pi, 0.01, 0.0]))
    with pytest.raises(ReachError, match="4 joints hold 4 of a pose's 6 coordinates: only the orientations"):
        solve_ik(scara, tilted, np.zeros(4), restarts=2)
    far = transform_from_xyz_rpy(np.array([3.0, 0.0, 0.25]), np.zeros(3))
    with pytest.raises(ReachError) as info:
        solve_ik(scara, far, np.zeros(4), position_only=True, restarts=2)
    assert "rotation" not in str(info.value) and "coordinates" not in str(info.value)
    with pytest.raises(ReachError) as info:  # out of reach, at an orientation it could hold: the position fails
        solve_ik(scara, transform_from_xyz_rpy(np.array([3.0, 0.0, 0.25]), np.array([np.pi, 0.0, 0.0])),
                 np.zeros(4), restarts=2)
    assert "coordinates" not in str(info.value)


@pytest.mark.parametrize("name", ARMS)
def test_the_batched_restarts_end_at_solutions_or_at_local_minima_within_the_limits(name):
    """_lm_batch's states mean what they say: 1 within tolerance (fk reproduces the target), -1 above it where
    no descent within the limits is left (the projected gradient ~0 against the residual's size), and every
    end point within the limits; on an unreachable target (2 reaches away) no seed ends within tolerance."""
    chain = chain_of(name)
    problem = ik._Problem(chain, fk(chain, random_configurations(chain, 1, 11)[0]), None, None, False,
                          1e-10, 1e-10, 100)
    seeds = ik._restart_seeds(chain, np.zeros(chain.dof), 64)
    for target in (problem.target, transform_from_xyz_rpy([2 * chain.reach, 0, 0], [0, 0, 0])):
        q, state, used = ik._lm_batch(problem.fns, seeds, problem.bounds, problem.params, np.eye(4), target, 6,
                                      1e-10, 1e-10)
        assert np.all((q >= chain.lower) & (q <= chain.upper)) and np.all(used <= ik.LM_ITERATIONS + 1)
        solved = state == 1
        if target is problem.target:
            assert solved.sum() >= 8
            assert np.allclose(fk(chain, q[solved]), target, atol=1e-9)
        else:
            assert not solved.any()
        evaluation = ik._Evaluation(problem.fns, problem.params, np.eye(4), target)
        for k in np.flatnonzero(state == -1):
            e, J, _ = evaluation(q[k])
            g = J.T @ e
            g[((q[k] <= chain.lower) & (g > 0)) | ((q[k] >= chain.upper) & (g < 0))] = 0.0  # held on a limit
            assert np.linalg.norm(g) <= 1e-3 * np.linalg.norm(J) * np.linalg.norm(e), (k, np.linalg.norm(g))


@pytest.mark.parametrize("name", ARMS)
def test_a_target_beyond_what_the_links_span_is_refused_without_a_search(name):
    """The sum of the link lengths and the tool's offset bounds the TCP's distance from the base (every one of
    10 000 random configurations within it, perturbed parameters too); a target beyond it is refused at once."""
    chain = chain_of(name)
    p = parameter_values(chain) * (1 + 0.01 * np.random.default_rng(2).standard_normal(len(parameter_values(chain))))
    q = np.random.default_rng(1).uniform(np.maximum(chain.lower, -np.pi), np.minimum(chain.upper, np.pi),
                                         (10_000, chain.dof))
    span = with_parameters(chain, p).reach + np.linalg.norm(TOOL[:3, 3])
    assert np.linalg.norm((fk(chain, q, p) @ TOOL)[:, :3, 3], axis=1).max() <= span
    far = transform_from_xyz_rpy([0.0, 1.01 * span, 0.0], [0, 0, 0])
    with pytest.raises(ReachError, match=rf"^FAR: {name} cannot reach it: [0-9.]+ mm from the base, beyond the"):
        solve_ik(chain, far, np.zeros(chain.dof), tool=TOOL, params=p, label="FAR")
    best = solve_ik(chain, far, np.zeros(chain.dof), tool=TOOL, params=p, raise_on_failure=False)
    assert not best.success and best.iterations <= 100  # the first seed's attempt alone


def test_a_slide_whose_zero_offset_or_travel_the_reach_bound_lacks_is_never_called_beyond_reach():
    """sweep 23A: Chain.reach is no bound with a prismatic joint (its zero offset, a travel without limits), so
    the at-once refusal is for revolute chains only: a rail's reachable target beyond chain.reach is not refused."""
    from calib.robots.chain import PRISMATIC, Chain, Joint

    arm = (Joint("j1", axis=(0, 0, 1), lower=-3, upper=3),
           Joint("j2", origin=(0.4, 0, 0, 0, 0, 0), axis=(0, 0, 1), lower=-3, upper=3))
    for rail in (Joint("rail", kind=PRISMATIC, lower=0.0, upper=1.0, axis=(1, 0, 0), offset=0.05),
                 Joint("rail", kind=PRISMATIC, axis=(1, 0, 0))):
        chain = Chain("rail", "urdf", (rail, *arm), flange=(0.3, 0, 0, 0, 0, 0))
        T = fk(chain, np.array([1.0, 0.1, 0.3]))
        assert np.linalg.norm(T[:3, 3]) > chain.reach
        assert ik._beyond_reach(chain, parameter_values(chain), None, T) is None
        assert solve_ik(chain, T, np.array([0.5, -2.0, -2.0]), position_only=True).success


def test_a_pose_the_batched_restarts_miss_is_still_found_from_the_seeds_themselves():
    """sweep 23A: the LM's basins are not the bounded solver's: a reachable pose of an AUBO-i5 with a 0.25 / 0.1 /
    0.6 m tool, reached by the seed-by-seed solver, ended every batched seed at a local minimum (35 mm); when
    none reaches it, the seeds whose end points came nearest go to the bounded solver from their start."""
    chain = chain_of("aubo_i5")
    target = np.array([[0.058347075898982685, 0.28275381898470436, 0.9574162608727737, 0.016876538704179267],
                       [-0.8658887649876926, 0.49162460919844686, -0.09242234739803404, 0.5854224991640464],
                       [-0.49682216677814084, -0.8236234099878653, 0.27351821350292876, -0.25877282860984024],
                       [0.0, 0.0, 0.0, 1.0]])
    tool = np.array([[0.3623577544766736, 0.0, 0.9320390859672263, 0.25], [0.0, 1.0, 0.0, 0.1],
                     [-0.9320390859672263, 0.0, 0.3623577544766736, 0.6], [0.0, 0.0, 0.0, 1.0]])
    q_ref = np.array([2.281180522367169, -2.582027610411253, -1.551966561104322, -1.446867111356151,
                      -2.815272234827201, 1.1476403912931792])
    r = solve_ik(chain, target, q_ref, tool=tool)
    assert r.success and np.allclose(fk(chain, r.q) @ tool, target, atol=1e-8)


def test_a_pose_missed_with_no_joint_on_a_limit_does_not_blame_the_limits():
    """Sweep 25C: a pose missed at a singularity or just out of the workspace was 'cannot reach ... within its
    joint limits' with no limit involved; the message says which joints the best attempt pressed on a limit."""
    ur5 = chain_of("ur5")
    target = fk(ur5, np.zeros(6))
    target[:3, 3] = [0.95, 0.0, 0.1]  # a hair beyond the stretched arm, the limits +-360 deg far away
    with pytest.raises(ReachError, match=r"cannot reach the position \(no joint on a limit at the best attempt"):
        solve_ik(ur5, target, np.zeros(6), position_only=True, label="edge")
