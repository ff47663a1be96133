"""Several rows per pose (targets, repeated samples): the residuals split into the error a pose's rows share and
the rest (identification.solver.PoseNoise), and a covariance that allows for the shared part. Virtual cells
whose robot jitters between poses (a pose's targets and samples share the jitter, the tracker noise is their
own)."""

from dataclasses import replace

import numpy as np
import pytest
from consistency import validation_errors

from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses
from identification.flange import flange_functions
from identification.parameters import free_mask, parameter_set
from identification.problem import Data, Problem, State
from identification.solver import covariance, identify

SAMPLES = 5
JITTER = 6e-5  # rad per joint and pose: the pose's shared error several times the tracker's noise


def _fit(model_name, samples, seed=4, jitter=JITTER, targets=None):
    """A virtual calibration with ``samples`` readings of each target at each of 40 poses (``targets``: a subset
    of the cell's, default all three)."""
    model = load_model(model_name)
    fun = flange_functions(model.chain)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=jitter))
    q = random_poses(cell, 40, rng)
    pose, tn, xyz = measure(cell, q, rng, samples)
    names = list(cell.nominal.targets) if targets is None else targets
    keep = np.isin(tn, names)
    ps = parameter_set(cell.nominal.chain, {t: cell.nominal.targets[t] for t in names}, 3)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz[keep], axis=1)
    data = Data.from_rows(q[pose][keep], xyz[keep], sigma, tn[keep], names)
    pb = Problem(cell.nominal.chain, ps, data, fun)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(cell.nominal.chain, ps, "geometric"))
    return cell, pb, ps, fun, fit, rng


@pytest.mark.parametrize("model_name", ["aubo_i5", "ur5"])
def test_repeated_samples_predict_the_actual_error(model_name):
    cell, pb, ps, fun, fit, rng = _fit(model_name, SAMPLES)
    rep = fit.pose_noise
    assert rep is not None and rep.poses == 40 and rep.rows == 40 * 3 * SAMPLES
    assert 0.85 < rep.within < 1.15  # the tracker's noise, as declared
    assert rep.shared > 2.0 or rep.joints > 0.5 * JITTER  # the jitter the samples share: a shift, or the joints'
    actual, predicted = validation_errors(cell, fit, ps, fun, 300, rng)
    assert 0.8 <= np.sqrt(actual / predicted) <= 1.25, np.sqrt(actual / predicted)
    # counted as independent rows (sigma_hat^2 (J^T J)^-1), the same fit claims to be much better than it is
    A = pb.evaluate(fit.state, fit.weights).normal_equations(fit.estimated)[0]
    naive = replace(fit, cov=fit.sigma_hat ** 2 * np.linalg.inv(A))
    assert np.sqrt(actual / validation_errors(cell, naive, ps, fun, 300, np.random.default_rng(9))[1]) > 1.6


def test_one_row_per_pose_keeps_the_plain_covariance():
    _, pb, _, _, fit, _ = _fit("aubo_i5", 1, targets=["T2"])
    assert fit.pose_noise is None
    A = pb.evaluate(fit.state, fit.weights).normal_equations(fit.estimated)[0]
    np.testing.assert_allclose(fit.cov, fit.sigma_hat ** 2 * np.linalg.inv(A), rtol=1e-8)


def test_rows_given_twice_do_not_shrink_the_uncertainty():
    # the same rows twice (a file pasted into itself): no new information, the covariance of the single rows
    _, pb, _, fun, fit, _ = _fit("aubo_i5", 1, targets=["T2"])
    d = pb.data
    twice = Data(np.repeat(d.q, 2, axis=0), np.repeat(d.xyz, 2, axis=0), np.repeat(d.sigma, 2),
                 np.repeat(d.target, 2))
    pb2 = Problem(pb.chain, pb.ps, twice, fun)
    cov2, _, _, rep = covariance(pb2, fit.state, fit.estimated)
    assert rep.within < 1e-6 and rep.poses == pb.n_poses
    np.testing.assert_allclose(cov2, fit.cov, rtol=1e-8, atol=1e-30)


def test_excluded_rows_leave_the_groups():
    _, pb, _, _, fit, _ = _fit("aubo_i5", 2, targets=["T2"])
    w = np.ones(pb.m)
    w[::2] = 0.0  # one of the two samples of every pose out: no pose has two rows any more
    assert len(pb.pose_groups(w)[0]) == 0 and len(pb.pose_groups()[0]) == pb.m
    assert covariance(pb, fit.state, fit.estimated, w)[3] is None


