"""How the ``aubo_i5_paper`` preset was sized: why small geometric errors under a TCP offset reproduce the paper.

The reference paper's AUBO-i5 shows ISO 9283 pose accuracy AP_p of about 1 mm with distance accuracy |AD_p|
below 0.1 mm on every pair. Part 1 measures, per geometric parameter of the nominal model (CasADi
Jacobians), two effects of a unit error (1 mm or 1 mrad): the RMS position error it leaves over the
workspace after registration (frame and targets fitted: what a calibration set sees before calibration) and
the RMS change of the five ISO distances of the 300 mm test cube (what AD_p sees). Their ratio says how much
cube distortion comes with each millimetre of workspace error. Part 2 runs the preset's virtual cell over
seeds: registration-only RMS of a 40-pose set, and the ISO characteristics of its ``iso/`` recordings.

Run: ``python experiments/paper_preset.py [--seeds 16]`` (about 25 s).
"""

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from calib.iso.recordings import load_iso
from calib.iso.program import PAPER_PAIRS
from calib.iso.virtual import IsoSettings, _program, default_cube
from calib.iso.tables import evaluate
from calib.measurements import load_set
from calib.robots.model_file import load_model
from calib.virtual_cell import PRESETS, make_cell, random_poses, simulate_set
from identification.design import pose_rows
from calib.workflows.identify import calibrate
from identification.parameters import parameter_set
from identification.problem import State

PRESET = "aubo_i5_paper"


def sensitivities(n_poses: int = 200, seed: int = 0) -> list[tuple[str, float, float]]:
    """(name, workspace RMS after registration, cube-distance RMS) per unit error of each geometric parameter."""
    preset = PRESETS[PRESET]
    model = load_model(preset.model)
    cell = make_cell(model, np.random.default_rng(seed), preset)
    nominal = replace(cell.nominal, measurement_to_base=None)
    ps = parameter_set(nominal.chain, nominal.targets, 3)
    x = ps.nominal.copy()
    x[ps.base] = 0.0
    state = State(x, np.eye(3))
    q = random_poses(cell, n_poses, np.random.default_rng([seed, 1]))
    _, J = pose_rows(nominal.chain, ps, state, q)
    J = J.reshape(-1, ps.size)
    Q, _ = np.linalg.qr(J[:, ps.is_frame()])  # registration: frame and targets
    program = _program(nominal, default_cube(nominal), IsoSettings())
    xyz, Jc = pose_rows(nominal.chain, ps, state, program.q)
    xyz, Jc = xyz[:, 0], Jc[:, :3]  # the TCP (first target) at P1..P5
    k = {label: i for i, label in enumerate(program.labels)}
    out = []
    for c in np.flatnonzero(~ps.is_frame()):
        r = J[:, c] - Q @ (Q.T @ J[:, c])
        ws = float(np.linalg.norm(r) / np.sqrt(len(r) / 3))
        ad = [np.dot(Jc[k[a], :, c] - Jc[k[b], :, c], (xyz[k[a]] - xyz[k[b]]) / np.linalg.norm(xyz[k[a]] - xyz[k[b]]))
              for a, b in PAPER_PAIRS]
        if ws > 1e-9:
            out.append((ps.names[c], ws * 1e-3, float(np.sqrt(np.mean(np.square(ad)))) * 1e-3))
    return out


def seed_sweep(seeds: int) -> np.ndarray:
    """(seeds, 6): seed, registration-only RMS, AP_p mean, |AD_p| mean, |AD_p| max, AT_p mean (mm)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(seeds):
            folder = Path(tmp) / str(seed)
            simulate_set(PRESETS[PRESET].model, folder, 40, 0, seed, preset=PRESET, iso=True)
            reg = calibrate(load_set(folder), level="registration").calibration.after.rms_mm
            r = evaluate(load_iso(folder))
            ad = [abs(v["AD_p"]) for key, v in r["distance"].items() if key != "Avg"]
            rows.append((seed, reg, r["pose"]["Avg"]["AP_p"], np.mean(ad), max(ad), r["path"]["Avg"]["AT_p"]))
    return np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=16)
    args = ap.parse_args()
    print("Part 1: per unit error (1 mm or 1 mrad) of each geometric parameter, AUBO-i5 nominal model")
    print(f"{'parameter':<12}{'workspace mm':>14}{'cube AD mm':>12}{'ratio':>8}")
    rows = sensitivities()
    for name, ws, ad in rows:
        print(f"{name:<12}{ws * 1e3:14.4f}{ad * 1e3:12.4f}{ad / ws:8.2f}")
    ratios = np.array([ad / ws for _, ws, ad in rows])
    print(f"ratio median {np.median(ratios):.2f}, range {ratios.min():.2f}-{ratios.max():.2f}: each mm of geometric "
          f"workspace error bends the cube by about {np.median(ratios):.1f} mm\n")
    print(f"Part 2: preset {PRESET} over {args.seeds} seeds (mm)")
    o = seed_sweep(args.seeds)
    print(f"{'seed':>4}{'reg. RMS':>10}{'AP_p':>8}{'|AD_p|':>8}{'max|AD|':>9}{'AT_p':>8}")
    for r in o:
        print(f"{int(r[0]):4d}" + "".join(f"{v:{w}.3f}" for v, w in zip(r[1:], (10, 8, 8, 9, 8))))
    med = np.median(o, axis=0)
    print(f"median{med[1]:8.3f}{med[2]:8.3f}{med[3]:8.3f}{med[4]:9.3f}{med[5]:8.3f}")
    print(f"AP_p mean in 0.5-1.5: {np.sum((o[:, 2] >= 0.5) & (o[:, 2] <= 1.5))} of {len(o)} seeds; "
          f"mean |AD_p| < 0.15: {np.sum(o[:, 3] < 0.15)}; AT_p in 0.5-1.2: {np.sum((o[:, 5] >= 0.5) & (o[:, 5] <= 1.2))}")


if __name__ == "__main__":
    main()
