"""The pose-set design study: how many poses are enough, which index predicts the post-calibration error, and
how much an optimal design gains over a random one.

For one built-in robot (default the virtual AUBO-i5), every pose count N and every strategy (random; greedy +
exchange on O1, O3, O4, O5 or I; the convex relaxation of D with rounding and exchanges), a design is chosen
ONCE from the candidates on the NOMINAL model (the design cannot know the true robot), with a fixed seed. Then
every Monte Carlo trial draws a fresh true robot (:func:`calib.virtual_cell.make_cell`, trial seed; the same true
robot for every design of a trial, so that designs are compared on paired trials), measures the chosen poses
with fresh noise (:func:`calib.virtual_cell.measure`), identifies at level ``geometric`` and measures the true
position error of the calibrated model on held-out task poses: noiseless, every target at every task pose, in
the measurement frame (so that the frame's and the targets' estimates count, as in a validation), RMS in mm.

The measurement frame. :func:`calib.virtual_cell.make_cell` draws the frame anywhere around the robot, and a design
made in one frame is not measurable in another (the SMR must face the tracker). The study fixes the frame: the
design is made in the default frame of ``calib design`` (robot base 3 m along the tracker's x axis, facing it),
and each trial's true frame is that frame moved by a small random rigid motion (``frame_sigma_m`` per axis,
``frame_sigma_rad`` per angle, 1 sigma) so that the chosen poses stay measurable. The identification does not
use the design frame: it registers the frame from scratch, as :mod:`calib.calibrate` does.

Task poses: uniform within the joint limits with every target above the mounting plane (``Workspace.floor``);
the I criterion uses one draw of them, the error is measured on another (held out from the design too).

Writes ``OUT/trials.csv`` (one row per N, strategy and trial), ``OUT/designs.csv`` (one row per design: its
indices on the nominal model), ``OUT/error_vs_n.png``, ``OUT/index_vs_error.png`` and ``OUT/summary.md``.

Runs on a process pool (``--workers``), or on a Dask cluster: ``--scheduler ADDRESS`` (an existing cluster;
its workers need ``calib`` installed; this file is uploaded to them) or ``--dask`` (a local cluster of
``--workers`` processes). Dask is an optional extra, imported only then. Usage::

    python experiments/pose_set_study.py [--robot aubo_i5] [--trials 100] [--workers 2] [--out DIR]
        [--n 10,15,20,30,50,100] [--strategies random,O1,O3,O4,O5,D,I] [--candidates 2000] [--task 1000]
        [--repeatability RAD] [--scheduler ADDRESS | --dask]
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # one BLAS thread per worker process, set before numpy loads
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import argparse
import csv
import io
import math
import multiprocessing
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calib.workflows.design import DEFAULT_FRAME, Cell, design_criteria, design_space
from calib.frames import transform_from_xyz_rpy
from calib.robots.model_file import load_model
from calib.robots.predict import predict_positions
from calib.virtual_cell import PRESETS, make_cell, measure
from identification import candidates as cz
from identification import design as dz
from identification.flange import flange_functions
from identification.parameters import free_mask
from identification.problem import Data, Problem, State
from identification.solver import identify
from identification.start import initial_state

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "pose_set_study"
#: strategy -> (criterion, method of identification.design); the order fixes each strategy's noise stream
STRATEGIES = {"random": ("D", "random"), "O1": ("O1", "exchange"), "O3": ("O3", "exchange"),
              "O4": ("O4", "exchange"), "O5": ("O5", "exchange"), "D": ("D", "relaxation"), "I": ("I", "exchange")}
LABELS = {"random": "random", "O1": "O1", "O3": "O3", "O4": "O4", "O5": "O5", "D": "D (relaxation)", "I": "I (task)"}
INDICES = ("O1", "O2", "O3", "O4", "O5", "D", "A", "E", "I")
LARGER_IS_BETTER = {"O1", "O2", "O3", "O4", "O5", "D", "E"}  # A and I are variances: smaller is better
TRIAL_COLUMNS = ("n", "strategy", "trial", "rms_mm", "max_mm", "rms_nominal_mm")
DESIGN_COLUMNS = ("n", "strategy", "criterion", "method", "design_s", *INDICES, "predicted_rms_mm", "I_bound")


@dataclass(frozen=True)
class Study:
    """What the study runs (SI). ``preset`` "" means ``aubo_i5_paper`` for aubo_i5, ``default`` otherwise."""

    robot: str = "aubo_i5"
    preset: str = ""
    ns: tuple = (10, 15, 20, 30, 50, 100)
    strategies: tuple = tuple(STRATEGIES)
    trials: int = 100
    candidates: int = 2000
    n_task: int = 1000
    seed: int = 0
    prescreen: int = dz.PRESCREEN
    acceptance_deg: float = 30.0
    frame_sigma_m: float = 0.005
    frame_sigma_rad: float = math.radians(0.2)
    repeatability: float | None = None  # joint jitter per pose (rad); None: the preset's
    chunk: int = 25  # trials per task

    @property
    def preset_name(self) -> str:
        return self.preset or ("aubo_i5_paper" if self.robot == "aubo_i5" else "default")

    @property
    def space_key(self) -> tuple:
        """What a worker's :class:`Context` depends on."""
        return (self.robot, self.preset_name, self.repeatability, self.candidates, self.n_task, self.seed,
                self.acceptance_deg)


# ----------------------------------------------------------------------------------------------- worker side

@dataclass(frozen=True, eq=False)
class Context:
    """What a worker builds once per study: the nominal model and design cell, the candidates and their
    information, the row functions, the parameter mask, and the held-out task rows (a Problem to predict them)."""

    model: object
    preset: object
    cell: Cell
    space: object
    fun: object
    free: np.ndarray
    eval_q: np.ndarray  # (n_task * k, dof) rows: every target at every held-out task pose
    eval_targets: np.ndarray  # (n_task * k,) names
    eval_problem: Problem


