"""The virtual ISO 9283 test of every built-in robot on one IK branch: per seed, the branch of the program, the
largest joint step between path samples, and the path characteristics (AT_p, RT_p, FV) of `calib iso`.

Before the branch fix the UR5's P4 was on another wrist branch for every seed (its P2-P4 trace jumped 148 mm:
AT_p 12.7 mm, FV 5840 %). Writes experiments/results/iso_branches.md::

    python experiments/iso_branches.py [--seeds 10]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from calib.cli import main as calib
from calib.robots import branches as br
from calib.robots.model_file import load_model

ROBOTS = ("aubo_i5", "aubo_i5_paper", "abb_irb120", "ur5")


def one(name: str, seed: int, tmp: Path) -> dict:
    out = tmp / f"{name}_{seed}"
    with contextlib.redirect_stdout(io.StringIO()):
        assert calib(["simulate", name, "--out", str(out), "--poses", "5", "--validation", "0", "--seed", str(seed),
                      "--iso", "--force"]) == 0
        assert calib(["iso", str(out), "--out", str(out / "res"), "--force"]) == 0
    r = json.loads((out / "res" / "iso.json").read_text())
    chain = load_model(name).chain
    lines = (out / "iso" / "pose.csv").read_text().splitlines()
    head = lines[0].split(",")
    cols = [head.index(f"q{k}") for k in range(1, 7)]
    q = np.radians([[float(line.split(",")[c]) for c in cols] for line in lines[1:6]])
    return {"robot": name, "seed": seed, "branch": br.branch(chain, q[0]).label(),
            "changes": len(br.branch_changes(chain, q)), "AT_p": r["path"]["Avg"]["AT_p"],
            "AT_max": max(v["AT_p"] for k, v in r["path"].items() if k != "Avg"), "RT_p": r["path"]["Avg"]["RT_p"],
            "FV": r["path"]["Avg"].get("FV"), "status": r.get("status", "ok")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "iso_branches.md"))
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in ROBOTS:
            for seed in range(a.seeds):
                rows.append(one(name, seed, Path(tmp)))
                print(rows[-1], flush=True)
    lines = ["# The virtual ISO 9283 test on one branch", "",
             f"`python experiments/iso_branches.py --seeds {a.seeds}`: every built-in robot, preset default; the "
             f"branch of P1 (shoulder, elbow, wrist), the branch changes among P1..P5 (0: one branch), the path "
             f"characteristics of `calib iso` (mm; FV %).", "",
             "| robot | seed | branch | changes | AT_p Avg | AT_p max | RT_p Avg | FV Avg | status |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['robot']} | {r['seed']} | {r['branch']} | {r['changes']} | {r['AT_p']:.3f} | {r['AT_max']:.3f} | "
              f"{r['RT_p']:.4f} | {r['FV']:.2f} | {r['status']} |" for r in rows]
    lines.append("")
    for name in ROBOTS:
        at = [r["AT_p"] for r in rows if r["robot"] == name]
        lines.append(f"- {name}: AT_p Avg {min(at):.3f}-{max(at):.3f} mm over {len(at)} seeds, "
                     f"{sum(r['changes'] for r in rows if r['robot'] == name)} branch changes")
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[-len(ROBOTS):]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
