"""Benchmark of the commands end to end: wall time and peak RSS of ``calib identify SET --out OUT --force``
(with its report) on virtual AUBO-i5 sets of 30 to 50 000 poses, against a baseline tree run in the same
session, with a competing CPU-bound process, from an empty compiled-code cache; ``calib --help``, ``calib
info``; ``calib design`` with 10 000 candidates, ``calib compensate`` of 10 000 targets and ``calib predict``
of 100 000 joint rows.

Each command runs as its own process under ``/usr/bin/time -v`` (wall clock, maximum resident set size), with
the default BLAS threads: what a user runs. ``solve s`` is result.json's ``timing.solve_s``. ``--baseline
TREE`` runs the same identify commands with another checkout's code (e.g. the commit before this work) and
prints the ratio baseline / ours; ``--repeat N`` runs each identify N times (ours and the baseline's
alternating) and reports the fastest of each, the run least disturbed by other work on a shared machine. Sets
are made once with ``calib simulate aubo_i5 --poses N --validation 50 --seed 1`` into ``--work`` and kept
there. Both trees' Python bytecode is compiled first (``compileall``), as ``pip install`` leaves an installed
package: where ``PYTHONDONTWRITEBYTECODE`` is set (this project's machine sets it) an editable install never
writes it, and every command would compile calib's modules from source (0.25-0.3 s).

    python experiments/bench_cli.py [--sizes 30 1000 10000 50000] [--baseline /tmp/old] [--work /tmp/bench_cli]
        [--repeat 1] [--out experiments/results/bench_cli.md]
"""

from __future__ import annotations

import argparse
import compileall
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {1000: 2.0, 10000: 5.0, 50000: 20.0}  # s, issue 14


def timed(cmd: list[str], env: dict | None = None, cwd: Path | None = None) -> dict:
    """Wall time (s), peak RSS (MB) and exit status of a command run under /usr/bin/time -v."""
    p = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True, env=env, cwd=cwd)
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (?:(\d+):)?(\d+):([\d.]+)", p.stderr)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr)
    h, m, s = (float(g) if g else 0.0 for g in wall.groups())
    if p.returncode not in (0, 3):
        sys.stderr.write(p.stderr[-2000:])
    return {"wall_s": 3600 * h + 60 * m + s, "rss_mb": int(rss.group(1)) / 1024, "status": p.returncode}


def calib(tree: Path | None = None) -> list[str]:
    """The command line of calib from a tree (this one by default)."""
    return [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(tree or ROOT)!r}); "
            "from calib.cli import main; sys.exit(main())"]


def busy(n: int = 1):
    """n competing CPU-bound processes (a pure-Python loop each)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def make_set(work: Path, n: int) -> Path:
    path = work / f"aubo_{n}"
    if not (path / "poses.csv").exists():
        subprocess.run([*calib(), "simulate", "aubo_i5", "--out", str(path), "--poses", str(n), "--validation",
                        "50", "--seed", "1", "--force"], check=True, capture_output=True)
    return path


def identify(set_dir: Path, out: Path, tree: Path | None = None, env=None) -> dict:
    r = timed([*calib(tree), "identify", str(set_dir), "--out", str(out), "--force", "--quiet"], env=env)
    result = out / "result.json"
    if result.exists():
        r["solve_s"] = json.loads(result.read_text()).get("timing", {}).get("solve_s")
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[30, 1000, 10000, 50000])
    ap.add_argument("--baseline", type=Path, help="another checkout to run the same identify commands with")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "bench_cli")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of each identify (ours and the baseline's alternating): the fastest is reported")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    for tree in [ROOT] + ([args.baseline] if args.baseline else []):
        compileall.compile_dir(tree / "calib", quiet=1)
        compileall.compile_dir(tree / "identification", quiet=1)
    lines = [f"# calib end to end\n\n`python experiments/bench_cli.py {' '.join(argv or sys.argv[1:])}` on "
             f"{platform.node()} ({os.cpu_count()} CPUs), {time.strftime('%Y-%m-%d %H:%M')}; warm compiled-code "
             f"cache unless said.\n",
             "| command | poses | wall s | peak RSS MB | solve s | target s | baseline wall s | baseline / ours |",
             "|---|---|---|---|---|---|---|---|"]

    def row(what, n, r, base=None):
        target = TARGETS.get(n) if what == "identify" else None
        line = (f"| {what} | {n} | {r['wall_s']:.2f} | {r['rss_mb']:.0f} | "
                f"{'' if r.get('solve_s') is None else format(r['solve_s'], '.3f')} | "
                f"{'' if target is None else target} | {'' if base is None else format(base['wall_s'], '.2f')} | "
                f"{'' if base is None else format(base['wall_s'] / r['wall_s'], '.1f')} |")
        print(line, flush=True)
        lines.append(line)

    fastest = lambda runs: min(runs, key=lambda r: r["wall_s"])  # noqa: E731 - the least disturbed run

    for n in args.sizes:
        s = make_set(args.work, n)
        identify(s, args.work / f"out_{n}")  # warm the compiled-code cache and the disk
        ours, base = [], []
        for _ in range(args.repeat):  # alternating: both see the same machine
            ours.append(identify(s, args.work / f"out_{n}"))
            if args.baseline:
                base.append(identify(s, args.work / f"base_{n}", args.baseline))
        row("identify", n, fastest(ours), fastest(base) if base else None)
    if 1000 in args.sizes:
        s = make_set(args.work, 1000)
        loaded, cold = [], []
        for _ in range(args.repeat):
            procs = busy(1)
            try:
                loaded.append(identify(s, args.work / "out_busy"))
            finally:
                for p in procs:
                    p.kill()
            with tempfile.TemporaryDirectory() as cache:
                cold.append(identify(s, args.work / "out_cold", env={**os.environ, "CALIB_JIT_CACHE": cache}))
        row("identify, 1 competing CPU-bound process", 1000, fastest(loaded))
        row("identify, empty compiled-code cache", 1000, fastest(cold))
    row("calib --help", 0, timed([*calib(), "--help"]))
    row("calib info data/aubo_i5", 100, timed([*calib(), "info", str(ROOT / "data" / "aubo_i5")]))
    row("design --candidates 10000 --poses 60", 0, timed([*calib(), "design", "aubo_i5", "--poses", "60",
                                                          "--candidates", "10000", "--out",
                                                          str(args.work / "design"), "--force"]))
    rng = np.random.default_rng(0)
    q = rng.uniform(-150, 150, (100000, 6))
    q[:, 1] = rng.uniform(-90, 90, 100000)
    joints = args.work / "joints_100k.csv"
    joints.write_text("pose,q1,q2,q3,q4,q5,q6\n" + "\n".join(f"P{i}," + ",".join(f"{v:.4f}" for v in r)
                                                             for i, r in enumerate(q)) + "\n")
    model = args.work / "out_1000" / "model.toml"
    if model.exists():
        row("predict (with sigma)", 100000, timed([*calib(), "predict", str(model), str(joints), "--target", "T1",
                                                    "--out", str(args.work / "pred.csv"), "--force"]))
        targets = args.work / "targets_10k.csv"
        p = np.column_stack([rng.uniform(-400, -200, 10000), rng.uniform(-200, 200, 10000),
                             rng.uniform(200, 500, 10000)])
        targets.write_text("name,x,y,z\n" + "\n".join(f"C{i},{a:.3f},{b:.3f},{c:.3f}" for i, (a, b, c) in
                                                      enumerate(p)) + "\n")
        row("compensate", 10000, timed([*calib(), "compensate", str(model), str(targets), "--out",
                                        str(args.work / "comp.csv"), "--force"]))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
