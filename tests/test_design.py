"""Pose selection: candidates honour their tests, the rank updates equal direct computations, the
algorithms are ordered as theory says (random <= greedy <= exchange <= relaxation bound), and results are
deterministic."""

import math
from dataclasses import replace

import numpy as np
import pytest

from calib.errors import InputError
from calib.workflows.design import design_space, load_design_cell
from calib.robots.kinematics import fk
from identification import candidates as cz
from identification import design as dz
from identification.identifiability import analyse
from identification.observability import CRITERIA, criteria

N_CAND, N = 300, 10


@pytest.fixture(scope="module")
def cell():
    return load_design_cell("aubo_i5")


@pytest.fixture(scope="module")
def space(cell):
    lo, hi = cz.joint_box(cell.model.chain)
    task = np.random.default_rng(5).uniform(lo, hi, size=(40, cell.model.chain.dof))
    return design_space(cell, "geometric", cz.Workspace(), N_CAND, 0, task)


@pytest.fixture(scope="module")
def blocks(space):
    return space.blocks


def direct_utility(blocks, idx, criterion, ridge=0.0):
    return dz.utility(blocks.information(idx) + ridge * np.eye(blocks.p), blocks, criterion)


# ------------------------------------------------------------------------------------------------ candidates

def test_candidates_pass_every_test_and_are_deterministic(cell, space):
    ws = cz.Workspace()
    q, _ = cz.candidate_poses(cell.model, ws, N_CAND, 0)
    assert np.array_equal(q, space.q)
    lo, hi = cz.joint_box(cell.model.chain)
    assert np.all((q >= lo) & (q <= hi))
    # the cone by its definition: SMR axis (flange z) against the line of sight to the origin
    T_mf = cell.model.measurement_to_base @ fk(cell.model.chain, q)
    for t, v in enumerate(cell.model.targets.values()):
        p = T_mf[:, :3, :3] @ v[:3] + T_mf[:, :3, 3]
        assert np.allclose(p, space.xyz[:, t], atol=1e-9)
        cos = np.einsum("ni,ni->n", T_mf[:, :3, 2], -p) / np.linalg.norm(p, axis=1)
        assert np.all(np.degrees(np.arccos(np.clip(cos, -1, 1))) <= 30.0 + 1e-9)
        assert np.all(np.linalg.norm(p, axis=1) >= ws.min_distance)
    assert np.all(cz.min_singular_values(cell.model.chain, q) >= ws.min_singular)
    other, _ = cz.candidate_poses(cell.model, ws, N_CAND, 1)
    assert not np.array_equal(q, other)


def test_no_measurable_candidate_names_the_tests_that_alone_reject_poses(cell):
    # an impossible --min-singular: "the test rejecting most is 'cone'" was the message (sweep 5), the cone
    # counting poses the other tests reject too; now the poses each test alone turns away, the singularity among
    with pytest.raises(InputError, match=r"only 0 of 4096 candidate poses are measurable.*"
                                         r"'singularity' \(--min-singular\) [1-9]"):
        cz.candidate_poses(cell.model, cz.Workspace(min_singular=2.0), 10, 0, batch=4096, max_draws=4096)


def test_a_narrower_cone_rejects_more(cell):
    q = np.random.default_rng(0).uniform(*cz.joint_box(cell.model.chain), size=(3000, 6))
    wide = cz.measurable(cell.model, q, cz.Workspace(acceptance=math.radians(45)))["cone"]
    narrow = cz.measurable(cell.model, q, cz.Workspace(acceptance=math.radians(15)))["cone"]
    assert np.all(wide[narrow]) and narrow.sum() < wide.sum()


def test_flange_jacobian_matches_finite_differences(cell):
    chain = cell.model.chain
    q = np.random.default_rng(1).uniform(-2, 2, size=(4, chain.dof))
    J = cz.flange_jacobians(chain, q)
    h = 1e-6
    for k in range(chain.dof):
        dq = np.zeros(chain.dof)
        dq[k] = h
        Tp, Tm = fk(chain, q + dq), fk(chain, q - dq)
        assert np.allclose((Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h), J[:, :3, k], atol=1e-7)
        W = np.einsum("nij,nkj->nik", (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h), fk(chain, q)[:, :3, :3])
        assert np.allclose(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], 1), J[:, 3:, k], atol=1e-7)


