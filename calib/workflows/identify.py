"""``calib identify``: a measurement set calibrated at a level, before (registration only) and after.

The glue between a loaded set (:mod:`calib.measurements`) and the engine (:mod:`identification`): the rows as
solver data, the two fits, the position errors of the calibration and validation rows, and the
:class:`~calib.result.CalibrationResult` with the calibrated :class:`~calib.robots.model.RobotModel`.
"""

from __future__ import annotations

import hashlib
import sys
import time
from dataclasses import replace

import numpy as np

from calib import __version__
from calib.errors import FitError, InputError
from calib.frames import apply_transform, invert_transform, matrix_to_rpy
from calib.measurements import MeasurementSet, Measurements, check_enough_data
from calib.report import page as report
from calib.result import (BeforeAfter, CalibrationResult, ErrorStats, FlaggedRow, IdentifiabilitySummary,
                          ParameterRow, RowErrors, json_text, residuals_csv, result_json)
from calib.robots.chain import with_parameters
from calib.robots.model import RobotModel
from calib.robots.model_file import model_to_toml
from calib.workflows import verdict
from calib.workflows.iso import identification_iso
from identification.flange import flange_functions
from identification.identifiability import correlated_pairs
from identification.observability import jacobian_criteria
from identification.parameters import LEVELS, ParameterSet, free_mask, parameter_set
from identification.problem import Problem, State
from identification.solver import MAX_OUTLIER_SHARE, OUTLIER_THRESHOLD, Fit, Priors, identify, levenberg_marquardt


def _tau(mset: MeasurementSet, meas: Measurements, compliance: bool) -> np.ndarray | None:
    if not compliance:
        return None
    from calib.robots.compliance import gravity_torques

    return gravity_torques(mset.model, meas.q)


def _priors(mset: MeasurementSet, ps: ParameterSet) -> Priors | None:
    if not mset.priors:
        return None
    idx = np.array([ps.index(p.name) for p in mset.priors])
    mean = np.array([ps.nominal[i] if p.mean is None else p.mean for i, p in zip(idx, mset.priors)])
    return Priors(idx, mean, np.array([p.sigma for p in mset.priors]))


def _bounds(mset: MeasurementSet, ps: ParameterSet):
    if not mset.bounds:
        return None
    lo, hi = np.full(ps.size, -np.inf), np.full(ps.size, np.inf)
    for name, (a, b) in mset.bounds.items():
        lo[ps.index(name)], hi[ps.index(name)] = a, b
    return lo, hi


def _model_from_state(nominal: RobotModel, ps: ParameterSet, state: State) -> RobotModel:
    chain = with_parameters(nominal.chain, state.x[ps.kin])
    compliance = {j.name: float(state.x[ps.index(f"{j.name}.k")]) for j in chain.joints
                  if state.x[ps.index(f"{j.name}.k")] != 0.0}
    tg = {t: state.target_vector(ps, i) for i, t in enumerate(ps.targets)}
    return replace(nominal, chain=chain, measurement_to_base=state.base_transform(ps), targets=tg, compliance=compliance)


def _validation_errors(mset: MeasurementSet, fit_state: State, ps: ParameterSet, compliance: bool):
    """Validation errors (m, 3) with the fitted state, and notes; a target not in the calibration set gets its
    own offset fitted alone (everything else held fixed)."""
    val = mset.validation
    targets = list(ps.targets)
    new = sorted(set(val.target) - set(targets))
    all_targets = targets + new
    vps = parameter_set(mset.model.chain, {t: mset.model.targets[t] for t in all_targets}, ps.target_dim)
    new_x = [vps.nominal[vps.target(len(targets) + i)] for i in range(len(new))]
    x = np.concatenate([fit_state.x[:ps.compliance.start], *new_x, fit_state.x[ps.compliance]])
    R0t = fit_state.R0t + tuple(np.eye(3) for _ in new) if ps.target_dim == 6 else ()
    state = State(x, fit_state.R0, R0t)
    problem = Problem(mset.model.chain, vps, val.data(all_targets, mset.angle_sigma, _tau(mset, val, compliance)))
    notes = []
    if new:
        cols = np.concatenate([np.arange(vps.target(i).start, vps.target(i).stop)
                               for i in range(len(targets), len(all_targets))])
        state = levenberg_marquardt(problem, state, cols).state
        notes.append(f"validation target(s) {', '.join(new)} not in the calibration set: their offsets were "
                     f"fitted alone on the validation rows, everything else held fixed")
    return problem.predict(state)[0] - val.xyz, notes


