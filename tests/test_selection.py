"""Model selection (identification.selection) on virtual cells, where the truth is known, and its
cross-validation against a brute-force computation."""

import numpy as np
import pytest
from consistency import cell_data
from selection_study import run

from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses
from identification.parameters import free_mask, parameter_set
from identification.problem import Problem, State
from identification.selection import (
    _cross_validation,
    _fold_sums,
    _folds,
    _held_at_nominal,
    _visibility_order,
    _workspace_clusters,
)
from identification.solver import identify, levenberg_marquardt

SEEDS = range(3)


def _virtual_problem(robot: str, n: int, seed: int):
    """(the seeded generator, joints q (n, dof), problem, parameter set) of a virtual cell of ``robot`` measured
    at n random poses (3 targets each, the nominal model's)."""
    rng = np.random.default_rng(seed)
    cell = make_cell(load_model(robot), rng, PRESETS["default"])
    q = random_poses(cell, n, rng)
    pose, tn, xyz = measure(cell, q, rng)
    ps = parameter_set(cell.nominal.chain, cell.nominal.targets, 3)
    return rng, q, Problem(cell.nominal.chain, ps, cell_data(cell, q[pose], xyz, tn)), ps


@pytest.mark.parametrize("robot", ["aubo_i5", "ur5", "abb_irb120"])
def test_few_poses_sparse_errors_selection_predicts_better(robot):
    """12 poses, 5 parameters in error: the selected model predicts hidden poses better than the full set."""
    res = [run(robot, 12, s, "sparse", variants={"pose": ("pose", "least")}) for s in range(6)]
    full, selected = np.mean([r["full_mm"] for r in res]), np.mean([r["pose_mm"] for r in res])
    assert selected < 0.95 * full  # measured: 0.81-0.86 (experiments/results/selection_study.md)
    assert np.mean([r["kept_pose"] / r["of"] for r in res]) < 0.9


@pytest.mark.parametrize("robot", ["aubo_i5", "ur5", "abb_irb120"])
def test_many_poses_selection_loses_nothing(robot):
    """100 poses, every parameter in error: (nearly) the full set, as accurate and as efficient."""
    res = [run(robot, 100, s, "all", variants={"pose": ("pose", "least")}) for s in SEEDS]
    full, selected = np.mean([r["full_mm"] for r in res]), np.mean([r["pose_mm"] for r in res])
    assert selected < 1.01 * full
    assert np.mean([r["kept_pose"] / r["of"] for r in res]) > 0.95
    assert 0.8 < np.mean([r["efficiency_pose"] for r in res]) < 1.1  # actual / Cramer-Rao RMS


def test_the_significant_rule_keeps_at_least_what_the_least_error_rule_keeps():
    # it moves from the least-error step only towards the full set, and only when the gain is within the noise
    variants = {"least": ("pose", "least"), "significant": ("pose", "significant")}
    for seed in range(3):
        r = run("ur5", 25, seed, "unmodelled", "middle", variants=variants)
        assert r["kept_significant"] in (r["kept_least"], r["of"])
    with pytest.raises(ValueError, match="rule"):
        run("ur5", 12, 0, "sparse", variants={"x": ("pose", "bogus")})


def test_leave_one_pose_out_matches_refitting_without_the_pose():
    """The one-step re-solve of each fold equals a refit without the pose to a small fraction (the model is
    nearly linear over a fold's change)."""
    _, _, pb, ps = _virtual_problem("ur5", 15, 4)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(pb.chain, ps, "geometric"))
    folds = _folds(pb, fit.weights > 0)
    assert len(folds) == 15  # leave-one-pose-out
    cv, _, _, _ = _cross_validation(_fold_sums(pb, fit.state, fit.weights, fit.estimated, folds),
                                    ps.scale[fit.estimated], np.zeros(len(fit.estimated)))
    ss, n = 0.0, 0
    for _, mask in folds:
        st = levenberg_marquardt(pb, fit.state, fit.estimated, fit.weights * ~mask).state
        r = pb.residuals(st, fit.weights * mask)
        ss, n = ss + r @ r, n + int(mask.sum()) * 3
    assert cv == pytest.approx(ss / n, rel=0.02)