_CONTEXTS: dict = {}  # (space key, thread) -> Context: CasADi functions and buffers are not shared by threads


def task_poses(model, ws: cz.Workspace, n: int, seed) -> np.ndarray:
    """(n, dof) joint values uniform within the limits with every target above the floor (base-frame z)."""
    lo, hi = cz.joint_box(model.chain)
    rng = np.random.default_rng(seed)
    out = []
    while sum(map(len, out)) < n:
        q = rng.uniform(lo, hi, size=(2 * n, model.chain.dof))
        out.append(q[cz.measurable(model, q, ws)["floor"]])
    return np.concatenate(out)[:n]


def workspace(study: Study) -> cz.Workspace:
    return cz.Workspace(acceptance=math.radians(study.acceptance_deg))


def context(study: Study) -> Context:
    key = (study.space_key, threading.get_ident())
    if key not in _CONTEXTS:
        preset = PRESETS[study.preset_name]
        if study.repeatability is not None:
            preset = replace(preset, repeatability=study.repeatability)
        model = load_model(study.robot)
        targets = {k: np.array(v, float) for k, v in preset.targets.items()}
        cell = Cell(replace(model, targets=targets, measurement_to_base=DEFAULT_FRAME, compliance={}),
                    preset.tracker.a, preset.tracker.b, "default (3 m from the instrument)",
                    {k: "default" for k in targets})
        ws = workspace(study)
        task_design = task_poses(cell.model, ws, study.n_task, [study.seed, 1])
        space = design_space(cell, "geometric", ws, study.candidates, study.seed, task_design)
        fun = flange_functions(model.chain)
        eval_pose = task_poses(cell.model, ws, study.n_task, [study.seed, 2])
        names = list(targets)
        eval_q = np.repeat(eval_pose, len(names), axis=0)
        eval_t = np.tile(names, len(eval_pose))
        data = Data(eval_q, np.zeros((len(eval_q), 3)), np.ones(len(eval_q)), np.tile(np.arange(len(names)), len(eval_pose)))
        _CONTEXTS[key] = Context(model, preset, cell, space, fun, free_mask(model.chain, space.ps, "geometric"),
                                 eval_q, eval_t, Problem(model.chain, space.ps, data, fun))
    return _CONTEXTS[key]


def design_task(args) -> dict:
    """Choose the design of one (N, strategy) on the nominal model; its indices and joint values."""
    study, n, strategy = args
    ctx = context(study)
    b = ctx.space.blocks
    criterion, method = STRATEGIES[strategy]
    t0 = time.perf_counter()
    if method == "random":
        sel = dz.random_design(b, n, criterion, seed=study.seed * 100003 + n)
    elif method == "relaxation":
        sel = dz.relaxation(b, n, criterion, prescreen=study.prescreen)
    else:
        sel = dz.select(b, n, criterion, method)
    seconds = time.perf_counter() - t0
    crit = design_criteria(ctx.space, b.information(sel.index), n * b.J.shape[1])
    return {"n": n, "strategy": strategy, "criterion": criterion, "method": method, "design_s": seconds,
            "q": ctx.space.q[np.sort(sel.index)], **{k: crit.get(k) for k in (*INDICES, "predicted_rms_mm")},
            "I_bound": task_bound(b, n) if strategy == "I" else None}


def task_bound(b: dz.Blocks, n: int) -> float:
    """A certified lower bound (mm^2) on the I criterion of every n-pose design from the candidates: the
    gradient bound (:func:`identification.design.upper_bound`) at the multiplicative algorithm's weights;
    0 where it certifies nothing."""
    return max(0.0, -dz.upper_bound(b, dz.multiplicative(b, n, "I"), n, "I")) * 1e6


def true_cell(study: Study, ctx: Context, trial: int):
    """The true robot of one trial (the same for every design): make_cell, then the study's frame."""
    rng = np.random.default_rng([study.seed, 7, trial])
    vc = make_cell(ctx.model, rng, ctx.preset)
    dT = transform_from_xyz_rpy(rng.normal(0.0, study.frame_sigma_m, 3), rng.normal(0.0, study.frame_sigma_rad, 3))
    return replace(vc, truth=replace(vc.truth, measurement_to_base=DEFAULT_FRAME @ dT))


def one_trial(study: Study, ctx: Context, n: int, strategy: str, q: np.ndarray, trial: int) -> dict:
    """Measure the design q on the trial's true robot, identify, and score on the held-out task poses."""
    vc = true_cell(study, ctx, trial)
    rng = np.random.default_rng([study.seed, 11, trial, n, list(STRATEGIES).index(strategy)])
    pose, names, xyz = measure(vc, q, rng)
    sigma = vc.tracker.a + vc.tracker.b * np.linalg.norm(xyz, axis=1)
    order = list(vc.nominal.targets)
    ps = ctx.space.ps
    problem = Problem(ctx.model.chain, ps, Data.from_rows(q[pose], xyz, sigma, names, order), ctx.fun)
    truth = predict_positions(vc.truth, ctx.eval_q, ctx.eval_targets)

    def errors(state: State) -> np.ndarray:
        return np.linalg.norm(ctx.eval_problem.predict(state)[0] - truth, axis=1) * 1e3

    start = initial_state(problem, State(ps.nominal.copy()))  # nominal kinematics, frame and targets registered
    row = {"n": n, "strategy": strategy, "trial": trial, "rms_nominal_mm": float(np.sqrt(np.mean(errors(start) ** 2)))}
    try:
        fit = identify(problem, start, ctx.free, start=False)
        e = errors(fit.state)
        row |= {"rms_mm": float(np.sqrt(np.mean(e ** 2))), "max_mm": float(e.max())}
    except Exception as exc:  # noqa: BLE001 - a failed fit is a result of the study, not a crash of it
        row |= {"rms_mm": math.nan, "max_mm": math.nan, "error": f"{type(exc).__name__}: {exc}"}
    return row