def validation_outliers(meas: Measurements, err: np.ndarray, threshold: float | None) -> np.ndarray:
    """(m,) mask of validation rows whose largest |coordinate error| / sigma exceeds ``threshold`` robust
    sigmas (1.4826 x median over the rows), the rule the fit applies to calibration rows; none when None."""
    if threshold is None or len(meas) == 0:
        return np.zeros(len(meas), bool)
    r = np.abs(err) / meas.sigma[:, None]
    scale = 1.4826 * np.median(r)
    out = r.max(axis=1) > threshold * max(scale, 1e-300)
    return out if out.sum() <= MAX_OUTLIER_SHARE * len(meas) else np.zeros(len(meas), bool)


def _observability(problem: Problem, fit: Fit) -> dict:
    """O1..O5 and the D, A, E criteria of the calibration poses: scaled Jacobian of the estimated parameters at
    the solution, kinematic parameters after marginalising the base frame and targets (see
    :mod:`identification.observability`)."""
    est = fit.estimated
    if not np.any(est < problem.ps.n_kin):
        return {}  # registration only: no kinematic parameter to observe
    _, J = problem.residuals_and_jacobian(fit.state, fit.weights)
    Js = J[:, est] * problem.ps.scale[est]
    return {k: float(v) for k, v in jacobian_criteria(Js, keep=est < problem.ps.n_kin).items()}


def _parameter_table(mset: MeasurementSet, ps: ParameterSet, fit: Fit, free: np.ndarray) -> tuple[ParameterRow, ...]:
    """Parameters in the set's units: nominal, estimate, std, status."""
    L, A = mset.L, mset.A
    std = np.full(ps.size, np.nan)
    std[fit.estimated] = fit.std
    unident = {i for i, _ in fit.identifiability.unidentifiable}
    estimated = set(fit.estimated.tolist())
    rpy = matrix_to_rpy(fit.state.base_transform(ps)[:3, :3])
    rows = []
    for i, name in enumerate(ps.names):
        if name.startswith("flange.") or (name.endswith(".k") and not free[i]):
            continue
        unit = ps.units[i]
        f, label = (L, mset.length_unit) if unit == "m" else (A, mset.angle_unit) if unit == "rad" else (1.0, unit)
        est, nominal = fit.state.x[i], ps.nominal[i]
        if name in ("base.rx", "base.ry", "base.rz"):  # report the frame's rpy; std of the small increments
            est, nominal = rpy["xyz".index(name[-1])], None
        if name.startswith("base.t"):
            nominal = None
        status = "estimated" if i in estimated else "unidentifiable" if i in unident else "fixed"
        rows.append(ParameterRow(name, label, None if nominal is None else float(nominal / f), float(est / f),
                                 None if not np.isfinite(std[i]) else float(std[i] / f), status))
    return tuple(rows)


def _row_errors(meas: Measurements, before: np.ndarray, after: np.ndarray, outlier: np.ndarray,
                model: RobotModel) -> RowErrors:
    base = apply_transform(invert_transform(model.measurement_to_base), meas.xyz)
    return RowErrors(meas.pose, meas.target, meas.row, outlier, before, after, base)


def _flagged(rows: RowErrors, index) -> tuple[FlaggedRow, ...]:
    return tuple(FlaggedRow(str(rows.pose[i]), str(rows.target[i]), int(rows.row[i]),
                            float(np.linalg.norm(rows.after[i]) * 1e3)) for i in index)