def test_identifiability_from_the_triangular_factor_equals_that_of_the_jacobian(space):
    # design_space analyses R of J = QR instead of J: the same subset
    J = space.blocks.J.reshape(-1, space.blocks.p)
    R = np.linalg.qr(J, mode="r")
    ones, free = np.ones(J.shape[1]), np.ones(J.shape[1], bool)
    always = ~space.blocks.keep
    assert np.array_equal(analyse(J, ones, [str(i) for i in range(J.shape[1])], free, always).estimated,
                          analyse(R, ones, [str(i) for i in range(J.shape[1])], free, always).estimated)


# ------------------------------------------------------------------------------------------------ updates

@pytest.mark.parametrize("criterion", ["D", "A", "I"])
def test_block_updates_equal_the_direct_computation(blocks, criterion):
    # removals are well conditioned once the design sees every parameter (as in an exchange), not before
    ridge = dz._ridge(blocks)
    start = list(range(100, 112))
    st = dz._Sequential(blocks, criterion, start + [3, 17, 40], ridge)
    for j, s in ((8, 1), (50, 1), (17, -1), (91, 1), (3, -1)):
        st.move(j, s)
    assert sorted(st.order) == [8, 40, 50, 91] + start
    M = blocks.information(st.order) + ridge * np.eye(blocks.p)
    assert st.P == pytest.approx(np.linalg.inv(M), rel=1e-8, abs=1e-12 * np.abs(st.P).max())
    J = blocks.J
    assert np.moveaxis(st.B, 2, 0) == pytest.approx(np.einsum("nrp,pq,nsq->nrs", J, np.linalg.inv(M), J),
                                                    rel=1e-7, abs=1e-9)
    u0 = direct_utility(blocks, st.order, criterion, ridge)
    idx = np.array([0, 1, 2, 60, 299])
    added = [direct_utility(blocks, st.order + [i], criterion, ridge) - u0 for i in idx]
    assert st.gains(idx, 1) == pytest.approx(added, rel=1e-7, abs=1e-12)
    removed = [direct_utility(blocks, [k for k in st.order if k != j], criterion, ridge) - u0 for j in st.order]
    assert st.gains(np.array(st.order), -1) == pytest.approx(removed, rel=1e-6, abs=1e-12)
    short = np.array([1, 5, 77])
    D = sorted(st.order)
    pairs = [[direct_utility(blocks, [k for k in D if k != j] + [i], criterion, ridge) - u0 for i in short] for j in D]
    assert st.swap_gains(short) == pytest.approx(np.array(pairs), rel=1e-6, abs=1e-12)


def test_task_factor_reproduces_the_task_weight(space):
    F = dz.task_factor(space.J_task)
    assert F @ F.T == pytest.approx(space.J_task.T @ space.J_task / (len(space.J_task) / 3), rel=1e-9, abs=1e-20)
    M = space.blocks.information(np.arange(30))
    assert -dz.utility(M, space.blocks, "I") == pytest.approx(criteria(M, space.blocks.keep, 1, space.J_task)["I"])


@pytest.mark.parametrize("criterion", CRITERIA)
def test_criterion_values_match_the_observability_module(space, criterion):
    idx = np.arange(0, 200, 7)
    M, m = space.blocks.information(idx), len(idx) * space.blocks.J.shape[1]
    expected = criteria(M, space.blocks.keep, m, space.J_task)[criterion]
    u = dz.utility(M, space.blocks, criterion)
    assert dz.criterion_value(u, criterion, int(space.blocks.keep.sum()), m) == pytest.approx(expected, rel=1e-9)


# ------------------------------------------------------------------------------------------------ selection

@pytest.mark.parametrize("criterion", ["D", "A", "E", "I", "O2", "O4"])
def test_greedy_beats_random_and_exchange_keeps_or_improves(blocks, criterion):
    g = dz.greedy(blocks, N, criterion)
    assert len(set(g.index)) == N
    for seed in range(5):
        assert g.utility >= dz.random_design(blocks, N, criterion, seed).utility
    e = dz.exchange(blocks, g.index, criterion)
    assert len(set(e.index)) == N and e.utility >= g.utility - 1e-9 * abs(g.utility)
    assert e.utility == pytest.approx(direct_utility(blocks, e.index, criterion))


