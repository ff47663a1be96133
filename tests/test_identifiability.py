"""Identifiability (identification/identifiability.py): known degeneracies, determinism, tolerance, correlations."""

from dataclasses import replace

import numpy as np
import pytest

from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses
from identification.identifiability import TIE, TOLERANCE, ZERO, _pivoted_qr_order, analyse, correlated_pairs
from identification.parameters import free_mask, parameter_set
from identification.problem import Data, Problem, State
from identification.solver import identify
from identification.start import initial_state


def _virtual(name="aubo_i5", n_poses=30, seed=0, one_configuration=False):
    """(problem, start state) of a virtual cell, the start registered in closed form."""
    model = load_model(name)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=0.0))
    q = random_poses(cell, 1 if one_configuration else n_poses, rng)
    if one_configuration:
        q = np.repeat(q, n_poses, axis=0)
    pose, tn, xyz = measure(cell, q, rng)
    chain = cell.nominal.chain
    tnames = list(cell.nominal.targets)
    ps = parameter_set(chain, cell.nominal.targets, 3)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    pb = Problem(chain, ps, Data.from_rows(q[pose], xyz, sigma, tn, tnames))
    return pb, initial_state(pb, State(ps.nominal.copy()))


def _analyse(pb, st, level, J=None):
    ps = pb.ps
    if J is None:
        _, J = pb.residuals_and_jacobian(st)
    return analyse(J, ps.scale, ps.names, free_mask(pb.chain, ps, level), ps.is_frame())


def _names(pb, ident):
    return {pb.ps.names[i]: reason for i, reason in ident.unidentifiable}


@pytest.mark.parametrize("name", ["aubo_i5", "ur5", "abb_irb120"])
@pytest.mark.parametrize("level", ["offsets", "geometric"])
def test_j1_theta_not_separable_from_base_rz(name, level):
    pb, st = _virtual(name)
    ident = _analyse(pb, st, level)
    un = _names(pb, ident)
    assert un["j1.theta"] == "not separable from base.rz"
    assert pb.ps.index("j1.theta") not in ident.estimated
    # the last joint's zero is absorbed by the targets
    assert un["j6.theta"].startswith("not separable from T")
    assert np.isfinite(ident.condition_number) and ident.condition_number < 1e4
    assert ident.tolerance == TOLERANCE
    if level == "geometric" and name == "aubo_i5":  # MDH: j1's constant placement is the base frame's
        assert un["j1.alpha"] == "not separable from base.rx"
        assert un["j1.d"] == "not separable from base.tz"
    # frames and targets are all estimated in a good design
    assert set(np.flatnonzero(pb.ps.is_frame())) <= set(ident.estimated)


def test_fit_fixes_unidentifiable_and_lists_them():
    pb, st = _virtual()
    mask = free_mask(pb.chain, pb.ps, "geometric")
    fit = identify(pb, st, mask)
    j = pb.ps.index("j1.theta")
    assert j not in fit.estimated and fit.state.x[j] == st.x[j]  # held at its current value
    assert len(fit.estimated) + len(fit.identifiability.unidentifiable) == mask.sum()
    assert fit.cov.shape == (len(fit.estimated),) * 2 and np.all(np.isfinite(fit.std))


def test_same_data_same_subset_under_row_permutation_and_duplication():
    pb, st = _virtual("ur5", seed=3)
    ps = pb.ps
    _, J = pb.residuals_and_jacobian(st)
    ref = _analyse(pb, st, "geometric", J)
    rng = np.random.default_rng(7)
    for _ in range(3):
        perm = rng.permutation(len(J))
        other = _analyse(pb, st, "geometric", J[perm])
        np.testing.assert_array_equal(other.estimated, ref.estimated)
        assert [i for i, _ in other.unidentifiable] == [i for i, _ in ref.unidentifiable]
        assert other.condition_number == pytest.approx(ref.condition_number, rel=1e-8)
    doubled = _analyse(pb, st, "geometric", np.vstack([J, J]))
    np.testing.assert_array_equal(doubled.estimated, ref.estimated)
    # the same through the whole pipeline: permuted measurement rows (closed-form start included)
    d = pb.data
    perm = rng.permutation(pb.m)
    pb2 = Problem(pb.chain, ps, Data(d.q[perm], d.xyz[perm], d.sigma[perm], d.target[perm]), pb.fun)
    st2 = initial_state(pb2, State(ps.nominal.copy()))
    np.testing.assert_array_equal(_analyse(pb2, st2, "geometric").estimated, ref.estimated)
    # and deterministic on a rerun
    again = _analyse(pb, st, "geometric", J.copy())
    np.testing.assert_array_equal(again.estimated, ref.estimated)
    assert again.unidentifiable == ref.unidentifiable