def _inputs(mset: MeasurementSet) -> dict:
    out = {}
    for name in ("cell.toml", mset.calibration.source.name, "validation.csv"):
        p = mset.path / name
        if p.is_file():
            out[name] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def calibrate(mset: MeasurementSet, level: str = "geometric", keep_outliers: bool = False,
              outlier_threshold: float = OUTLIER_THRESHOLD, command: str = "", verbose: bool = False) -> CalibrationResult:
    """Identify a set at a level; 'before' is the registration-only fit of the nominal model.

    mset: a loaded set (:func:`calib.measurements.load_set`); level: one of ``LEVELS``; keep_outliers: no
    outlier rounds; outlier_threshold: robust sigmas above which a row is an outlier; command: provenance;
    verbose: solver progress on stderr.
    """
    if level not in LEVELS:
        raise InputError(f"--level: unknown level {level!r}; one of {', '.join(LEVELS)}")
    meas = mset.calibration
    if meas is None:
        raise InputError(f"{mset.path}: no poses.csv: nothing to identify")
    model = mset.model
    compliance = level == "compliance"
    if compliance and not model.masses:
        raise InputError(f"{mset.path / 'cell.toml'}: --level compliance needs a mass model (mass, com per joint "
                         f"in the robot model file)")
    targets = mset.targets
    six = meas.quat is not None
    ps = parameter_set(model.chain, {t: model.targets[t] for t in targets}, 6 if six else 3)
    t0 = time.perf_counter()
    fun = flange_functions(model.chain)
    problem = Problem(model.chain, ps, meas.data(targets, mset.angle_sigma, _tau(mset, meas, compliance)), fun)
    build_s = time.perf_counter() - t0
    x0 = ps.nominal.copy()
    state0 = State(x0, np.eye(3), tuple(np.eye(3) for _ in targets) if six else ())
    if model.measurement_to_base is not None:
        x0[ps.base] = np.concatenate([model.measurement_to_base[:3, 3], np.zeros(3)])
        state0 = replace(state0, R0=model.measurement_to_base[:3, :3].copy())
    free = free_mask(model.chain, ps, level)
    threshold = None if keep_outliers else outlier_threshold

    def progress(it, cost, lam):
        if verbose:
            print(f"  iteration {it:3d}  cost {cost:.6g}  lambda {lam:.2g}", file=sys.stderr)

    t1 = time.perf_counter()
    if verbose:
        print("before: registration only (nominal kinematics)", file=sys.stderr)
    before = identify(problem, state0, free_mask(model.chain, ps, "registration"), outlier_threshold=threshold,
                      progress=progress)
    # the after fit starts without the rows the registration fit rejected (gross errors would pull a
    # kinematic fit into a wrong minimum); further outliers may be found
    if verbose:
        print(f"after: level {level}", file=sys.stderr)
    after = identify(problem, before.state, free, before.weights, priors=_priors(mset, ps), bounds=_bounds(mset, ps),
                     outlier_threshold=threshold, progress=progress, start=False)
    check_enough_data(meas, len(after.estimated))
    solve_s = time.perf_counter() - t1
    if not np.isfinite(after.cost_final):
        raise FitError(f"{mset.path}: the fit diverged (non-finite cost)")
    calibrated = _model_from_state(model, ps, after.state)
    outlier = np.zeros(problem.m, bool)
    outlier[after.outliers] = True
    position_errors = lambda fit: problem.predict(fit.state)[0] - meas.xyz
    rows = {"calibration": _row_errors(meas, position_errors(before), position_errors(after), outlier, calibrated)}
    notes = []
    if mset.validation is not None:
        vb, _ = _validation_errors(mset, before.state, ps, compliance)
        va, notes = _validation_errors(mset, after.state, ps, compliance)
        rows["validation"] = _row_errors(mset.validation, vb, va,
                                         validation_outliers(mset.validation, va, threshold), calibrated)
    result = _result(mset, level, ps, before, after, rows, notes, free, fun.jit.compiled, build_s, solve_s,
                     command, _observability(problem, after), calibrated, _model_from_state(model, ps, before.state))
    status, reasons = verdict.assess(mset, level, problem, before, after, result.calibration, result.validation,
                                     free, _bounds(mset, ps))
    if status == verdict.FAILED:
        reasons = verdict.diagnose(mset, calibrated) + reasons  # the likely cause first
    return replace(result, status=status, reasons=tuple(reasons))


