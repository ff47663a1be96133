"""Several rows per pose on virtual cells whose robot jitters between poses (the targets and samples of a pose
share the jitter; the tracker's noise is each row's own), 40 calibration poses, 3 targets, geometric level, 300
noiseless hidden poses. Two questions:

- ``--study covariance``: does the covariance describe the error of hidden poses? The RMS actual error over the
  RMS predicted by the covariance, for the covariance that allows for the error a pose's rows share
  (identification.solver.PoseNoise, the default: a shift, the rows' own error and the joints' jitter), for the
  same with the two-component split (shift and own) and for ``sigma_hat^2 (J^T J)^-1`` (every row counted as
  independent). 1.0 is a covariance that tells the truth; above 1, it claims too much.
- ``--study gls``: would weighting the fit by that model help? The efficient fit whitens each pose's residuals:
  the pose-mean part of its rows (variance s^2 + n_k t^2, the two-component split) is scaled by
  s / sqrt(s^2 + n_k t^2) against the rest (variance s^2). That fit is made by Gauss-Newton steps on the
  whitened residuals from the default fit's solution (with its s and t, on its estimated parameters); both fits
  are scored by the RMS error of the hidden poses (mm). A study, not the toolkit's fit.

    python experiments/pose_noise_study.py [--study covariance|gls] [--seeds 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from consistency import validation_errors  # noqa: E402

from calib.robots.model_file import load_model  # noqa: E402
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses  # noqa: E402
from identification.flange import flange_functions  # noqa: E402
from identification.parameters import free_mask, parameter_set  # noqa: E402
from identification.problem import Data, Problem, State  # noqa: E402
from identification import solver  # noqa: E402
from identification.solver import identify  # noqa: E402


def virtual_calibration(model_name: str, samples: int, jitter: float, seed: int, fun, **identify_options):
    """(cell, problem, fit) of one virtual calibration: ``samples`` readings of each target at 40 poses, the
    robot's joints jittering by ``jitter`` (rad, 1 sigma) per pose."""
    model = load_model(model_name)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=jitter))
    q = random_poses(cell, 40, rng)
    pose, tn, xyz = measure(cell, q, rng, samples)
    ps = parameter_set(cell.nominal.chain, cell.nominal.targets, 3)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    pb = Problem(cell.nominal.chain, ps, Data.from_rows(q[pose], xyz, sigma, tn, list(cell.nominal.targets)), fun)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(cell.nominal.chain, ps, "geometric"), **identify_options)
    return cell, pb, fit


def hidden(cell, fit, pb, fun, seed: int) -> tuple[float, float]:
    """(actual, predicted) mean squared error (m^2) of 300 noiseless hidden poses (the same ones for a seed)."""
    return validation_errors(cell, fit, pb.ps, fun, 300, np.random.default_rng(seed + 1000))


@contextmanager
def two_components():
    """The pose noise split into the shift and the rows' own error only (the joints' jitter not split off)."""
    split, solver._joint_split = solver._joint_split, lambda *args: None
    try:
        yield
    finally:
        solver._joint_split = split


def covariance_ratios(model_name: str, samples: int, jitter: float, seed: int, fun) -> tuple[float, float, float]:
    """(three components, two, independent): RMS actual / RMS predicted error of hidden poses for one virtual
    calibration, with its covariance (the joints' jitter split off where the rows allow), with the two-component
    split alone (shift and own; the joint split switched off) and with every row independent."""
    cell, pb, fit = virtual_calibration(model_name, samples, jitter, seed, fun)
    A = pb.evaluate(fit.state, fit.weights).normal_equations(fit.estimated)[0]
    naive = replace(fit, cov=fit.sigma_hat ** 2 * np.linalg.inv(A))
    with two_components():
        two = replace(fit, cov=solver.covariance(pb, fit.state, fit.estimated, fit.weights)[0])
    return tuple(float(np.sqrt(a / p)) for a, p in (hidden(cell, f, pb, fun, seed) for f in (fit, two, naive)))