def trial_task(args) -> list[dict]:
    study, n, strategy, q, trials = args
    ctx = context(study)
    return [one_trial(study, ctx, n, strategy, q, t) for t in trials]


# ----------------------------------------------------------------------------------------------- executors

class PoolExecutor:
    """The tasks on a process pool; each worker builds its context once and keeps it.

    Workers are spawned, not forked: a fork of a process whose solver or BLAS thread pools are already running
    (a test session, a notebook) can deadlock in the child. Spawned workers import this module by name and
    start from the parent's sys.path, so its folder goes there."""

    name = "process pool"

    def __init__(self, workers: int):
        self.workers = workers
        if str(HERE) not in sys.path:
            sys.path.insert(0, str(HERE))
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))

    def map(self, fn, tasks) -> list:
        return list(self.pool.map(fn, tasks))

    def close(self):
        self.pool.shutdown()


class DaskExecutor:
    """The tasks on a Dask cluster: the one at ``address``, or a local one of ``workers`` processes."""

    def __init__(self, address: str | None, workers: int = 2):
        from distributed import Client, LocalCluster

        self.cluster = None
        if address is None:
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True)
            address = self.cluster.scheduler_address
        self.client = Client(address)
        self.name = f"Dask ({address})"
        if not address.startswith("inproc://") and self.cluster is None:
            self.client.upload_file(str(Path(__file__).resolve()))  # remote workers import this module

    def map(self, fn, tasks) -> list:
        tasks = list(tasks)
        return self.client.gather(self.client.map(fn, tasks, pure=False))

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def run_study(study: Study, workers: int = 2, scheduler: str | None = None, dask: bool = False,
              log=print) -> tuple[list[dict], list[dict], dict]:
    """(designs, trial rows, run info): designs first (slowest first), then the trials in chunks."""
    t0 = time.perf_counter()
    ex = DaskExecutor(scheduler, workers) if (scheduler or dask) else PoolExecutor(workers)
    try:
        cost = {"relaxation": 3, "exchange": 2, "random": 0}
        jobs = sorted(((study, n, s) for n in study.ns for s in study.strategies),
                      key=lambda j: (-cost[STRATEGIES[j[2]][1]], -j[1]))
        designs = ex.map(design_task, jobs)
        t_design = time.perf_counter() - t0
        log(f"{len(designs)} designs in {t_design:.1f} s ({ex.name})")
        chunks = [list(range(s, min(s + study.chunk, study.trials))) for s in range(0, study.trials, study.chunk)]
        tasks = [(study, d["n"], d["strategy"], d["q"], c) for d in sorted(designs, key=lambda d: -d["n"])
                 for c in chunks]
        rows = [r for part in ex.map(trial_task, tasks) for r in part]
    finally:
        ex.close()
    wall = time.perf_counter() - t0
    log(f"{len(rows)} trials in {wall - t_design:.1f} s; wall time {wall:.1f} s")
    order = {s: i for i, s in enumerate(study.strategies)}
    designs.sort(key=lambda d: (d["n"], order[d["strategy"]]))
    rows.sort(key=lambda r: (r["n"], order[r["strategy"]], r["trial"]))
    return designs, rows, {"wall_s": wall, "design_s": t_design, "backend": ex.name,
                           "workers": workers if not scheduler else None}


# ----------------------------------------------------------------------------------------------- analysis

def _f(v) -> float:
    return math.nan if v is None else float(v)


def error_table(study: Study, rows: list[dict]) -> dict:
    """(n, strategy) -> errors (trials,) mm, NaN for failed fits, in trial order."""
    out = {}
    for r in rows:
        out.setdefault((r["n"], r["strategy"]), np.full(study.trials, math.nan))[r["trial"]] = r["rms_mm"]
    return out


def poses_to_reach(ns, mean: np.ndarray, target: float) -> tuple[str, float]:
    """(first grid N with mean <= target or '>N_max', log-log interpolated N or NaN)."""
    ns = np.asarray(ns, float)
    hit = np.flatnonzero(mean <= target)
    if not len(hit):
        return f">{int(ns[-1])}", math.nan
    k = int(hit[0])
    if k == 0:
        return f"<={int(ns[0])}", ns[0]
    x0, x1, y0, y1 = np.log(ns[k - 1]), np.log(ns[k]), np.log(mean[k - 1]), np.log(mean[k])
    return str(int(ns[k])), float(np.exp(x0 + (np.log(target) - y0) * (x1 - x0) / (y1 - y0)))


def slope(ns, mean: np.ndarray) -> float:
    """d log(error) / d log(N) between the last two pose counts (NaN with one)."""
    if len(ns) < 2:
        return math.nan
    return float(np.log(mean[-1] / mean[-2]) / np.log(ns[-1] / ns[-2]))


def reach_ci(ns, table: dict, strategy: str, seed: int = 0, draws: int = 1000) -> tuple[float, float]:
    """95 % paired bootstrap interval (over the trials) of the interpolated N at which ``strategy`` reaches the
    mean error of random at the largest N (NaN where a resample does not reach it: reported as > N_max)."""
    ref = table[(ns[-1], "random")]
    E = np.array([table[(n, strategy)] for n in ns])  # (n_N, trials)
    idx = np.random.default_rng(seed).integers(0, E.shape[1], size=(draws, E.shape[1]))
    out = np.array([poses_to_reach(ns, np.nanmean(E[:, i], axis=1), np.nanmean(ref[i]))[1] for i in idx])
    out = np.where(np.isfinite(out), out, np.inf)
    return float(np.percentile(out, 2.5, method="lower")), float(np.percentile(out, 97.5, method="higher"))


