"""Model selection on virtual cells, where the truth is known: does the selected model predict hidden poses
better than the full set with few poses, and lose nothing with many?

Per robot, seed and case: a true robot (preset "default" without joint jitter; ``sparse``: only 5 parameters
in error, at twice the default size), calibration poses, the full geometric fit and the fit of the parameters
:func:`identification.selection.select_parameters` keeps, both from the same registration; then the RMS error
of each on 300 noiseless hidden poses, and the full fit's Cramer-Rao prediction of it (efficiency = actual /
predicted RMS). Printed: means over the seeds.

    python experiments/selection_study.py [--seeds 6] [--out experiments/results/selection_study.md]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from consistency import cell_data  # noqa: E402

from calib.robots.chain import parameter_roles, parameter_values, with_parameters  # noqa: E402
from calib.robots.model_file import load_model  # noqa: E402
from calib.robots.predict import predict_positions  # noqa: E402
from calib.virtual_cell import PRESETS, make_cell, measure, random_poses  # noqa: E402
from identification.parameters import free_mask, parameter_set  # noqa: E402
from identification.problem import Problem, State  # noqa: E402
from identification.selection import select_parameters  # noqa: E402
from identification.solver import identify  # noqa: E402

CASES = ((12, True), (25, True), (25, False), (100, False))  # (calibration poses, sparse errors)
ROBOTS = ("aubo_i5", "ur5", "abb_irb120")


def run(name: str, n_cal: int, seed: int, sparse: bool, n_hidden: int = 300) -> dict:
    """One virtual calibration with and without selection: hidden-pose RMS errors (mm), kept count, and the
    full and selected fits' actual / Cramer-Rao-predicted RMS ratio."""
    rng = np.random.default_rng(seed)
    cell = make_cell(load_model(name), rng, replace(PRESETS["default"], repeatability=0.0))
    chain = cell.nominal.chain
    if sparse:  # only a few parameters in error
        nom, tru = parameter_values(chain), parameter_values(cell.truth.chain)
        idx = np.flatnonzero(np.array(parameter_roles(chain)) != "held")
        keep = rng.choice(idx, 5, replace=False)
        new = nom.copy()
        new[keep] = tru[keep] + (tru[keep] - nom[keep]) * 2
        cell = replace(cell, truth=replace(cell.truth, chain=with_parameters(chain, new)))
    q = random_poses(cell, n_cal, rng)
    pose, tn, xyz = measure(cell, q, rng)
    ps = parameter_set(chain, cell.nominal.targets, 3)
    pb = Problem(chain, ps, cell_data(cell, q[pose], xyz, tn))
    before = identify(pb, State(ps.nominal.copy()), free_mask(chain, ps, "registration"))
    free = free_mask(chain, ps, "geometric")
    full = identify(pb, before.state, free, before.weights, start=False)
    cand = np.zeros(ps.size, bool)
    cand[:ps.n_kin] = True
    sel = select_parameters(pb, full, ps.nominal, cand)
    chosen = identify(pb, before.state, free & sel.keep, before.weights, start=False)
    qv = random_poses(cell, n_hidden, rng)
    tnames = list(cell.nominal.targets)
    rows, tv = np.repeat(qv, len(tnames), axis=0), np.tile(tnames, n_hidden)
    y = predict_positions(cell.truth, rows, tv)
    pv = Problem(chain, ps, cell_data(cell, rows, y, tv, sigma=np.ones(len(y))))

    def rms_and_efficiency(fit):
        r, J = pv.residuals_and_jacobian(fit.state)
        Jv = J[:, fit.estimated]
        predicted = float(np.einsum("ij,jk,ik->", Jv, fit.cov, Jv)) / len(y)
        actual = float(r @ r) / len(y)
        return np.sqrt(actual) * 1e3, np.sqrt(actual / predicted)

    (e_full, eff_full), (e_sel, eff_sel) = rms_and_efficiency(full), rms_and_efficiency(chosen)
    return {"full_mm": e_full, "selected_mm": e_sel, "kept": len(sel.kept), "of": len(sel.kept) + len(sel.fixed),
            "efficiency_full": eff_full, "efficiency_selected": eff_sel}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = ap.parse_args(argv)
    lines = ["| robot | poses | errors | full mm | selected mm | ratio | kept | efficiency full | "
             "efficiency selected |", "|---|---|---|---|---|---|---|---|---|"]
    for name in ROBOTS:
        for n_cal, sparse in CASES:
            res = [run(name, n_cal, s, sparse) for s in range(args.seeds)]
            mean = {k: float(np.mean([r[k] for r in res])) for k in res[0]}
            line = (f"| {name} | {n_cal} | {'5 of them' if sparse else 'all'} | {mean['full_mm']:.4f} | "
                    f"{mean['selected_mm']:.4f} | {mean['selected_mm'] / mean['full_mm']:.3f} | "
                    f"{mean['kept']:.1f} / {mean['of']:.0f} | {mean['efficiency_full']:.3f} | "
                    f"{mean['efficiency_selected']:.3f} |")
            print(line, flush=True)
            lines.append(line)
    if args.out:
        args.out.write_text(f"# Model selection on virtual cells\n\n`python experiments/selection_study.py "
                            f"--seeds {args.seeds}`, means over the seeds; hidden poses noiseless.\n\n"
                            + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
