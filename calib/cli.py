"""The ``calib`` command: parse options, call one workflow per sub-command, print, map errors to exit statuses.

Exit statuses: 0 done (status ok or warning); 2 an error in the input or the options, one line on stderr
naming the file, the row or key and the problem, nothing written; 3 ``calib identify`` ran but the fit failed
(its verdict names why; its files are written so that they can be looked at), or ``calib iso`` could not score
a part of the test (the others scored); 130 interrupted (Ctrl-C),
nothing left behind. Each command imports what it needs when it runs, so that ``calib --help`` answers at once.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import sys
from pathlib import Path

from calib import __version__
from calib.errors import CalibError, InputError

USAGE = """Robot kinematic calibration with a laser tracker.

Lengths and angles in files are in the units the file declares ([units] in cell.toml or the model file);
reports give mm and degrees. Exit status: 0 done, 2 input error, 3 identification failed (files written) or an
ISO 9283 part that cannot be scored (the rest scored), 130 interrupted."""
LEVELS = ("registration", "offsets", "geometric", "compliance")  # identification.parameters.LEVELS (tested)
CRITERIA = ("O1", "O2", "O3", "O4", "O5", "D", "A", "E", "I")  # observability.CRITERIA (tested)
EXIT_INPUT, EXIT_FAILED, EXIT_INTERRUPTED = 2, 3, 130


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit status 2, like every other error."""

    def error(self, message: str):
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message}\n")


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Help with the description as written and every option's default, unless its help says it already or it
    has none to show (a required option, a flag, or one whose default the help describes: None is none)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or action.required or action.nargs == 0:
            return text
        return super()._get_help_string(action)


def _int(lo: int, hi: int | None = None):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < lo or hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {lo}"
                                             + ("" if hi is None else f" and <= {hi}") + f", got {text!r}")
        return v
    return parse


MAX_ROWS = 1_000_000  # candidates a design draws: beyond, hours of work and GBs
MIN_CUBE = 1e-3  # m: an ISO 9283 test cube smaller than 1 mm has its poses closer than a robot's pose errors


def _float(lo: float = -math.inf, hi: float = math.inf, above: bool = False):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < lo or v > hi or (above and v == lo):
            low = (f"> {lo:g}" if above else f">= {lo:g}") if math.isfinite(lo) else ""
            high = f"<= {hi:g}" if math.isfinite(hi) else ""
            bounds = " and ".join(b for b in (low, high) if b)
            raise argparse.ArgumentTypeError(f"expected a finite number{' ' + bounds if bounds else ''}, got "
                                             f"{text!r}")
        return v
    return parse


def _numbers(text: str, n: int, option: str):
    """``n`` comma-separated finite numbers of an option (e.g. ``--cube-center 400,0,400``), an array."""
    import numpy as np

    what = "a finite number" if n == 1 else f"{n} comma-separated finite numbers"
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise InputError(f"{option}: expected {what}, got {text!r}") from None
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise InputError(f"{option}: expected {what}, got {text!r}")
    return values


def _joints(text: str, model, option: str):
    """(dof,) joint values (SI) of a joint option (e.g. ``--q-ref``), given in the model's joint units and within
    its joint limits: a reference configuration the robot cannot take is a mistake, not a preference."""
    from calib.tables import outside_limits
    from calib.units import angle_factor, joint_factors, length_factor

    chain = model.chain
    L, A = length_factor(model.length_unit, "model units"), angle_factor(model.angle_unit, "model units")
    f = joint_factors(chain, L, A)
    q = _numbers(text, chain.dof, option) * f
    if (first := outside_limits(q[None], chain)) is not None:
        k = first[1]
        unit = model.length_unit if not chain.is_revolute[k] else model.angle_unit
        raise InputError(f"{option}: {chain.joints[k].name} = {q[k] / f[k]:.6g} {unit} is outside its joint limits "
                         f"[{chain.lower[k] / f[k]:.6g}, {chain.upper[k] / f[k]:.6g}] {unit}")
    return q


def _command_line(args) -> str:
    """The command as typed (the argv given to :func:`main`), for provenance."""
    return "calib " + " ".join(shlex.quote(a) for a in args.argv)


def _model_file(spec: str | None) -> Path | None:
    """The file behind a model given by name or path (None for a built-in), an input of the command."""
    if spec is None:
        return None
    path = Path(spec)
    return path if path.exists() else None


def _warn_if_failed(result: Path | None) -> None:
    """A warning on stderr when ``result`` is the result.json of a failed identification (its model.toml is
    the model a command was given)."""
    from calib.workflows.predict import failed_identification

    if result is not None and (reason := failed_identification(result)):
        print(f"warning: {result}: the identification that wrote this model failed ({reason}): its predictions "
              f"are not to be trusted", file=sys.stderr)


def _model_inputs(spec: str | None) -> list[Path]:
    """The files behind a model given by name or path, inputs of the command: the model file and the URDF it
    reads (none for a built-in; a folder, a measurement set, is one input with everything in it)."""
    path = _model_file(spec)
    if path is None or path.suffix != ".toml" or not path.is_file():
        return [path] if path else []
    from calib.robots.model_file import load_model

    return [path, *(f for f in load_model(path).files if f != path)]


# ---------------------------------------------------------------------------------------------- commands


def cmd_info(args) -> None:
    from calib.measurements import load_set

    s = load_set(args.set, require_poses=False)
    c = s.model.chain
    print(f"set          {s.path}")
    print(f"robot        {c.name} ({c.convention}, {c.dof} joints: {', '.join(c.joint_names)})")
    print(f"units        length {s.length_unit}, angle {s.angle_unit}")
    print(f"instrument   {s.instrument.kind}: sigma {s.instrument.sigma / s.L:.4g} {s.length_unit}"
          + (f" + {s.instrument.sigma_per_m / s.L:.3g} {s.length_unit}/m" if s.instrument.sigma_per_m else ""))
    print(f"targets      {', '.join(s.model.targets)}")
    for label, m in (("calibration", s.calibration), ("validation", s.validation)):
        if m is None:
            print(f"{label:<13}none")
            continue
        six = " (6-DoF)" if m.quat is not None else ""
        print(f"{label:<13}{len(set(m.pose))} poses, {len(m)} target measurements{six} ({m.source.name})")
    if s.calibration is not None:
        print("joint ranges used (calibration):")
        for k, j in enumerate(c.joints):
            f = s.L if j.kind == "prismatic" else s.A
            unit = s.length_unit if j.kind == "prismatic" else s.angle_unit
            lo, hi = s.calibration.q[:, k].min() / f, s.calibration.q[:, k].max() / f
            print(f"  q{k + 1} {j.name:<18} {lo:10.3f} .. {hi:10.3f} {unit}")
    from calib.misreadings import preflight

    line, found = preflight(s)
    if line:
        print(f"nominal fit  {line}")
    if (s.path / "iso").is_dir():
        print(f"iso          {', '.join(sorted(p.name for p in (s.path / 'iso').iterdir()))}")
    for w in s.warnings + found:
        print(f"warning: {w}")


