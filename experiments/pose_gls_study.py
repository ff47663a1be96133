"""Would weighting the fit by the pose noise model help? Feasible generalised least squares against the
default fit, on virtual cells whose robot jitters between poses.

The default fit (``identification.solver.identify``) weights every row by its instrument sigma; when the rows
of a pose share an error (``identification.solver.PoseNoise``: s within, t shared, per coordinate), the
efficient fit whitens each pose's residuals: the pose-mean part of its rows (variance s^2 + n_k t^2) is scaled
by s / sqrt(s^2 + n_k t^2) against the rest (variance s^2). Here that fit is made by Gauss-Newton steps on the
whitened residuals from the default fit's solution (with its s and t), on the default fit's estimated
parameters, and both fits are scored on 300 noiseless hidden poses (RMS position error, mm). A study, not the
toolkit's fit: the default stays unless this shows a clear gain.

    python experiments/pose_gls_study.py [--seeds 5] [--out experiments/results/pose_gls.md]
"""

from __future__ import annotations

import argparse
import sys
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
from identification.solver import identify  # noqa: E402

CASES = [(1, 0.0), (1, 1e-5), (1, 6e-5), (5, 6e-5), (1, 2e-4), (5, 2e-4)]  # (readings per target, jitter per pose, rad)


def whitened(pb: Problem, state: State, est: np.ndarray, s: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (m n_res,) and Jacobian (m n_res, k) with each pose's mean part scaled against the rest."""
    r, J = pb.residuals_and_jacobian(state)
    r, J = r.reshape(pb.m, pb.n_res).copy(), J[:, est].reshape(pb.m, pb.n_res, len(est)).copy()
    for k in range(pb.n_poses):
        rows = np.flatnonzero(pb.pose == k)
        alpha = s / np.sqrt(s * s + len(rows) * t * t)
        for X in (r, J):
            mean = X[rows].mean(axis=0)
            X[rows] -= (1.0 - alpha) * mean
    return r.ravel(), J.reshape(-1, len(est))


def gls(pb: Problem, fit, steps: int = 6) -> State:
    """The whitened fit, from the default fit's state, with its pose noise (Gauss-Newton)."""
    s, t = fit.pose_noise.within, fit.pose_noise.shared
    state, est = fit.state, fit.estimated
    for _ in range(steps):
        r, J = whitened(pb, state, est, s, t)
        dx = np.linalg.lstsq(J, -r, rcond=None)[0]
        x = state.x.copy()
        x[est] += dx
        state = replace(state, x=x).folded(pb.ps)
    return state


def one(model_name: str, samples: int, jitter: float, seed: int, fun) -> tuple[float, float]:
    """(default, whitened): RMS error (mm) of 300 noiseless hidden poses."""
    model = load_model(model_name)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=jitter))
    q = random_poses(cell, 40, rng)
    pose, tn, xyz = measure(cell, q, rng, samples)
    ps = parameter_set(cell.nominal.chain, cell.nominal.targets, 3)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    pb = Problem(cell.nominal.chain, ps, Data.from_rows(q[pose], xyz, sigma, tn, list(cell.nominal.targets)), fun)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(cell.nominal.chain, ps, "geometric"), outlier_threshold=None)
    out = []
    for state in (fit.state, gls(pb, fit)):
        actual, _ = validation_errors(cell, replace(fit, state=state), ps, fun, 300, np.random.default_rng(seed + 1000))
        out.append(float(np.sqrt(actual) * 1e3))
    return out[0], out[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--robots", default="aubo_i5,ur5,abb_irb120")
    ap.add_argument("--out", default=str(HERE / "results" / "pose_gls.md"))
    a = ap.parse_args(argv)
    robots = a.robots.split(",")
    funs = {r: flange_functions(load_model(r).chain) for r in robots}
    lines = ["# Pose noise in the fit: whitened (feasible GLS) against the default fit", "",
             f"`python experiments/pose_gls_study.py --seeds {a.seeds}`: RMS error of 300 noiseless hidden poses (mm), "
             "mean over the seeds; 40 calibration poses, 3 targets each; the jitter is shared by a pose's rows.", "",
             "| robot | readings per target | jitter per pose, rad | default fit | whitened fit | whitened / default |",
             "|---|---|---|---|---|---|"]
    for r in robots:
        for samples, jitter in CASES:
            res = np.array([one(r, samples, jitter, seed, funs[r]) for seed in range(a.seeds)])
            ratio = res[:, 1] / res[:, 0]
            lines.append(f"| {r} | {samples} | {jitter:g} | {res[:, 0].mean():.4f} | {res[:, 1].mean():.4f} | "
                         f"{ratio.mean():.3f} ({ratio.min():.3f}-{ratio.max():.3f}) |")
            print(lines[-1], flush=True)
    Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