def whitened(pb: Problem, state: State, est: np.ndarray, s: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (m n_res,) and Jacobian (m n_res, k) with each pose's mean part scaled against the rest."""
    r, J = pb.residuals_and_jacobian(state)
    r, J = r.reshape(pb.m, pb.n_res).copy(), J[:, est].reshape(pb.m, pb.n_res, len(est)).copy()
    for k in range(pb.n_poses):
        rows = np.flatnonzero(pb.pose == k)
        alpha = s / np.sqrt(s * s + len(rows) * t * t)
        for X in (r, J):
            X[rows] -= (1.0 - alpha) * X[rows].mean(axis=0)
    return r.ravel(), J.reshape(-1, len(est))


def gls(pb: Problem, fit, steps: int = 6) -> State:
    """The whitened fit, from the default fit's state, with its pose noise (Gauss-Newton)."""
    s, t = fit.pose_noise.within, fit.pose_noise.shared
    state, est = fit.state, fit.estimated
    for _ in range(steps):
        r, J = whitened(pb, state, est, s, t)
        x = state.x.copy()
        x[est] += np.linalg.lstsq(J, -r, rcond=None)[0]
        state = replace(state, x=x).folded(pb.ps)
    return state


def gls_errors(model_name: str, samples: int, jitter: float, seed: int, fun) -> tuple[float, float]:
    """(default, whitened): RMS error (mm) of the hidden poses (the whitening by the two-component split)."""
    with two_components():
        cell, pb, fit = virtual_calibration(model_name, samples, jitter, seed, fun, outlier_threshold=None)
    return tuple(float(np.sqrt(hidden(cell, replace(fit, state=st), pb, fun, seed)[0]) * 1e3)
                 for st in (fit.state, gls(pb, fit)))


STUDIES = {  # study: (function, cases (readings per target, jitter rad), title, what the figures are, column
    # header, results file)
    "covariance": (covariance_ratios, [(1, 0.0), (1, 1e-5), (1, 6e-5), (5, 1e-5), (5, 6e-5)],
                   "Pose noise: does the covariance describe hidden poses?",
                   "RMS actual / RMS predicted error (1.0: the covariance tells the truth; above 1 it claims "
                   "too much)",
                   "shift, own and joints (the default) | shift and own | every row independent |", "pose_noise.md"),
    "gls": (gls_errors, [(1, 0.0), (1, 1e-5), (1, 6e-5), (5, 6e-5), (1, 2e-4), (5, 2e-4)],
            "Pose noise in the fit: whitened (feasible GLS) against the default fit", "RMS error (mm)",
            "default fit, mm | whitened fit, mm | whitened / default |", "pose_gls.md"),
}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="covariance", choices=list(STUDIES))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--robots", default="aubo_i5,ur5,abb_irb120")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    fn, cases, title, what, columns, out = STUDIES[a.study]
    robots = a.robots.split(",")
    funs = {r: flange_functions(load_model(r).chain) for r in robots}
    lines = [f"# {title}", "",
             f"`python experiments/pose_noise_study.py --study {a.study} --seeds {a.seeds}`: {what} of 300 "
             "noiseless hidden poses, mean over the seeds (range); 40 calibration poses, 3 targets each; the jitter is shared by a "
             "pose's rows, the tracker noise (0.01 mm + 0.4 um/m) is each row's own.", "",
             f"| robot | readings per target | jitter per pose, rad | {columns}",
             "|---" * (3 + columns.count("|")) + "|"]
    for r in robots:
        for samples, jitter in cases:
            res = np.array([fn(r, samples, jitter, seed, funs[r]) for seed in range(a.seeds)])
            if a.study == "gls":
                res = np.column_stack([res, res[:, 1] / res[:, 0]])
            cells = [f"{res[:, k].mean():.4g} ({res[:, k].min():.4g}-{res[:, k].max():.4g})"
                     for k in range(res.shape[1])]
            lines.append(f"| {r} | {samples} | {jitter:g} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    Path(a.out or HERE / "results" / out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