def test_duplicated_column_is_dropped_with_its_twin_as_reason():
    pb, st = _virtual()
    ps = pb.ps
    _, J = pb.residuals_and_jacobian(st)
    free = free_mask(pb.chain, ps, "geometric")
    ref = analyse(J, ps.scale, ps.names, free, ps.is_frame())
    for name in ("j3.a", "j2.theta", "j5.alpha"):
        k = ps.index(name)
        J2 = np.hstack([J, J[:, [k]]])
        names = list(ps.names) + [name + "_copy"]
        ident = analyse(J2, np.append(ps.scale, ps.scale[k]), names, np.append(free, True),
                        np.append(ps.is_frame(), False))
        assert list(ident.estimated) == list(ref.estimated)  # the original (earlier) wins the tie
        un = {names[i]: r for i, r in ident.unidentifiable}
        assert un[name + "_copy"] == f"not separable from {name}"
    # a kinematic copy of a frame column goes, the frame stays
    b = ps.index("base.tx")
    J3 = np.hstack([J, J[:, [b]]])
    ident = analyse(J3, np.append(ps.scale, ps.scale[b]), list(ps.names) + ["fake"], np.append(free, True),
                    np.append(ps.is_frame(), False))
    assert (len(ps.names), "not separable from base.tx") in ident.unidentifiable
    assert list(ident.estimated) == list(ref.estimated)


def test_one_configuration_is_low_rank():
    """Every pose at the same joint values: 9 distinct coordinates (3 targets) can fix at most 9 parameters."""
    pb, st = _virtual(n_poses=20, one_configuration=True)
    _, J = pb.residuals_and_jacobian(st)
    rank = np.linalg.matrix_rank(J * pb.ps.scale)
    assert rank == 9
    for level in ("registration", "geometric"):
        ident = _analyse(pb, st, level, J)
        assert len(ident.estimated) == rank
        assert all(i >= pb.ps.n_kin for i in ident.estimated)  # no kinematic parameter survives
        assert np.isfinite(ident.condition_number) and ident.condition_number < 1e3
    fit = identify(pb, st, free_mask(pb.chain, pb.ps, "geometric"))
    assert len(fit.estimated) == rank and np.all(np.isfinite(fit.std))


def test_tolerance_on_sine_of_angle():
    """A column at angle asin(eps) to the span of the others is dropped iff eps < tolerance."""
    rng = np.random.default_rng(0)
    A = np.linalg.qr(rng.normal(size=(50, 4)))[0]
    frame = A[:, :2]
    names = ["f1", "f2", "c1", "c2"]
    always = np.array([True, True, False, False])
    for eps, dropped in ((1e-6, True), (1e-4, False)):
        c1 = A[:, 0] + A[:, 2]
        c2 = (c1 / np.linalg.norm(c1)) * np.sqrt(1 - eps ** 2) + eps * A[:, 3]  # nearly parallel to c1
        J = np.column_stack([frame, c1, c2])
        ident = analyse(J, np.ones(4), names, np.ones(4, bool), always)
        assert (3 in [i for i, _ in ident.unidentifiable]) == dropped
        if dropped:
            assert ident.unidentifiable == [(3, "not separable from c1")]
    # a column with no effect at all
    J = np.column_stack([frame, A[:, 2], np.zeros(50)])
    ident = analyse(J, np.ones(4), names, np.ones(4, bool), always)
    assert ident.unidentifiable == [(3, "no effect on the measurements")]
    # columns not free are neither estimated nor listed
    ident = analyse(J, np.ones(4), names, np.array([True, True, True, False]), always)
    assert list(ident.estimated) == [0, 1, 2] and ident.unidentifiable == []


def test_condition_number_is_of_the_scaled_estimated_columns():
    pb, st = _virtual()
    _, J = pb.residuals_and_jacobian(st)
    ident = _analyse(pb, st, "geometric", J)
    s = np.linalg.svd((J * pb.ps.scale)[:, ident.estimated], compute_uv=False)
    assert ident.condition_number == pytest.approx(s[0] / s[-1], rel=1e-10)


def test_correlated_pairs():
    std = np.array([1.0, 2.0, 0.5, 3.0])
    corr = np.eye(4)
    corr[0, 1] = corr[1, 0] = 0.97
    corr[2, 3] = corr[3, 2] = -0.99
    corr[0, 2] = corr[2, 0] = 0.9
    cov = corr * np.outer(std, std)
    pairs = correlated_pairs(cov, ["a", "b", "c", "d"])
    assert [(a, b) for a, b, _ in pairs] == [("c", "d"), ("a", "b")]  # strongest first, 0.9 not listed
    assert pairs[0][2] == pytest.approx(-0.99) and pairs[1][2] == pytest.approx(0.97)
    assert correlated_pairs(cov, list("abcd"), limit=0.98) == [("c", "d", pytest.approx(-0.99))]


