"""Benchmark of the pose selection: 10 000 candidates to 50 poses on the D criterion, one core.

Compares, in one process: the naive greedy (log det of every candidate's design recomputed from scratch at
every step, batched), the greedy with block rank updates, greedy + exchange over all candidates, the
``exchange`` method (multiplicative-algorithm start, rounded, exchanges over its pool), a random design, and
the relaxation (cvxpy/Clarabel by column generation, :func:`identification.design.relaxation`), whose weights
certify, by the gradient bound, an upper bound over all 10 000 candidates: no 50-pose design can exceed it.
D = det(S)^(1/p) of the kinematic parameters (frames and targets marginalised), so ratios of D are
D-efficiencies. Run: ``python experiments/bench_design.py [--robot ur5] [--candidates 5000] [--n 100]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, before numpy loads
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from calib.workflows.design import design_space, load_design_cell  # noqa: E402
from identification import candidates as cz  # noqa: E402
from identification import design as dz  # noqa: E402



def naive_greedy(blocks: dz.Blocks, n: int) -> np.ndarray:
    """The same greedy as :func:`identification.design.greedy` on D, every log det computed from scratch."""
    nu = np.flatnonzero(~blocks.keep)
    M = dz._ridge(blocks) * np.eye(blocks.p)
    A = np.einsum("nrp,nrq->npq", blocks.J, blocks.J)
    chosen = []
    for _ in range(n):
        trial = M[None] + A
        g = np.linalg.slogdet(trial)[1] - np.linalg.slogdet(trial[:, nu][:, :, nu])[1]
        g[chosen] = -np.inf
        k = int(np.argmax(g))
        chosen.append(k)
        M = M + A[k]
    return np.array(chosen)


def timed(f):
    t = time.perf_counter()
    out = f()
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="aubo_i5", help="built-in model (default aubo_i5)")
    ap.add_argument("--candidates", type=int, default=10000)
    ap.add_argument("--n", type=int, default=50, help="poses to choose")
    args = ap.parse_args()
    N = args.n
    cell = load_design_cell(args.robot)
    space, t_space = timed(lambda: design_space(cell, "geometric", cz.Workspace(), args.candidates, 0, None))
    b = space.blocks
    p = int(b.keep.sum())
    print(f"{args.robot}, default cell: {b.n} candidates ({space.report['drawn']} Sobol points drawn), blocks "
          f"{b.J.shape[1]} x {b.p}, {p} kinematic parameters of interest; built in {t_space:.1f} s\n")
    naive, t_naive = timed(lambda: naive_greedy(b, N))
    greedy, t_greedy = timed(lambda: dz.greedy(b, N, "D"))
    exch, t_exch = timed(lambda: dz.exchange(b, greedy.index, "D"))
    fast, t_fast = timed(lambda: dz.select(b, N, "D", "exchange"))
    rand = dz.random_design(b, N, "D", 0)
    relaxed_sel, t_relax = timed(lambda: dz.relaxation(b, N, "D"))
    w = relaxed_sel.weights
    relaxed = dz.utility(b.weighted_information(w), b, "D")
    bound = relaxed_sel.bound
    same = np.array_equal(naive, greedy.index)
    D = lambda u: math.exp(u / p)  # noqa: E731
    rows = [
        ("naive greedy (log det from scratch)", t_naive, dz.utility(b.information(naive), b, "D")),
        ("greedy, block rank updates", t_greedy, greedy.utility),
        ("greedy + exchange (all candidates)", t_greedy + t_exch, exch.utility),
        ("exchange method (multiplicative start)", t_fast, fast.utility),
        ("random", 0.0, rand.utility),
        (f"relaxation (cvxpy, {int((w > 1e-6).sum())} poses used), relaxed", t_relax, relaxed),
        ("relaxation rounded + exchange", t_relax, relaxed_sel.utility),
        ("certified bound over all candidates", float("nan"), bound),
    ]
    print(f"{'method':<48}{'time s':>9}{'D':>12}{'D / relax':>11}{'D / bound':>11}")
    for name, t, u in rows:
        ts = f"{t:9.2f}" if math.isfinite(t) and t > 0 else f"{'':>9}"
        print(f"{name:<48}{ts}{D(u):12.5g}{D(u) / D(relaxed):11.4f}{D(u) / D(bound):11.4f}")
    print(f"\nspeed-up of the rank updates over the naive greedy: {t_naive / t_greedy:.1f}x "
          f"(same poses chosen: {same})")
    print(f"exchange method against greedy + exchange: {(t_greedy + t_exch) / t_fast:.1f}x faster, "
          f"D {D(fast.utility) / D(exch.utility):.4f}x")


if __name__ == "__main__":
    main()
