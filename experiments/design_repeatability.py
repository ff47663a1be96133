"""Does ``calib design``'s predicted error hold when the robot is not perfectly repeatable?

design.json's ``predicted_rms_mm`` is the RMS position error, over task poses, that the parameter uncertainty
of a calibration leaves when the rows' only error is the instrument's noise; ``--repeatability-mm RP``
adds ``predicted_rms_with_repeatability_mm``, the robot's repeatability taken as an isotropic normal error the
targets of a pose share (RP_l / 3.616 per coordinate). This study checks both against the actual error.

For each robot and joint jitter (the virtual cell's repeatability, rad per joint per pose), for each of a few
true robots (:func:`calib.virtual_cell.make_cell`): a design of N poses for the cell (its frame and nominal
targets in a cell.toml, 1000 random hidden poses as the I criterion's task poses); the robot's RP_l is what its
jitter gives at the chosen poses (the RMS over poses and targets of the jitter through the true robot's joint
Jacobian, per coordinate, times 3.616: the figure an ISO 9283 test of that robot would read, on average); then
``seeds`` measurements of the chosen poses with fresh tracker noise and jitter, ``calib identify``'s
``calibrate`` on each (``--select none``: the design predicts the full model's error), and the actual RMS
error of the calibrated model at the hidden poses, noiseless, in the measurement frame (the frame's and the
targets' estimates count, as in the prediction). Ratio: RMS over seeds of the actual RMS / the prediction.

    python experiments/design_repeatability.py [--robots aubo_i5 ur5 abb_irb120] [--jitter 0 1e-5 2e-5]
        [--poses 30] [--truths 3] [--seeds 12] [--out experiments/results/design_repeatability.md]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from calib.frames import xyz_rpy_from_transform
from calib.measurements import load_set
from calib.robots.model_file import load_model
from calib.robots.predict import predict_positions
from calib.virtual_cell import DEG, PRESETS, _poses_csv, make_cell, measure
from calib.workflows.design import RP_PER_SIGMA, design
from calib.workflows.identify import calibrate

MM = 1e-3


def cell_toml(robot: str, cell) -> str:
    """A cell.toml of the virtual cell: its tracker, nominal targets and true frame (mm, deg)."""
    xyz, rpy = xyz_rpy_from_transform(cell.truth.measurement_to_base)
    targets = "\n".join(f"{k} = [{', '.join(f'{x / MM:.3f}' for x in v)}]" for k, v in cell.nominal.targets.items())
    return (f'[robot]\nmodel = "{robot}"\n[units]\nlength = "mm"\nangle = "deg"\n[instrument]\n'
            f'kind = "laser_tracker"\nsigma = {cell.tracker.a / MM:.6f}\nsigma_per_m = {cell.tracker.b / MM:.7f}\n'
            f"[targets]\n{targets}\n[frames]\nmeasurement_to_base = {{ xyz = [{', '.join(f'{v / MM:.4f}' for v in xyz)}], "
            f"rpy = [{', '.join(f'{v / DEG:.6f}' for v in rpy)}] }}\n")


def jitter_sigma(cell, q: np.ndarray, jitter: float) -> float:
    """RMS per coordinate (m) of the targets' displacement by a joint jitter (rad, 1 sigma per joint) at poses
    q (n, dof), through the true robot's joint Jacobian (central differences, 1e-6 rad)."""
    names = list(cell.truth.targets)
    rows, tn = np.repeat(q, len(names), axis=0), np.tile(names, len(q))
    h, total = 1e-6, 0.0
    for j in range(q.shape[1]):
        dq = np.zeros(q.shape[1])
        dq[j] = h
        d = (predict_positions(cell.truth, rows + dq, tn) - predict_positions(cell.truth, rows - dq, tn)) / (2 * h)
        total += float(np.sum(d * d))
    return jitter * float(np.sqrt(total / (3 * len(rows))))