def gain_ci(ref: np.ndarray, e: np.ndarray, seed: int = 0, draws: int = 2000) -> tuple[float, float, float]:
    """Ratio of mean errors ref / e, and its 95 % paired bootstrap interval over the trials."""
    ok = np.isfinite(ref) & np.isfinite(e)
    ref, e = ref[ok], e[ok]
    idx = np.random.default_rng(seed).integers(0, len(ref), size=(draws, len(ref)))
    boot = ref[idx].mean(axis=1) / e[idx].mean(axis=1)
    return float(ref.mean() / e.mean()), float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def predicted_gain(designs: list[dict], n: int, strategy: str) -> float:
    """sqrt(I of random / I of the design) at N: the error ratio the nominal model predicts."""
    I = {d["strategy"]: _f(d["I"]) for d in designs if d["n"] == n}
    return math.sqrt(I["random"] / I[strategy])


def spearman(x, y) -> float:
    from scipy.stats import spearmanr

    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return math.nan
    return float(spearmanr(x[ok], y[ok]).statistic)


def index_correlations(study: Study, designs: list[dict], table: dict) -> dict:
    """index -> {"all": rho, N: rho, "means": rho, "means_within_n": rho}: Spearman rho of each index of the
    chosen sets with the measured error, over every (N, strategy, trial), per N (strategies x trials), over the
    design means (one point per (N, strategy)), and over the design means of each N, averaged over the N."""
    out = {}
    for k in INDICES:
        x_all, y_all, per_n, xm, ym, within = [], [], {}, [], [], {}
        for d in designs:
            e = table[(d["n"], d["strategy"])]
            v = _f(d[k])
            x_all += [v] * len(e)
            y_all += list(e)
            per_n.setdefault(d["n"], ([], []))
            per_n[d["n"]][0].extend([v] * len(e))
            per_n[d["n"]][1].extend(e)
            xm.append(v)
            ym.append(np.nanmean(e))
            within.setdefault(d["n"], ([], []))
            within[d["n"]][0].append(v)
            within[d["n"]][1].append(np.nanmean(e))
        rho_within = [spearman(*within[n]) for n in study.ns]
        out[k] = {"all": spearman(x_all, y_all), "means": spearman(xm, ym),
                  "means_within_n": float(np.nanmean(rho_within)) if np.isfinite(rho_within).any() else math.nan,
                  **{n: spearman(*per_n[n]) for n in study.ns}}
    return out


def agreement(index: str, rho: float) -> float:
    """rho with the sign that makes 'predicts a smaller error' positive."""
    return -rho if index in LARGER_IS_BETTER else rho


def _mm(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.4f}"


