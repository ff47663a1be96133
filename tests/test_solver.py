"""The solver (identification/solver.py): closed-form start, LM, statistics, outliers, priors, bounds."""

import itertools
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import least_squares

from calib.frames import rot_x, rpy_to_matrix, so3_exp
from calib.robots.chain import parameter_values
from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses
from identification.flange import flange_functions
from identification.parameters import free_mask, parameter_set
from identification.problem import Data, Problem, State
from identification.solver import (
    OUTLIER_THRESHOLD,
    Priors,
    identify,
    levenberg_marquardt,
    normalised_residuals,
)
from identification.start import initial_state


def _virtual(name="aubo_i5", n_poses=40, seed=0, nominal_is_truth=False, noise=True):
    model = load_model(name)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=0.0))
    if not noise:
        cell = replace(cell, tracker=replace(cell.tracker, a=0.0, b=0.0))
    q = random_poses(cell, n_poses, rng)
    pose, tn, xyz = measure(cell, q, rng)
    chain = cell.truth.chain if nominal_is_truth else cell.nominal.chain
    tnames = list(cell.nominal.targets)
    ps = parameter_set(chain, cell.nominal.targets, 3)
    sigma = 8e-6 + 0.4e-6 * np.linalg.norm(xyz, axis=1)
    pb = Problem(chain, ps, Data.from_rows(q[pose], xyz, sigma, tn, tnames))
    return pb, cell


@pytest.fixture(scope="module")
def clean():
    pb, cell = _virtual()
    fit = identify(pb, State(pb.ps.nominal.copy()), free_mask(pb.chain, pb.ps, "geometric"))
    return pb, cell, fit


def test_closed_form_start_recovers_frame_and_targets():
    """With the true kinematics and no noise, the closed-form start is the answer."""
    pb, cell = _virtual(nominal_is_truth=True, noise=False)
    st = initial_state(pb, State(pb.ps.nominal.copy()))
    np.testing.assert_allclose(st.base_transform(pb.ps), cell.truth.measurement_to_base, atol=1e-9)
    for i, t in enumerate(pb.ps.targets):
        np.testing.assert_allclose(st.target_vector(pb.ps, i), cell.truth.targets[t], atol=1e-9)
    assert np.abs(pb.residuals(st)).max() < 1e-3  # in sigmas


def test_converges_with_statistics(clean):
    pb, cell, fit = clean
    assert fit.status == "converged" and fit.message in ("cost change below ftol", "predicted cost change below ftol", "step below xtol")
    assert fit.cost_final < 1e-3 * fit.cost_initial
    k = len(fit.estimated)
    m = pb.m * 3
    assert fit.dof == m - k
    r = pb.residuals(fit.state)
    assert fit.sigma_hat ** 2 == pytest.approx(r @ r / (m - k), rel=1e-9)  # sigma_hat^2 = RSS / (m - p)
    assert 0.8 < fit.sigma_hat < 1.2
    _, J = pb.residuals_and_jacobian(fit.state)
    Je = J[:, fit.estimated]
    np.testing.assert_allclose(fit.cov, fit.sigma_hat ** 2 * np.linalg.inv(Je.T @ Je), rtol=1e-8)
    # gradient zero at the solution (in scaled variables)
    g = (Je * pb.ps.scale[fit.estimated]).T @ r
    assert np.abs(g).max() < 1e-4 * np.linalg.norm(Je * pb.ps.scale[fit.estimated]) * np.linalg.norm(r) / np.sqrt(m)
    assert len(fit.outliers) == 0
    # truth within the error bars
    truth = parameter_values(cell.truth.chain)
    kin = np.flatnonzero(fit.estimated < pb.ps.n_kin)
    z = (fit.state.x[fit.estimated[kin]] - truth[fit.estimated[kin]]) / fit.std[kin]
    assert np.abs(z).max() < 4.5


def test_a_fit_without_its_uncertainty_is_the_same_fit(corrupted):
    # the registration-only "before" fit of a calibration is wanted for its state and row judgements only
    pb, _ = corrupted
    free = free_mask(pb.chain, pb.ps, "registration")
    full = identify(pb, State(pb.ps.nominal.copy()), free)
    lean = identify(pb, State(pb.ps.nominal.copy()), free, uncertainty=False)
    assert lean.cov is None and lean.pose_noise is None and full.cov is not None
    np.testing.assert_array_equal(lean.state.x, full.state.x)
    np.testing.assert_array_equal(lean.outliers, full.outliers)
    assert len(full.outliers) > 0
    assert (lean.sigma_hat, lean.dof, lean.status) == (full.sigma_hat, full.dof, full.status)