def test_the_path_solved_as_one_stack_matches_each_model_solved_alone():
    # many poses: every model of the path from the full fit's sums at once (held columns padded); each model
    # alone: its own columns' sums, the held ones' effect moved into g and c by hand, priors on two columns
    rng, q, pb, ps = _virtual_problem("abb_irb120", 30, 5)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(pb.chain, ps, "geometric"))
    est = fit.estimated
    folds = [(g, np.isin(pb.pose, g)) for g in np.array_split(np.arange(pb.n_poses), 6)]
    sums = _fold_sums(pb, fit.state, fit.weights, est, folds)
    kin = est < ps.n_kin
    keeps = np.tile(~kin, (4, 1))
    for k, j in enumerate(np.flatnonzero(kin)[::-1][:3]):
        keeps[k + 1:, j] = True
    prior = np.zeros(len(est))
    prior[np.flatnonzero(kin)[:2]] = [1e4, 3e5]
    shift = rng.normal(0, 1e-4, len(est))
    means, ses, steps, held = _cross_validation(_held_at_nominal(sums, keeps, shift), ps.scale[est], prior, keeps)
    A, g, c, n = sums
    for k, keep in enumerate(keeps):
        d = np.where(keep, 0.0, shift)
        alone = (A[:, keep][:, :, keep], (g + A @ d)[:, keep], c + 2 * g @ d + np.einsum("i,fij,j->f", d, A, d), n)
        mean, se, step, ss = _cross_validation(alone, ps.scale[est[keep]], prior[keep])
        assert means[k] == pytest.approx(mean, rel=1e-9) and ses[k] == pytest.approx(se, rel=1e-6)
        np.testing.assert_allclose(held[k], ss, rtol=1e-9)
        np.testing.assert_allclose(steps[k][keep], step, rtol=1e-7, atol=1e-12)
        assert np.all(steps[k][~keep] == 0)


def test_workspace_clusters_are_regions_of_the_joint_space():
    # three well-separated groups of joint vectors (and a joint that does not move): k-means finds them, whatever
    # the order of the rows; the folds then hold whole poses
    rng = np.random.default_rng(3)
    centres = np.array([[-1.0, 0.0, 2.0], [1.0, 1.0, 2.0], [0.0, -1.5, 2.0]])
    q = np.vstack([c + 0.05 * rng.standard_normal((7, 3)) * [1, 1, 0] for c in centres])
    label = _workspace_clusters(q, 3)
    assert sorted(np.bincount(label)) == [7, 7, 7]
    assert all(len(set(label[7 * g:7 * g + 7])) == 1 for g in range(3))
    perm = rng.permutation(len(q))
    again = _workspace_clusters(q[perm], 3)
    assert len({(a, b) for a, b in zip(label[perm], again)}) == 3  # the same partition


def test_workspace_folds_hold_whole_poses_and_cover_every_row():
    _, q, pb, ps = _virtual_problem("ur5", 23, 5)
    active = np.ones(pb.m, bool)
    folds = _folds(pb, active, "workspace")
    assert 2 <= len(folds) <= 10
    masks = np.array([m for _, m in folds])
    assert np.array_equal(masks.sum(axis=0), np.ones(pb.m))  # every row in exactly one fold
    for poses, m in folds:
        assert np.array_equal(m, np.isin(pb.pose, poses))  # a pose's rows together
    with pytest.raises(ValueError, match="grouping"):
        _folds(pb, active, "cluster")


def test_a_selection_reports_the_identifiability_of_every_parameter(tmp_path, capsys):
    # sweep 7: once the selection fixed a parameter, the unidentifiable ones (j1.*, j6.d, ...) were listed as
    # plain "fixed", the report lost its table of them and the rank counted the selected parameters
    from calib.measurements import load_set
    from calib.virtual_cell import simulate_set
    from calib.workflows.identify import calibrate

    simulate_set("aubo_i5", tmp_path / "s", 12, 10, 8)
    mset = load_set(tmp_path / "s")
    auto, none = calibrate(mset), calibrate(mset, select="none")
    assert auto.selection["fixed"]  # this set's selection leaves some out
    assert auto.identifiability.unidentifiable == none.identifiability.unidentifiable != ()
    assert auto.identifiability.rank == none.identifiability.rank
    status = {p.name: p.status for p in auto.parameters}
    unidentifiable = {n for n, s in status.items() if s == "unidentifiable"}
    assert {n for n, _ in none.identifiability.unidentifiable} <= unidentifiable
    assert {n for n, s in status.items() if s == "not selected"} == set(auto.selection["fixed"])
    # the count the terminal and the report give as estimated is the final fit's, not the rank
    assert auto.n_estimated == auto.identifiability.rank - len(auto.selection["fixed"]) == len(auto.covariance["names"])
    assert none.n_estimated == none.identifiability.rank
    from calib.cli import _print_summary

    _print_summary(auto)
    ident = auto.identifiability
    assert (f"level geometric: {auto.n_estimated} parameters estimated of {ident.rank} identifiable "
            f"(model selection) (condition number {ident.estimated_condition_number:.3g}; of all {ident.rank} "
            f"identifiable {ident.condition_number:.3g})") in capsys.readouterr().out
    # sweep 24B: the condition number shown beside the selected count was every identifiable parameter's, the
    # verdict judged the estimated ones': both now, each named. Columns left out cannot raise it (interlacing)
    assert ident.estimated_condition_number < ident.condition_number
    assert none.identifiability.estimated_condition_number == pytest.approx(none.identifiability.condition_number)
    from calib.report.page import build
    from calib.result import read_result, residuals_csv, result_json

    assert "condition number (scaled), estimated" in build(auto)["report.html"]
    (tmp_path / "result.json").write_text(result_json(auto))
    (tmp_path / "residuals.csv").write_text(residuals_csv(auto))
    back = read_result(tmp_path).identifiability
    assert back.estimated_condition_number == pytest.approx(ident.estimated_condition_number)


