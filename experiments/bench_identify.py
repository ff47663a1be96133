"""Benchmark: our identification (CasADi flange functions once per pose, normal equations summed per pose,
Levenberg-Marquardt) against ``scipy.optimize.least_squares`` with a finite-difference Jacobian over a
vectorized numpy model.

Virtual AUBO-i5 (preset ``default``), 3 targets per pose, level ``geometric``. Both solvers start from the
same closed-form registration of the nominal model (``initial_state``), estimate the same parameters (the
identifiable subset of the level, from ``analyse``), in the same scaled variables, and must reach the same
cost (1e-6 relative). The numpy model is ``calib.robots.kinematics.fk(chain, q, params)`` on every row with
the same base (``R0 Rz Ry Rx`` increments) and target parametrization; scipy's Jacobian is ``2-point``.
Single thread (OMP/OPENBLAS/MKL threads = 1, set before numpy is imported).

Columns: ``build``: the Problem for that size (the flange functions are built before, see the header); ``ours LM``:
levenberg_marquardt alone; ``ours identify``: the whole ``identify`` (identifiability, LM, outlier round,
covariance) from the same start; both from a cold start (no evaluation kept from the run before); ``ours LM, VM``: levenberg_marquardt with the functions on CasADi's virtual
machine (what runs without a C compiler); ``scipy``: least_squares, ``nfev`` as scipy reports it (the
finite-difference evaluations come on top: ~(params + 1) per Jacobian); ``ratio`` = scipy / ours LM; ``peak MB``: tracemalloc
peak of the Python/numpy allocations during our identify and during scipy; ``maxrss``: process peak RSS so far.

    python experiments/bench_identify.py [--sizes 30 100 1000 10000] [--method lm] [--out results/bench_identify.md]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
           "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import platform
import resource
import sys
import tempfile
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from calib.frames import rpy_to_matrix
from calib.robots.kinematics import fk
from calib.robots.model_file import load_model
from calib.robots.predict import predict_positions
from calib.virtual_cell import PRESETS, make_cell, measure
from identification.identifiability import analyse
from identification.flange import FlangeFunctions
from identification.parameters import free_mask, parameter_set
from identification.problem import Data, Problem, State
from identification.solver import identify, levenberg_marquardt
from identification.start import initial_state


def fast_poses(cell, n, rng, floor=0.05):
    """Vectorized version of calib.virtual_cell.random_poses (same acceptance rule)."""
    chain = cell.nominal.chain
    lo = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    names = list(cell.truth.targets)
    out = np.zeros((0, chain.dof))
    while len(out) < n:
        q = rng.uniform(lo, hi, size=(2 * n + 8, chain.dof))
        rows = np.repeat(q, len(names), axis=0)
        tn = np.tile(names, len(q))
        base = predict_positions(replace(cell.truth, measurement_to_base=None), rows, tn).reshape(len(q), -1, 3)
        meas = predict_positions(cell.truth, rows, tn).reshape(len(q), -1, 3)
        ok = (base[:, :, 2].min(axis=1) > floor) & (np.linalg.norm(meas, axis=2).min(axis=1) > cell.tracker.min_distance)
        out = np.vstack([out, q[ok]])
    return out[:n]


def make_problem(n_poses, seed, fun, model):
    rng = np.random.default_rng(seed)
    cell = make_cell(model, rng, PRESETS["default"])
    q = fast_poses(cell, n_poses, rng)
    pose, tn, xyz = measure(cell, q, rng)
    chain = cell.nominal.chain
    ps = parameter_set(chain, cell.nominal.targets, 3)
    sigma = cell.tracker.a + cell.tracker.b * np.linalg.norm(xyz, axis=1)
    data = Data.from_rows(q[pose], xyz, sigma, tn, list(cell.nominal.targets))
    t0 = time.perf_counter()
    pb = Problem(chain, ps, data, fun)
    return pb, time.perf_counter() - t0


def numpy_residual(pb, state, est):
    """r(z) for the scipy solver: z = x[est] / scale; numpy FK on every row, same parametrization as Problem."""
    ps, d, chain = pb.ps, pb.data, pb.chain
    scale = ps.scale[est]
    x0 = state.x.copy()
    R0 = state.R0
    nt = len(ps.targets)
    inv_sigma = 1.0 / d.sigma[:, None]

    def fun(z):
        x = x0.copy()
        x[est] = z * scale
        F = fk(chain, d.q, x[ps.kin])  # no compliance at level geometric
        tg = x[ps.target(0).start:ps.target(0).start + 3 * nt].reshape(nt, 3)[d.target]
        p_base = F[:, :3, 3] + np.einsum("nij,nj->ni", F[:, :3, :3], tg)
        Rb = R0 @ rpy_to_matrix(x[ps.base][3:])
        p = p_base @ Rb.T + x[ps.base][:3]
        return ((p - d.xyz) * inv_sigma).ravel()

    return fun


def best_time(f, repeat):
    """Fastest of ``repeat`` runs (s) and the last result: the least disturbed by other load on the machine."""
    ts, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return float(np.min(ts)), out


def traced_peak(f):
    tracemalloc.start()
    tracemalloc.reset_peak()
    try:
        out = f()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2 ** 20, out


def maxrss_mb():
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024 if sys.platform != "darwin" else r / 2 ** 20


def bench(n_poses, fun, model, method, seed=1, fun_vm=None):
    t0 = time.perf_counter()
    pb, t_problem = make_problem(n_poses, seed, fun, model)
    ps = pb.ps
    start = initial_state(pb, State(ps.nominal.copy()))
    _, J = pb.residuals_and_jacobian(start)
    mask = free_mask(pb.chain, ps, "geometric")
    est = analyse(J, ps.scale, ps.names, mask, ps.is_frame()).estimated
    repeat = 20 if n_poses <= 100 else 5 if n_poses <= 1000 else 2

    def ours_lm():
        pb._cache = None  # a cold start: no evaluation kept from the previous run
        return levenberg_marquardt(pb, start, est)

    def ours_identify():
        pb._cache = None
        return identify(pb, start, mask, start=False)

    t_lm, res = best_time(ours_lm, repeat)
    t_id, _ = best_time(ours_identify, repeat)
    t_vm = float("nan")
    if fun_vm is not None:  # the same problem on CasADi's virtual machine (no C compiler)
        pb_vm = Problem(pb.chain, ps, pb.data, fun_vm)
        t_vm, res_vm = best_time(lambda: levenberg_marquardt(pb_vm, start, est), max(1, repeat // 2))
        assert abs(res_vm.cost_final - res.cost_final) <= 1e-9 * res.cost_final
    peak_ours, _ = traced_peak(ours_identify)
    rss_ours = maxrss_mb()

    f = numpy_residual(pb, start, est)
    z0 = start.x[est] / ps.scale[est]
    kw = {"jac": "2-point", "method": method, "xtol": 1e-10, "ftol": 1e-12, "gtol": 1e-12}
    if method == "lm":
        kw["max_nfev"] = 200 * (len(z0) + 1)
    t_sp, sol = best_time(lambda: least_squares(f, z0, **kw), max(1, repeat // 4) if n_poses <= 1000 else 1)
    peak_sp, _ = traced_peak(lambda: least_squares(f, z0, **kw))
    rss = maxrss_mb()
    rel = abs(sol.cost - res.cost_final) / sol.cost
    return {"poses": n_poses, "rows": pb.m, "params": len(est), "build_s": t_problem, "lm_s": t_lm,
            "lm_it": res.iterations, "identify_s": t_id, "lm_vm_s": t_vm, "scipy_s": t_sp, "scipy_nfev": sol.nfev,
            "ratio": t_sp / t_lm, "ratio_identify": t_sp / t_id, "cost_ours": res.cost_final,
            "cost_scipy": sol.cost, "rel_cost": rel, "peak_ours_mb": peak_ours, "peak_scipy_mb": peak_sp,
            "maxrss_ours_mb": rss_ours, "maxrss_mb": rss, "status": res.status, "total_s": time.perf_counter() - t0}


TARGETS = {100: 50.0, 1000: 50.0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[30, 100, 1000, 10000])
    ap.add_argument("--method", default="lm", choices=["lm", "trf"])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_identify.md"))
    a = ap.parse_args(argv)
    model = load_model("aubo_i5")

    def build():
        t = time.perf_counter()
        f = FlangeFunctions(model.chain)  # a new instance, not the process's cached one
        for name in FlangeFunctions.NAMES:
            f.function(name)
        return f, time.perf_counter() - t

    saved = os.environ.get("CALIB_JIT_CACHE")
    with tempfile.TemporaryDirectory() as tmp:  # a cold build: symbolic model, C code generation, compilation
        os.environ["CALIB_JIT_CACHE"] = tmp
        _, t_cold = build()
    if saved is None:
        del os.environ["CALIB_JIT_CACHE"]
    else:
        os.environ["CALIB_JIT_CACHE"] = saved
    fun, t_fun = build()  # warm: the compiled code comes from the cache
    fun_vm = FlangeFunctions(model.chain, compile=False)
    rows = []
    for n in a.sizes:
        r = bench(n, fun, model, a.method, fun_vm=fun_vm)
        rows.append(r)
        print({k: (round(v, 6) if isinstance(v, float) else v) for k, v in r.items()}, flush=True)
    lines = [
        "# Identification benchmark: ours vs scipy least_squares (finite differences)",
        "",
        (f"`python experiments/bench_identify.py --sizes {' '.join(map(str, a.sizes))} --method {a.method}`; "
         f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, one thread, "
         f"best of several runs (the machine is shared). CasADi flange functions "
         f"({'compiled C' if fun.compiled else 'CasADi VM'}) built in {t_fun * 1e3:.0f} ms from the compiled-code "
         f"cache, {t_cold:.1f} s cold (code generation and compilation, once per chain); "
         f"`build` is then the Problem for that size (its distinct poses)."),
        "",
        ("| poses | rows | params | build ms | ours LM ms (it) | ours identify ms | ours LM, VM ms | scipy ms (nfev) "
         "| ratio LM | ratio identify | rel. cost diff | peak MB ours / scipy | maxrss MB |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['poses']} | {r['rows']} | {r['params']} | {r['build_s'] * 1e3:.1f} | {r['lm_s'] * 1e3:.1f} "
            f"({r['lm_it']}) | {r['identify_s'] * 1e3:.1f} | {r['lm_vm_s'] * 1e3:.1f} | {r['scipy_s'] * 1e3:.0f} ({r['scipy_nfev']}) "
            f"| {r['ratio']:.0f}x | {r['ratio_identify']:.0f}x | {r['rel_cost']:.1e} "
            f"| {r['peak_ours_mb']:.1f} / {r['peak_scipy_mb']:.1f} | {r['maxrss_mb']:.0f} |")
    checks = []
    for r in rows:
        if r["rel_cost"] > 1e-6:
            checks.append(f"FAIL {r['poses']} poses: costs differ by {r['rel_cost']:.1e} relative")
        if r["poses"] in TARGETS:
            ok = r["ratio"] >= TARGETS[r["poses"]]
            checks.append(f"{'ok' if ok else 'MISS'} {r['poses']} poses: {r['ratio']:.0f}x faster (target >= 50x)")
        if r["poses"] == 1000:
            ok = r["lm_s"] < 0.05
            checks.append(f"{'ok' if ok else 'MISS'} 1000 poses solved in {r['lm_s'] * 1e3:.1f} ms (target < 50 ms)")
        if r["poses"] == 10000:
            ok = r["identify_s"] < 1.0 and r["maxrss_mb"] < 1024
            checks.append(f"{'ok' if ok else 'MISS'} 10000 poses: identify {r['identify_s']:.2f} s (< 1 s), "
                          f"peak RSS {r['maxrss_mb']:.0f} MB (< 1 GB)")
    lines += [""] + [f"- {c}" for c in checks]
    text = "\n".join(lines) + "\n"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