def one_case(robot: str, jitter: float, n: int, truths: int, seeds: int, work: Path) -> list[dict]:
    model = load_model(robot)
    preset = replace(PRESETS["default"], repeatability=jitter)
    qf = np.array([MM if j.kind == "prismatic" else DEG for j in model.chain.joints])
    out = []
    for t in range(truths):
        cell = make_cell(model, np.random.default_rng(100 + t), preset)
        folder = work / f"{robot}_{jitter:g}_{t}"
        folder.mkdir(parents=True)
        text = cell_toml(robot, cell)
        (folder / "cell.toml").write_text(text)
        hq = np.random.default_rng([t, 77]).uniform(model.chain.lower, model.chain.upper, (1000, model.chain.dof))
        hq = np.round(hq / qf, 6) * qf
        (folder / "hidden.csv").write_text("pose," + ",".join(f"q{i + 1}" for i in range(model.chain.dof)) + "\n"
                                           + "\n".join(f"H{i}," + ",".join(f"{v:.6f}" for v in row / qf)
                                                       for i, row in enumerate(hq)) + "\n")
        probe = design(robot, n, cell_path=str(folder / "cell.toml"), task_poses=str(folder / "hidden.csv"), seed=t)
        q = np.round(probe.q / qf, 8) * qf
        rp = RP_PER_SIGMA * jitter_sigma(cell, q, jitter) / MM
        d = design(robot, n, cell_path=str(folder / "cell.toml"), task_poses=str(folder / "hidden.csv"), seed=t,
                   repeatability_mm=rp or None)
        names = list(cell.truth.targets)
        hrows, htn = np.repeat(hq, len(names), axis=0), np.tile(names, len(hq))
        true_h = predict_positions(cell.truth, hrows, htn)
        errs = []
        for s in range(seeds):
            pi, tn, xyz = measure(cell, q, np.random.default_rng([t, s, 9]))
            sdir = folder / f"set{s}"
            sdir.mkdir()
            (sdir / "cell.toml").write_text(text)
            (sdir / "poses.csv").write_text(_poses_csv("P", pi, tn, q, xyz, MM, qf))
            res = calibrate(load_set(sdir), select="none")
            e = predict_positions(res.model, hrows, htn) - true_h
            errs.append(float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) / MM)
        c = d.result["chosen"]
        actual = float(np.sqrt(np.mean(np.square(errs))))
        out.append({"robot": robot, "jitter": jitter, "truth": t, "rp": rp, "actual": actual,
                    "pred": c["predicted_rms_mm"], "pred_rp": c.get("predicted_rms_with_repeatability_mm")})
        print(out[-1], flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", nargs="+", default=["aubo_i5", "ur5", "abb_irb120"])
    ap.add_argument("--jitter", nargs="+", type=float, default=[0.0, 1e-5, 2e-5])
    ap.add_argument("--poses", type=int, default=30)
    ap.add_argument("--truths", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--out", default="experiments/results/design_repeatability.md")
    a = ap.parse_args(argv)
    t0 = time.time()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for robot in a.robots:
            for jitter in a.jitter:
                rows += one_case(robot, jitter, a.poses, a.truths, a.seeds, Path(tmp))
    lines = [f"`python experiments/design_repeatability.py {' '.join(argv or sys.argv[1:])}` on {platform.node()}, "
             f"{time.strftime('%Y-%m-%d %H:%M')}, {time.time() - t0:.0f} s; {a.poses} designed poses (D, exchange), "
             f"{a.seeds} measurements of them per true robot, `--select none`.", "",
             "| robot | jitter rad | true robot | RP_l mm | actual RMS mm | predicted mm | actual / predicted | "
             "predicted with RP mm | actual / predicted with RP |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        with_rp = f"{r['pred_rp']:.4f} | {r['actual'] / r['pred_rp']:.3f}" if r["pred_rp"] else "- | -"
        lines.append(f"| {r['robot']} | {r['jitter']:g} | {r['truth']} | {r['rp']:.4f} | {r['actual']:.4f} | "
                     f"{r['pred']:.4f} | {r['actual'] / r['pred']:.3f} | {with_rp} |")
    ratios = [r["actual"] / (r["pred_rp"] or r["pred"]) for r in rows]
    lines += ["", f"actual / predicted (with RP where the robot jitters): {min(ratios):.3f} to {max(ratios):.3f} over "
              f"{len(rows)} cases, RMS {float(np.sqrt(np.mean(np.square(ratios)))):.3f}."]
    text = "\n".join(lines) + "\n"
    Path(a.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