def test_too_few_coordinates_per_parameter_skip_the_selection(tmp_path):
    # a virtual AUBO-i5 of 6 poses (54 coordinates for 33 parameters): cross-validation by pose picked 19
    # parameters and predicted hidden poses 3.8 times worse than the full set; now skipped, and said so
    from calib.measurements import load_set
    from calib.virtual_cell import simulate_set
    from calib.workflows.identify import calibrate

    simulate_set("aubo_i5", tmp_path / "s", 6, 30, 1)
    mset = load_set(tmp_path / "s")
    auto, none = calibrate(mset), calibrate(mset, select="none")
    assert auto.selection is None and auto.validation.after.rms_mm == none.validation.after.rms_mm
    assert any("model selection skipped" in n and "fewer than 3 per parameter" in n for n in auto.notes)


def test_a_posture_read_again_is_held_out_with_its_repeats():
    """sweep 24D: leave-one-pose-out held each of 30 readings of one posture (joints 1e-4 deg apart) out alone
    while its 29 siblings trained: the held-out error leaked (0.0238 -> 0.0210 mm, the validation unchanged).
    A configuration is one fold."""
    from calib.robots.model_file import load_model
    from identification.parameters import parameter_set
    from identification.problem import Data, Problem
    from identification.selection import _folds

    model = load_model("ur5")
    rng = np.random.default_rng(0)
    q = np.vstack([rng.uniform(-2, 2, (14, 6)), q0 := np.repeat(rng.uniform(-2, 2, (1, 6)), 30, axis=0)])
    q[14:] += np.radians(1e-4) * rng.normal(size=q0.shape)
    ps = parameter_set(model.chain, {"T1": np.zeros(3)}, 3)
    pb = Problem(model.chain, ps, Data.from_rows(q, np.zeros((len(q), 3)), 1e-5, ["T1"] * len(q), ["T1"]))
    folds = _folds(pb, np.ones(len(q), bool))
    assert pb.n_poses == 44 and len(folds) == 15
    assert sorted(int(mask.sum()) for _, mask in folds) == [1] * 14 + [30]
    assert sum(len(poses) for poses, _ in folds) == 44  # every pose in one fold


def _reference_visibility_order(A, scale, cand):
    """:func:`_visibility_order` with the candidates left as a list (its former form)."""
    M = A * np.outer(scale, scale)
    kept, rest = np.flatnonzero(~cand), np.flatnonzero(cand)
    S = M[np.ix_(rest, rest)]
    if len(kept):
        B = M[np.ix_(kept, rest)]
        S = S - B.T @ np.linalg.lstsq(M[np.ix_(kept, kept)], B, rcond=None)[0]
    order, live = [], list(range(len(rest)))
    while live:
        j = live[int(np.argmax(np.diag(S)[live]))]
        order.append(int(rest[j]))
        live.remove(j)
        if S[j, j] > 1e-12 * M.diagonal().max():
            S = S - np.outer(S[:, j], S[j]) / S[j, j]
    return order


@pytest.mark.parametrize("seed", range(4))
def test_visibility_order_is_the_list_based_one(seed):
    # the candidates left are a mask: the same order, ties (equal columns) and a column with no norm left included
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((30, 10))
    J[:, 6] = J[:, 4]  # a tie until one of them is taken, then nothing left of the other
    J[:, 8] = J[:, 0] + J[:, 1]  # a combination of an always-kept column and a candidate
    cand = np.ones(10, bool)
    cand[[0, 2]] = False
    scale = rng.uniform(0.5, 2.0, 10)
    A = J.T @ J
    assert _visibility_order(A, scale, cand) == _reference_visibility_order(A, scale, cand)
    assert _visibility_order(A, scale, np.zeros(10, bool)) == []  # no candidate: nothing to order