@pytest.mark.parametrize("samples, targets", [(1, None), (3, None), (4, ["T2"])])
def test_pose_sums_from_sums_match_the_rows(samples, targets, monkeypatch):
    # Q and Qn from the per-pose sums of the weights (position rows) against the Jacobian rows themselves, those
    # formed in chunks of a few poses
    import identification.solver as solver
    from identification.solver import _pose_sums_by_rows

    monkeypatch.setattr(solver, "CHUNK_ROWS", 7)

    _, pb, _, _, fit, _ = _fit("aubo_i5", samples, targets=targets)
    w = np.ones(pb.m)
    w[::7] = 0.0  # some rows out: their poses keep fewer rows
    ev = pb.evaluate(fit.state, w)
    est = fit.estimated
    A = ev.normal_equations(est)[0]
    rows, starts = pb.pose_groups(w)
    Q, Qn = _pose_sums_by_rows(pb, ev, est, rows, starts, A)
    n_k = np.bincount(pb.pose[w > 0], minlength=pb.n_poses)
    np.testing.assert_allclose(ev.pose_information(est, np.ones(pb.n_poses)), Q, rtol=1e-9, atol=1e-9 * abs(Q).max())
    np.testing.assert_allclose(ev.pose_information(est, 1.0 / np.maximum(n_k, 1)), Qn, rtol=1e-9,
                               atol=1e-9 * abs(Qn).max())


def test_pose_sums_of_the_targets_alone():
    """sweep 16A: a validation re-registration of the targets alone (no twist column) crashed in pose_information
    ("cannot reshape array of size 0"): its sums against the Jacobian rows, target columns only."""
    from identification.solver import _pose_sums_by_rows

    _, pb, _, _, fit, _ = _fit("aubo_i5", 3)
    cols = np.concatenate([np.arange(pb.ps.target(i).start, pb.ps.target(i).stop) for i in range(len(pb.ps.targets))])
    ev = pb.evaluate(fit.state)
    rows, starts = pb.pose_groups()
    Q, _ = _pose_sums_by_rows(pb, ev, cols, rows, starts, ev.normal_equations(cols)[0])
    np.testing.assert_allclose(ev.pose_information(cols, np.ones(pb.n_poses)), Q, rtol=1e-9, atol=1e-9 * abs(Q).max())


def test_readings_of_a_posture_a_hair_apart_share_its_error(monkeypatch):
    """sweep 24D: the covariance grouped a pose's rows by their exact joints, so readings of one posture at rest
    whose logged joints differ by 1e-4 deg (encoder noise) were each their own pose and their shared error was
    taken as independent (NEES 5.3 over 30 seeds). Grouped by configuration, the split and the covariance are
    those of the identical joints."""
    from calib.robots.model_file import load_model
    from identification.parameters import free_mask, parameter_set
    from identification.problem import Data, Problem, State
    from identification.solver import identify

    model = load_model("ur5")
    rng = np.random.default_rng(4)
    q = np.vstack([rng.uniform(-2, 2, (12, 6)), np.repeat(rng.uniform(-2, 2, (1, 6)), 20, axis=0)])
    targets = {"T1": np.array([0.0, 0.0, 0.1]), "T2": np.array([0.1, 0.0, 0.05])}
    ps = parameter_set(model.chain, targets, 3)
    rows = np.repeat(np.arange(len(q)), 2)
    names = np.tile(["T1", "T2"], len(q))
    truth = State(ps.nominal + np.where(free_mask(model.chain, ps, "geometric"), 1e-4, 0.0))
    xyz, _ = Problem(model.chain, ps, Data.from_rows(q[rows], np.zeros((len(rows), 3)), 1e-5, names,
                                                     list(targets))).predict(truth)
    shared = np.repeat(3e-5 * rng.normal(size=(len(q), 3)), 2, axis=0)
    shared[-40:] = shared[-40]  # at rest: one error for every reading of the repeated posture
    xyz = xyz + shared + 1e-5 * rng.normal(size=xyz.shape)
    hair = q.copy()
    hair[12:] += np.radians(1e-4) * rng.normal(size=(20, 6))

    def fit(joints):
        pb = Problem(model.chain, ps, Data.from_rows(joints[rows], xyz, 1e-5, names, list(targets)))
        return identify(pb, State(ps.nominal.copy()), free_mask(model.chain, ps, "geometric"), outlier_threshold=None)

    exact, apart = fit(q), fit(hair)
    assert exact.pose_noise is not None and apart.pose_noise is not None
    assert apart.pose_noise.poses == exact.pose_noise.poses == 13
    assert apart.pose_noise.shared == pytest.approx(exact.pose_noise.shared, rel=0.05)
    np.testing.assert_allclose(np.sqrt(np.diag(apart.cov)), np.sqrt(np.diag(exact.cov)), rtol=0.05)
    monkeypatch.setattr(Problem, "configuration", property(lambda self: self.pose))  # grouped by exact joints
    split = fit(hair)
    assert split.pose_noise.poses == 32 and np.all(np.sqrt(np.diag(split.cov)) < 0.9 * np.sqrt(np.diag(exact.cov)))