def test_a_singular_information_matrix_is_a_fit_error_not_a_traceback(clean):
    # every row of a target out, its position still asked for: the covariance (and the pose-noise split before
    # its inverse, sweep 9's LinAlgError) refuse in one line
    from calib.errors import FitError
    from identification.solver import covariance

    pb, _, fit = clean
    weights = (pb.data.target != 0).astype(float)
    with pytest.raises(FitError, match="singular at the solution"):
        covariance(pb, fit.state, fit.estimated, weights)


def test_rows_that_no_longer_identify_a_target_leave_it_out_of_the_fit(clean):
    # sweep 20A: an incidence-dependent reflector error on one target got every row of it excluded, and the fit
    # ended in a singular information matrix
    pb = clean[0]
    d = pb.data
    xyz = d.xyz.copy()
    rng = np.random.default_rng(3)
    mine = d.target == 1
    v = rng.normal(size=(mine.sum(), 3))
    xyz[mine] += 2e-3 * v / np.linalg.norm(v, axis=1)[:, None]  # every row of T2 2 mm off, each its own way
    bad = Problem(pb.chain, pb.ps, Data(d.q, xyz, d.sigma, d.target), pb.fun)
    fit = identify(bad, State(pb.ps.nominal.copy()), free_mask(pb.chain, pb.ps, "geometric"))
    t2 = [i for i, n in enumerate(pb.ps.names) if n.startswith(pb.ps.targets[1] + ".")]
    assert set(np.flatnonzero(mine)) == set(fit.outliers)
    assert not set(t2) & set(fit.estimated) and np.all(np.isfinite(fit.std))
    assert any(n.startswith(f"every row of target {pb.ps.targets[1]} was excluded") for n in fit.notes), fit.notes