def cmd_simulate(args) -> None:
    from calib.fileio import check_output
    from calib.virtual_cell import simulate_set

    inputs = [*_model_inputs(args.model), *_model_inputs(args.iso_controller)]
    check_output(args.out, inputs, args.force)
    out = Path(args.out)
    simulate_set(args.model, out, args.poses, args.validation, args.seed, preset=args.preset,
                 compliance=args.compliance, command=_command_line(args), force=args.force, iso=args.iso,
                 iso_controller=args.iso_controller, inputs=inputs, samples=args.samples)
    print(f"wrote {out} ({args.poses} calibration poses, {args.validation} validation poses, seed {args.seed}"
          + (", ISO 9283 recordings in iso/" if args.iso else "")
          + (", compensated re-run in iso_compensated/)" if args.iso_controller else ")"))


#: The options of ``calib import`` that only some formats read.
IMPORT_OPTIONS = {"joints": ("leica-tscan",), "probe_angles": ("leica-tscan",), "probe_turn_deg": ("leica-tscan",),
                  "hold_out_every": ("leica-tscan",), "markers": ("qualisys-static",),
                  "joint_columns": ("qualisys-static",), "validation_target": ("points-csv",),
                  "validation": ("qualisys-static", "points-csv")}


def cmd_import(args) -> None:
    from calib.fileio import check_output, write_folder
    from calib.workflows.importing import ImportOptions, check_set, import_files

    inputs = [Path(p) for p in args.input]
    extra = [Path(p) for p in (args.validation or [])] + ([Path(args.joints)] if args.joints else [])
    check_output(args.out, inputs + extra + _model_inputs(args.model), args.force)
    names = lambda text: tuple(v.strip() for v in text.split(",") if v.strip()) if text else ()  # noqa: E731
    try:
        markers = tuple(int(m) for m in names(args.markers))
    except ValueError:
        raise InputError(f"--markers: expected whole numbers separated by commas, got {args.markers!r}") from None
    if len(set(markers)) < len(markers):
        raise InputError(f"--markers: a marker named twice in {args.markers!r}")
    if args.markers is not None and not markers:
        raise InputError(f"--markers: no marker in {args.markers!r}")
    columns = names(args.joint_columns)
    if len(set(columns)) < len(columns):
        twice = next(c for c in columns if columns.count(c) > 1)
        raise InputError(f"--joint-columns: column {twice!r} named twice (each joint reads its own column)")
    if args.probe_turn_deg and not args.probe_angles:
        raise InputError("--probe-turn-deg turns the probe's orientations: give --probe-angles rad|deg with it")
    for option, formats in IMPORT_OPTIONS.items():  # an option of another format would be silently ignored
        if getattr(args, option) and args.format not in formats:
            raise InputError(f"--{option.replace('_', '-')}: for {' and '.join(formats)} files, not {args.format}")
    options = ImportOptions(
        model=args.model, validation=tuple(Path(p) for p in (args.validation or [])),
        joints=Path(args.joints) if args.joints else None, sigma=args.sigma, kind=args.kind,
        probe_angles=args.probe_angles, probe_turn_deg=args.probe_turn_deg, hold_out_every=args.hold_out_every,
        markers=markers or (1,), joint_columns=columns,
        validation_target=args.validation_target, base_link=args.base_link, tip_link=args.tip_link,
        urdf_joints=names(args.urdf_joints), limit_margin=args.limit_margin)
    files, origins = import_files(args.format, inputs, options)
    out = Path(args.out)
    imported = check_set(files, out, inputs + extra, origins)
    files["README.md"] = (f"# Measurement set imported by calib\n\n`{_command_line(args)}`\n\nFrom: "
                          + ", ".join(str(p) for p in inputs + extra) + "\n")
    write_folder(out, files, args.force, inputs + extra)
    counts = {name: text.count("\n") - 1 for name, text in files.items() if name.endswith(".csv")}
    print(f"wrote {out}: " + ", ".join(f"{name} ({n} rows)" for name, n in counts.items()) + ", cell.toml")
    from calib.misreadings import preflight

    line, found = preflight(imported)
    if line:
        print(f"nominal fit: {line}")
    for w in imported.warnings + found:
        print(f"calib import: warning: {w}", file=sys.stderr)


def _mm(v: float) -> str:
    """A millimetre figure in a 10-wide column, at a precision that fits."""
    return f"{v:10.4f}" if abs(v) < 1e3 else f"{v:10.1f}" if abs(v) < 1e7 else f"{v:10.3g}"


def _print_summary(result) -> None:
    """The end of ``calib identify`` on the terminal: rank, error table, outliers, notes, verdict."""
    ident = result.identifiability
    n = result.n_estimated
    est = ident.estimated_condition_number
    cond = (f"condition number {ident.condition_number:.3g}" if est is None or n >= ident.rank else
            f"condition number {est:.3g}; of all {ident.rank} identifiable {ident.condition_number:.3g}")
    print(f"level {result.level}: {n} parameters estimated" + (f" of {ident.rank} identifiable (model selection)"
                                                              if n < ident.rank else "") + f" ({cond})")
    print(f"{'position error, mm':<22}{'':>6}{'RMS':>10}{'mean':>10}{'p95':>10}{'max':>10}{'n':>7}")
    for label, block in (("calibration", result.calibration), ("validation", result.validation),
                         ("  without flagged", result.validation_without_flagged)):
        if block is None:
            continue
        for when, b in (("before", block.before), ("after", block.after)):
            print(f"{label:<22}{when:>6}" + "".join(_mm(v) for v in (b.rms_mm, b.mean_mm, b.p95_mm, b.max_mm))
                  + f"{b.n:7d}")
    for label, block in (result.orientation or {}).items():
        label = {"validation_without_flagged": "  without flagged"}.get(label, label)
        for when, b in (("before", block.before), ("after", block.after)):
            print(f"{label + ' deg':<22}{when:>6}" + "".join(_mm(v) for v in (b.rms_deg, b.mean_deg, b.p95_deg,
                                                                               b.max_deg)) + f"{b.n:7d}")
    for label, rows in (("calibration rows excluded", result.outliers),
                        ("validation rows flagged (counted in the validation figures)", result.validation_outliers)):
        if rows:
            kinds = {k: sum(r.kind == k for r in rows) for k in dict.fromkeys(r.kind for r in rows)}
            print(f"{label}: {len(rows)} ({', '.join(f'{n} {k}' for k, n in kinds.items())}), e.g. pose "
                  + ", ".join(sorted({o.pose for o in rows})[:10]))
    for note in result.notes:
        print(f"note: {note}")
    print(f"status: {result.status.upper()}" + ("" if result.reasons else " (the fit explains the data)"))
    for reason in result.reasons:
        print(f"  - {reason}")


def cmd_identify(args) -> int:
    from calib.report.drawing import Drawers

    with Drawers() as drawers:  # started first: they import matplotlib while the set is read and fitted
        return _identify(args, drawers)