def _result(mset, level, ps, before: Fit, after: Fit, rows: dict, notes, free, compiled: bool, build_s, solve_s,
            command, observability, calibrated, before_model) -> CalibrationResult:
    cal = rows["calibration"]
    norm = lambda e: np.linalg.norm(e, axis=1)
    act_b = np.ones(len(cal), bool)
    act_b[before.outliers] = False
    val = rows.get("validation")
    validation = None if val is None else BeforeAfter(ErrorStats.of(norm(val.before[~val.outlier])),
                                                      ErrorStats.of(norm(val.after[~val.outlier])))
    est_names = [ps.names[i] for i in after.estimated]
    std = after.std
    model, meas = mset.model, mset.calibration
    ident = after.identifiability
    return CalibrationResult(
        level=level, status="ok", reasons=(),
        robot={"name": model.chain.name, "convention": model.chain.convention, "dof": model.chain.dof,
               "joints": model.chain.joint_names},
        instrument={"kind": mset.instrument.kind, "sigma_mm": mset.instrument.sigma * 1e3,
                    "sigma_per_m_mm": mset.instrument.sigma_per_m * 1e3},
        counts={"calibration_poses": int(len(set(meas.pose))), "calibration_rows": int(len(meas)),
                "validation_poses": 0 if val is None else int(len(set(val.pose))),
                "validation_rows": 0 if val is None else int(len(val)), "targets": list(model.targets)},
        set=str(mset.path),
        calibration=BeforeAfter(ErrorStats.of(norm(cal.before[act_b])), ErrorStats.of(norm(cal.after[~cal.outlier]))),
        validation=validation,
        notes=tuple(notes + before.notes + after.notes),
        parameters=_parameter_table(mset, ps, after, free),
        identifiability=IdentifiabilitySummary(
            int(len(after.estimated)), int(free.sum()), ident.condition_number, ident.tolerance,
            tuple((ps.names[i], r) for i, r in ident.unidentifiable),
            tuple(correlated_pairs(after.cov, est_names))),
        correlation_names=tuple(est_names),
        correlation=after.cov / np.outer(std, std),
        outliers=_flagged(cal, after.outliers),
        validation_outliers=() if val is None else _flagged(val, np.flatnonzero(val.outlier)),
        statistics={"sigma_hat": after.sigma_hat, "dof": after.dof,
                    "instrument_sigma_mm": float(np.median(meas.sigma) * 1e3)},
        solver={"iterations": after.iterations, "status": after.status, "message": after.message,
                "cost_initial": after.cost_initial, "cost_final": after.cost_final, "compiled": compiled,
                "before": {"iterations": before.iterations, "status": before.status,
                           "cost_final": before.cost_final}},
        timing={"build_s": build_s, "solve_s": solve_s},
        provenance={"inputs": _inputs(mset), "version": __version__, "command": command,
                    "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        observability=observability,
        rows=rows, model=calibrated, before_model=before_model)


def identification_files(mset: MeasurementSet, result: CalibrationResult) -> tuple[dict, list[str]]:
    """(files, warnings) of an identification folder: model.toml, result.json, residuals.csv, iso.json when
    the set has ISO recordings, report.html, report.md and figures/; warnings for what had to be left out."""
    files = {"model.toml": "# Calibrated by calib identify; see result.json\n" + model_to_toml(result.model),
             "result.json": result_json(result), "residuals.csv": residuals_csv(result)}
    iso, warning = identification_iso(mset.path, result.model)
    if iso is not None:
        files["iso.json"] = json_text(iso)
    files.update(report.build(result, iso=None if iso is None else report.iso_block(iso)))
    return files, [warning] if warning else []