def test_same_minimum_as_scipy(clean):
    """LM reaches the minimum an independent solver finds (scipy trf with our analytic Jacobian)."""
    pb, _, fit = clean
    est = fit.estimated
    st = initial_state(pb, State(pb.ps.nominal.copy()))
    scale = pb.ps.scale[est]

    def fun(z):
        x = st.x.copy()
        x[est] = z * scale
        return pb.residuals(State(x, st.R0, st.R0t))

    def jac(z):
        x = st.x.copy()
        x[est] = z * scale
        return pb.residuals_and_jacobian(State(x, st.R0, st.R0t))[1][:, est] * scale

    sol = least_squares(fun, st.x[est] / scale, jac=jac, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert fit.cost_final == pytest.approx(sol.cost, rel=1e-8)


def test_status_when_iterations_run_out():
    pb, _ = _virtual(n_poses=20)
    st = initial_state(pb, State(pb.ps.nominal.copy()))
    est = np.flatnonzero(free_mask(pb.chain, pb.ps, "offsets"))
    est = est[[pb.ps.names[i] not in ("j1.theta", "j6.theta") for i in est]]
    res = levenberg_marquardt(pb, st, est, max_iter=1)
    assert res.status == "max_iterations" and res.iterations == 1 and "1 iterations" in res.message
    assert res.cost_final < res.cost_initial
    seen = []
    res = levenberg_marquardt(pb, st, est, progress=lambda it, c, lam: seen.append((it, c)))
    assert res.status == "converged" and [s[0] for s in seen] == list(range(1, res.iterations + 1))
    assert all(b[1] <= a[1] for a, b in itertools.pairwise(seen))  # monotone cost


@pytest.fixture(scope="module")
def corrupted(clean):
    pb = clean[0]
    d = pb.data
    xyz = d.xyz.copy()
    bad = np.array([7, 50])
    xyz[bad[0]] += [5e-3, 0, 0]
    xyz[bad[1]] += np.array([1.0, -1.0, 1.0]) / np.sqrt(3) * 5e-3
    pb2 = Problem(pb.chain, pb.ps, Data(d.q, xyz, d.sigma, d.target), pb.fun)
    return pb2, bad


def test_outliers_flagged_and_fit_recovers(clean, corrupted):
    pb, _, ref = clean
    pb2, bad = corrupted
    fit = identify(pb2, State(pb.ps.nominal.copy()), free_mask(pb.chain, pb.ps, "geometric"))
    assert list(fit.outliers) == list(bad)
    assert 0.8 < fit.sigma_hat < 1.2
    assert fit.dof == ref.dof - 2 * 3
    np.testing.assert_array_equal(fit.estimated, ref.estimated)
    # the same estimates as without the corrupted rows, to a fraction of their uncertainty
    assert np.max(np.abs(fit.state.x[fit.estimated] - ref.state.x[ref.estimated]) / ref.std) < 0.5
    nr = normalised_residuals(pb2, fit.state)
    assert np.all(nr[bad] > 50 * OUTLIER_THRESHOLD) and np.all(np.delete(nr, bad) < OUTLIER_THRESHOLD)


def test_rows_excluded_at_the_start_are_readmitted(clean):
    """A row given weight 0 that the fitted model explains is judged again and re-admitted."""
    pb, _, ref = clean
    w = np.ones(pb.m)
    w[[3, 4, 5]] = 0.0
    fit = identify(pb, State(pb.ps.nominal.copy()), free_mask(pb.chain, pb.ps, "geometric"), w)
    assert len(fit.outliers) == 0 and np.all(fit.weights > 0)
    assert fit.dof == ref.dof


def test_outliers_kept_on_request(corrupted):
    pb2, _ = corrupted
    fit = identify(pb2, State(pb2.ps.nominal.copy()), free_mask(pb2.chain, pb2.ps, "geometric"),
                   outlier_threshold=None)
    assert len(fit.outliers) == 0 and len(fit.history) == 1
    assert fit.sigma_hat > 20  # the corrupted rows stay in and inflate the fit's scatter
    assert np.all(fit.weights == 1)


def test_tight_prior_pins_a_parameter(clean):
    pb, _, ref = clean
    ps = pb.ps
    j = ps.index("j3.a")
    i_ref = list(ref.estimated).index(j)
    assert ref.std[i_ref] > 1e-6  # the data alone know it to a few um
    mean = ref.state.x[j] + 20 * ref.std[i_ref]  # far from what the data say
    sig = 1e-8
    fit = identify(pb, State(ps.nominal.copy()), free_mask(pb.chain, ps, "geometric"),
                   priors=Priors(np.array([j]), np.array([mean]), np.array([sig])))
    i = list(fit.estimated).index(j)
    assert abs(fit.state.x[j] - mean) < 3 * sig
    assert fit.std[i] == pytest.approx(sig, rel=0.05)  # prior rows keep their stated sigma
    assert fit.dof == ref.dof  # sigma_hat and dof are of the data rows
    # a loose prior changes nothing
    loose = identify(pb, State(ps.nominal.copy()), free_mask(pb.chain, ps, "geometric"),
                     priors=Priors(np.array([j]), np.array([ps.nominal[j]]), np.array([1.0])))
    assert abs(loose.state.x[j] - ref.state.x[j]) < 0.01 * ref.std[i_ref]


def test_bounds_clip(clean):
    pb, _, ref = clean
    ps = pb.ps
    j = ps.index("j2.theta")
    lo = np.full(ps.size, -np.inf)
    hi = np.full(ps.size, np.inf)
    i_ref = list(ref.estimated).index(j)
    assert abs(ref.state.x[j] - ps.nominal[j]) > 5 * ref.std[i_ref]  # the unbounded estimate moves away
    lo[j] = hi[j] = ps.nominal[j]
    lo[j] -= 1e-9
    hi[j] += 1e-9
    fit = identify(pb, State(ps.nominal.copy()), free_mask(pb.chain, ps, "geometric"), bounds=(lo, hi))
    assert lo[j] <= fit.state.x[j] <= hi[j]
    assert fit.cost_final > ref.cost_final


def _six_dof(n_poses: int = 25, seed: int = 4, angle_sigma: float = 5e-5):
    """(problem with 6-DoF rows, true parameter vector, true state) of a virtual cell's probe data."""
    pb3, cell = _virtual(n_poses=n_poses, seed=seed)
    chain = pb3.chain
    ps = parameter_set(chain, cell.nominal.targets, 6)
    fun = flange_functions(chain)
    rng = np.random.default_rng(1)
    truth = ps.nominal.copy()
    truth[ps.kin] = parameter_values(cell.truth.chain)
    T = cell.truth.measurement_to_base
    truth[ps.base] = np.concatenate([T[:3, 3], [0, 0, 0]])
    R0t = []
    for i, t in enumerate(ps.targets):
        truth[ps.target(i)] = np.concatenate([cell.truth.targets[t], rng.normal(0, 0.01, 3)])
        R0t.append(np.eye(3))
    st_true = State(truth, T[:3, :3], tuple(R0t))
    d = pb3.data
    p, R = Problem(chain, ps, Data(d.q, d.xyz, d.sigma, d.target), fun).predict(st_true)
    p = p + d.sigma[:, None] * rng.standard_normal(p.shape)
    R = np.array([Ri @ so3_exp(angle_sigma * rng.standard_normal(3)) for Ri in R])
    return Problem(chain, ps, Data(d.q, p, d.sigma, d.target, R=R, angle_sigma=angle_sigma), fun), truth, st_true


def test_six_dof_identification():
    """6-DoF probe data generated from a perturbed model: identified within the error bars."""
    pb, truth, _ = _six_dof()
    chain, ps = pb.chain, pb.ps
    start = State(ps.nominal.copy(), np.eye(3), tuple(np.eye(3) for _ in ps.targets))
    fit = identify(pb, start, free_mask(chain, ps, "geometric"))
    assert fit.status == "converged" and len(fit.outliers) == 0
    assert 0.8 < fit.sigma_hat < 1.2 and fit.dof == 6 * pb.m - len(fit.estimated)
    kin = np.flatnonzero(fit.estimated < ps.n_kin)
    z = (fit.state.x[fit.estimated[kin]] - truth[fit.estimated[kin]]) / fit.std[kin]
    assert np.abs(z).max() < 4.5
    # the target orientations (reference rotation x increments) too
    for i in range(len(ps.targets)):
        Rt = fit.state.R0t[i] @ rpy_to_matrix(fit.state.x[ps.target(i)][3:])
        assert np.linalg.norm(Rt - rpy_to_matrix(truth[ps.target(i)][3:])) < 1e-3


@pytest.mark.parametrize("level", ["registration", "geometric"])
@pytest.mark.parametrize("fraction", [0.1, 0.25, 0.4])
def test_wrong_probe_orientations_are_found_and_do_not_turn_the_start(level, fraction):
    # sweep 12A: 3 of 40 rows turned 90 deg (positions right) pulled the start's target rotation (a plain mean)
    # 7 deg; every row then exceeded the threshold, none was excluded, and the registration-only fit (the
    # "before" figures) read 5 mm / 6.7 deg against 0.59 mm / 0.08 deg clean
    pb, _, _ = _six_dof(n_poses=40)
    rng = np.random.default_rng(7)
    bad = np.sort(rng.choice(pb.m, int(round(fraction * pb.m)), replace=False))
    R = pb.data.R.copy()
    turns = [rot_x(np.pi / 2), so3_exp(np.array([0.0, 0.4, 0.0]))]  # 90 deg about x, 23 deg about y
    R[bad] = R[bad] @ np.array([turns[k % 2] for k in range(len(bad))])
    d = pb.data
    wrong = Problem(pb.chain, pb.ps, Data(d.q, d.xyz, d.sigma, d.target, R=R, angle_sigma=d.angle_sigma), pb.fun)
    start = State(pb.ps.nominal.copy(), np.eye(3), tuple(np.eye(3) for _ in pb.ps.targets))
    free = free_mask(pb.chain, pb.ps, level)
    clean, fit = identify(pb, start, free), identify(wrong, start, free)
    np.testing.assert_array_equal(fit.outliers, bad)
    good = np.setdiff1d(np.arange(pb.m), bad)
    # the fit of the good rows: the same as the clean set's fit without those rows, to its own precision
    ref = identify(pb, start, free, weights=np.isin(np.arange(pb.m), good).astype(float), outlier_threshold=None)
    assert np.abs(fit.state.x - ref.state.x)[fit.estimated].max() < 1e-6 + 1e-3 * np.abs(clean.std).max()
    Rt = lambda st: st.R0t[0] @ rpy_to_matrix(st.x[pb.ps.target(0)][3:])  # noqa: E731
    assert np.degrees(np.arccos(np.clip((np.trace(Rt(fit.state).T @ Rt(ref.state)) - 1) / 2, -1, 1))) < 1e-4


def test_identify_is_a_pure_function_of_its_arguments(corrupted):
    """Two identical calls on one problem give identical fits, whatever was run on it in between (row
    weights are arguments and results, never state of the problem)."""
    pb2, bad = corrupted
    start, free = State(pb2.ps.nominal.copy()), free_mask(pb2.chain, pb2.ps, "geometric")
    first = identify(pb2, start, free)
    identify(pb2, start, free, outlier_threshold=None)  # another fit, other weights, on the same problem
    levenberg_marquardt(pb2, first.state, first.estimated, weights=np.zeros(pb2.m) + 0.5)
    second = identify(pb2, start, free)
    np.testing.assert_array_equal(first.outliers, bad)
    np.testing.assert_array_equal(second.outliers, first.outliers)
    np.testing.assert_array_equal(second.state.x, first.state.x)
    assert second.sigma_hat == first.sigma_hat
    np.testing.assert_array_equal(second.weights, first.weights)
    assert not second.weights.flags.writeable


def test_underdetermined_fit_is_refused(clean):
    """Fewer measured coordinates than identifiable parameters (+1 for the noise) is an error, not a fit."""
    from calib.errors import FitError

    pb = clean[0]
    d = pb.data
    few = Problem(pb.chain, pb.ps, Data(d.q[:3], d.xyz[:3], d.sigma[:3], d.target[:3]), pb.fun)  # one pose
    with pytest.raises(FitError, match="underdetermined"):
        identify(few, State(pb.ps.nominal.copy()), free_mask(pb.chain, pb.ps, "geometric"))


def test_a_fit_a_whole_turn_away_is_reported_within_half_a_turn():
    # sweep 9: a UR5 fit with joint 1's sign flipped found the equivalent model with j3.alpha at -360 deg and
    # j4.theta, j5.theta at +360 deg: "angles moved more than 10 deg", and model.toml kept them
    from calib.robots.chain import with_parameters
    from calib.robots.kinematics import fk
    from calib.robots.model_file import load_model
    from identification.parameters import parameter_set, within_half_a_turn

    chain = load_model("ur5").chain
    ps = parameter_set(chain, {"T1": np.zeros(3)}, 3)
    x = ps.nominal.copy()
    turned = {"j3.alpha": -2 * np.pi + 1e-3, "j4.theta": 2 * np.pi - 2e-3, "j5.theta": 4 * np.pi, "j2.a": 7.0,
              "base.rz": 2 * np.pi + 0.1}
    for name, dx in turned.items():
        x[ps.index(name)] += dx
    y = within_half_a_turn(ps, x)
    change = dict(zip(ps.names, y - ps.nominal))
    assert change["j3.alpha"] == pytest.approx(1e-3) and change["j4.theta"] == pytest.approx(-2e-3)
    assert change["j5.theta"] == pytest.approx(0.0, abs=1e-12)
    assert change["j2.a"] == 7.0 and change["base.rz"] == 2 * np.pi + 0.1  # lengths and the frame untouched
    q = np.random.default_rng(0).uniform(-2, 2, (5, 6))
    np.testing.assert_allclose(fk(with_parameters(chain, y[:ps.n_kin]), q), fk(with_parameters(chain, x[:ps.n_kin]), q),
                               atol=1e-9)


def test_exact_rows_give_a_zero_covariance_not_nan():
    # sweep 10: a fit of the nominal model's own positions (rss 0) divided the information by sigma_hat^2 = 0
    import warnings

    chain = load_model("aubo_i5").chain
    ps = parameter_set(chain, {"T1": np.array([0.0, 0.0, 0.1])}, 3)
    q = np.random.default_rng(0).uniform(-1.0, 1.0, size=(30, chain.dof))
    xyz = Problem(chain, ps, Data.from_rows(q, np.zeros((30, 3)), 1e-5, ["T1"] * 30, ["T1"])).predict(
        State(ps.nominal.copy()))[0]
    pb = Problem(chain, ps, Data.from_rows(q, xyz, 1e-5, ["T1"] * 30, ["T1"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = identify(pb, State(ps.nominal.copy()), free_mask(chain, ps, "registration"), outlier_threshold=None,
                       start=False)
    assert fit.sigma_hat < 1e-6 and np.isfinite(fit.cov).all() and np.abs(fit.cov).max() < 1e-20


def test_a_target_the_rounds_leave_few_rows_says_what_its_estimate_rests_on(clean):
    # sweep 21B: a faulty reflector's target kept by 1-4 of its rows was "estimated" with a sigma 10x below its
    # error, without a word
    pb = clean[0]
    d = pb.data
    xyz = d.xyz.copy()
    rng = np.random.default_rng(4)
    mine = np.flatnonzero(d.target == 1)
    bad = mine[3:]  # all but three rows of T2 2 mm off, each its own way
    v = rng.normal(size=(len(bad), 3))
    xyz[bad] += 2e-3 * v / np.linalg.norm(v, axis=1)[:, None]
    fit = identify(Problem(pb.chain, pb.ps, Data(d.q, xyz, d.sigma, d.target), pb.fun), State(pb.ps.nominal.copy()),
                   free_mask(pb.chain, pb.ps, "geometric"))
    assert set(bad) == set(fit.outliers)
    t2 = pb.ps.targets[1]
    assert any(n.startswith(f"target {t2} rests on 3 of its {len(mine)} rows") for n in fit.notes), fit.notes
