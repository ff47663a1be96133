"""``calib identify``: a measurement set calibrated at a level, before (registration only) and after.

The glue between a loaded set (:mod:`calib.measurements`) and the engine (:mod:`identification`): the rows as
solver data, the two fits, the position errors of the calibration and validation rows, and the
:class:`~calib.result.CalibrationResult` with the calibrated :class:`~calib.robots.model.RobotModel`.
"""

from __future__ import annotations

import hashlib
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

from calib import __version__
from calib.errors import FitError, InputError
from calib.frames import apply_transform, invert_transform, matrix_to_rpy, quat_to_matrix, rpy_to_matrix, so3_log
from calib.measurements import MeasurementSet, Measurements
from calib import rigid_body
from calib.iso.recordings import ISO_DIR
from calib.report import page as report
from calib.report.drawing import Drawers
from calib.result import (INCONSISTENT, MODEL_ERRS, MODEL_WORD, AngleStats, BeforeAfter, CalibrationResult, ErrorStats,
                          FlaggedRow, IdentifiabilitySummary,
                          ParameterRow, RowErrors, json_text, residuals_csv, result_json)
from calib.robots.chain import FAR_FROM_MODEL, FAR_FROM_MODEL_TURN, parameter_names, with_parameters
from calib.robots.model import RobotModel
from calib.robots.model_file import model_to_toml
from calib.virtual_cell import COMPENSATED
from calib.workflows import verdict
from calib.workflows.iso import identification_iso
from calib.workflows.predict import Covariance, accuracy_map, model_check, prediction_covariances
from identification.flange import flange_functions
from identification.identifiability import correlated_pairs, correlation
from identification.joint_noise import jitter_columns
from identification.observability import criteria
from identification.parameters import LEVELS, ParameterSet, free_mask, parameter_set
from identification.problem import Problem, State, configurations, repeat_shares
from identification.robust import robust_start
from identification.selection import select_parameters, unjudged
from identification.solver import (MAX_OUTLIER_SHARE, MAX_OUTLIER_THRESHOLD, MIN_OUTLIER_THRESHOLD, OUTLIER_THRESHOLD,
                                   Fit, Priors, beyond_share, identify, prior_rows, robust_scores)
from identification.threads import one_blas_thread
from identification.uncertainty import within_bound

SELECTED_LEVELS = ("geometric", "compliance")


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
    """Validation errors (m, 3) with the fitted kinematics, notes, (coordinates, parameters) of the
    re-registration on the validation rows (None without one), and the targets fitted there ({name: (3,) or
    (6,)}, as a model file holds them: those measured only in the validation rows).

    The instrument frame and the targets are the calibration's unless the set's [validation] section says
    "refit": then they are re-registered on the validation rows with the kinematics held fixed, robustly (the
    robust start's least-trimmed-squares registration finds the gross errors and starts the frame; least squares
    with outlier rounds on the rest: the UR5's mis-tracked pose 18, 591 mm off, pulled a plain least-squares
    refit to 143 mm RMS and hid itself); the errors are of every row. A target not in the calibration set always
    gets its own offset fitted that way.
    """
    val = mset.validation
    notes = []
    if val.quat is not None and ps.target_dim == 3:  # the targets' orientations were never fitted
        val = replace(val, quat=None)
        notes.append("the validation file's orientations were not used: the calibration file has positions only")
    targets = list(ps.targets)
    new = sorted(set(val.target) - set(targets))
    all_targets = targets + new
    vps = parameter_set(mset.model.chain, {t: mset.model.targets[t] for t in all_targets}, ps.target_dim)
    new_x = [vps.nominal[vps.target(len(targets) + i)] for i in range(len(new))]
    x = np.concatenate([fit_state.x[:ps.compliance.start], *new_x, fit_state.x[ps.compliance]])
    R0t = fit_state.R0t + tuple(np.eye(3) for _ in new) if ps.target_dim == 6 else ()
    state = State(x, fit_state.R0, R0t)
    problem = Problem(mset.model.chain, vps, val.data(all_targets, mset.angle_sigma, _tau(mset, val, compliance)))
    seen = set(val.target)  # only the targets the validation rows measure can be refitted on them
    refitted = [i for i, t in enumerate(all_targets)
                if t in seen and (t in new or mset.validation_targets == "refit")]
    cols = [np.arange(vps.target(i).start, vps.target(i).stop) for i in refitted]
    start, weights = robust_start(problem, state, None, OUTLIER_THRESHOLD) if cols or \
        mset.validation_frame == "refit" else (state, None)
    if mset.validation_frame == "refit":  # a frame hundreds of mm away needs the registration's start
        keep = np.ones(vps.size, bool)
        keep[vps.base] = False
        for c in cols:
            keep[c] = False
        x = np.where(keep, state.x, start.x)
        state = State(x, start.R0, tuple(start.R0t[i] if i in refitted else r for i, r in enumerate(state.R0t)))
        cols.append(np.arange(vps.base.start, vps.base.stop))
    refit = None
    if cols:  # (what, coordinates, parameters) of the whole refit and of each refitted target's own rows
        parts = [(f"{len(val)} rows", len(val) * problem.n_res, int(sum(len(c) for c in cols)))]
        for i in refitted:
            rows = int(np.count_nonzero(val.target == all_targets[i]))
            parts.append((f"target {str(all_targets[i])!r}'s {rows} rows", rows * problem.n_res, vps.target_dim))
        what, n, k = min(parts, key=lambda part: part[1] / part[2])  # the least redundant
        if n <= k:
            hint = " (or [validation] frame = \"same\")" if mset.validation_frame == "refit" else ""
            raise InputError(f"{val.source}: {what} ({n} coordinates) cannot re-register the {k} parameters the "
                             f"validation refits with them (they would be fitted exactly): more rows are needed{hint}")
        refit = (n, k)
        free = np.zeros(vps.size, bool)
        free[np.concatenate(cols)] = True
        state = identify(problem, state, free, weights, start=False).state
    if new:
        notes.append(f"validation target(s) {', '.join(new)} not in the calibration set: their offsets were "
                     f"fitted alone on the validation rows, everything else held fixed (in model.toml's [targets])")
    fitted = {t: state.target_vector(vps, len(targets) + i) for i, t in enumerate(new)}
    return row_errors(problem, state), notes, refit, fitted


