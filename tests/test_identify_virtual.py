"""Identification on virtual cells (calib.virtual_cell): the statistics are honest and compliance removes its floor.

- Geometric errors + Gaussian tracker noise only (repeatability 0), every built-in robot, a few seeds: the
  normalised errors (estimate - truth) / std of the estimated kinematic parameters have mean square ~1, and
  the calibrated model predicts noiseless validation poses as well as the Cramer-Rao expectation
  sqrt(mean_rows trace(J_v Cov J_v^T)) says (the full Monte Carlo: experiments/identify_statistics.py).
- A virtual AUBO-i5 with joint compliance: level ``geometric`` leaves a floor far above the noise, level
  ``compliance`` (gravity torques from the mass model) brings the validation error down to it; in memory and
  end to end through calib.workflows.identify on a simulated set.
"""

from dataclasses import replace

import numpy as np
import pytest

from consistency import cell_data, validation_errors, virtual_fit

from calib.measurements import load_set
from calib.robots.compliance import gravity_torques
from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses, simulate_set
from calib.workflows.identify import calibrate
from identification.flange import flange_functions
from identification.parameters import free_mask, parameter_set
from identification.problem import Problem, State
from identification.solver import identify

ROBOTS = ("aubo_i5", "ur5", "abb_irb120")
SEEDS = range(12)
N_CAL, N_VAL = 60, 30


def _virtual_fit(name, seed):
    v = virtual_fit(load_model(name), seed, N_CAL, N_VAL)
    return v.fit, v.z, v.nees, v.act_ms, v.pred_ms


@pytest.fixture(scope="module")
def runs():
    return {name: [_virtual_fit(name, seed) for seed in SEEDS] for name in ROBOTS}


@pytest.mark.parametrize("name", ROBOTS)
def test_fits_converge_cleanly(runs, name):
    for fit, *_ in runs[name]:
        assert fit.status == "converged" and len(fit.outliers) == 0
        assert 0.85 < fit.sigma_hat < 1.15
        names = {fit.identifiability.unidentifiable[k][0] for k in range(len(fit.identifiability.unidentifiable))}
        assert len(names) == 6 and fit.identifiability.condition_number < 1e3


@pytest.mark.parametrize("name", ROBOTS)
def test_normalised_parameter_errors(runs, name):
    z = np.concatenate([r[1] for r in runs[name]])
    ms = float(np.mean(z ** 2))
    assert 0.7 <= ms <= 1.3, ms
    assert abs(np.mean(z)) < 0.25
    nees = np.mean([r[2] for r in runs[name]])  # whitened: less scatter
    assert 0.7 <= nees <= 1.3, nees  # 12 seeds x ~27 parameters: 1 sigma of the mean is about 0.08


@pytest.mark.parametrize("name", ROBOTS)
def test_validation_error_matches_cramer_rao(runs, name):
    act = np.mean([r[3] for r in runs[name]])
    pred = np.mean([r[4] for r in runs[name]])
    ratio = np.sqrt(act / pred)
    assert 1 / 1.5 <= ratio <= 1.5, ratio
    assert np.sqrt(pred) < 10e-6  # a few um with this design and a tracker of ~9 um per coordinate


def test_compliance_removes_the_floor_geometric_leaves():
    model = load_model("aubo_i5")
    assert model.masses  # the built-in AUBO-i5 has a mass model
    fun = flange_functions(model.chain)
    rng = np.random.default_rng(0)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=0.0), compliance=True)
    assert np.median(list(cell.truth.compliance.values())) == pytest.approx(2e-5, rel=0.5)  # the simulator's size
    q = random_poses(cell, N_CAL, rng)
    pose, tn, xyz = measure(cell, q, rng)
    chain = cell.nominal.chain
    ps = parameter_set(chain, cell.nominal.targets, 3)
    tau = gravity_torques(cell.nominal, q[pose])
    noise = float(np.sqrt(np.mean(3 * (cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)) ** 2)))
    val_rng = np.random.default_rng(100)
    res = {}
    for level in ("geometric", "compliance"):
        pb = Problem(chain, ps, cell_data(cell, q[pose], xyz, tn, tau if level == "compliance" else None), fun)
        fit = identify(pb, State(ps.nominal.copy()), free_mask(chain, ps, level))
        act, pred = validation_errors(cell, fit, ps, fun, N_VAL, np.random.default_rng(val_rng.integers(1 << 30)),
                                compliance=level == "compliance")
        res[level] = (fit, np.sqrt(act), np.sqrt(pred))
    geo, comp = res["geometric"], res["compliance"]
    # the simulator's compliance (~2e-5 rad/(N m)) is visible to a geometric model: a floor far above the noise
    assert geo[1] > 2 * noise and geo[0].sigma_hat > 2
    # the compliance level fits it: the error is what the measurement noise leaves (Cramer-Rao), sigma_hat ~ 1
    assert comp[1] <= 1.5 * comp[2], (comp[1], comp[2])
    assert comp[1] < 0.5 * noise and 0.85 < comp[0].sigma_hat < 1.15
    assert geo[1] > 10 * comp[1]
    k = {ps.names[j]: comp[0].state.x[j] for j in comp[0].estimated if ps.names[j].endswith(".k")}
    assert len(k) >= 5  # the joints gravity loads are estimated


def test_compliance_level_end_to_end(tmp_path):
    """The same through files and calib.workflows.identify (preset default, with the robot's repeatability jitter)."""
    simulate_set("aubo_i5", tmp_path / "set", 60, 40, seed=3, compliance=True)
    mset = load_set(tmp_path / "set")
    geo = calibrate(mset, "geometric")
    comp = calibrate(mset, "compliance")
    floor = np.sqrt(3) * comp.statistics["instrument_sigma_mm"]  # tracker noise of one point, mm
    g, c = geo.validation.after.rms_mm, comp.validation.after.rms_mm
    assert g > 2 * floor  # the floor geometric leaves
    assert c < 1.5 * floor and g > 5 * c
    assert comp.statistics["sigma_hat"] < 1.3 < geo.statistics["sigma_hat"]
    assert not comp.outliers