def summary_markdown(study: Study, designs: list[dict], rows: list[dict], info: dict, command: str) -> str:
    table = error_table(study, rows)
    ns, strategies = list(study.ns), list(study.strategies)
    mean = {s: np.array([np.nanmean(table[(n, s)]) for n in ns]) for s in strategies}
    std = {s: np.array([np.nanstd(table[(n, s)], ddof=1) for n in ns]) for s in strategies}
    failed = sum(1 for r in rows if not np.isfinite(r["rms_mm"]))
    nominal = np.array([r["rms_nominal_mm"] for r in rows])
    p = PRESETS[study.preset_name]
    if study.repeatability is not None:
        p = replace(p, repeatability=study.repeatability)
    e = p.errors
    n_max = ns[-1]
    workers = f"{info['workers']} workers, " if info.get("workers") else ""
    lines = [
        f"# Pose-set design study: {study.robot}", "",
        (f"`{command}`: {len(designs)} designs, {len(rows)} identifications, wall time {info['wall_s']:.0f} s "
        f"({workers}{info['backend']}; designs {info['design_s']:.0f} s)."), "",
        "## Set-up", "",
        (f"- True robot per trial: `calib.virtual_cell.make_cell` with preset `{study.preset_name}` (1 sigma: lengths "
        f"{e.length * 1e3:.3g} mm, angles {math.degrees(e.angle):.3g} deg, joint zeros {math.degrees(e.joint_zero):.3g} "
        f"deg, Hayati twists {math.degrees(e.beta):.3g} deg, targets {e.target * 1e3:.3g} mm); tracker noise "
        f"{p.tracker.a * 1e6:.1f} um + {p.tracker.b * 1e6:.2f} um/m per coordinate; joint jitter "
        f"{p.repeatability:.2g} rad per pose (not in the sigmas the design and the fit use). Trial t has the same "
        f"true robot for every design (paired comparisons); the noise is drawn afresh for each design."),
        (f"- Frame: designs are made in the default frame of `calib design` (robot base 3 m along the tracker's x "
        f"axis, facing it); each trial's true frame is that frame moved by {study.frame_sigma_m * 1e3:.3g} mm and "
        f"{math.degrees(study.frame_sigma_rad):.2g} deg (1 sigma per axis), so that the designed poses stay "
        f"measurable. The fit registers the frame from scratch."),
        (f"- Designs: chosen once per (N, strategy) on the nominal model from {study.candidates} measurable "
        f"candidates (scrambled Sobol, seed {study.seed}; SMR acceptance cone {study.acceptance_deg:g} deg), "
        f"3 targets per pose. O1: exchanges from the multiplicative algorithm's rounded weights; O3, O4, O5, I: "
        f"greedy + exchange (`identification.design.select`); D: the cvxpy relaxation by column generation "
        f"(first subset {study.prescreen} candidates), rounded, then exchanges; random: "
        f"`random_design` (one seeded draw per N). Indices of the chosen sets on the kinematic parameters with the "
        f"frame and targets marginalised; I (mm^2) over {study.n_task} task poses."),
        ("- Identification: `identification.solver.identify`, level `geometric`, from the nominal model (frame "
        "and targets registered in closed form first)."),
        (f"- Error: RMS over every target at {study.n_task} held-out task poses (uniform in the joint limits, "
        f"targets above the mounting plane; another draw than the I criterion's) of |calibrated model - true "
        f"robot|, noiseless, measurement frame. For scale: the nominal model with registered frame and targets "
        f"is off by {np.mean(nominal):.3f} mm RMS on the same poses (mean over all trials)."),
        "",
        f"## Post-calibration RMS error, mm (mean +- std over {study.trials} trials)", "",
        "| N | " + " | ".join(LABELS[s] for s in strategies) + " |",
        "|---|" + "---|" * len(strategies),
    ]
    for i, n in enumerate(ns):
        lines.append(f"| {n} | " + " | ".join(f"{_mm(mean[s][i])} +- {_mm(std[s][i])}" for s in strategies) + " |")
    if failed:
        lines += ["", f"{failed} of {len(rows)} fits failed (left out of the means)."]
    # poses needed
    has_random = "random" in strategies
    ref_label = f"random at N = {n_max}"
    target = mean["random"][-1] if has_random else math.nan
    lines += ["", "## How many poses are enough", "",
              (f"N needed to reach {ref_label} ({_mm(target)} mm): the first N of the grid whose mean error is at "
              f"most that, and the log-log interpolation between grid points; and the first N within 10 % of the "
              f"strategy's own error at N = {n_max} (its asymptote on this grid). The interval is the 95 % paired "
              f"bootstrap over the trials of the interpolated N (inf: some resamples do not reach it by N = {n_max}). "
              f"Slope: d log(error) / d log(N) between the last two N (-0.5 is the rate at which noise averages out)."),
              "",
              f"| strategy | N to reach {ref_label} | interpolated [95 %] | N within 10 % of own N = {n_max} | slope |",
              "|---|---|---|---|---|"]
    reach = {}
    for s in strategies:
        g, interp = poses_to_reach(ns, mean[s], target) if has_random else ("-", math.nan)
        own, _ = poses_to_reach(ns, mean[s], 1.1 * mean[s][-1])
        reach[s] = interp
        ci = ""
        if has_random and s != "random":
            lo, hi = reach_ci(ns, table, s, seed=study.seed)
            ci = f" [{lo:.0f}, {hi:.0f}]"
        lines.append(f"| {LABELS[s]} | {g} | {'-' if not np.isfinite(interp) else f'{interp:.0f}'}{ci} | {own} "
                     f"| {slope(ns, mean[s]):+.2f} |")
    if has_random and len(ns) > 2:
        lines += ["", ("Poses each design needs to reach the mean error of random sets of each size (log-log "
                       "interpolation of the design's mean error; '<' below the grid's first N, '>' beyond its last), "
                       "and as a share of random's poses:"), "",
                  "| strategy | " + " | ".join(f"random N={n}" for n in ns[1:]) + " |", "|---|" + "---|" * (len(ns) - 1)]
        for s in (x for x in strategies if x != "random"):
            cells = []
            for i, n in enumerate(ns[1:], start=1):
                g, interp = poses_to_reach(ns, mean[s], mean["random"][i])
                cells.append(f"{g}" if not np.isfinite(interp) or g.startswith("<")
                             else f"{interp:.0f} ({interp / n * 100:.0f} %)")
            lines.append(f"| {LABELS[s]} | " + " | ".join(cells) + " |")
    # gains
    designed = [s for s in strategies if s != "random"]
    if has_random and designed:
        lines += ["", "## Gain of each design over random", "",
                  ("Mean error of random / mean error of the design at the same N (> 1: the design is better), "
                  "with the 95 % paired bootstrap interval over the trials, and (pred) the gain the nominal model "
                  "predicts before any measurement, sqrt(I of random / I of the design)."), "",
                  "| N | " + " | ".join(LABELS[s] for s in designed) + " |", "|---|" + "---|" * len(designed)]
        for n in ns:
            cells = []
            for s in designed:
                g, lo, hi = gain_ci(table[(n, "random")], table[(n, s)], seed=n)
                cells.append(f"{g:.2f} [{lo:.2f}, {hi:.2f}] (pred {predicted_gain(designs, n, s):.2f})")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += limit_section(designs, ns)
    # indices
    corr = index_correlations(study, designs, table)
    lines += ["", "## Which index predicts the post-calibration error", "",
              ("Spearman rank correlation (`scipy.stats.spearmanr`) of each index of the chosen sets with the measured "
              "error: over every (N, strategy, trial) row (\"all\"); per N over the strategies' sets x trials (the "
              "trial-to-trial spread of one design dilutes these); over the design means, one point per (N, strategy) "
              "(\"means\"); and over the design means of each N, averaged over the N (\"means within N\": how well "
              "the index ranks sets of the same size). A good index has rho near -1 for O1..O5, D, E (larger is "
              "better) and near +1 for A, I (variances). Rank: by the sign-corrected rho of \"all\". O3 and E, O5 and "
              "A are monotone in each other, and so are O1 and D at a given N (O1 = sqrt(D / rows))."), "",
              "| index | all | " + " | ".join(f"N={n}" for n in ns) + " | means | means within N | rank |",
              "|---|---|" + "---|" * len(ns) + "---|---|---|"]
    ranked = sorted(INDICES, key=lambda k: -np.nan_to_num(agreement(k, corr[k]["all"]), nan=-9))
    for k in INDICES:
        c = corr[k]
        lines.append(f"| {k} | {c['all']:+.2f} | " + " | ".join(f"{c[n]:+.2f}" for n in ns)
                     + f" | {c['means']:+.2f} | {c['means_within_n']:+.2f} | {ranked.index(k) + 1} |")
    per_n_best = {n: max(INDICES, key=lambda k: np.nan_to_num(agreement(k, corr[k][n]), nan=-9)) for n in ns}
    lines += ["", "Best index per N (sign-corrected rho over sets x trials): "
              + ", ".join(f"N={n}: {per_n_best[n]}" for n in ns) + "."]
    pred = {d["strategy"]: [] for d in designs}
    for d in designs:
        pred[d["strategy"]].append(np.nanmean(table[(d["n"], d["strategy"])]) / _f(d["predicted_rms_mm"]))
    lines += ["", "Measured / predicted error, the prediction sqrt(I) being the parameter uncertainty alone "
              "(tracker sigma, no joint jitter), median over N: "
              + ", ".join(f"{LABELS[s]} {np.nanmedian(v):.2f}" for s, v in pred.items()) + "."]
    # design time
    lines += ["", f"Design time at N = {n_max} (s, one core): " + ", ".join(
        f"{LABELS[d['strategy']]} {d['design_s']:.1f}" for d in designs if d["n"] == n_max) + "."]
    lines += ["", "## Conclusion", ""] + conclusion(study, designs, mean, reach, ranked, corr, table, designed, has_random)
    lines += ["", ("Figures: `error_vs_n.png` (mean +- std per strategy, and the gain over random), "
              "`index_vs_error.png` (each index of the chosen sets against the mean error). Data: `trials.csv`, "
              "`designs.csv`.")]
    return "\n".join(lines) + "\n"


