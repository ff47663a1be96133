"""Is the uncertainty a selected model reports honest at poses it was not fitted on, and would counting the
parameters it leaves out as an uncorrected bias (GUM) make it more so?

Per robot, seed and case (:func:`selection_study.case`: a true robot, calibration poses, the full geometric fit,
noiseless hidden poses): the model selection's fit, and at the hidden poses the ratio actual / predicted RMS
error (1 is honest; above 1 optimistic) of

- ``selected``: the selected fit's own covariance (the left-out parameters exactly at nominal; what identify
  reports);
- ``GUM``: plus each left-out parameter as an uncorrected bias of standard uncertainty ``sqrt(b^2 + u^2)``
  (b, u: the full fit's estimate and 1-sigma), propagated with the sensitivity of the selected fit to it
  (``[A_KK^-1 A_KF; -I]``, A the information matrix at the selected fit);
- ``unbiased``: the same with ``max(b^2 - u^2, 0)``, an unbiased estimate of the bias's square.

Printed: RMS over the seeds of each ratio, the mean numbers of kept and left-out parameters.

    python experiments/selection_uncertainty.py [--seeds 10] [--out experiments/results/selection_uncertainty.md]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from selection_study import ROBOTS, case, hidden_errors, selected  # noqa: E402

CASES = ((12, "sparse"), (25, "sparse"), (25, "all"))


def ratios(name: str, n_cal: int, seed: int, errors: str) -> dict:
    """The three actual / predicted ratios of one case (module docstring), and the kept and left-out counts."""
    c = case(name, n_cal, seed, errors)
    _, fit = selected(c)
    K, F = fit.estimated, np.setdiff1d(c.full.estimated, fit.estimated)
    out = {"kept": len(K), "left out": len(F), "selected": hidden_errors(c, fit)[1]}
    if not len(F):
        return {**out, "GUM": out["selected"], "unbiased": out["selected"]}
    cols = np.concatenate([K, F])
    A = c.pb.evaluate(fit.state, fit.weights).normal_equations(cols)[0]
    G = np.vstack([np.linalg.solve(A[:len(K), :len(K)], A[:len(K), len(K):]), -np.eye(len(F))])
    at = [list(c.full.estimated).index(f) for f in F]
    b2, u2 = (c.full.state.x[F] - fit.state.x[F]) ** 2, np.diag(c.full.cov)[at]
    for label, U in (("GUM", b2 + u2), ("unbiased", np.maximum(b2 - u2, 0.0))):
        C = np.zeros((len(cols), len(cols)))
        C[:len(K), :len(K)] = fit.cov
        out[label] = hidden_errors(c, fit, C + G @ np.diag(U) @ G.T, cols)[1]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = ap.parse_args(argv)
    lines = ["| robot | poses | errors | kept | left out | selected | GUM | unbiased | range selected | range GUM |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for name in ROBOTS:
        for n_cal, errors in CASES:
            res = [ratios(name, n_cal, s, errors) for s in range(args.seeds)]
            rms = {k: float(np.sqrt(np.mean([r[k] ** 2 for r in res]))) for k in ("selected", "GUM", "unbiased")}
            span = {k: (min(r[k] for r in res), max(r[k] for r in res)) for k in ("selected", "GUM")}
            line = (f"| {name} | {n_cal} | {errors} | {np.mean([r['kept'] for r in res]):.1f} | "
                    f"{np.mean([r['left out'] for r in res]):.1f} | {rms['selected']:.2f} | {rms['GUM']:.2f} | "
                    f"{rms['unbiased']:.2f} | {span['selected'][0]:.2f}-{span['selected'][1]:.2f} | "
                    f"{span['GUM'][0]:.2f}-{span['GUM'][1]:.2f} |")
            print(line, flush=True)
            lines.append(line)
    if args.out:
        args.out.write_text(f"# The uncertainty of a selected model at hidden poses\n\n`python experiments/"
                            f"selection_uncertainty.py --seeds {args.seeds}`: actual / predicted RMS error at 300 "
                            f"noiseless hidden poses, RMS over the seeds (1: honest; above: optimistic).\n\n"
                            + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
