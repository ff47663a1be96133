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
from identification.selection import _cross_validation, _fold_sums, _folds
from identification.solver import identify, levenberg_marquardt

SEEDS = range(3)


@pytest.mark.parametrize("robot", ["aubo_i5", "ur5", "abb_irb120"])
def test_few_poses_sparse_errors_selection_predicts_better(robot):
    """12 poses, 5 parameters in error: the selected model predicts hidden poses better than the full set."""
    res = [run(robot, 12, s, sparse=True) for s in range(6)]
    full, selected = np.mean([r["full_mm"] for r in res]), np.mean([r["selected_mm"] for r in res])
    assert selected < 0.95 * full  # measured: 0.81-0.86 (experiments/results/selection_study.md)
    assert np.mean([r["kept"] / r["of"] for r in res]) < 0.9


@pytest.mark.parametrize("robot", ["aubo_i5", "ur5", "abb_irb120"])
def test_many_poses_selection_loses_nothing(robot):
    """100 poses, every parameter in error: (nearly) the full set, as accurate and as efficient."""
    res = [run(robot, 100, s, sparse=False) for s in SEEDS]
    full, selected = np.mean([r["full_mm"] for r in res]), np.mean([r["selected_mm"] for r in res])
    assert selected < 1.01 * full
    assert np.mean([r["kept"] / r["of"] for r in res]) > 0.95
    assert 0.8 < np.mean([r["efficiency_selected"] for r in res]) < 1.1  # actual / Cramer-Rao RMS


def test_leave_one_pose_out_matches_refitting_without_the_pose():
    """The one-step re-solve of each fold equals a refit without the pose to a small fraction (the model is
    nearly linear over a fold's change)."""
    rng = np.random.default_rng(4)
    cell = make_cell(load_model("ur5"), rng, PRESETS["default"])
    q = random_poses(cell, 15, rng)
    pose, tn, xyz = measure(cell, q, rng)
    chain = cell.nominal.chain
    ps = parameter_set(chain, cell.nominal.targets, 3)
    pb = Problem(chain, ps, cell_data(cell, q[pose], xyz, tn))
    fit = identify(pb, State(ps.nominal.copy()), free_mask(chain, ps, "geometric"))
    folds = _folds(pb, fit.weights > 0)
    assert len(folds) == 15  # leave-one-pose-out
    cv, _, _ = _cross_validation(_fold_sums(pb, fit.state, fit.weights, fit.estimated, folds), ps.scale[fit.estimated],
                              np.zeros((len(fit.estimated),) * 2))
    ss, n = 0.0, 0
    for _, mask in folds:
        st = levenberg_marquardt(pb, fit.state, fit.estimated, fit.weights * ~mask).state
        r = pb.residuals(st, fit.weights * mask)
        ss, n = ss + r @ r, n + int(mask.sum()) * 3
    assert cv == pytest.approx(ss / n, rel=0.02)