def limit_section(designs: list[dict], ns) -> list[str]:
    """What any design could gain over random, certified: the I bound of each N against random's I."""
    by = {(d["n"], d["strategy"]): d for d in designs}
    if not all((n, "I") in by and (n, "random") in by for n in ns):
        return []
    lines = ["", "## What any design could gain (certified)", "",
             ("Predicted RMS error sqrt(I) (mm, parameter uncertainty alone) of random and of the I design, and a lower "
              "bound on it for every N-pose design from the candidates: the convex relaxation's gradient bound at "
              "the multiplicative algorithm's weights (`task_bound`). Limit gain = random / bound: no design of "
              "N poses can be predicted better than that."), "",
             "| N | random | I design | bound (any design) | gain of I | limit gain |", "|---|---|---|---|---|---|"]
    for n in ns:
        r, i, bnd = (_f(by[(n, "random")]["I"]), _f(by[(n, "I")]["I"]), _f(by[(n, "I")]["I_bound"]))
        limit = f"{math.sqrt(r / bnd):.2f}" if bnd > 0 else "none certified"
        lines.append(f"| {n} | {math.sqrt(r):.4f} | {math.sqrt(i):.4f} | "
                     f"{math.sqrt(bnd) if bnd > 0 else 0:.4f} | {math.sqrt(r / i):.2f} | {limit} |")
    n_max = ns[-1]
    target = _f(by[(n_max, "random")]["I"])
    need = certified_poses(designs, ns)
    if np.isfinite(need):
        lines += ["", (f"To be predicted as good as {n_max} random poses (I = {target:.3g} mm^2), any design needs "
                       f"at least ~{need:.0f} poses (the bound's log-log interpolation between grid points).")]
    return lines


def certified_poses(designs: list[dict], ns) -> float:
    """The N (log-log interpolation over the grid) below which the certified I bounds exceed the I of random at
    the largest N: no design of fewer poses is predicted as good as that random set. NaN when not bracketed
    or when the I or random designs are missing."""
    by = {(d["n"], d["strategy"]): d for d in designs}
    if not all((n, "I") in by and (n, "random") in by for n in ns):
        return math.nan
    target = _f(by[(ns[-1], "random")]["I"])
    bounds = [_f(by[(n, "I")]["I_bound"]) for n in ns]
    x, ok = np.log(np.asarray(ns, float)), [b > 0 for b in bounds]
    for k in range(len(ns) - 1):
        if ok[k] and ok[k + 1] and bounds[k] >= target >= bounds[k + 1]:
            y0, y1 = math.log(bounds[k]), math.log(bounds[k + 1])
            t = 0.0 if y0 == y1 else (math.log(target) - y0) / (y1 - y0)
            return float(math.exp(x[k] + t * (x[k + 1] - x[k])))
    return math.nan


def random_equivalent(ns, random_mean: np.ndarray, error: float) -> float:
    """The N (log-log interpolation of random's mean error) at which random sets reach ``error``; NaN outside."""
    y = np.log(random_mean)
    x = np.log(np.asarray(ns, float))
    for k in range(len(ns) - 1):
        if (y[k] - np.log(error)) * (y[k + 1] - np.log(error)) <= 0 and y[k] != y[k + 1]:
            return float(np.exp(x[k] + (np.log(error) - y[k]) * (x[k + 1] - x[k]) / (y[k + 1] - y[k])))
    return math.nan