@pytest.mark.parametrize("criterion", ["D", "A", "E", "O2"])
@pytest.mark.parametrize("spare", [0, 3])
def test_no_pose_is_chosen_twice_when_few_candidates_are_left(blocks, criterion, spare):
    # sweep 8: with fewer unchosen candidates than the exchange's shortlist, poses already in the design were
    # offered again and chosen twice (40 poses from 80 candidates: 37 distinct), their copies counted as
    # information; 20 of 30 for O2 even failed as "singular"
    few = replace(blocks, J=blocks.J[:N + spare])
    for method in ("exchange", "relaxation") if criterion != "O2" else ("exchange",):  # O2: no relaxation
        sel = dz.select(few, N, criterion, method)
        assert len(set(sel.index.tolist())) == N, (method, sorted(sel.index))


def test_selection_is_deterministic(blocks):
    a, b = dz.select(blocks, N, "D", "exchange"), dz.select(blocks, N, "D", "exchange")
    assert np.array_equal(a.index, b.index)
    r1, r2 = dz.select(blocks, N, "D", "random", seed=3), dz.select(blocks, N, "D", "random", seed=3)
    assert np.array_equal(r1.index, r2.index)


@pytest.mark.parametrize("criterion", ["D", "A", "E", "I"])
def test_relaxation_bounds_every_design(blocks, criterion):
    if criterion == "I":  # a task weight of rank 4 (its largest directions) keeps the solve short
        blocks = replace(blocks, task=blocks.task[:, -4:])
    k = 80
    sub = np.arange(k)
    w = dz.relax(blocks, N, criterion, sub)
    assert w.sum() == pytest.approx(N, rel=1e-6) and np.all(w[k:] == 0) and w.max() <= 1.0
    bound = dz.upper_bound(blocks, w, N, criterion)
    relaxed = dz.utility(blocks.weighted_information(w), blocks, criterion)
    ex = dz.exchange(blocks, dz.greedy(blocks, N, criterion).index, criterion)
    assert bound >= relaxed - 1e-6 * abs(relaxed)
    assert bound >= ex.utility
    # on its own subset, the relaxation is an upper bound of what the designs drawn from it reach
    sub_blocks = replace(blocks, J=blocks.J[sub])
    sub_ex = dz.exchange(sub_blocks, dz.greedy(sub_blocks, N, criterion).index, criterion)
    assert relaxed >= sub_ex.utility - 1e-6 * abs(sub_ex.utility)


def test_relaxation_method_rounds_within_its_bound(blocks):
    sel = dz.relaxation(blocks, N, "D", prescreen=60)
    assert len(set(sel.index)) == N and sel.bound >= sel.utility
    assert sel.utility >= dz.greedy(blocks, N, "D").utility - 1e-9


@pytest.fixture(scope="module")
def full_relaxation(blocks):
    """The D relaxation's value solved on every candidate at once."""
    return dz.utility(blocks.weighted_information(dz.relax(blocks, N, "D")), blocks, "D")


def test_relaxation_rounds_reach_the_relaxation_on_every_candidate(blocks, full_relaxation):
    # column generation from 40 candidates against one solve on all 300: its certified bound is above the
    # full relaxation's value (a bound) and within the stopping gap of it (the rounds found its support)
    p, full = int(blocks.keep.sum()), full_relaxation
    sel = dz.relaxation(blocks, N, "D", prescreen=40)
    assert full <= sel.bound + 1e-6 * abs(full)
    assert math.exp((sel.bound - full) / p) - 1 <= 2 * dz.RELAX_GAP
    assert sel.weights[sel.weights > 0].size < blocks.n  # it never needed every candidate


def test_multiplicative_weights_are_feasible_and_near_the_relaxation(blocks, full_relaxation):
    w = dz.multiplicative(blocks, N, "D")
    assert w.sum() == pytest.approx(N, rel=1e-9) and w.min() >= 0 and w.max() <= 1 + 1e-12
    p, full = int(blocks.keep.sum()), full_relaxation
    mult = dz.utility(blocks.weighted_information(w), blocks, "D")
    assert full >= mult - 1e-6 * abs(full)  # the relaxation's optimum is the best any weights reach
    assert math.exp((mult - full) / p) > 0.97
    assert dz.upper_bound(blocks, w, N, "D") >= full - 1e-6 * abs(full)
    # for a trace criterion its weights certify a bound every design respects
    wi = dz.multiplicative(blocks, N, "I")
    assert wi.sum() == pytest.approx(N, rel=1e-9) and wi.max() <= 1 + 1e-12
    bound = dz.upper_bound(blocks, wi, N, "I")
    assert all(bound >= dz.select(blocks, N, "I", m).utility for m in ("greedy", "exchange", "random"))
    with pytest.raises(ValueError, match="log-det or trace"):
        dz.multiplicative(blocks, N, "E")