def _identify(args, drawers) -> int:
    from calib.fileio import check_output, write_folder
    from calib.measurements import load_set
    from calib.workflows.identify import OUTLIER_THRESHOLD, calibrate, identification_files

    if args.keep_outliers and args.outlier_threshold is not None:  # it would be ignored without a word
        raise InputError("--outlier-threshold: --keep-outliers keeps every row, no threshold applies: one or the other")
    threshold = OUTLIER_THRESHOLD if args.outlier_threshold is None else args.outlier_threshold
    s = load_set(args.set)
    out = Path(args.out) if args.out else s.path / "calibration"
    check_output(out, s.inputs, args.force)
    result = calibrate(s, level=args.level, keep_outliers=args.keep_outliers, outlier_threshold=threshold,
                       command=_command_line(args), verbose=not args.quiet, select=args.select)
    files, warnings = identification_files(s, result, drawers)
    for w in warnings:
        print(f"calib identify: warning: {w}", file=sys.stderr)
    write_folder(out, files, force=args.force, inputs=s.inputs)
    _print_summary(result)
    if "iso.json" in files:
        _print_iso_summary(json.loads(files["iso.json"]))
    print(f"wrote {out}/: {', '.join(n for n in files if not n.startswith('figures/'))}, figures/")
    print(f"report: {out / 'report.html'}")
    if result.status == "failed":
        print(f"calib identify: the fit failed: {result.reasons[0]}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _print_iso_summary(iso: dict) -> None:
    """ISO 9283 before / after in one or two lines: pose accuracy and repeatability, distance accuracy (mm)."""
    pose, dist = iso["pose"]["Avg"], iso.get("distance", {}).get("Avg", {})
    after, comp = iso.get("after") or {}, iso.get("compensated") or {}
    same = (iso.get("before_identified_frame") or {}).get("pose")
    parts = [f"AP_p {pose['AP_p']:.4g} mm measured before" + (
        f" ({same['Avg']['AP_p']:.4g} mm in the nominal model's identified frame, scored as the prediction is)"
        if same else "")]
    if after.get("pose"):
        parts.append(f"{after['pose']['Avg']['AP_p']:.4g} mm predicted after")
    if comp.get("pose"):
        parts.append(f"{comp['pose']['Avg']['AP_p']:.4g} mm measured on the compensated re-run")
    line = f"ISO 9283 (iso/, Avg of P1-P5): {' -> '.join(parts)}; repeatability RP_l {pose['RP_l']:.4g} mm"
    if dist.get("AD_p") is not None:  # the largest |AD_p|: the signed values of the pairs cancel in their mean
        worst = lambda table: max(abs(v["AD_p"]) for k, v in table.items() if k != "Avg")  # noqa: E731
        line += f"; distance accuracy max |AD_p| {worst(iso['distance']):.4g} mm" + (
            f" -> {worst(after['distance']):.4g} mm predicted" if after.get("distance") else "")
    print(line)
    for part, label in ((iso, "iso/"), (comp, "iso_compensated/")):  # what the tables leave out, or warn of
        for reason in part.get("reasons") or []:
            print(f"ISO 9283 ({label}) {part.get('status', 'warning')}: {reason}")


def _check_model_rows(folder: Path, result) -> None:
    """InputError when the identification folder's model.toml (where there is one) does not hold result.json's
    parameter values, as calib predict tests them (:func:`calib.workflows.predict.differing_estimate`): the
    report would give the estimates of another fit than the model's, or values edited in one file."""
    from calib.robots.model_file import load_model
    from calib.workflows.predict import differing_estimate

    if not (folder / "model.toml").is_file():
        return
    path = folder / "result.json"
    if differs := differing_estimate([vars(p) for p in result.parameters], load_model(folder / "model.toml"), path):
        raise InputError(f"{path}: parameters: {differs}: result.json and model.toml are not of one identification "
                         f"(or one was edited)")


def cmd_report(args) -> None:
    from calib.fileio import write_files
    from calib.report.drawing import FigureError
    from calib.report.page import build, read_iso_json
    from calib.result import read_result

    out = Path(args.out)
    result, iso = read_result(out), read_iso_json(out / "iso.json")
    _check_model_rows(out, result)
    try:  # result.json checked for the keys and types the report reads; a field edited beyond those: one line
        files = build(result, iso=iso)
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise InputError(f"{out / 'result.json'}: a field the report reads is missing or not of the type calib "
                         f"identify writes ({type(exc).__name__}: {exc}): run calib identify again") from None
    except FigureError as exc:  # the figures of a calib identify's values draw: a value edited beyond them
        raise InputError(f"{out / 'result.json'}: figure {exc.name!r} cannot be drawn from its values "
                         f"({exc.reason}): a value edited beyond what calib identify writes? run calib identify "
                         f"again") from None
    write_files(out, files)
    print(f"wrote {out}/report.html, report.md and {sum(n.startswith('figures/') for n in files)} figures")


def cmd_predict(args) -> None:
    from calib.fileio import check_output_file, write_file
    import numpy as np

    from calib.pose_lists import predictions_csv, read_joint_list
    from calib.robots.model_file import load_model
    from calib.robots.predict import predict_positions
    from calib.tables import radians_hint
    from calib.units import ANGLE, LENGTH
    from calib.workflows.predict import beyond_noise, failed_identification, prediction_covariances, read_covariance
    from identification.uncertainty import sigma_of

    model_file = _model_file(args.model)
    result = Path(args.result) if args.result else (model_file.parent / "result.json" if model_file else None)
    if result is not None and result.is_dir():  # the identification's folder: its result.json
        result = result / "result.json"
    inputs = [p for p in (*_model_inputs(args.model), args.joints, result) if p is not None]
    check_output_file(args.out, inputs, args.force)
    model = load_model(args.model)
    _warn_if_failed(result)
    poses, targets, q = read_joint_list(Path(args.joints), model, args.target, args.limit_margin)
    if hint := radians_hint(q, model.chain, ANGLE[model.angle_unit]):
        print(f"warning: {args.joints}: {hint}", file=sys.stderr)
    cov = None if result is None else read_covariance(result, model)
    if args.result and cov is None:
        raise InputError(f"{result}: no covariance (missing file, or written by an older calib identify)")
    sigma = None if cov is None else sigma_of(prediction_covariances(model, cov, q, targets))
    if sigma is not None and (s := beyond_noise(result)) and not failed_identification(result):
        print(f"warning: {result}: the fit's residuals are {s:.3g} times the declared sigma: the sigma column is "
              f"the parameters' uncertainty with that excess taken as noise; an error the model lacks is not in "
              f"it, and away from the calibration poses the errors may be several times larger", file=sys.stderr)
    if cov is not None and (bare := sorted({t for t in targets if f"{t}.x" not in cov.names})):
        one = len(bare) == 1
        print(f"warning: {result}: the covariance has no offset of target{'' if one else 's'} {', '.join(bare)} "
              f"(fitted on the validation rows, or not at all): {'its' if one else 'their'} sigma leaves out the "
              f"uncertainty of {'its' if one else 'their'} own offset", file=sys.stderr)
    write_file(args.out, predictions_csv(poses, targets, predict_positions(model, q, targets), model, sigma),
               args.force, inputs)
    out = Path(args.out)
    frame = "measurement" if model.measurement_to_base is not None else "base (the model has no [frames])"
    print(f"wrote {out}: {len(poses)} predicted positions in the {frame} frame, {model.length_unit}"
          + ("" if sigma is None else f", with their predicted 1-sigma uncertainty (from {result}; median "
             f"{np.median(sigma) / LENGTH[model.length_unit]:.4g} {model.length_unit})"))


def cmd_register(args) -> None:
    import numpy as np

    from calib.frames import (apply_transform, odd_point, register_points, registration_rotation_sigma,
                              xyz_rpy_from_transform)
    from calib.measurements import NOISE_FLOOR, read_registration
    from calib.units import LENGTH

    f = LENGTH[args.unit]
    labels, base, meas = read_registration(Path(args.points), f)
    T = register_points(base, meas)
    res = apply_transform(T, base) - meas
    xyz, rpy = xyz_rpy_from_transform(T)
    d = 4 if args.unit == "mm" else 7  # decimals: 0.1 um either way
    print(f"measurement_to_base (pose of the robot base in the measurement frame), {args.unit} / deg:")
    print(f"  measurement_to_base = {{ xyz = [{', '.join(f'{v / f:.{d + 2}f}' for v in xyz)}], "
          f"rpy = [{', '.join(f'{np.degrees(v):.6f}' for v in rpy)}] }}")
    print(f"  (for a cell.toml whose [units] angle is rad: rpy = [{', '.join(f'{v:.9f}' for v in rpy)}])")
    print(f"residuals ({args.unit}):")
    for lab, r in zip(labels, res):
        print(f"  {lab:<10}{np.linalg.norm(r) / f:{d + 6}.{d}f}   ({', '.join(f'{v / f:+.{d}f}' for v in r)})")
    print(f"  RMS       {np.sqrt(np.mean(np.sum(res ** 2, axis=1))) / f:{d + 6}.{d}f}")
    print(f"rotation known to {np.degrees(registration_rotation_sigma(base, res, NOISE_FLOOR)):.3g} deg (1 sigma "
          f"from the residuals, at least {NOISE_FLOOR * 1e3:g} mm per coordinate, about its weakest axis)")
    if (odd := odd_point(base, meas, noise_floor=NOISE_FLOOR)) is not None:
        k, miss, rest = odd
        print(f"warning: {args.points}: point {labels[k]} is {miss / f:.4g} {args.unit} from where the other points "
              f"put it (they register to {rest / f:.3g} {args.unit} RMS): a point taught or measured wrongly?",
              file=sys.stderr)


def _workspace_options(args) -> dict:
    """The candidate tests given on the command line, in SI (see identification.candidates.Workspace)."""
    import numpy as np

    out = {}
    if args.box_mm:
        box = _numbers(args.box_mm, 6, "--box-mm") * 1e-3
        if any(box[:3] >= box[3:]):
            raise InputError(f"--box-mm: each minimum must be below its maximum, got {args.box_mm!r}")
        out |= {"box_min": tuple(box[:3]), "box_max": tuple(box[3:])}
    if args.range_m:
        lo, hi = _numbers(args.range_m, 2, "--range-m")
        if not 0 <= lo < hi:
            raise InputError(f"--range-m: expected 0 <= MIN < MAX (m), got {args.range_m!r}")
        out |= {"min_distance": float(lo), "max_distance": float(hi)}
    if args.floor_mm is not None:
        out["floor"] = args.floor_mm * 1e-3
    if args.min_singular is not None:
        out["min_singular"] = args.min_singular
    if args.smr_axis:
        axis = _numbers(args.smr_axis, 3, "--smr-axis")
        if not np.linalg.norm(axis) > 0:
            raise InputError(f"--smr-axis: expected a direction (not zero), got {args.smr_axis!r}")
        out["axis"] = tuple(float(v) for v in axis / np.linalg.norm(axis))
    return out


def cmd_design(args) -> None:
    from calib.report.drawing import Drawers

    with Drawers(workers=1) as drawer:  # started first: it imports matplotlib while the candidates are drawn
        _design(args, drawer)


def _design(args, drawer) -> None:
    from calib.fileio import check_output, write_folder
    from calib.workflows.design import design, design_files

    inputs = [*_model_inputs(args.source), args.cell, args.task_poses, args.collision]
    if not args.collision and (args.collision_packages or args.collision_margin_mm is not None):
        raise InputError("--collision-margin-mm and --collision-packages need --collision (the URDF they are for)")
    for folder in args.collision_packages:
        if not Path(folder).is_dir():
            raise InputError(f"--collision-packages {folder}: no such folder")
    out = Path(args.out)
    check_output(out, inputs, args.force)
    d = design(args.source, args.poses, criterion=args.criterion, method=args.method, n_candidates=args.candidates,
               cell_path=args.cell, seed=args.seed, level=args.level, task_poses=args.task_poses,
               acceptance_deg=args.acceptance_angle, workspace=_workspace_options(args), command=_command_line(args),
               collision=args.collision,
               collision_margin_mm=10.0 if args.collision_margin_mm is None else args.collision_margin_mm,
               collision_packages=args.collision_packages, repeatability_mm=args.repeatability_mm)
    files = design_files(d, drawer)
    if args.program:
        from calib.programs import program, program_name

        names = [f"D{k + 1:03d}" for k in range(len(d.q))]  # as in poses.csv
        files[program_name(args.program)] = program(args.program, names, d.q, d.model,
                                                    title=f"calib design: {_command_line(args)}", stem="poses")
    write_folder(out, files, force=args.force, inputs=inputs)
    r = d.result
    for w in r["warnings"]:
        print(f"calib design: warning: {w}", file=sys.stderr)
    print(f"{r['n_poses']} poses by {r['method']} on {r['criterion']} from {r['candidates']['n']} candidates "
          f"({len(r['parameters']['of_interest'])} parameters of interest); frame: {r['frame']}; targets: "
          + ", ".join(f"{t} ({src})" for t, src in r["targets_from"].items()))
    with_rp = "repeatability" in r
    print(f"{'':<10}" + "".join(f"{k:>11}" for k in ("O1", "O3", "D", "A", "E", "RMS mm"))
          + (f"{'with RP':>11}" if with_rp else ""))
    for label in ("chosen", "random", "measured"):
        if label in r:
            c = r[label]
            vals = [c["O1"], c["O3"], c["D"], c["A"], c["E"], c.get("predicted_rms_mm")]
            vals += [c.get("predicted_rms_with_repeatability_mm")] if with_rp else []
            print(f"{label:<10}" + "".join(f"{v:11.4g}" if v is not None else f"{'-':>11}" for v in vals))
    print(f"wrote {out}/: " + ", ".join(sorted(files)))


def cmd_iso(args) -> int:
    from calib.fileio import check_output, write_folder
    from calib.iso.tables import format_markdown, format_text
    from calib.result import json_text
    from calib.robots.model_file import load_model
    from calib.workflows.iso import iso_results

    set_dir = Path(args.set)
    rel = Path(os.path.normpath(args.recordings))  # as written: a folder linked in from elsewhere is the set's
    if rel.is_absolute() and Path(os.path.abspath(set_dir)) in rel.parents:
        rel = rel.relative_to(os.path.abspath(set_dir))
    if rel.is_absolute() or rel.parts[:1] in ((), ("..",)):  # not the set itself either
        raise InputError(f"--recordings {args.recordings}: a folder inside {set_dir} (its recordings are scored "
                         f"against its cell.toml), such as iso or iso_compensated")
    args.recordings = rel.as_posix()
    inputs = [set_dir / "cell.toml", set_dir / args.recordings, *_model_inputs(args.model)]
    default = "iso_results" if args.recordings == "iso" else f"{args.recordings}_results"
    out = Path(args.out) if args.out else set_dir / default
    check_output(out, inputs, args.force)
    model = load_model(args.model) if args.model else None
    results = iso_results(set_dir, args.recordings, model, args.model)
    write_folder(out, {"iso.json": json_text(results), "iso.md": format_markdown(results)}, force=args.force,
                 inputs=inputs)
    print(format_text(results), end="")
    print(f"wrote {out}/iso.json, iso.md")
    if results.get("status") == "failed":
        print(f"calib iso: the test could not be scored: {results['reasons'][-1]}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def cmd_iso_program(args) -> None:
    import numpy as np

    from calib.fileio import check_output, write_folder
    from calib.iso.program import make_program, program_files, tcp_text, unit_hints
    from calib.robots.branches import parse_flags
    from calib.robots.model_file import load_model
    from calib.units import angle_factor, joint_factors, length_factor

    inputs = _model_inputs(args.model)
    out = Path(args.out)
    check_output(out, inputs, args.force)
    model = load_model(args.model)
    L, A = length_factor(model.length_unit, "model units"), angle_factor(model.angle_unit, "model units")
    center = _numbers(args.cube_center, 3, "--cube-center") * L
    size = _numbers(args.cube_size, 1, "--cube-size")[0] * L
    if size <= 0:
        raise InputError(f"--cube-size: expected an edge length > 0 ({model.length_unit}), got {args.cube_size!r}")
    if size < MIN_CUBE:
        raise InputError(f"--cube-size: {args.cube_size} {model.length_unit} is below {MIN_CUBE / L:g} "
                         f"{model.length_unit}: the test's poses would be closer together than its own errors")
    if size > 2 * model.chain.reach:  # no cube wider than the reach sphere fits in it
        raise InputError(f"--cube-size: {args.cube_size} {model.length_unit} is more than twice the robot's reach "
                         f"({model.chain.reach / L:.4g} {model.length_unit}): no such cube is within reach")
    # default: the tool pointing down, (180, 0, 0) deg in whichever angle unit the model uses
    orientation = np.array([np.pi, 0.0, 0.0]) if args.orientation is None else \
        _numbers(args.orientation, 3, "--orientation") * A
    if np.any(np.abs(orientation) > 2 * np.pi + 1e-9):
        raise InputError(f"--orientation: expected angles within one turn ({model.angle_unit}), "
                         f"got {args.orientation!r}")
    tcp = None if args.tcp is None else _numbers(args.tcp, 3, "--tcp") * L
    qf = joint_factors(model.chain, L, A)
    q_ref = None if args.q_ref is None else _joints(args.q_ref, model, "--q-ref")
    for w in unit_hints(model, None if args.orientation is None else orientation, tcp, q_ref):
        print(f"calib iso-program: warning: {w}", file=sys.stderr)
    branch = None if args.config is None else parse_flags(args.config, "--config", model.chain)
    program = make_program(model, center, size, orientation, args.cycles, tcp=tcp, q_ref=q_ref,
                           rectangle=args.rectangle, branch=branch)
    files = program_files(program, model, command=_command_line(args))
    if args.program:
        from calib.programs import program as robot_program, program_name

        files[program_name(args.program, "program")] = robot_program(
            args.program, program.labels, program.q, model, cycles=args.cycles, stem="program",
            title=f"ISO 9283 pose cycles (program.csv): {_command_line(args)}")
    write_folder(out, files, force=args.force, inputs=inputs)
    print(f"ISO 9283 test program for {model.chain.name} ({model.length_unit}, {model.angle_unit}); "
          f"{tcp_text(program, model)}")
    for name, p, q in zip(program.labels, program.xyz, program.q):
        print(f"  {name}  xyz ({', '.join(f'{v / L:9.3f}' for v in p)})   q ({', '.join(f'{v:8.3f}' for v in q / qf)})")
    print(f"wrote {out}: commanded.csv, program.csv ({args.cycles} cycles), path_commanded.csv "
          f"({', '.join(program.paths)}), path_program.csv, README.md"
          + (f", {program_name(args.program, 'program')}" if args.program else ""))


def cmd_compensate(args) -> None:
    from calib.fileio import check_output_file, write_output_files
    from calib.pose_lists import compensation_csv, read_cartesian_targets
    from calib.robots.branches import parse_flags
    from calib.robots.model_file import load_model
    from calib.robots.model_file import nominal_for
    from calib.workflows.compensate import compensate, summary

    inputs = [*_model_inputs(args.model), args.targets, *_model_inputs(args.nominal)]
    check_output_file(args.out, inputs, args.force)
    program_out = None
    if args.program:
        from calib.programs import program, program_name

        program_out = Path(args.out).with_name(program_name(args.program, Path(args.out).stem))
        if program_out.resolve() == Path(args.out).resolve():
            raise InputError(f"--out {args.out}: the {args.program} program would be written over it (its name is "
                             f"--out's with {program_out.suffix}); give --out another suffix, e.g. .csv")
        check_output_file(program_out, inputs, args.force)
    model = load_model(args.model)
    model_file = _model_file(args.model)
    _warn_if_failed(model_file.parent / "result.json" if model_file else None)
    nominal = nominal_for(model, args.nominal)
    targets = read_cartesian_targets(Path(args.targets), model, frame=args.frame, margin=args.limit_margin)
    for w in targets.warnings:
        print(f"warning: {w}", file=sys.stderr)
    q_ref = None if args.q_ref is None else _joints(args.q_ref, model, "--q-ref")
    branch = None if args.config is None else parse_flags(args.config, "--config", model.chain)
    columns = "shoulder,elbow,wrist" if targets.config is not None else "q1..qN" if targets.q_ref is not None else None
    option = "--config" if branch is not None else "--q-ref" if q_ref is not None else None
    if columns and option:  # the file's columns would win, the option be ignored
        raise InputError(f"{option} and the {columns} columns of {args.targets} both choose the targets' branch: "
                         f"give one or the other")
    result = compensate(model, nominal, targets, tcp=args.tcp, q_ref=q_ref, branch=branch)
    text = None if program_out is None else program(args.program, result.names, result.q, model,
                                                     stem=program_out.stem, title=f"calib compensate: {_command_line(args)}")
    outputs = {args.out: compensation_csv(result, model)} | ({} if text is None else {program_out: text})
    write_output_files(outputs, args.force, inputs)  # all or nothing
    out = Path(args.out)
    for line in summary(result, model, targets):
        print(line)
    print(f"wrote {out}: joint commands and filtered targets (nominal {nominal.chain.name}, robot base frame), "
          f"model units"
          + (f"; {program_out}: the joint commands as a {args.program} program" if program_out else ""))


def cmd_export(args) -> None:
    from calib.robots.model_file import load_model, nominal_for
    from calib.units import length_factor
    from calib.workflows.export import DEFLECTION_POSES, deflection_left_out, write_exports

    if not (args.urdf or args.table or args.changes):
        raise InputError("nothing to do; give --urdf OUT.urdf, --table OUT and/or --changes NOMINAL --out OUT")
    if bool(args.changes) != bool(args.out):
        raise InputError("--changes NOMINAL and --out CHANGES go together")
    if args.no_measurement_frame and not args.urdf:
        raise InputError("--no-measurement-frame is an option of the URDF export: give --urdf OUT.urdf too")
    model = load_model(args.model)
    nominal = nominal_for(model, args.changes, option="--changes") if args.changes else None
    inputs = [*_model_inputs(args.model), *_model_inputs(args.changes)]
    left_out = deflection_left_out(model) if model.compliance and (args.urdf or args.table) else None  # before
    for path in write_exports(model, urdf=args.urdf, table=args.table, changes_nominal=nominal, changes=args.out,
                              measurement_frame=not args.no_measurement_frame, force=args.force, inputs=inputs):
        print(f"wrote {path}")  # anything is written: a compliance without a mass model is an error, no output
    if left_out is not None:
        rms, worst = left_out
        L = length_factor(model.length_unit, "model units")
        print(f"warning: the model's joint compliance ([compliance]: {', '.join(model.compliance)}) is in neither "
              f"a URDF nor a DH table: the exported kinematics are the calibrated model without its gravity "
              f"deflection, {rms / L:.3g} {model.length_unit} RMS ({worst / L:.3g} max) from the model over "
              f"{DEFLECTION_POSES} random poses within the joint limits (calib predict and calib compensate "
              f"include it)", file=sys.stderr)


# ---------------------------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="calib", description=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"calib {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    def command(name: str, help: str, func):
        s = sub.add_parser(name, help=help, description=help, formatter_class=_Help)
        s.set_defaults(func=func)
        return s

    force = "replace an existing output (a folder only when calib wrote it)"

    s = command("info", "load and validate a measurement set, print what it holds", cmd_info)
    s.add_argument("set", help="measurement-set folder (cell.toml, poses.csv, ...)")

    s = command("simulate", "write a virtual measurement set (a true robot with known errors)", cmd_simulate)
    s.add_argument("model", help="built-in model name (aubo_i5, ur5, abb_irb120, ...) or model file")
    s.add_argument("--out", required=True, help="output set folder (must not exist unless --force)")
    s.add_argument("--poses", type=_int(1), default=100, help="calibration poses (at most a million)")
    s.add_argument("--validation", type=_int(0), default=50, help="validation poses (at most a million)")
    s.add_argument("--seed", type=_int(0), default=0, help="random seed; the same seed gives byte-identical files")
    s.add_argument("--samples", type=_int(1, 1000), default=1, help="readings of each target at each pose (a "
                   "tracker's repeated readings at rest: the robot's jitter shared, the tracker noise their own; "
                   "poses times targets times samples at most a million rows)")
    s.add_argument("--preset", default="default", help="error sizes: 'default' (lengths 0.3 mm, angles 0.05 deg "
                   "1-sigma) or 'aubo_i5_paper' (ISO pose accuracy about 1 mm, mostly a TCP offset, over 0.3 mm of "
                   "geometric error; as in the reference paper); default: default")
    s.add_argument("--compliance", action="store_true", help="give the true robot joint compliance "
                   "(gravity deflection, about 2e-5 rad/(N m) per joint)")
    s.add_argument("--iso", action="store_true", help="add ISO 9283 recordings (iso/: poses, paths, stabilization, "
                   "in the tracker frame with 4 taught registration points), from a generator of their own")
    s.add_argument("--iso-controller", metavar="MODEL.toml", help="with --iso: also re-run the ISO test with the "
                   "joint commands, TCP and base frame of this model (e.g. a calibrated model.toml: compensated "
                   "commands), into iso_compensated/")
    s.add_argument("--force", action="store_true", help=force)

    s = command("identify", "identify the kinematic errors of a set; write model.toml, result.json and the report",
                cmd_identify)
    s.add_argument("set", help="measurement-set folder")
    s.add_argument("--out", help="output folder (default SET/calibration/)")
    s.add_argument("--level", default="geometric", choices=LEVELS,
                   help="error model: registration (frames and targets only), offsets (+ joint zeros), geometric "
                        "(+ every DH/MDH parameter), compliance (+ one joint compliance per joint)")
    s.add_argument("--select", default="auto", choices=["auto", "none"],
                   help="model selection at the geometric and compliance levels: auto estimates the kinematic "
                        "parameters whose set predicts held-out poses best (cross-validation by pose), none every "
                        "identifiable one")
    s.add_argument("--keep-outliers", action="store_true", help="do not exclude outliers")
    s.add_argument("--outlier-threshold", type=_float(), default=None,
                   help="normalised residual (robust sigmas, at least 3) above which a row is an outlier (default 5)")
    s.add_argument("--force", action="store_true", help=force)
    s.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    s = command("report", "(re)write report.html, report.md and figures of an identification folder", cmd_report)
    s.add_argument("out", metavar="folder", help="an output folder of calib identify (holds result.json and "
                   "residuals.csv; the report is written there)")

    s = command("predict", "predict target positions (measurement frame) for joint values", cmd_predict)
    s.add_argument("model", help="model file (a calibrated model.toml stores frames and targets)")
    s.add_argument("joints", help="CSV with pose,target,q1..qN (or pose,q1..qN with --target), model units")
    s.add_argument("--target", help="target name when JOINTS has no target column")
    s.add_argument("--limit-margin", type=_float(0.0, 1e3), default=0.0, metavar="M",
                   help="accept joint values up to M beyond the model's limits, in its joint units (as the set's "
                        "[robot] limit_margin: readings of a joint at its end stop)")
    s.add_argument("--result", help="result.json (or its folder) whose covariance gives each position's predicted "
                   "1-sigma uncertainty (default: result.json beside MODEL, when there is one)")
    s.add_argument("--out", required=True, help="output CSV: pose,target,x,y,z[,sigma] in the model's length unit "
                   "(sigma: the calibrated model's predicted 1-sigma uncertainty, RMS of the 3-D error)")
    s.add_argument("--force", action="store_true", help="replace an existing output file")

    s = command("import", "a measurement set from instrument and robot files (formats: leica-tscan, "
                "qualisys-static, points-csv; README, 'Importing')", cmd_import)
    s.add_argument("format", choices=["leica-tscan", "qualisys-static", "points-csv"], help="the files' format")
    s.add_argument("input", nargs="+", help="the calibration recording (leica-tscan: the Pos N export)")
    s.add_argument("--model", required=True, help="the nominal model: built-in name, model file or URDF")
    s.add_argument("--out", required=True, help="the measurement set folder to write")
    s.add_argument("--validation", action="append", help="a recording that validates (qualisys-static, "
                   "points-csv; another day's or another point's)")
    s.add_argument("--joints", help="leica-tscan: the robot's joints file N,q1..q6 (rad)")
    s.add_argument("--sigma", type=_float(0.0, above=True), help="instrument 1-sigma per coordinate in the set's "
                   "length unit (default: leica-tscan 0.015 mm, qualisys-static 0.0005 m; points-csv: required)")
    s.add_argument("--kind", help="instrument description written to cell.toml")
    s.add_argument("--probe-angles", choices=["rad", "deg"], help="leica-tscan: unit of the probe's RotX/RotY/RotZ; "
                   "without it only positions are imported")
    s.add_argument("--probe-turn-deg", type=_float(-360.0, 360.0), default=0.0, help="leica-tscan: the probe's "
                   "orientation frame turned this much (deg) about the tracker's z axis from the X/Y/Z frame")
    s.add_argument("--hold-out-every", type=_int(2), help="leica-tscan: every N-th pose (by number) to "
                   "validation.csv")
    s.add_argument("--markers", help="qualisys-static: the marker points k (columns xk,yk,zk) used "
                   "as targets Mk, comma-separated (default: 1)")
    s.add_argument("--joint-columns", help="qualisys-static: the joint columns, comma-separated, in the model's "
                   "joint order (default: the model's joint names)")
    s.add_argument("--validation-target", help="points-csv: target name of a validation file's single point px,py,pz")
    s.add_argument("--base-link", help="URDF model: the base link")
    s.add_argument("--tip-link", help="URDF model: the tip link")
    s.add_argument("--urdf-joints", help="URDF model: the calibrated joints, comma-separated")
    s.add_argument("--limit-margin", type=_float(0.0, 1e3), help="tolerance beyond the joint limits (joint units)")
    s.add_argument("--force", action="store_true", help="replace an existing set written by calib")

    s = command("register", "rigid transform between robot base and instrument from paired points", cmd_register)
    s.add_argument("points", help="CSV with point,x_base,y_base,z_base,x,y,z (e.g. 4 points taught on the pendant)")
    s.add_argument("--unit", default="mm", choices=["mm", "m"], help="length unit of the CSV")

    s = command("design", "choose the poses of the next measurement campaign (observability)", cmd_design)
    s.add_argument("source", metavar="MODEL|SET", help="built-in model name or model file, or a measurement set "
                   "(its cell.toml; the observability of its measured poses is reported too)")
    s.add_argument("--poses", type=_int(1), required=True, help="number of poses to choose")
    s.add_argument("--criterion", default="D", choices=CRITERIA,
                   help="criterion on the kinematic parameters, frames and targets marginalised (s_i the singular "
                        "values of the scaled Jacobian): O1 (s_1...s_n)^(1/n)/sqrt(m), O2 s_min/s_max, O3 s_min, O4 "
                        "s_min^2/s_max, O5 1/sum(1/s_i^2) (= 1/A: the same poses as A), D, A, E; I: predicted "
                        "position error over the task poses")
    s.add_argument("--method", default="exchange", choices=["greedy", "exchange", "relaxation", "random"],
                   help="greedy, exchange (exchanges from the multiplicative algorithm's rounded weights for D "
                        "and O1, from the greedy design otherwise), relaxation (cvxpy, rounded, then exchanges; "
                        "reports an upper bound) or random")
    s.add_argument("--candidates", type=_int(1, MAX_ROWS), default=10000, help="measurable candidate poses")
    s.add_argument("--cell", help="cell.toml (or its folder) for a MODEL: instrument, targets and frame")
    s.add_argument("--seed", type=_int(0), default=0, help="random seed (candidates, task poses, random baseline)")
    s.add_argument("--level", default="geometric", choices=LEVELS, help="error model whose parameters are to be "
                   "identified")
    s.add_argument("--task-poses", help="CSV pose,q1..qN (model units) for the I criterion (default 1000 random "
                   "poses within the joint limits)")
    s.add_argument("--acceptance-angle", type=_float(0.0, 90.0, above=True), default=30.0,
                   help="half-angle (deg) of the SMR's acceptance cone about its axis (--smr-axis)")
    s.add_argument("--smr-axis", metavar="X,Y,Z", help="the direction the SMRs face, in the flange frame for "
                   "position-only targets (default 0,0,1: the flange z axis; a SCARA's or a gantry's tool points "
                   "down, its SMRs sideways: 1,0,0)")
    s.add_argument("--box-mm", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="keep candidates whose targets are inside this box of the measurement frame (mm; default "
                   "unbounded; write --box-mm=-500,... when it starts with '-')")
    s.add_argument("--range-m", metavar="MIN,MAX", help="instrument range (m) from the measurement-frame origin "
                   "(default 1,30)")
    s.add_argument("--floor-mm", type=_float(), help="every target, and the arm's elbow, wrist and flange, this far "
                   "above the robot's mounting plane (mm, default 50)")
    s.add_argument("--min-singular", type=_float(0.0), help="smallest singular value of the flange Jacobian, linear "
                   "rows divided by the reach (dimensionless, default 0.05; 0 at a singularity)")
    s.add_argument("--collision", help="URDF with collision geometry: reject self-colliding candidates "
                   "(Pinocchio; joints matched by name, else in order)")
    s.add_argument("--collision-margin-mm", type=_float(0.0),
                   help="clearance (mm) below which two bodies count as colliding (default: 10)")
    s.add_argument("--collision-packages", action="append", default=[],
                   help="folder holding the URDF's package:// meshes (repeatable)")
    s.add_argument("--repeatability-mm", type=_float(0.0, 100.0, above=True), metavar="RP",
                   help="the robot's own pose repeatability, ISO 9283 RP_l (mm: a datasheet's +/- figure; calib "
                   "iso's RP_l holds this instrument's noise too, 3.616 sigma per coordinate of it: give "
                   "sqrt(RP_l^2 - (3.616 sigma)^2)): design.json's predicted_rms_with_repeatability_mm counts it, "
                   "an isotropic normal error a pose's targets share (RP_l / 3.616 per coordinate), beside "
                   "predicted_rms_mm's instrument alone; the choice of poses is the same")
    s.add_argument("--program", choices=["urscript", "rapid", "krl"], help="also the poses as a robot program "
                   "(UR movej, ABB MoveAbsJ, KUKA PTP) at a safe speed, a wait at each (README, 'Robot programs')")
    s.add_argument("--out", required=True, help="output folder: poses.csv, design.json, design.png")
    s.add_argument("--force", action="store_true", help=force)

    s = command("iso", "ISO 9283 performance characteristics of a set's iso/ recordings (paper's Tables 2-7)",
                cmd_iso)
    s.add_argument("set", help="measurement-set folder with cell.toml and iso/ (poses.csv is not needed)")
    s.add_argument("--out", help="output folder for iso.json and iso.md (default SET/iso_results/, or "
                   "SET/RECORDINGS_results/ for --recordings other than iso)")
    s.add_argument("--model", help="calibrated model.toml: also the characteristics predicted after calibration "
                   "(needs joint columns q1..qN in iso/pose.csv; TCP = [iso] tcp or the model's first target)")
    s.add_argument("--recordings", default="iso", help="folder of the recordings inside SET (iso_compensated for a "
                   "re-run with compensated commands)")
    s.add_argument("--force", action="store_true", help=force)

    s = command("iso-program", "ISO 9283 test program: cube poses P1..P5, cycles, path lines, joints by IK",
                cmd_iso_program)
    s.add_argument("model", help="built-in model name or model file (lengths and angles in its units)")
    s.add_argument("--cube-center", required=True, metavar="X,Y,Z",
                   help="cube centre in the base frame, in the model's length unit (mm for the built-ins; write "
                        "--cube-center=-100,0,400 when it starts with '-')")
    s.add_argument("--cube-size", required=True, metavar="L", help="cube edge length, in the model's length unit")
    s.add_argument("--orientation", metavar="A,B,C",
                   help="TCP angles a,b,c, R = Rz(c) Ry(b) Rx(a), in the model's angle unit (default: the tool "
                        "pointing down, 180,0,0 in degrees, 3.14159,0,0 in radians)")
    s.add_argument("--cycles", type=_int(2, 1000), default=30, help="cycles P1->P2->P3->P4->P5 (ISO 9283: 30)")
    s.add_argument("--tcp", metavar="X,Y,Z", help="TCP in the flange frame, in the model's length unit, with the "
                   "flange's axes (default: the model's first target with its rotation, the orientation commanded "
                   "then being the target frame's; else the flange)")
    s.add_argument("--q-ref", metavar="Q1,...,QN", help="reference configuration, in the model's joint units: P1's "
                   "joint solution is the one nearest to it (default zeros), the other poses nearest to P1's")
    s.add_argument("--config", metavar="S,E,W", help="the branch of every pose: shoulder, elbow, wrist flags, +1 or "
                   "-1 each (calib.robots.branches; default: P1's solution nearest to --q-ref, on a branch that "
                   "reaches every pose)")
    s.add_argument("--rectangle", action="store_true", help="add the rectangle path R1 = P2-P3-P4-P5-P2 (corners)")
    s.add_argument("--program", choices=["urscript", "rapid", "krl"], help="also the poses as a robot program "
                   "(UR movej, ABB MoveAbsJ, KUKA PTP) at a safe speed, a wait at each (README, 'Robot programs')")
    s.add_argument("--out", required=True, help="output folder (must not exist unless --force)")
    s.add_argument("--force", action="store_true", help=force)

    s = command("compensate", "joint commands reaching Cartesian targets on the calibrated model, and filtered "
                "targets for the nominal controller", cmd_compensate)
    s.add_argument("model", help="calibrated model.toml (its first target is the TCP unless --tcp)")
    s.add_argument("targets", help="CSV name,x,y,z[,a,b,c][,q1..qN][,shoulder,elbow,wrist] in the model's units, "
                   "robot base frame; a,b,c: R = Rz(c) Ry(b) Rx(a) (absent: position only); q1..qN: reference joints; "
                   "shoulder,elbow,wrist: the branch (+1/-1)")
    s.add_argument("--program", choices=["urscript", "rapid", "krl"], help="also the poses as a robot program "
                   "(UR movej, ABB MoveAbsJ, KUKA PTP) at a safe speed, a wait at each (README, 'Robot programs')")
    s.add_argument("--out", required=True, help="output CSV: name,q1..qN,x_f,y_f,z_f[,a_f,b_f,c_f],residual_mm"
                   "[,residual_deg],dq_max,shoulder,elbow,wrist (the bracketed columns for targets with a,b,c)")
    s.add_argument("--tcp", help="TCP: a target of the model, or 'flange' (default: the model's first target)")
    s.add_argument("--nominal", help="the controller's nominal model, built-in name or file (default: the "
                   "built-in named like the calibrated model); it gets the calibrated TCP offset")
    s.add_argument("--frame", default="base", choices=["base", "measurement"],
                   help="frame of the targets: robot base or measurement (via the model's measurement_to_base)")
    s.add_argument("--q-ref", metavar="Q1,...,QN", help="reference joints of the first target without q columns, in "
                   "the model's joint units (default zeros); later ones start from the previous solution")
    s.add_argument("--limit-margin", type=_float(0.0, 1e3), default=0.0, metavar="M",
                   help="accept the targets' reference joints (q columns) up to M beyond the model's limits, in its "
                        "joint units (a robot's recorded joints at an end stop; the commands stay within them)")
    s.add_argument("--config", metavar="S,E,W", help="the branch of every target: shoulder, elbow, wrist flags, +1 "
                   "or -1 each (default: columns shoulder,elbow,wrist of TARGETS, else the first target's branch)")
    s.add_argument("--force", action="store_true", help="replace an existing output file")

    s = command("export", "export a model as URDF, as a DH/MDH table, or as a table of changes", cmd_export)
    s.add_argument("model", help="model file (e.g. a calibrated model.toml)")
    s.add_argument("--urdf", metavar="OUT.urdf", help="URDF with the model's joints (controller values), links "
                   "base_link, flange and one per target, rooted at 'measurement' when the model has [frames]")
    s.add_argument("--no-measurement-frame", action="store_true", help="URDF rooted at base_link")
    s.add_argument("--table", metavar="OUT", help="parameter table OUT.csv and OUT.md (mm, deg)")
    s.add_argument("--changes", metavar="NOMINAL", help="nominal model (built-in name or file) for a changes table")
    s.add_argument("--out", metavar="CHANGES", help="changes table CHANGES.csv and CHANGES.md (with --changes)")
    s.add_argument("--force", action="store_true", help="replace existing output files")
    return p


def _negative_values_attached(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """argv with each option's value that starts with a minus sign and a digit attached (``--config=-1,+1,+1``):
    argparse takes ``--config -1,+1,+1`` or ``--q-ref -10,20,30,0,40,0`` for two options and names neither."""
    valued = {o for action in parser._actions if isinstance(action, argparse._SubParsersAction)
              for sub in action.choices.values() for a in sub._actions if a.nargs != 0 for o in a.option_strings}
    takes_value = lambda arg: arg in valued or (arg.startswith("--") and any(  # noqa: E731 - or its abbreviation
        o.startswith(arg) for o in valued))
    out, i = [], 0
    while i < len(argv):
        if takes_value(argv[i]) and i + 1 < len(argv) and re.match(r"-\.?\d", argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _printable(text: str) -> str:
    """``text`` with its control characters escaped (``\\x1b``, ``\\x0c``): an error quotes the input's own
    words, and a terminal runs an escape sequence (one clearing the screen) or breaks the line at a form feed."""
    return "".join(c if c.isprintable() or c == " " else repr(c)[1:-1] for c in text)


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(_negative_values_attached(parser, argv))
    args.argv = argv
    try:
        return args.func(args) or 0
    except CalibError as exc:
        print(f"calib {args.command}: error: {_printable(str(exc))}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"calib {args.command}: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # output piped into a reader that stopped (e.g. head): not an error of ours
        sys.stderr.close()
        return 0
    except OSError as exc:  # the machine's, not the input's: a full disk, a permission
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"calib {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_INPUT
    except MemoryError as exc:  # numpy's says how much it wanted; nothing was written (outputs are whole or none)
        print(f"calib {args.command}: error: out of memory ({exc or 'an allocation failed'}): ask for less (fewer "
              f"rows, candidates or poses) or run where there is more; nothing written", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
