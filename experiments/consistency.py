"""Statistical consistency of the identification on virtual cells, where the truth is known.

One virtual calibration (:func:`virtual_fit`): a fresh true robot (geometric errors and tracker noise only),
random calibration poses, a geometric fit; then the normalised errors of the estimated kinematic parameters,
the whitened error (NEES), and the noiseless validation error against its Cramer-Rao prediction
``mean over rows of trace(J_v Cov J_v^T)``. The acceptance tests and ``experiments/identify_statistics.py``
share it (the tests load it by path, as they load the pose-set study).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from calib.robots.chain import parameter_values
from calib.robots.compliance import gravity_torques
from calib.robots.predict import predict_positions
from calib.virtual_cell import PRESETS, VirtualCell, make_cell, measure, random_poses
from identification.flange import flange_functions
from identification.parameters import free_mask, parameter_set
from identification.problem import Data, Problem, State
from identification.solver import Fit, identify


@dataclass(frozen=True, eq=False)
class VirtualFit:
    """A virtual calibration and its consistency statistics (SI; mean squares in m^2 per row)."""

    fit: Fit
    names: list[str]  # the estimated kinematic parameters compared with the truth
    z: np.ndarray  # (k,) (estimate - truth) / std
    nees: float  # e^T Cov^-1 e / k
    act_ms: float  # mean squared validation error
    pred_ms: float  # its Cramer-Rao prediction


def cell_data(cell: VirtualCell, q, xyz, target_names, tau=None, sigma=None) -> Data:
    """Rows of a virtual cell as identification data; sigma defaults to the tracker's a + b * distance."""
    if sigma is None:
        sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    return Data.from_rows(q, xyz, sigma, target_names, list(cell.nominal.targets), tau)


def validation_errors(cell: VirtualCell, fit: Fit, ps, fun, n: int, rng, compliance: bool = False):
    """(actual, predicted) mean squared position error (m^2) of a fit on n noiseless validation poses."""
    qv = random_poses(cell, n, rng)
    tnames = list(cell.nominal.targets)
    rows, tv = np.repeat(qv, len(tnames), axis=0), np.tile(tnames, n)
    y = predict_positions(cell.truth, rows, tv)  # noiseless, with the true compliance when there is one
    tau = gravity_torques(cell.nominal, rows) if compliance else None
    pb = Problem(cell.nominal.chain, ps, cell_data(cell, rows, y, tv, tau, sigma=np.ones(len(y))), fun)
    r, J = pb.residuals_and_jacobian(fit.state)
    Jv = J[:, fit.estimated]
    predicted = float(np.einsum("ij,jk,ik->", Jv, fit.cov, Jv)) / len(y)
    return float(r @ r) / len(y), predicted


def virtual_fit(model, seed: int, n_cal: int = 60, n_val: int = 30, fun=None) -> VirtualFit:
    """One virtual calibration of ``model`` (geometric level, preset "default" without joint jitter)."""
    fun = fun or flange_functions(model.chain)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=0.0))
    q = random_poses(cell, n_cal, rng)
    pose, tn, xyz = measure(cell, q, rng)
    chain = cell.nominal.chain
    ps = parameter_set(chain, cell.nominal.targets, 3)
    pb = Problem(chain, ps, cell_data(cell, q[pose], xyz, tn), fun)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(chain, ps, "geometric"))
    truth = parameter_values(cell.truth.chain)
    kin = np.flatnonzero(fit.estimated < ps.n_kin)  # estimated kinematic parameters: the truth is representable
    idx = fit.estimated[kin]
    e = fit.state.x[idx] - truth[idx]
    nees = float(e @ np.linalg.solve(fit.cov[np.ix_(kin, kin)], e)) / len(kin)
    act, pred = validation_errors(cell, fit, ps, fun, n_val, rng)
    return VirtualFit(fit, [ps.names[i] for i in idx], e / fit.std[kin], nees, act, pred)