def conclusion(study, designs, mean, reach, ranked, corr, table, designed, has_random) -> list[str]:
    """The closing note, written from the numbers (it says what they say, whichever way it goes)."""
    ns, n_max = list(study.ns), study.ns[-1]
    out = []
    if has_random and designed:
        frac = {s: reach[s] / n_max if np.isfinite(reach[s]) else math.inf for s in designed}
        ordered = sorted(designed, key=lambda s: frac[s])
        clear = [s for s in ordered if frac[s] <= 0.6]
        some = [s for s in ordered if 0.6 < frac[s] <= 0.9]
        rest = [s for s in ordered if frac[s] > 0.9]
        ref = f"the error of {n_max} random poses ({mean['random'][-1]:.4f} mm)"
        names = lambda group: ", ".join(f"{LABELS[s]} ~{reach[s]:.0f}" for s in group)
        if clear:
            out.append(f"- Designed sets reach {ref} with clearly fewer poses: {names(clear)}"
                       + (f"; {names(some)} with somewhat fewer" if some else "") + ".")
        elif some:
            lo, hi = (f"{min(frac[s] for s in some) * 100:.0f}", f"{max(frac[s] for s in some) * 100:.0f}")
            out.append(f"- Designed sets reach {ref} with fewer poses, but not clearly fewer: {names(some)} "
                       f"({lo if lo == hi else f'{lo}-{hi}'} % of random's poses, interpolated; see the bootstrap "
                       f"intervals above).")
        else:
            out.append(f"- Designed sets do not reach {ref} with fewer poses in this study.")
        need = certified_poses(designs, ns)
        if np.isfinite(need):
            out.append(f"- No design could do much better in this cell: the relaxation's bound certifies that any "
                       f"design needs at least ~{need:.0f} poses to be predicted as good as {n_max} random ones "
                       f"(see 'What any design could gain').")
        if rest:
            out.append("- " + ", ".join(LABELS[s] for s in rest) + f": about as many poses as random, or more "
                       f"(> {0.9 * n_max:.0f}).")
        for n in ns[:2]:
            g = {s: np.nanmean(table[(n, "random")]) / np.nanmean(table[(n, s)]) for s in designed}
            b = max(g, key=g.get)
            eq = random_equivalent(ns, mean["random"], np.nanmean(table[(n, b)]))
            out.append(f"- At N = {n} the best design, {LABELS[b]}, is {g[b]:.2f}x better than a random set of the same "
                       f"size (range over the designs {min(g.values()):.2f}-{max(g.values()):.2f})"
                       + (f"; random needs ~{eq:.0f} poses for its error." if np.isfinite(eq) else "."))
        g = {s: np.nanmean(table[(n_max, "random")]) / np.nanmean(table[(n_max, s)]) for s in designed}
        modest = max(g.values()) < 1.25
        out.append(f"- At N = {n_max} the gains are {min(g.values()):.2f}-{max(g.values()):.2f}"
                   + (": with many poses a random set of measurable poses is nearly as good." if modest else "."))
        crit = {(x["n"], x["strategy"]): x for x in designs}
        ends = (ns[0], n_max)
        d_eff = [_f(crit[(n, "random")]["D"]) / max(_f(crit[(n, s)]["D"]) for s in designed) for n in ends]
        i_eff = [min(_f(crit[(n, s)]["I"]) for s in designed) / _f(crit[(n, "random")]["I"]) for n in ends]
        pg = [max(predicted_gain(designs, n, s) for s in designed) for n in ends]
        dev = np.nanmedian([abs(math.log(np.nanmean(table[(n, "random")]) / np.nanmean(table[(n, s)])
                                         / predicted_gain(designs, n, s))) for n in ns for s in designed])
        agree = (f"the trials measure about that (median deviation of the measured gains from the predicted ones "
                 f"{dev * 100:.0f} %)" if dev < 0.1 else f"the measured gains depart from the predicted ones by "
                 f"{dev * 100:.0f} % (median)")
        out.append(f"- {'Why the gains are modest' if modest else 'Where the gains come from'}: the error goes as "
                   f"sqrt(I) and I as 1 / N, so the poses a random set "
                   f"needs to match a design grow as I(random) / I(design) and the error gain as its square root. The "
                   f"candidates are already measurable poses (facing the tracker, in range, away from singularities), "
                   f"and random sets of them are not bad: against the best design, random's I-efficiency is "
                   f"{i_eff[0]:.2f} at N = {ns[0]} and {i_eff[1]:.2f} at N = {n_max} (D-efficiency {d_eff[0]:.2f} and "
                   f"{d_eff[1]:.2f}), so the nominal model predicts gains of at most {pg[0]:.2f} and {pg[1]:.2f}; "
                   f"{agree}.")
    if len(ns) > 1:
        base = "random" if has_random else designed[0]
        sl = [slope(ns, mean[s]) for s in study.strategies]
        plateau = max(sl) > -0.2
        out.append("- How many poses are enough: "
                   + (f"the error levels off by N = {n_max} (slopes {min(sl):+.2f} to {max(sl):+.2f}). "
                      if plateau else
                      f"there is no plateau by N = {n_max}: between the last two N the error still falls with log-log "
                      f"slopes {min(sl):+.2f} to {max(sl):+.2f}, about the rate at which noise averages out, so the "
                      f"number is set by the accuracy wanted, not by a knee in the curve. ")
                   + f"With {LABELS[base]} sets: " + ", ".join(f"{n} poses {m:.4f} mm" for n, m in zip(ns, mean[base]))
                   + ".")
    top = ranked[0]
    within = max(INDICES, key=lambda k: np.nan_to_num(agreement(k, corr[k]["means_within_n"]), nan=-9))
    out.append(f"- The index that ranks the measured error best over all rows is {top} (rho {corr[top]['all']:+.2f}); "
               f"then {ranked[1]} ({corr[ranked[1]]['all']:+.2f}) and {ranked[2]} ({corr[ranked[2]]['all']:+.2f}). "
               f"Among sets of the same size, {within} ranks the designs best (mean rho "
               f"{corr[within]['means_within_n']:+.2f}). O1 is divided by sqrt(rows), so it only compares sets of "
               f"equal size.")
    return out


# ----------------------------------------------------------------------------------------------- output

def _csv(rows: list[dict], columns) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        out = []
        for c in columns:
            v = r.get(c)
            if isinstance(v, float):
                v = "" if not math.isfinite(v) else (f"{v:.5f}" if c.endswith("_mm") else f"{v:.6g}")
            out.append("" if v is None else v)
        w.writerow(out)
    return buf.getvalue()