def row_errors(problem: Problem, state: State) -> tuple[np.ndarray, np.ndarray | None]:
    """(position errors model minus measured (m, 3) m, orientation errors (m,) rad or None) of every row."""
    p, R = problem.predict(state)
    d = problem.data
    if d.R is None:
        return p - d.xyz, None
    chord = np.linalg.norm(R - d.R, axis=(1, 2))  # = 2 sqrt(2) sin(angle / 2), accurate at small angles
    return p - d.xyz, 2 * np.arcsin(np.minimum(chord / (2 * np.sqrt(2)), 1.0))


def validation_outliers(meas: Measurements, err: np.ndarray, threshold: float | None,
                        revolute) -> tuple[np.ndarray, str | None]:
    """((m,) mask of validation rows whose largest |coordinate error| / sigma exceeds ``threshold`` robust
    sigmas (:func:`identification.solver.robust_scores`, a configuration's repeated readings counted once: the
    rule the fit applies to calibration rows), a note or None): none when None, and none with a note saying so
    when they are more than outliers can be (:func:`identification.solver.beyond_share`). revolute: (dof,) which
    joints turn."""
    if threshold is None or len(meas) == 0:
        return np.zeros(len(meas), bool), None
    shares = repeat_shares(configurations(meas.q, revolute), meas.target)
    out = robust_scores(err / meas.sigma[:, None], shares=shares) > threshold
    if not beyond_share(shares, out, np.ones(len(meas), bool)):
        return out, None
    return np.zeros(len(meas), bool), (
        f"{meas.source.name}: {out.sum()} of {len(meas)} rows lie beyond {threshold:g} robust sigmas of the "
        f"validation errors, more than outliers can be ({MAX_OUTLIER_SHARE:.0%}): none is flagged, and no figure "
        f"is given without them (gross errors in that many rows, or a model that errs there: the rows in "
        f"residuals.csv tell which)")


def _observability(problem: Problem, fit: Fit) -> dict:
    """O1..O5 and the D, A, E criteria of the calibration poses: scaled Jacobian of the parameters ``fit``
    estimated (the fit of every identifiable one: the pose set's figures, whatever a model selection keeps, on
    the basis ``calib design`` uses) at its solution, kinematic parameters after marginalising the others (the
    base frame, targets and compliances; see :mod:`identification.observability`), from the normal equations (the
    Jacobian is not formed)."""
    est = fit.estimated
    if not np.any(est < problem.ps.n_kin):
        return {}  # registration only: no kinematic parameter to observe
    M = problem.evaluate(fit.state, fit.weights).normal_equations(est)[0] * np.outer(problem.ps.scale[est],
                                                                                    problem.ps.scale[est])
    m = int(np.count_nonzero(fit.weights)) * problem.n_res
    return {k: float(v) for k, v in criteria(M, est < problem.ps.n_kin, m).items()}