def test_weighted_information_is_the_weighted_sum_of_blocks(blocks):
    w = np.zeros(blocks.n)
    w[[3, 8, 200]] = [0.5, 1.0, 0.25]
    J = blocks.J
    expected = 0.5 * J[3].T @ J[3] + J[8].T @ J[8] + 0.25 * J[200].T @ J[200]
    assert blocks.weighted_information(w) == pytest.approx(expected, rel=1e-12, abs=1e-12 * np.abs(expected).max())


def test_exchange_method_is_near_the_relaxation_bound_and_stays_in_its_pool(blocks):
    # 50 poses (at 10 the relaxation spreads weight no 10 poses can match: every method is ~25 % below it)
    p, n = int(blocks.keep.sum()), 50
    bound = dz.relaxation(blocks, n, "D").bound
    sel = dz.select(blocks, n, "D", "exchange")
    assert len(set(sel.index)) == n and sel.utility <= bound
    assert math.exp((sel.utility - bound) / p) >= 0.98
    pool = np.arange(0, blocks.n, 2)
    start = pool[:N]
    ex = dz.exchange(blocks, start, "D", pool=pool)
    assert np.all(np.isin(ex.index, pool)) and ex.utility >= direct_utility(blocks, start, "D") - 1e-9
    assert ex.utility == pytest.approx(direct_utility(blocks, ex.index, "D"))
    with pytest.raises(ValueError, match="pool"):
        dz.exchange(blocks, [1] + list(start[1:]), "D", pool=pool)


def test_upper_bound_at_the_full_candidate_set_is_valid_for_every_design(blocks):
    w = np.full(blocks.n, N / blocks.n)  # any weights give a valid bound
    bound = dz.upper_bound(blocks, w, N, "D")
    assert bound >= dz.exchange(blocks, dz.greedy(blocks, N, "D").index, "D").utility


def test_unknown_names_are_user_errors(blocks):
    with pytest.raises(InputError, match="criterion"):
        dz.greedy(blocks, N, "X")
    with pytest.raises(InputError, match="method"):
        dz.select(blocks, N, "D", "annealing")
    with pytest.raises(InputError, match="not concave"):
        dz.relax(blocks, N, "O2")


# ------------------------------------------------------------------------------------------------ travel

def test_travel_order_sorts_poses_on_a_line():
    q = np.zeros((9, 2))
    q[:, 0] = np.random.default_rng(0).permutation(np.arange(9.0)) + 1.0
    order = dz.travel_order(q)
    assert np.array_equal(q[order, 0], np.arange(1.0, 10.0))


def test_travel_order_is_a_permutation_shorter_than_the_given_order():
    q = np.random.default_rng(1).uniform(-3, 3, size=(40, 6))
    order = dz.travel_order(q)
    assert sorted(order) == list(range(40))
    D = np.max(np.abs(q[:, None] - q[None]), axis=2)
    length = lambda o: D[o[:-1], o[1:]].sum()  # noqa: E731
    assert length(order) < length(np.arange(40))


def test_exchange_on_the_task_variance_improves_on_greedy(blocks):
    # sweep 10: the stop was rtol * max(|utility|, 1): I's utility is in m^2 (1e-10), so no exchange ever
    # counted and the design stayed greedy's (a single swap improved a small case by 24 %)
    g = dz.greedy(blocks, N, "I")
    e = dz.exchange(blocks, g.index, "I")
    assert e.utility > g.utility + 0.05 * abs(g.utility)  # measured: 14.5 % smaller task variance


def test_candidates_keep_the_arm_above_the_floor(cell, space):
    # sweep 10: only the targets were kept above the mounting plane: 9 of 20 default AUBO-i5 poses put the elbow
    # or wrist under it (down to -266 mm), no pose a table-mounted robot can take
    from calib.robots.kinematics import joint_axes

    floor = cz.Workspace().floor
    points = joint_axes(cell.model.chain, space.q)[0]
    assert (points[:, 2:, 2] > floor).all() and (fk(cell.model.chain, space.q)[:, 2, 3] > floor).all()


def test_every_candidate_test_names_its_option(cell):
    # review: a test without an entry would make the refusal's message a KeyError traceback
    q = np.random.default_rng(0).uniform(*cz.joint_box(cell.model.chain), size=(50, 6))
    assert set(cz.measurable(cell.model, q, cz.Workspace())) <= set(cz.TEST_OPTIONS)