def figures(study: Study, designs: list[dict], rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = error_table(study, rows)
    ns, strategies = np.array(study.ns, float), list(study.strategies)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    offsets = np.exp(np.linspace(-0.06, 0.06, len(strategies)))
    colors = {s: plt.get_cmap("tab10")(i) for i, s in enumerate(STRATEGIES)}
    lo_hi = [math.inf, 0.0]
    for s, off in zip(strategies, offsets):
        m = np.array([np.nanmean(table[(n, s)]) for n in study.ns])
        sd = np.array([np.nanstd(table[(n, s)], ddof=1) for n in study.ns])
        axes[0].errorbar(ns * off, m, yerr=sd, marker="o", ms=3, capsize=2, lw=1, label=LABELS[s], color=colors[s])
        lo_hi = [min(lo_hi[0], np.nanmin(m - sd)), max(lo_hi[1], np.nanmax(m + sd))]
        if s != "random" and "random" in strategies:
            g = [gain_ci(table[(n, "random")], table[(n, s)], seed=n) for n in study.ns]
            g = np.array(g)
            axes[1].errorbar(ns * off, g[:, 0], yerr=[g[:, 0] - g[:, 1], g[:, 2] - g[:, 0]], marker="o", ms=3,
                             capsize=2, lw=1, label=LABELS[s], color=colors[s])
    if "random" in strategies:
        axes[0].axhline(np.nanmean(table[(study.ns[-1], "random")]), ls=":", c="0.5", lw=1,
                        label=f"random at N={study.ns[-1]}")
    axes[0].set(xscale="log", yscale="log", xlabel="poses N", ylabel="RMS position error after calibration, mm",
                title=f"{study.robot}: mean +- std over {study.trials} trials")
    ticks = [v * 10.0 ** k for k in range(-4, 2) for v in (1, 2, 5)]
    axes[0].set_yticks([t for t in ticks if lo_hi[0] * 0.8 <= t <= lo_hi[1] * 1.25], minor=False)
    axes[0].yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    axes[1].axhline(1.0, c="0.5", lw=1)
    axes[1].set(xscale="log", xlabel="poses N", ylabel="mean error of random / of the design",
                title="gain over random (95 % bootstrap interval)")
    for ax in axes:
        ax.minorticks_off()
        ax.set_xticks(ns, [str(int(n)) for n in ns])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "error_vs_n.png", dpi=90, metadata={"Software": None})
    plt.close(fig)

    fig, axes = plt.subplots(3, 3, figsize=(10, 8.5), layout="constrained")
    means = np.array([np.nanmean(table[(d["n"], d["strategy"])]) for d in designs])
    nn = np.array([d["n"] for d in designs])
    markers = dict(zip(strategies, "o^sv<>Dph"))
    for ax, k in zip(axes.ravel(), INDICES):
        x = np.array([_f(d[k]) for d in designs])
        for s in strategies:
            sel = np.array([d["strategy"] == s for d in designs])
            sc = ax.scatter(x[sel], means[sel], c=np.log(nn[sel]), vmin=np.log(ns[0]), vmax=np.log(ns[-1]),
                            cmap="viridis", marker=markers[s], s=22, label=LABELS[s])
        fin = x[np.isfinite(x)]
        if len(fin) and fin.min() > 0 and fin.max() > 3 * fin.min():
            ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_yticks([t for t in ticks if np.nanmin(means) * 0.8 <= t <= np.nanmax(means) * 1.25])
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.set_title(k + (" (mm^2)" if k == "I" else ""), fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=6)
    cb = fig.colorbar(sc, ax=axes, shrink=0.6)
    cb.set_ticks(np.log(ns), labels=[str(int(n)) for n in ns])
    cb.set_label("N")
    fig.supylabel("mean RMS error after calibration, mm")
    fig.suptitle("index of the chosen set (nominal model) vs measured error, one point per (N, strategy)")
    fig.savefig(out / "index_vs_error.png", dpi=80, metadata={"Software": None})
    plt.close(fig)


def write_results(out: Path, study: Study, designs: list[dict], rows: list[dict], info: dict, command: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    (out / "trials.csv").write_text(_csv(rows, TRIAL_COLUMNS))
    (out / "designs.csv").write_text(_csv(designs, DESIGN_COLUMNS))
    figures(study, designs, rows, out)
    text = summary_markdown(study, designs, rows, info, command)
    (out / "summary.md").write_text(text)
    return text


def _ints(text: str) -> tuple:
    return tuple(int(v) for v in text.split(","))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="aubo_i5", help="built-in robot model (aubo_i5, ur5, abb_irb120) or a file")
    ap.add_argument("--preset", default="", help="calib.virtual_cell preset (default: aubo_i5_paper for aubo_i5)")
    ap.add_argument("--n", default="10,15,20,30,50,100", help="pose counts, comma-separated")
    ap.add_argument("--strategies", default=",".join(STRATEGIES), help=f"of {', '.join(STRATEGIES)}")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--candidates", type=int, default=2000)
    ap.add_argument("--task", type=int, default=1000, help="task poses (I criterion; held-out error)")
    ap.add_argument("--prescreen", type=int, default=dz.PRESCREEN, help="candidates given to the relaxation")
    ap.add_argument("--repeatability", type=float, help="joint jitter per pose, rad (default: the preset's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", help="address of a Dask scheduler to run on")
    ap.add_argument("--dask", action="store_true", help="run on a local Dask cluster of --workers processes")
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    a = ap.parse_args(argv)
    strategies = tuple(a.strategies.split(","))
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        ap.error(f"--strategies: unknown {', '.join(unknown)}; of {', '.join(STRATEGIES)}")
    study = Study(robot=a.robot, preset=a.preset, ns=tuple(sorted(_ints(a.n))), strategies=strategies,
                  trials=a.trials, candidates=a.candidates, n_task=a.task, seed=a.seed, prescreen=a.prescreen,
                  repeatability=a.repeatability)
    designs, rows, info = run_study(study, a.workers, a.scheduler, a.dask)
    args = " ".join(argv if argv is not None else sys.argv[1:])
    command = f"python experiments/pose_set_study.py{' ' + args if args else ''}"
    print(write_results(Path(a.out), study, designs, rows, info, command))
    print(f"wall time {info['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    # run the importable copy of this file, so that the pools pickle its functions by reference
    sys.path.insert(0, str(HERE))
    import pose_set_study

    sys.exit(pose_set_study.main())