def _parameter_table(mset: MeasurementSet, ps: ParameterSet, fit: Fit, free: np.ndarray,
                     not_selected: set = frozenset(), identified: Fit | None = None) -> tuple[ParameterRow, ...]:
    """Parameters in the set's units: nominal, estimate, std, status (estimated, unidentifiable, not selected,
    fixed)."""
    L, A = mset.L, mset.A
    std = np.full(ps.size, np.nan)
    std[fit.estimated] = fit.std
    unident = {i for i, _ in (identified or fit).identifiability.unidentifiable}
    estimated = set(fit.estimated.tolist())
    rpy = {f"base.r{c}": v for c, v in zip("xyz", matrix_to_rpy(fit.state.base_transform(ps)[:3, :3]))}
    for i, (t, R0) in enumerate(zip(ps.targets, fit.state.R0t)):  # a 6-DoF target's rotation: its start's times
        turn = R0 @ rpy_to_matrix(fit.state.x[ps.target(i)][3:])  # the increments the fit estimated
        rpy |= {f"{t}.r{c}": v for c, v in zip("xyz", matrix_to_rpy(turn))}
    rows = []
    for i, name in enumerate(ps.names):
        if name.startswith("flange.") or (name.endswith(".k") and not free[i]):
            continue
        unit = ps.units[i]
        f, label = (L, mset.length_unit) if unit == "m" else (A, mset.angle_unit) if unit == "rad" else (1.0, unit)
        est, nominal = fit.state.x[i], ps.nominal[i]
        if name in rpy:  # a frame's or 6-DoF target's rotation: its rpy; the std of the small increments
            est, nominal = rpy[name], None
        if name.startswith("base.t"):
            nominal = None
        status = ("estimated" if i in estimated else "unidentifiable" if i in unident else
                  "not selected" if name in not_selected else "fixed")
        rows.append(ParameterRow(name, label, None if nominal is None else float(nominal / f), float(est / f),
                                 None if not np.isfinite(std[i]) else float(std[i] / f), status))
    return tuple(rows)


def _row_errors(meas: Measurements, before: tuple, after: tuple, outlier: np.ndarray,
                model: RobotModel) -> RowErrors:
    """The :class:`RowErrors` of a file from the :func:`row_errors` before and after calibration."""
    base = apply_transform(invert_transform(model.measurement_to_base), meas.xyz)
    return RowErrors(meas.pose, meas.target, meas.row, outlier, before[0], after[0], base, before[1], after[1])


def _flagged(rows: RowErrors, meas: Measurements, index, reach: float, angle_sigma: float) -> tuple[FlaggedRow, ...]:
    """The flagged rows ``index`` of a file with their errors after calibration and what the model-free tests
    say of each: the rigid-body and repeated-reading checks (:mod:`calib.rigid_body`; ``angle_sigma``, rad, of
    6-DoF readings), and an error no robot model could make (more than 2 % of the ``reach`` (m) or 10 deg, the
    verdict's limits, from a model that fits the other rows)."""
    if not len(index):
        return ()
    rb = rigid_body.check(meas.pose, meas.target, meas.xyz, meas.sigma,
                          None if meas.quat is None else quat_to_matrix(meas.quat), angle_sigma)
    impossible = np.linalg.norm(rows.after, axis=1) > FAR_FROM_MODEL * reach
    if rows.angle_after is not None:
        impossible |= rows.angle_after > FAR_FROM_MODEL_TURN
    inconsistent = rb.inconsistent | impossible
    kind = lambda i: INCONSISTENT if inconsistent[i] else MODEL_ERRS if rb.checked[i] else MODEL_WORD
    return tuple(FlaggedRow(str(rows.pose[i]), str(rows.target[i]), int(rows.row[i]),
                            float(np.linalg.norm(rows.after[i]) * 1e3), kind(i)) for i in index)


