"""Monte Carlo check of the identification statistics on virtual cells (geometric errors + Gaussian noise).

For every built-in robot (aubo_i5, ur5, abb_irb120) and many seeds: draw a true robot (calib.virtual_cell,
repeatability 0), measure calibration poses with tracker noise, identify at level ``geometric`` and compare

- the normalised errors ``(estimate - truth) / std`` of the estimated kinematic parameters (those the true
  robot can represent: the indices < n_kin that identifiability kept): their mean square should be ~1;
- the whitened error ``e^T Cov^-1 e / k`` (NEES) of the same parameters: should be ~1;
- the error of the calibrated model on NOISELESS validation poses against its Cramer-Rao expectation
  ``sqrt(mean_rows trace(J_v Cov J_v^T))``: the ratio should be ~1.

Writes experiments/results/identify_statistics.md. Usage:

    python experiments/identify_statistics.py [--seeds 200] [--poses 60] [--validation 30]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import consistency
from calib.robots.model_file import load_model
from identification.flange import flange_functions

ROBOTS = ("aubo_i5", "ur5", "abb_irb120")


def virtual_fit(model, seed: int, n_cal: int = 60, n_val: int = 30, fun=None) -> dict:
    """One virtual calibration (:func:`consistency.virtual_fit`); returns a dict of statistics."""
    v = consistency.virtual_fit(model, seed, n_cal, n_val, fun)
    fit = v.fit
    return {"z2": float(np.mean(v.z ** 2)), "z": v.z, "names": v.names, "nees": v.nees, "k": len(v.z),
            "pred_ms": v.pred_ms, "act_ms": v.act_ms, "sigma_hat": fit.sigma_hat, "status": fit.status,
            "outliers": len(fit.outliers), "iterations": fit.iterations,
            "n_unident": len(fit.identifiability.unidentifiable)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--poses", type=int, default=60)
    ap.add_argument("--validation", type=int, default=30)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "identify_statistics.md"))
    a = ap.parse_args(argv)
    rows = []
    t_start = time.time()
    for name in ROBOTS:
        model = load_model(name)
        fun = flange_functions(model.chain)
        res = []
        t0 = time.time()
        for seed in range(a.seeds):
            res.append(virtual_fit(model, seed, a.poses, a.validation, fun))
        dt = time.time() - t0
        z = np.concatenate([r["z"] for r in res])
        z2 = np.array([r["z2"] for r in res])
        nees = np.array([r["nees"] for r in res])
        crb = np.sqrt(np.mean([r["act_ms"] for r in res]) / np.mean([r["pred_ms"] for r in res]))
        crb_seed = np.sqrt(np.array([r["act_ms"] / r["pred_ms"] for r in res]))
        row = {"robot": name, "seeds": a.seeds, "k": int(np.median([r["k"] for r in res])),
               "ms_z": float(np.mean(z ** 2)), "ms_z_se": float(np.std(z2) / np.sqrt(len(z2))),
               "mean_z": float(np.mean(z)), "frac_2sig": float(np.mean(np.abs(z) > 2)),
               "nees": float(np.mean(nees)), "nees_se": float(np.std(nees) / np.sqrt(len(nees))),
               "crb_ratio": float(crb), "crb_seed_median": float(np.median(crb_seed)),
               "pred_rms_um": float(np.sqrt(np.mean([r["pred_ms"] for r in res])) * 1e6),
               "act_rms_um": float(np.sqrt(np.mean([r["act_ms"] for r in res])) * 1e6),
               "sigma_hat": float(np.mean([r["sigma_hat"] for r in res])),
               "converged": sum(r["status"] == "converged" for r in res),
               "outlier_rows": sum(r["outliers"] for r in res), "s_per_fit": dt / a.seeds}
        per = {}
        for r in res:
            for n, v in zip(r["names"], r["z"]):
                per.setdefault(n, []).append(v)
        row["per_parameter"] = {n: (float(np.mean(np.square(v))), len(v)) for n, v in per.items()}
        rows.append(row)
        print({k: v for k, v in row.items() if k != "per_parameter"}, flush=True)
    lines = [
        "# Identification statistics on virtual cells",
        "",
        (f"`python experiments/identify_statistics.py --seeds {a.seeds} --poses {a.poses} --validation "
         f"{a.validation}` ({time.time() - t_start:.0f} s). Preset `default` with repeatability 0 (geometric "
         f"errors + tracker noise only), {a.poses} calibration poses x 3 targets, level `geometric`, "
         f"{a.validation} noiseless validation poses x 3 targets per seed."),
        "",
        ("- `MS(z)`: mean square of z = (estimate - truth) / std over the estimated kinematic parameters of all "
         "seeds (expected 1; +- standard error over seeds); `mean z`, `|z|>2`: expected 0 and 0.046."),
        "- `NEES/k`: whitened error e^T Cov^-1 e / k per seed, averaged (expected 1).",
        ("- `CRB ratio`: validation RMS error / Cramer-Rao prediction sqrt(mean trace(J_v Cov J_v^T)), pooled "
         "over seeds (expected 1); `median/seed`: median of the per-seed ratios."),
        "",
        ("| robot | seeds | k | MS(z) | mean z | \\|z\\|>2 | NEES/k | CRB ratio | median/seed | predicted RMS um "
         "| actual RMS um | mean sigma_hat | converged | outlier rows | s/fit |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robot']} | {r['seeds']} | {r['k']} | {r['ms_z']:.3f} +- {r['ms_z_se']:.3f} | {r['mean_z']:+.3f} "
            f"| {r['frac_2sig']:.3f} | {r['nees']:.3f} +- {r['nees_se']:.3f} | {r['crb_ratio']:.3f} "
            f"| {r['crb_seed_median']:.3f} | {r['pred_rms_um']:.2f} | {r['act_rms_um']:.2f} | {r['sigma_hat']:.3f} "
            f"| {r['converged']}/{r['seeds']} | {r['outlier_rows']} | {r['s_per_fit']:.3f} |")
    names = list(dict.fromkeys(n for r in rows for n in r["per_parameter"]))
    lines += ["", "Mean square of z per parameter (expected 1, standard error ~ sqrt(2 / seeds)):", "",
              "| parameter | " + " | ".join(r["robot"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for n in names:
        cells = [f"{r['per_parameter'][n][0]:.2f}" if n in r["per_parameter"] else "-" for r in rows]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