def test_no_forced_parameter():
    """Without frames or targets among the candidates (none forced) the analysis still works, on a tall J
    (reduced to its triangular factor) as on a short one."""
    rng = np.random.default_rng(3)
    J = rng.normal(size=(50, 4))
    J[:, 3] = J[:, 0] + J[:, 1]  # one redundant column
    for A in (J, J[:3]):
        ident = analyse(A, np.ones(4), ["a", "b", "c", "d"], np.ones(4, bool), np.zeros(4, bool))
        assert len(ident.estimated) == 3 if len(A) > 3 else len(ident.estimated) <= 3


@pytest.mark.parametrize("level", ["registration", "offsets", "geometric"])
def test_factor_of_the_free_columns_gives_the_analysis_of_the_whole_jacobian(level):
    # identification.solver.identifiability factors only the free columns (from the normal equations): the same subset,
    # reasons and condition number as the analysis of the whole Jacobian
    from identification.solver import identifiability

    pb, st = _virtual("ur5", n_poses=40, seed=2)
    free = free_mask(pb.chain, pb.ps, level)
    ours, whole = identifiability(pb, st, free), _analyse(pb, st, level)
    assert np.array_equal(ours.estimated, whole.estimated)
    assert [i for i, _ in ours.unidentifiable] == [i for i, _ in whole.unidentifiable]
    assert ours.condition_number == pytest.approx(whole.condition_number, rel=1e-8)
    R = pb.evaluate(st).gram_factor(pb.ps.scale, np.flatnonzero(free))
    Js = pb.residuals_and_jacobian(st)[1][:, free] * pb.ps.scale[free]
    assert R[:, free].T @ R[:, free] == pytest.approx(Js.T @ Js, rel=1e-9, abs=1e-9 * np.abs(Js.T @ Js).max())
    assert not R[:, ~free].any()


@pytest.mark.parametrize("level", ["offsets", "geometric"])
def test_one_target_near_the_last_axis_leaves_its_zero_to_the_target(tmp_path, level):
    # sweep 9: a single target 0.08 mm from joint 6's axis (its registered position): the Gram root's rounding,
    # 1e-8 of the largest column, made j6.theta's column (1e-4 of it, an exact copy of the target's x, y) look
    # independent: kept, condition 6e7 to 3e8, negative variances, a clean set failed; 9 of 12 seeds before
    import re

    from calib.measurements import load_set
    from calib.virtual_cell import simulate_set
    from calib.workflows.identify import calibrate

    f = tmp_path / "s"
    simulate_set("aubo_i5", f, 30, 20, 0)
    for name in ("poses.csv", "validation.csv"):  # T1 (on the axis, nominally) alone
        lines = (f / name).read_text().splitlines()
        (f / name).write_text("\n".join([lines[0]] + [x for x in lines[1:] if x.split(",")[1] == "T1"]) + "\n")
    (f / "cell.toml").write_text(re.sub(r"^T[23] = .*\n", "", (f / "cell.toml").read_text(), flags=re.M))
    r = calibrate(load_set(f), level=level)
    assert "j6.theta" in {n for n, _ in r.identifiability.unidentifiable}
    assert r.identifiability.condition_number < 1e4  # 6.3e7 (offsets), 8.4e7 (geometric) before


def _reference_order(A, norms0, tol):
    """The greedy selection of :func:`_pivoted_qr_order` written with ``np.linalg.norm`` (its former form)."""
    R = A.copy()
    live = norms0 > ZERO * max(norms0.max(initial=0.0), 1e-300)
    dropped, kept = np.flatnonzero(~live).tolist(), []
    while live.any():
        res = np.linalg.norm(R, axis=0)
        low = live & (res < tol * norms0)
        if low.any():
            dropped += np.flatnonzero(low).tolist()
            live &= ~low
            if not live.any():
                break
        res = np.where(live, res, -np.inf)
        pick = int(np.argmax(res >= res.max() * (1 - TIE)))
        v = R[:, pick] / np.linalg.norm(R[:, pick])
        for _ in range(2):
            R -= v[:, None] * (v @ R)
        kept.append(pick)
        live[pick] = False
    return kept, sorted(dropped)


@pytest.mark.parametrize("seed", range(4))
def test_pivoted_qr_order_is_the_norm_based_selection(seed):
    # the loop computes the column norms without np.linalg.norm's checks: the same picks and drops, ties and
    # dependent columns included
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((12, 9))
    A[:, 3] = A[:, 1]  # a tie, and a column the other one leaves nothing of
    A[:, 5] = 2 * A[:, 0] - A[:, 2] + 1e-7 * rng.standard_normal(12)  # dependent to below the tolerance
    A[:, 7] = 0.0  # no effect
    norms0 = np.linalg.norm(A, axis=0)
    assert _pivoted_qr_order(A, norms0, 1e-5) == _reference_order(A, norms0, 1e-5)