def _inputs(mset: MeasurementSet) -> dict:
    """SHA-256 of every file the identification read: cell.toml, the calibration and validation rows, and the ISO
    recordings its ISO section scores (iso/, iso_compensated/), by their path in the set."""
    files = [mset.path / "cell.toml", mset.calibration.source, mset.path / "validation.csv"]
    for folder in (ISO_DIR, COMPENSATED):
        files += sorted(p for p in (mset.path / folder).rglob("*") if p.is_file())
    return {p.relative_to(mset.path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in files if p.is_file()}


@one_blas_thread
def calibrate(mset: MeasurementSet, level: str = "geometric", keep_outliers: bool = False,
              outlier_threshold: float = OUTLIER_THRESHOLD, command: str = "", verbose: bool = False,
              select: str = "auto") -> CalibrationResult:
    """Identify a set at a level; 'before' is the registration-only fit of the nominal model.

    mset: a loaded set (:func:`calib.measurements.load_set`); level: one of ``LEVELS``; keep_outliers: no
    outlier rounds; outlier_threshold: robust sigmas above which a row is an outlier; command: provenance;
    verbose: solver progress on stderr; select: "auto" (model selection by cross-validation at the geometric
    and compliance levels, :mod:`identification.selection`) or "none" (every identifiable parameter).
    """
    if not (isinstance(outlier_threshold, (int, float))
            and MIN_OUTLIER_THRESHOLD <= outlier_threshold <= MAX_OUTLIER_THRESHOLD):
        raise InputError(f"--outlier-threshold {outlier_threshold!r}: expected a number of robust sigmas from "
                         f"{MIN_OUTLIER_THRESHOLD:g} (below, clean rows are taken for outliers: one in 8 at 2) to "
                         f"{MAX_OUTLIER_THRESHOLD:g} (for no outlier rounds at all: --keep-outliers)")
    if select not in ("auto", "none"):
        raise InputError(f"--select: expected auto or none, got {select!r}")
    if level not in LEVELS:
        raise InputError(f"--level: unknown level {level!r}; one of {', '.join(LEVELS)}")
    meas = mset.calibration
    if meas is None:
        raise InputError(f"{mset.path}: no poses.csv: nothing to identify")
    model = mset.model
    compliance = level == "compliance"
    if compliance and not verdict.has_masses(model):
        raise InputError(f"{mset.path / 'cell.toml'}: --level compliance needs a mass model (mass, com per joint "
                         f"in the robot model file, or a URDF with inertials)")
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

    headings = []  # printed with the first iteration after them: an input error before any stays alone on stderr

    def heading(text):
        if verbose:
            headings.append(text)

    def progress(it, cost, lam):
        if verbose:
            print(*headings, f"  iteration {it:3d}  cost {cost:.6g}  lambda {lam:.2g}", sep="\n", file=sys.stderr)
            headings.clear()

    t1 = time.perf_counter()
    heading("before: registration only (nominal kinematics)")
    with _named(meas.source):  # a fit the rows cannot carry names the file
        before = identify(problem, state0, free_mask(model.chain, ps, "registration"), outlier_threshold=threshold,
                          progress=progress, uncertainty=False)
        # the after fit starts without the rows the registration fit rejected (gross errors would pull a
        # kinematic fit into a wrong minimum); further outliers may be found
        heading(f"after: level {level}")
        priors, bounds = _priors(mset, ps), _bounds(mset, ps)
        start = before.state if bounds is None else replace(before.state, x=np.clip(before.state.x, *bounds))
        after = identify(problem, start, free, before.weights, priors=priors, bounds=bounds,
                         outlier_threshold=threshold, progress=progress, start=False)
        selection, full = None, after
        skipped = unjudged(problem, after, priors) if select == "auto" and level in SELECTED_LEVELS else None
        if select == "auto" and level in SELECTED_LEVELS and skipped is None:
            candidates = np.zeros(ps.size, bool)
            candidates[:ps.n_kin] = True
            candidates[ps.compliance] = True
            selection = select_parameters(problem, after, ps.nominal, candidates, priors)
            if selection.fixed:
                heading(f"after: {len(selection.kept)} of {len(selection.kept) + len(selection.fixed)} "
                        f"{'kinematic and compliance' if compliance else 'kinematic'} parameters kept by "
                        f"cross-validation")
                # a target the full fit did not estimate (every row of it excluded) where that fit held it
                held = ps.is_target_position() & ~np.isin(np.arange(ps.size), full.estimated)
                refit_start = replace(start, x=np.where(held, full.state.x, start.x))
                after = identify(problem, refit_start, free & selection.keep, before.weights, priors=priors,
                                 bounds=bounds, outlier_threshold=threshold, progress=progress, start=False)
                after = replace(after, notes=list(dict.fromkeys(full.notes + after.notes)))  # the full fit's too
    solve_s = time.perf_counter() - t1
    if headings:  # a fit that took no iteration: its heading still said, once the solve has succeeded
        print(*headings, sep="\n", file=sys.stderr)
    if not np.isfinite(after.cost_final):
        raise FitError(f"{mset.path}: the fit diverged (non-finite cost)")
    calibrated = _model_from_state(model, ps, after.state)
    outlier = np.zeros(problem.m, bool)
    outlier[after.outliers] = True
    rows = {"calibration": _row_errors(meas, row_errors(problem, before.state), row_errors(problem, after.state),
                                       outlier, calibrated)}
    notes, refit = [], None
    if mset.validation is not None:
        vb = _validation_errors(mset, before.state, ps, compliance)[0]
        va, notes, refit, fitted = _validation_errors(mset, after.state, ps, compliance)
        calibrated = replace(calibrated, targets={**calibrated.targets, **fitted})  # predict can use them too
        flags, note = validation_outliers(mset.validation, va[0], threshold, problem.chain.is_revolute)
        rows["validation"] = _row_errors(mset.validation, vb, va, flags, calibrated)
        notes += [note] if note else []
    if skipped is not None:
        notes.append(f"model selection skipped ({skipped}): every identifiable parameter estimated, as with "
                     f"--select none")
    elif selection is not None and selection.fixed:
        n = len(selection.fixed)
        notes.append(f"model selection left {n} parameter{'s' if n > 1 else ''} at nominal: the kept ones are the "
                     f"reduced model's values, which absorb the left-out ones' errors; their 1-sigma is that "
                     f"model's (its predictions), not the robot's physical parameters' (those: --select none)")
    if model.measurement_to_base is not None:
        notes.append(_frame_moved(model.measurement_to_base, calibrated.measurement_to_base, _frame_source(mset)))
    notes += _unused(mset, ps, after) + _held_targets(problem, after, free, priors)
    result = _result(mset, level, ps, before, after, rows, notes, free, fun.jit.compiled, build_s, solve_s,
                     command, _observability(problem, full), calibrated, _model_from_state(model, ps, before.state),
                     _selection_json(selection), full, threshold)
    cov = Covariance(tuple(result.correlation_names), after.cov)
    if mset.validation is not None:
        jitter = 0.0 if after.pose_noise is None else after.pose_noise.joints
        result = replace(result, prediction=_prediction_check(mset, result, cov, _noise_scale(after), jitter))
    first = targets[0]
    result = replace(result, accuracy_map=accuracy_map(
        calibrated, cov, np.unique(meas.q[meas.target == first], axis=0), first,
        None if mset.validation is None else np.unique(mset.validation.q, axis=0)))
    consistent, repeats, unflagged, bad = None, None, None, 0
    if mset.validation is not None:
        v = rows["validation"]
        keep = consistent_rows(result)
        bad = int(np.count_nonzero(~keep))
        stats = lambda m: BeforeAfter(ErrorStats.of(np.linalg.norm(v.before[m], axis=1)),  # noqa: E731
                                      ErrorStats.of(np.linalg.norm(v.after[m], axis=1)))
        consistent = stats(keep) if bad else None
        # each validation row's distance to the nearest calibration pose: the accuracy map's, by distinct pose
        which = np.unique(mset.validation.q, axis=0, return_inverse=True)[1].ravel()
        repeated = result.accuracy_map["validation_distance_deg"][which] < verdict.REPEAT_DEG
        judged = keep
        if repeated.any():
            fresh = keep & ~repeated
            repeats = (len(set(mset.validation.pose[repeated])), len(set(mset.validation.pose)),
                       stats(fresh) if fresh.any() else None)
            judged = fresh if fresh.any() else keep
        flagged = np.isin(v.row, [o.row for o in result.validation_outliers]) & judged
        unflagged = (int(flagged.sum()), stats(judged & ~flagged)) if flagged.any() else None
    status, reasons = verdict.assess(mset, level, problem, before, after, result.calibration, result.validation,
                                     free, bounds, identified=full.estimated, consistent=consistent,
                                     n_inconsistent=bad, refit=refit,
                                     predicted=None if result.prediction is None
                                     else result.prediction["validation_predicted_rms_mm"], repeats=repeats,
                                     coverage=None if result.prediction is None else _coverage(
                                         result.prediction, mset.validation, keep, problem.chain.is_revolute),
                                     unflagged=unflagged)
    if status == verdict.FAILED and not any(verdict.AT_BOUND in r for r in reasons):  # a bound is named first
        fits = verdict.channels(problem, after)
        s = verdict.worst_channel(fits)[0]
        explained = bool(np.isfinite(s) and s <= verdict.SIGMA_HAT_FAIL)
        angles = fits.get("orientations")
        reasons = verdict.diagnose(mset, calibrated, level, explained, angles, after.weights > 0,
                                   s) + reasons  # the likely cause first
    return replace(result, status=status, reasons=tuple(reasons))


@contextmanager
def _named(path: Path):
    """FitError messages prefixed with the file whose rows the fit is of."""
    try:
        yield
    except FitError as exc:
        raise FitError(f"{path}: {exc}") from None


def _unused(mset: MeasurementSet, ps: ParameterSet, fit: Fit) -> list[str]:
    """Notes on the [priors] and [bounds] of parameters the fit did not estimate (a level that does not free
    them, not identifiable, not selected): they had no effect."""
    estimated = {ps.names[i] for i in fit.estimated}
    out = []
    for section, names in (("priors", [p.name for p in mset.priors]), ("bounds", list(mset.bounds))):
        idle = [n for n in names if n not in estimated]
        if idle:
            out.append(f"cell.toml [{section}] {', '.join(idle)}: not estimated by this fit (not freed by the "
                       f"level, or not identified or selected by the data): no effect")
    return out


HELD_MM = 10.0  # the error of a held target coordinate's nominal value the estimates are tested against


def _held_targets(problem: Problem, fit: Fit, free: np.ndarray, priors: Priors | None) -> list[str]:
    """Notes on the target coordinates the fit holds at nominal (free, not identified at its start: a SCARA's
    target heights along its parallel axes, which the base's height takes up) on which the estimates still
    depend: at the fitted tilts the degeneracy is not exact, and the estimates move with the value held (from
    the normal equations at the solution, ``-A_ee^-1 A_eh``), by more than their 1-sigma per ``HELD_MM`` held (a
    target's nominal height from a drawing, or 0 where an import wrote none, is off by that much or more)."""
    ps, est = problem.ps, fit.estimated
    held = np.setdiff1d(np.flatnonzero(free & ps.is_target_position()), est)
    if not len(held):
        return []
    cols = np.union1d(est, held)
    A = problem.evaluate(fit.state, fit.weights).normal_equations(cols)[0]
    e, h = np.isin(cols, est), np.isin(cols, held)
    Jp = prior_rows(fit.state.x, est, priors)[1]  # the priors' information on the estimates
    try:
        moved = -np.linalg.solve(A[np.ix_(e, e)] + Jp.T @ Jp, A[np.ix_(e, h)]) * HELD_MM * 1e-3  # SI
    except np.linalg.LinAlgError:
        return []
    kin = est < ps.n_kin
    out = []
    for j, i in enumerate(held):
        z = np.abs(moved[kin, j]) / np.maximum(fit.std[kin], 1e-300)  # per HELD_MM held, in 1-sigma
        if z.size and z.max() > 1:
            worst = np.argsort(-z)[:3]
            out.append(f"{ps.names[i]} is not identified by these poses and is held at its nominal value, "
                       f"{ps.nominal[i] * 1e3:.4g} mm, yet the kinematic estimates depend on it: {HELD_MM:g} mm of "
                       f"it moves " + ", ".join(f"{ps.names[est[kin][w]]} by {z[w]:.2g} sigma" for w in worst)
                       + "; give it measured in cell.toml [targets] for the robot's physical parameters (the "
                       "predictions with these targets, fitted to the same rows either way, depend on it far less)")
    return out


def _frame_moved(given: np.ndarray, fitted: np.ndarray, source: str) -> str:
    """The note on a measurement_to_base given in ``source`` (cell.toml, or the robot model file when cell.toml
    leaves it to be estimated): the start of its estimate, and how far the fit moved it (mm, deg)."""
    d = np.linalg.norm(fitted[:3, 3] - given[:3, 3]) * 1e3
    turn = np.linalg.norm(so3_log(given[:3, :3].T @ fitted[:3, :3]))
    return (f"[frames] measurement_to_base of {source} was the start of the frame's estimate (it is always "
            f"estimated): the fitted frame is {d:.4g} mm and {np.degrees(turn):.4g} deg from it")


def _frame_source(mset: MeasurementSet) -> str:
    """Where the set's measurement_to_base comes from: cell.toml's [frames], else the robot model file's."""
    if isinstance(mset.cell.get("frames", {}).get("measurement_to_base"), dict):
        return "cell.toml"
    return f"the robot model {mset.cell.get('robot', {}).get('model', 'file')!r}"


def _noise_scale(fit: Fit) -> float:
    """The error of one new measured row beyond the model's, in units of the declared sigma: sigma_hat, or with
    several rows per pose the pose's shared error and the row's own together (a new row has both)."""
    if fit.pose_noise is not None:
        return float(np.hypot(fit.pose_noise.within, fit.pose_noise.shared))
    return fit.sigma_hat


def _prediction_check(mset: MeasurementSet, result: CalibrationResult, cov: Covariance, scale: float,
                      jitter: float = 0.0) -> dict:
    """The predicted uncertainty checked on the validation rows: the share of their errors inside the 95 %
    ellipsoid of the model's covariance plus the noise of a row (the declared sigma, times ``scale``
    (:func:`_noise_scale`) where the fit says it is too small, and the robot's joint ``jitter``, rad per joint,
    where the fit found one: :class:`identification.solver.PoseNoise`), and the predicted against the actual RMS
    error; every row, and where some are flagged as inconsistent measurements (errors of the measurement, which
    no model uncertainty is to describe), the share and the error of the others too."""
    val = mset.validation
    model = replace(result.model, targets={**mset.model.targets, **result.model.targets})
    C = prediction_covariances(model, cov, val.q, val.target)
    jitter_cov = 0.0
    if jitter > 0:  # a new measurement's joints land off by it: its targets move along the joints' directions
        names = tuple(np.array(parameter_names(model.chain))[jitter_columns(model.chain)])
        jitter_cov = prediction_covariances(model, Covariance(names, jitter ** 2 * np.eye(len(names))), val.q,
                                            val.target)
    noise = val.sigma * max(1.0, scale if np.isfinite(scale) else 1.0)
    v = result.rows["validation"]
    err = v.after
    inside = within_bound(err, C + jitter_cov, noise)
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))) * 1e3)  # noqa: E731
    spread = np.einsum("mii->m", C + jitter_cov) + 3 * noise ** 2
    out = {"noise_sigma_mm": float(np.median(noise) * 1e3), "validation_within_95": float(inside.mean()),
           "validation_rows": int(len(err)),
           "validation_predicted_rms_mm": float(np.sqrt(np.mean(spread)) * 1e3),
           "validation_model_sigma_rms_mm": float(np.sqrt(np.mean(np.einsum("mii->m", C))) * 1e3),
           "validation_actual_rms_mm": rms(err)}
    ok = consistent_rows(result)
    if ok.any() and not ok.all():
        out |= {"consistent_rows": int(ok.sum()), "consistent_within_95": float(inside[ok].mean()),
                "consistent_actual_rms_mm": rms(err[ok])}
    return out


