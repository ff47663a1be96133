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
from dataclasses import dataclass, replace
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

# (calibration poses, errors: "sparse" 5 parameters at twice the default size / "all" / "unmodelled" all and a
# once-per-revolution joint transmission error no kinematic parameter explains; training region: "all" the
# joint ranges / "middle" the middle half of each)
CASES = ((12, "sparse", "all"), (25, "sparse", "all"), (25, "all", "all"), (100, "all", "all"),
         (25, "unmodelled", "middle"), (40, "unmodelled", "middle"), (40, "sparse", "middle"))
CYCLIC = 2e-4  # rad: amplitude of the unmodelled once-per-revolution joint error
ROBOTS = ("aubo_i5", "ur5", "abb_irb120")
VARIANTS = {"workspace": ("workspace", "least"), "pose": ("pose", "least"),
            "pose, significant": ("pose", "significant")}  # label: (grouping of the folds, rule of the choice)


def _middle(cell, n: int, rng) -> np.ndarray:
    """n poses of ``random_poses`` with every joint in the middle half of its range."""
    lo, hi = cell.nominal.chain.lower, cell.nominal.chain.upper
    lo, hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    a, b = lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo)
    out = np.zeros((0, len(lo)))
    while len(out) < n:
        q = random_poses(cell, 4 * n, rng)
        out = np.vstack([out, q[np.all((q >= a) & (q <= b), axis=1)]])
    return out[:n]


@dataclass
class Case:
    """One virtual calibration: the problem of its rows, the registration and full geometric fits, the
    candidates of the selection, and noiseless hidden poses (their problem and true positions)."""

    pb: Problem
    before: object
    full: object
    free: np.ndarray
    candidates: np.ndarray
    hidden: Problem
    n_hidden_rows: int


def case(name: str, n_cal: int, seed: int, errors: str, region: str = "all", n_hidden: int = 300) -> Case:
    """The virtual calibration of a robot, size, seed, error case and training region (module docstring)."""
    rng = np.random.default_rng(seed)
    model = load_model(name)
    cell = make_cell(model, rng, replace(PRESETS["default"], repeatability=0.0))
    chain = cell.nominal.chain
    if errors == "sparse":  # only a few parameters in error
        nom, tru = parameter_values(chain), parameter_values(cell.truth.chain)
        idx = np.flatnonzero(np.array(parameter_roles(chain)) != "held")
        keep = rng.choice(idx, 5, replace=False)
        new = nom.copy()
        new[keep] = tru[keep] + (tru[keep] - nom[keep]) * 2
        cell = replace(cell, truth=replace(cell.truth, chain=with_parameters(chain, new)))
    q = random_poses(cell, n_cal, rng) if region == "all" else _middle(cell, n_cal, rng)
    cyclic = lambda q: q  # noqa: E731
    if errors == "unmodelled":
        phase = rng.uniform(0, 2 * np.pi, chain.dof)
        cyclic = lambda q: q + CYCLIC * np.sin(q + phase)  # noqa: E731
    pose, tn, xyz = measure(cell, cyclic(q), rng)
    ps = parameter_set(chain, cell.nominal.targets, 3)
    pb = Problem(chain, ps, cell_data(cell, q[pose], xyz, tn))
    before = identify(pb, State(ps.nominal.copy()), free_mask(chain, ps, "registration"))
    free = free_mask(chain, ps, "geometric")
    full = identify(pb, before.state, free, before.weights, start=False)
    cand = np.zeros(ps.size, bool)
    cand[:ps.n_kin] = True
    qv = random_poses(cell, n_hidden, rng)
    tnames = list(cell.nominal.targets)
    rows, tv = np.repeat(qv, len(tnames), axis=0), np.tile(tnames, n_hidden)
    y = predict_positions(cell.truth, cyclic(rows), tv)
    return Case(pb, before, full, free, cand, Problem(chain, ps, cell_data(cell, rows, y, tv, sigma=np.ones(len(y)))),
                len(y))


def hidden_errors(c: Case, fit, cov=None, cols=None) -> tuple[float, float]:
    """(actual RMS mm, actual / predicted RMS) of a fit at the hidden poses; the prediction from ``cov`` over
    the parameters ``cols`` (default the fit's own covariance and estimated parameters)."""
    cov, cols = (fit.cov, fit.estimated) if cov is None else (cov, cols)
    r, J = c.hidden.residuals_and_jacobian(fit.state)
    Jv = J[:, cols]
    predicted = float(np.einsum("ij,jk,ik->", Jv, cov, Jv)) / c.n_hidden_rows
    actual = float(r @ r) / c.n_hidden_rows
    return np.sqrt(actual) * 1e3, np.sqrt(actual / predicted)


def selected(c: Case, grouping: str = "pose", rule: str = "least"):
    """(selection, the fit of the parameters it keeps from the same registration)."""
    sel = select_parameters(c.pb, c.full, c.pb.ps.nominal, c.candidates, grouping=grouping, rule=rule)
    return sel, identify(c.pb, c.before.state, c.free & sel.keep, c.before.weights, start=False)


def run(name: str, n_cal: int, seed: int, errors: str, region: str = "all", n_hidden: int = 300,
        variants: dict = VARIANTS) -> dict:
    """One virtual calibration with and without selection (each grouping of the folds): hidden-pose RMS errors
    (mm, hidden poses over the whole joint ranges), kept count, and the fits' actual / Cramer-Rao-predicted RMS
    ratio."""
    c = case(name, n_cal, seed, errors, region, n_hidden)
    out = dict(zip(("full_mm", "efficiency_full"), hidden_errors(c, c.full)))
    for label, (grouping, rule) in variants.items():
        sel, chosen = selected(c, grouping, rule)
        out.update(zip((f"{label}_mm", f"efficiency_{label}"), hidden_errors(c, chosen)))
        out[f"kept_{label}"], out["of"] = len(sel.kept), len(sel.kept) + len(sel.fixed)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = ap.parse_args(argv)
    head = " | ".join(f"{g} mm | ratio | kept" for g in VARIANTS)
    lines = [f"| robot | poses | errors | training region | full mm | {head} | efficiency full |",
             "|" + "---|" * (5 + 3 * len(VARIANTS) + 1)]
    print("\n".join(lines), flush=True)
    for name in ROBOTS:
        for n_cal, errors, region in CASES:
            res = [run(name, n_cal, s, errors, region) for s in range(args.seeds)]
            mean = {k: float(np.mean([r[k] for r in res])) for k in res[0]}
            cells = " | ".join(f"{mean[g + '_mm']:.4f} | {mean[g + '_mm'] / mean['full_mm']:.3f} | "
                               f"{mean['kept_' + g]:.1f} / {mean['of']:.0f}" for g in VARIANTS)
            line = (f"| {name} | {n_cal} | {errors} | {region} | {mean['full_mm']:.4f} | {cells} | "
                    f"{mean['efficiency_full']:.3f} |")
            print(line, flush=True)
            lines.append(line)
    if args.out:
        args.out.write_text(f"# Model selection on virtual cells\n\n`python experiments/selection_study.py "
                            f"--seeds {args.seeds}`, means over the seeds; hidden poses noiseless, over the whole "
                            f"joint ranges.\n\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
