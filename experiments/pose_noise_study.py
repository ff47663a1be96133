"""Does the covariance describe the error of hidden poses when a pose has several rows? Virtual cells whose
robot jitters between poses (the targets and samples of a pose share the jitter; the tracker's noise is each
row's own), 40 calibration poses, 3 targets, geometric level: the RMS actual error of 300 noiseless hidden
poses over the RMS predicted by the covariance, for the covariance that allows for the error a pose's rows
share (identification.solver.PoseNoise, the default) and for ``sigma_hat^2 (J^T J)^-1`` (every row counted as
independent). 1.0 is a covariance that tells the truth; above 1, it claims too much.

    python experiments/pose_noise_study.py [--seeds 5] [--out experiments/results/pose_noise.md]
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

CASES = [  # (samples per target, joint jitter per pose rad)
    (1, 0.0), (1, 1e-5), (1, 6e-5), (5, 1e-5), (5, 6e-5)]


def ratios(model_name: str, samples: int, jitter: float, seed: int, fun) -> tuple[float, float]:
    """(split, independent): RMS actual / RMS predicted error of hidden poses for one virtual calibration."""
    model = load_model(model_name)
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=jitter))
    q = random_poses(cell, 40, rng)
    pose, tn, xyz = measure(cell, q, rng, samples)
    names = list(cell.nominal.targets)
    ps = parameter_set(cell.nominal.chain, cell.nominal.targets, 3)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    pb = Problem(cell.nominal.chain, ps, Data.from_rows(q[pose], xyz, sigma, tn, names), fun)
    fit = identify(pb, State(ps.nominal.copy()), free_mask(cell.nominal.chain, ps, "geometric"))
    A = pb.evaluate(fit.state, fit.weights).normal_equations(fit.estimated)[0]
    naive = replace(fit, cov=fit.sigma_hat ** 2 * np.linalg.inv(A))
    out = []
    for f in (fit, naive):
        actual, predicted = validation_errors(cell, f, ps, fun, 300, np.random.default_rng(seed + 1000))
        out.append(float(np.sqrt(actual / predicted)))
    return out[0], out[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--robots", default="aubo_i5,ur5,abb_irb120")
    ap.add_argument("--out", default=str(HERE / "results" / "pose_noise.md"))
    a = ap.parse_args(argv)
    robots = a.robots.split(",")
    funs = {r: flange_functions(load_model(r).chain) for r in robots}
    lines = ["# Pose noise: does the covariance describe hidden poses?", "",
             f"`python experiments/pose_noise_study.py --seeds {a.seeds}`: RMS actual / RMS predicted error of 300 "
             "noiseless hidden poses (1.0: the covariance tells the truth), mean over the seeds (range); 40 "
             "calibration poses, 3 targets each; the jitter is shared by a pose's rows, the tracker noise "
             "(0.01 mm + 0.4 um/m) is each row's own.", "",
             "| robot | samples per target | jitter per pose, rad | allowing for the shared error "
             "| every row independent |",
             "|---|---|---|---|---|"]
    for r in robots:
        for samples, jitter in CASES:
            res = np.array([ratios(r, samples, jitter, seed, funs[r]) for seed in range(a.seeds)])
            cells = [f"{res[:, k].mean():.2f} ({res[:, k].min():.2f}-{res[:, k].max():.2f})" for k in range(2)]
            lines.append(f"| {r} | {samples} | {jitter:g} | {cells[0]} | {cells[1]} |")
            print(lines[-1], flush=True)
    Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