def consistent_rows(result: CalibrationResult) -> np.ndarray:
    """(n,) mask of the validation rows not flagged as inconsistent measurements (the rigid-body check's)."""
    return ~np.isin(result.rows["validation"].row,
                    [o.row for o in result.validation_outliers if o.kind == INCONSISTENT])


def _coverage(prediction: dict, val: Measurements, consistent: np.ndarray,
              revolute: np.ndarray) -> tuple[float, int, int, int]:
    """(share inside the predicted 95 % bound, rows, configurations, rows left out as inconsistent measurements)
    of the validation rows the verdict judges the predicted uncertainty on: the ``consistent`` ones; a posture
    read again, whatever its pose labels, is one trial (:func:`identification.problem.configurations`)."""
    config = configurations(val.q, revolute)
    if "consistent_rows" in prediction:
        return (prediction["consistent_within_95"], prediction["consistent_rows"],
                len(set(config[consistent].tolist())), len(val) - prediction["consistent_rows"])
    return prediction["validation_within_95"], prediction["validation_rows"], len(set(config.tolist())), 0


def _pose_noise_json(noise, sigma: np.ndarray) -> dict | None:
    """The ``statistics.pose_noise`` block of result.json (None when every pose has one row)."""
    if noise is None:
        return None
    s = float(np.median(sigma) * 1e3)
    return {"within": noise.within, "shared": noise.shared, "within_mm": noise.within * s,
            "shared_mm": noise.shared * s, "rows": noise.rows, "poses": noise.poses,
            "joints_rad": noise.joints, "joints_deg": float(np.degrees(noise.joints))}


def _selection_json(sel) -> dict | None:
    """The ``selection`` block of result.json (None when no selection ran)."""
    if sel is None:
        return None
    return {"method": "cross-validation by pose along the parameters in the order a pivoted QR takes them; the "
                      "set of least held-out error (identification.selection)",
            "folds": sel.folds, "chosen": sel.chosen, "kept": list(sel.kept), "fixed": list(sel.fixed),
            "path": [{"k": st.k, "added": st.added, "cv_rms_mm": st.cv_rms * 1e3, "cv_se_mm": st.cv_se * 1e3}
                     for st in sel.path]}


def _result(mset, level, ps, before: Fit, after: Fit, rows: dict, notes, free, compiled: bool, build_s, solve_s,
            command, observability, calibrated, before_model, selection, full: Fit,
            threshold: float | None) -> CalibrationResult:
    """The result of a calibration; ``full``: the fit of every identifiable parameter (``after`` itself without
    a selection), whose identifiability is reported (a selection fixes parameters the data do identify);
    threshold: the outlier rule's robust sigmas (None: no outlier rounds)."""
    cal = rows["calibration"]
    norm = lambda e: np.linalg.norm(e, axis=1)
    kept = ~cal.outlier  # before and after over the same rows: those the calibrated fit kept (the rows the
    # registration fit alone rejected, on the nominal model's word, are counted on both sides)
    val = rows.get("validation")
    # the validation headline counts every row; the figure without the flagged rows is secondary and labelled
    validation = None if val is None else BeforeAfter(ErrorStats.of(norm(val.before)), ErrorStats.of(norm(val.after)))
    without = None if val is None or not val.outlier.any() else BeforeAfter(
        ErrorStats.of(norm(val.before[~val.outlier])), ErrorStats.of(norm(val.after[~val.outlier])))
    orientation = None
    if cal.angle_after is not None:
        orientation = {"calibration": BeforeAfter(AngleStats.of(cal.angle_before[kept]),
                                                  AngleStats.of(cal.angle_after[kept]))}
        if val is not None and val.angle_after is not None:  # a validation file with orientations
            orientation["validation"] = BeforeAfter(AngleStats.of(val.angle_before), AngleStats.of(val.angle_after))
            if val.outlier.any():  # secondary, as for the positions
                orientation["validation_without_flagged"] = BeforeAfter(
                    AngleStats.of(val.angle_before[~val.outlier]), AngleStats.of(val.angle_after[~val.outlier]))
    est_names = [ps.names[i] for i in after.estimated]
    model, meas = mset.model, mset.calibration
    ident = full.identifiability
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
        calibration=BeforeAfter(ErrorStats.of(norm(cal.before[kept])), ErrorStats.of(norm(cal.after[kept]))),
        validation=validation, validation_without_flagged=without,
        orientation=orientation,
        validation_registration=None if val is None else {
            "frame": mset.validation_frame, "targets": mset.validation_targets,
            "fitted_targets": sorted(set(mset.validation.target) - set(ps.targets))},  # measured there only
        notes=tuple(dict.fromkeys(mset.warnings + notes + [f"the registration-only (before) fit: {n}" for n in
                                                           before.notes] + after.notes)),  # each said once
        parameters=_parameter_table(mset, ps, after, free, set(selection["fixed"]) if selection else set(), full),
        identifiability=IdentifiabilitySummary(
            int(len(full.estimated)), int(free.sum()), ident.condition_number, ident.tolerance,
            tuple((ps.names[i], r) for i, r in ident.unidentifiable),
            tuple(correlated_pairs(after.cov, est_names)), after.identifiability.condition_number),
        correlation_names=tuple(est_names),
        correlation=correlation(after.cov),
        covariance={"names": est_names, "matrix": after.cov.tolist()},
        outliers=_flagged(cal, meas, after.outliers, model.chain.reach, mset.angle_sigma),
        validation_outliers=() if val is None else _flagged(val, mset.validation, np.flatnonzero(val.outlier),
                                                            model.chain.reach, mset.angle_sigma),
        statistics={"sigma_hat": after.sigma_hat, "dof": after.dof, "outlier_threshold": threshold,
                    "instrument_sigma_mm": float(np.median(meas.sigma) * 1e3),
                    "validation_sigma_mm": None if mset.validation is None or not len(mset.validation)
                    else float(np.median(mset.validation.sigma) * 1e3),
                    "pose_noise": _pose_noise_json(after.pose_noise, meas.sigma)},
        solver={"iterations": after.iterations, "status": after.status, "message": after.message,
                "cost_initial": after.cost_initial, "cost_final": after.cost_final, "compiled": compiled,
                "before": {"iterations": before.iterations, "status": before.status,
                           "cost_final": before.cost_final}},
        timing={"build_s": build_s, "solve_s": solve_s},
        provenance={"inputs": _inputs(mset), "version": __version__, "command": command,
                    "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        observability=observability, selection=selection,
        rows=rows, model=calibrated, before_model=before_model)


def identification_files(mset: MeasurementSet, result: CalibrationResult,
                         drawers: Drawers | None = None) -> tuple[dict, list[str]]:
    """(files, warnings) of an identification folder: model.toml, result.json, residuals.csv, iso.json when
    the set has ISO recordings, report.html, report.md and figures/ (drawn by ``drawers`` when given, see
    :mod:`calib.report.drawing`); warnings for what had to be left out."""
    # the figures drawn by the given workers while the rest is written (else by workers of report.build's own)
    figures = (lambda: None) if drawers is None else report.start_figures(result, drawers)
    iso, warning = identification_iso(mset.path, result.model, result.before_model)
    if warning:  # in the notes too: the report (and calib report, from result.json) says what was left out
        result = replace(result, notes=result.notes + (warning,))
    result = replace(result, model_check=model_check(result.model))  # of the model.toml written beside it
    files = {"model.toml": "# Calibrated by calib identify; see result.json\n" + model_to_toml(result.model),
             "result.json": result_json(result), "residuals.csv": residuals_csv(result)}
    if iso is not None:
        files["iso.json"] = json_text(iso)
    files.update(report.build(result, iso=None if iso is None else report.iso_block(iso), png=figures()))
    return files, [warning] if warning else []

