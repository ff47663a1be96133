"""The outcome of an identification, :class:`CalibrationResult`, and its files ``result.json`` and
``residuals.csv``: one writer and one reader for each.

``result.json`` (lengths in mm, angles in the set's units where a parameter is listed, SI otherwise as named)::

    {"level", "status": "ok" | "warning" | "failed", "reasons": [...], "robot": {"name", "convention", "dof",
     "joints"}, "instrument": {"kind", "sigma_mm", "sigma_per_m_mm"}, "counts": {"calibration_poses", "calibration_rows", "validation_poses",
     "validation_rows", "targets"}, "set", "calibration": {"before", "after"}, "validation": null or the same
     (every row), "validation_without_flagged": null or the same without the flagged validation rows, "validation_registration": null or {"frame",
     "targets" ("same" or "refit": re-registered on the validation rows, kinematics fixed), "fitted_targets" (the
     targets measured only in the validation rows, fitted on them)}, "notes", "parameters": [{"name", "unit", "nominal", "estimate", "std", "status"}], "identifiability":
     {"rank", "n_parameters", "condition_number" (scaled, of the identifiable parameters), "tolerance",
     "unidentifiable": [{"name", "reason"}], "correlated": [{"a", "b", "rho"}], "estimated_condition_number"
     (absent before it was written: the same of the parameters estimated, those a model selection kept; the
     figure the verdict judges)}, "correlation": {"names", "matrix"}, "outliers": [{"pose", "target",
     "row", "residual_mm", "kind"}], "validation_outliers": [...], "statistics": {"sigma_hat", "dof",
     "outlier_threshold" (robust sigmas; null with --keep-outliers; absent before it was written),
     "instrument_sigma_mm" (the calibration rows' median sigma), "validation_sigma_mm" (the validation rows';
     null without them; absent before it was written), "pose_noise": null or {"within", "shared", "within_mm",
     "shared_mm", "rows", "poses", "joints_rad", "joints_deg" (absent before they were written)} (sets with several
     rows per pose, targets or samples: the error the rows of a pose share and the rest, unit weight and mm; where
     a pose's rows see several targets or orientations, the robot's joint jitter from pose to pose split off the
     shared part, 1 sigma per revolute joint, 0 when none is found; the covariance then allows for the shared
     part and the jitter)}, "solver":
     {"iterations",
     "status", "message", "cost_initial", "cost_final",
     "compiled", "before": {"iterations", "status", "cost_final"}}, "timing": {"build_s", "solve_s"},
     "provenance": {"inputs", "version", "command", "date"}, "observability": {O1..O5, D, A, E} (of the
     calibration poses, over every identifiable kinematic parameter, whatever a model selection keeps: the
     basis ``calib design`` uses), "covariance": {"names",
     "matrix"} (the estimates' covariance, SI: m, rad, rad/(N m)), "prediction": null or {"noise_sigma_mm",
     "validation_within_95", "validation_rows", "validation_predicted_rms_mm" (model and noise),
     "validation_model_sigma_rms_mm" (the model's alone), "validation_actual_rms_mm", and where validation rows
     are flagged as inconsistent measurements "consistent_rows", "consistent_within_95",
     "consistent_actual_rms_mm": the same over the others, the rows the verdict judges the uncertainty on},
     "orientation": null or
     {"calibration": {"before", "after"}, "validation": null or the same, "validation_without_flagged": absent or
     the same without the flagged validation rows} (6-DoF sets; blocks {"rms_deg",
     "mean_deg", "max_deg", "p95_deg", "n"}), "selection": null or
     {"method", "folds", "chosen", "kept", "fixed", "path": [{"k", "added", "cv_rms_mm", "cv_se_mm"}]},
     "accuracy_map": null or {"target", "edge_deg", "distance_deg", "sigma_mm", "calibration_sigma_mm",
     ["validation_distance_deg", "validation_sigma_mm"]} (the report's predicted-accuracy figure: the calibrated
     model's 1-sigma at the target, mm, against the RMS joint distance to the nearest calibration pose, deg, for
     configurations drawn over the joint limits, the calibration and the validation poses; 6 digits),
     "model_check": absent or {"q" (joint configurations, rad / m), "targets", "positions_m" (what the
     calibrated model predicts for them, measurement frame, m)} (by which ``calib predict`` tells a model.toml
     edited after the identification from the one the covariance belongs to)}

each error block ``{"rms_mm", "mean_mm", "max_mm", "p95_mm", "n"}`` over position error norms. No value is
NaN or infinite: a number that is not finite (an infinite condition number, the correlation of a parameter
without uncertainty) is written as null.

``residuals.csv``: every measured row with its position error before and after calibration, ``set,pose,target,
row,outlier`` then the errors (model minus measured) in the measurement frame ``ex_before,ey_before,ez_before,
ex_after,ey_after,ez_after`` and the measured target position in the calibrated base frame ``x_base,y_base,
z_base``, all in mm; for 6-DoF sets then the orientation errors ``angle_before_deg,angle_after_deg`` (the
rotation angle between the modelled and the measured probe orientation, degrees; ``nan`` on the rows of a file
measured without orientations, the validation file of a 6-DoF calibration say).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.inputs import (closest, json_kind, json_number, json_object, json_string, json_texts, number_text, read_json,
                          read_text)
from calib.robots.chain import CONVENTIONS, FLANGE_PARAMETERS, JOINT_PARAMETERS, LENGTH_PARAMETERS
from calib.robots.model import RobotModel
from calib.tables import csv_rows, field_count_error, numeric_column
from calib.units import ANGLE, LENGTH
from identification.parameters import BASE, LEVELS

RESIDUAL_COLUMNS = ("set", "pose", "target", "row", "outlier", "ex_before", "ey_before", "ez_before",
                    "ex_after", "ey_after", "ez_after", "x_base", "y_base", "z_base")
ANGLE_COLUMNS = ("angle_before_deg", "angle_after_deg")  # appended for 6-DoF sets
SETS = ("calibration", "validation")
ISO_LEFT_OUT = "ISO 9283 section left out of the report"  # how a note of result.json says the ISO part is missing
MAP_SERIES = ("distance_deg", "sigma_mm", "calibration_sigma_mm", "validation_distance_deg", "validation_sigma_mm")


def _summary(values) -> tuple:
    """(RMS, mean, max, 95th percentile, n) of values (n,), None for each figure when n = 0."""
    e = np.asarray(values, dtype=float)
    if e.size == 0:
        return None, None, None, None, 0
    return float(np.sqrt(np.mean(e ** 2))), float(e.mean()), float(e.max()), float(np.percentile(e, 95)), int(e.size)


@dataclass(frozen=True)
class ErrorStats:
    """Norm-RMS, mean, max, 95th percentile (mm) and count of position error norms; None fields when n = 0."""

    rms_mm: float | None
    mean_mm: float | None
    max_mm: float | None
    p95_mm: float | None
    n: int

    @classmethod
    def of(cls, err_m) -> ErrorStats:
        """Statistics of error norms (m,) given in metres."""
        return cls(*_summary(np.asarray(err_m, dtype=float) * 1e3))


@dataclass(frozen=True)
class AngleStats:
    """RMS, mean, max, 95th percentile (deg) and count of orientation errors (the rotation angle between the
    modelled and the measured probe orientation); None fields when n = 0."""

    rms_deg: float | None
    mean_deg: float | None
    max_deg: float | None
    p95_deg: float | None
    n: int

    @classmethod
    def of(cls, err_rad) -> AngleStats:
        """Statistics of rotation angles (m,) given in radians."""
        return cls(*_summary(np.degrees(np.asarray(err_rad, dtype=float))))


@dataclass(frozen=True)
class BeforeAfter:
    """Error statistics before (registration only) and after calibration."""

    before: ErrorStats | AngleStats
    after: ErrorStats | AngleStats


@dataclass(frozen=True)
class ParameterRow:
    """One parameter in the set's units: nominal (None for frames), estimate, std (None unless estimated)."""

    name: str
    unit: str
    nominal: float | None
    estimate: float
    std: float | None
    status: str  # "estimated" | "unidentifiable" | "not selected" | "fixed"


INCONSISTENT = "measurement inconsistent"  # a model-free test (calib.rigid_body) condemns the row too
MODEL_ERRS = "the model errs here"  # the model-free test finds the measurement consistent
MODEL_WORD = "the model's word only"  # no model-free test possible (one target per pose, or one tracked body's points)
FLAG_KINDS = (INCONSISTENT, MODEL_ERRS, MODEL_WORD)


@dataclass(frozen=True)
class FlaggedRow:
    """A row flagged by the outlier rule: labels, 1-based row of its file, error norm after calibration (mm),
    and what a model-free check says of it (one of ``FLAG_KINDS``)."""

    pose: str
    target: str
    row: int
    residual_mm: float
    kind: str = MODEL_WORD


@dataclass(frozen=True)
class IdentifiabilitySummary:
    """rank (parameters identifiable), n_parameters (free candidates), scaled condition number (of the
    identifiable), QR tolerance, unidentifiable (name, reason), correlated (a, b, rho) with |rho| > 0.95,
    estimated_condition_number (of the parameters estimated, those a model selection kept; None in a file
    written before it was)."""

    rank: int
    n_parameters: int
    condition_number: float
    tolerance: float
    unidentifiable: tuple[tuple[str, str], ...]
    correlated: tuple[tuple[str, str, float], ...]
    estimated_condition_number: float | None = None


@dataclass(frozen=True, eq=False)
class RowErrors:
    """Errors of every row of one file (SI): labels (n,), 1-based file rows (n,), outlier flags (n,), position
    errors model minus measured before and after (n, 3) m in the measurement frame, the measured position in
    the calibrated base frame (n, 3) m, and for 6-DoF rows the orientation errors before and after (n,) rad
    (None otherwise)."""

    pose: np.ndarray
    target: np.ndarray
    row: np.ndarray
    outlier: np.ndarray
    before: np.ndarray
    after: np.ndarray
    base: np.ndarray
    angle_before: np.ndarray | None = None
    angle_after: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pose)

    def subset(self, keep) -> RowErrors:
        pick = lambda a: None if a is None else a[keep]
        return RowErrors(*(pick(getattr(self, f)) for f in ("pose", "target", "row", "outlier", "before", "after",
                                                              "base", "angle_before", "angle_after")))


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Everything ``calib identify`` found, as written to ``result.json`` and ``residuals.csv``.

    ``model`` and ``before_model`` (the calibrated and the registration-only models) are not in those files
    (``model.toml`` holds the calibrated one): None for a result read back with :func:`read_result`.
    """

    level: str
    status: str  # "ok" | "warning" | "failed" (calib.workflows.verdict)
    reasons: tuple[str, ...]  # plain language, why the status is not ok
    robot: dict  # name, convention, dof, joints
    instrument: dict  # kind, sigma_mm, sigma_per_m_mm
    counts: dict  # calibration_poses, calibration_rows, validation_poses, validation_rows, targets
    set: str
    calibration: BeforeAfter
    validation: BeforeAfter | None  # every validation row
    notes: tuple[str, ...]
    parameters: tuple[ParameterRow, ...]
    identifiability: IdentifiabilitySummary
    correlation_names: tuple[str, ...]
    correlation: np.ndarray  # (k, k)
    outliers: tuple[FlaggedRow, ...]
    validation_outliers: tuple[FlaggedRow, ...]
    statistics: dict  # sigma_hat, dof, instrument_sigma_mm, pose_noise
    solver: dict  # iterations, status, message, cost_initial, cost_final, compiled, before {...}
    timing: dict  # build_s, solve_s
    provenance: dict  # inputs {file: sha256}, version, command, date
    observability: dict  # O1..O5, D, A, E of the calibration poses ({} at level registration)
    validation_without_flagged: BeforeAfter | None = None  # secondary: without the flagged validation rows
    covariance: dict | None = None  # {"names", "matrix"}: the estimates' covariance, SI (m, rad, rad/(N m))
    prediction: dict | None = None  # the predicted uncertainty checked on the validation rows (see identify)
    orientation: dict | None = None  # 6-DoF sets: "calibration" / "validation" -> BeforeAfter of AngleStats
    validation_registration: dict | None = None  # {"frame", "targets"}: "same" or "refit" on the validation rows
    selection: dict | None = None  # method, folds, path [{k, added, cv_rms_mm, cv_se_mm}], chosen, kept, fixed
    rows: dict = field(default_factory=dict)  # "calibration" / "validation" -> RowErrors
    accuracy_map: dict | None = None  # calib.workflows.predict.accuracy_map: the report's predicted-accuracy figure
    model_check: dict | None = None  # calib.workflows.predict.model_check: the calibrated model's predictions
    model: RobotModel | None = None
    before_model: RobotModel | None = None

    def parameter(self, name: str) -> ParameterRow:
        """The parameter row named ``name`` (KeyError if absent)."""
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def n_estimated(self) -> int:
        """The parameters the final fit estimated: the identifiable ones less those a model selection fixed."""
        return len(self.correlation_names)

    @property
    def headline(self) -> BeforeAfter:
        """The figures the verdict quotes: validation when there is one, else calibration."""
        return self.validation or self.calibration

    def to_json(self) -> dict:
        """The ``result.json`` content (see the module docstring)."""
        pair = lambda b: None if b is None else {"before": vars(b.before), "after": vars(b.after)}
        flagged = lambda rows: [{"pose": r.pose, "target": r.target, "row": r.row, "residual_mm": r.residual_mm,
                                 "kind": r.kind} for r in rows]
        ident = self.identifiability
        return {
            "level": self.level, "status": self.status, "reasons": list(self.reasons), "robot": self.robot, "instrument": self.instrument, "counts": self.counts,
            "set": self.set, "calibration": pair(self.calibration), "validation": pair(self.validation),
            "validation_without_flagged": pair(self.validation_without_flagged),
            "validation_registration": self.validation_registration,
            "covariance": self.covariance, "prediction": self.prediction,
            "orientation": None if self.orientation is None else {k: pair(v) for k, v in self.orientation.items()},
            "notes": list(self.notes),
            "parameters": [{"name": p.name, "unit": p.unit, "nominal": p.nominal, "estimate": p.estimate,
                            "std": p.std, "status": p.status} for p in self.parameters],
            "identifiability": {
                "rank": ident.rank, "n_parameters": ident.n_parameters, "condition_number": ident.condition_number,
                "tolerance": ident.tolerance,
                "unidentifiable": [{"name": n, "reason": r} for n, r in ident.unidentifiable],
                "correlated": [{"a": a, "b": b, "rho": rho} for a, b, rho in ident.correlated],
                **({} if ident.estimated_condition_number is None
                   else {"estimated_condition_number": ident.estimated_condition_number})},
            "correlation": {"names": list(self.correlation_names),
                            "matrix": np.round(self.correlation, 6).tolist()},
            "outliers": flagged(self.outliers), "validation_outliers": flagged(self.validation_outliers),
            "statistics": self.statistics, "solver": self.solver, "timing": self.timing,
            "provenance": self.provenance, "observability": self.observability, "selection": self.selection,
            "accuracy_map": None if self.accuracy_map is None else {
                k: ([float(f"{x:.6g}") for x in v] if k in MAP_SERIES else v) for k, v in self.accuracy_map.items()},
            **({} if self.model_check is None else {"model_check": self.model_check}),
        }


def finite_json(value):
    """``value`` (nested dicts, lists, numbers) with every non-finite float replaced by None."""
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def json_text(value) -> str:
    """JSON text of ``value`` with no NaN or infinity (:func:`finite_json`)."""
    return json.dumps(finite_json(value), indent=2, allow_nan=False) + "\n"


def result_json(result: CalibrationResult) -> str:
    """The text of ``result.json``."""
    return json_text(result.to_json())


def residual_values(r: RowErrors, six: bool) -> np.ndarray:
    """(n, 9 or 11) the numeric columns of residuals.csv for the rows ``r``: errors before and after and the
    base-frame position (mm), with ``six`` the angles before and after (deg)."""
    values = np.hstack([r.before, r.after, r.base]) * 1e3
    if six:
        angles = (np.full((len(r), 2), np.nan) if r.angle_after is None  # a set measured without orientations
                  else np.degrees(np.column_stack([r.angle_before, r.angle_after])))
        values = np.hstack([values, angles])
    return values


def residuals_csv(result: CalibrationResult) -> str:
    """The text of ``residuals.csv`` (see the module docstring)."""
    six = any(r.angle_after is not None for r in result.rows.values())
    lines = [",".join(RESIDUAL_COLUMNS + (ANGLE_COLUMNS if six else ()))]
    for name in SETS:
        r = result.rows.get(name)
        if r is not None:
            lines += csv_rows([np.full(len(r), name), r.pose, r.target, r.row, r.outlier.astype(int)],
                              residual_values(r, six))
    return "\n".join(lines) + "\n"


def _stats(d: dict, unit: str = "mm") -> ErrorStats | AngleStats:
    """An error block of result.json (checked: :data:`RESULT_REQUIRED`)."""
    keys = [f"{k}_{unit}" for k in ("rms", "mean", "max", "p95")]
    return (ErrorStats if unit == "mm" else AngleStats)(*(float(d[k]) for k in keys), int(d["n"]))


def _pair(d: dict | None, unit: str = "mm") -> BeforeAfter | None:
    """A {before, after} pair of error blocks of result.json (checked), None for null."""
    return None if d is None else BeforeAfter(_stats(d["before"], unit), _stats(d["after"], unit))


def _float(v, default=np.nan) -> float:
    """A number of result.json (null: ``default``, for what was not finite)."""
    return default if v is None else float(v)


def _selection(d, where: str) -> dict | None:
    """The ``selection`` block of result.json checked: its path of {k, added, cv_rms_mm, cv_se_mm} and the
    chosen step's index into it (None: no selection ran)."""
    if d is None:
        return None
    try:
        path = [{"k": int(st["k"]), "added": None if st.get("added") is None else str(st["added"]),
                 "cv_rms_mm": float(st["cv_rms_mm"]), "cv_se_mm": float(st["cv_se_mm"])} for st in d["path"]]
        chosen = int(d["chosen"])
        out = {**d, "path": path, "chosen": chosen, "folds": int(d["folds"]),
               "kept": [str(n) for n in d["kept"]], "fixed": [str(n) for n in d["fixed"]]}
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: expected {{folds, chosen, kept, fixed, path: [{{k, added, cv_rms_mm, "
                         f"cv_se_mm}}, ...]}} ({type(exc).__name__}: {exc})") from None
    if not 0 <= chosen < len(path):
        raise InputError(f"{where}: chosen {chosen} is not a step of its path (0 to {len(path) - 1})")
    return out


def _accuracy_map(d, where: str) -> dict | None:
    """The ``accuracy_map`` block of result.json checked: its target, edge (deg) and series of finite numbers,
    the distances and sigmas of a series pair of one length (None: not written, by an earlier version)."""
    if d is None:
        return None
    try:
        out = {"target": str(d["target"]), "edge_deg": float(d["edge_deg"])}
        for k in MAP_SERIES:
            if k in d:
                out[k] = np.array([float(v) for v in d[k]])
                if not np.isfinite(out[k]).all():
                    raise ValueError(f"{k}: a value that is not finite")
        for a, b in (("distance_deg", "sigma_mm"), ("validation_distance_deg", "validation_sigma_mm")):
            if (a in out or b in out) and len(out.get(a, ())) != len(out.get(b, ())):
                raise ValueError(f"{a} and {b} of different lengths")
        if "sigma_mm" not in out or "calibration_sigma_mm" not in out:
            raise KeyError("sigma_mm, calibration_sigma_mm")
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: expected {{target, edge_deg, distance_deg, sigma_mm, calibration_sigma_mm, "
                         f"[validation_distance_deg, validation_sigma_mm]}} ({type(exc).__name__}: {exc})") from None
    return out


Check = Callable[[object, str], None]  # a check of a JSON value: InputError naming ``where`` (the file and key path)


def _bounds(lo: float, hi: float, above: bool) -> str:
    """A range in words: "> 0", ">= 1", "from -1 to 1"."""
    if lo > -math.inf and hi < math.inf:
        return f" from {lo:g} to {hi:g}"
    return f" {'>' if above else '>='} {lo:g}" if lo > -math.inf else f" <= {hi:g}" if hi < math.inf else ""


def _number(lo: float = -math.inf, hi: float = math.inf, *, above: bool = False, null: bool = False) -> Check:
    """A JSON number within [lo, hi] (``above``: > lo); ``null``: or null, as identify writes a value that is
    not finite (an infinite condition number, a standard deviation not estimated)."""
    def check(v, where: str) -> None:
        json_number(v, where, null)
        if v is not None and not ((v > lo if above else v >= lo) and v <= hi):
            raise InputError(f"{where}: expected a number{_bounds(lo, hi, above)}, got {json_kind(v)}")
    return check


def _whole(lo: int = 0) -> Check:
    """A JSON whole number >= lo (a count)."""
    def check(v, where: str) -> None:
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise InputError(f"{where}: expected a whole number >= {lo}, got {json_kind(v)}")
    return check


def _choice(options) -> Check:
    """A JSON text, one of ``options``."""
    def check(v, where: str) -> None:
        if json_string(v, where) not in options:
            raise InputError(f"{where}: {v!r} is not one of {', '.join(options)}{closest(v, options)}")
    return check


def _list(item: Check, at_least: int = 0) -> Check:
    """A JSON list of at least ``at_least`` values each passing ``item``."""
    def check(v, where: str) -> None:
        if not isinstance(v, list):
            raise InputError(f"{where}: expected a list, got {json_kind(v)}")
        if len(v) < at_least:
            raise InputError(f"{where}: expected at least {at_least} {'entry' if at_least == 1 else 'entries'}, "
                             f"got an empty list")
        for i, x in enumerate(v):
            item(x, f"{where}[{i}]")
    return check


def _object(keys: dict, optional: dict | None = None, *, null: bool = False, strict: bool = False,
            top: bool = False) -> Check:
    """A JSON object with ``keys`` {key: check} each present and ``optional`` ones where present passing their
    checks; ``null``: or null; ``strict``: no other key (a key mistyped by hand would be ignored, its content
    lost without a word); ``top``: the file's own object (its keys named "file: key", not "file.key")."""
    optional = optional or {}

    def check(v, where: str) -> None:
        if v is None and null:
            return
        if not isinstance(v, dict):
            raise InputError(f"{where}: expected an object, got {json_kind(v)}")
        for key in v if strict else ():
            if key not in keys and key not in optional:
                raise InputError(f"{where}: unknown key {key!r}{closest(key, [*keys, *optional])}")
        at = f"{where}: " if top else f"{where}."
        for key, item in keys.items():
            if key not in v:
                raise InputError(f"{where}: missing key {key!r}")
            item(v[key], at + key)
        for key, item in optional.items():
            if key in v:
                item(v[key], at + key)
    return check


def _values(item: Check, null: bool = False) -> Check:
    """A JSON object whose every value passes ``item`` (free keys: file names, index names); ``null``: or null."""
    def check(v, where: str) -> None:
        for key, x in ({} if v is None and null else json_object(v, where)).items():
            item(x, f"{where}.{key}")
    return check


def _row(keys: dict, optional: dict | None = None) -> Check:
    """A JSON list of rows: objects of ``keys`` (and ``optional``) and no other key."""
    return _list(_object(keys, optional, strict=True))


PARAMETER_UNITS = {**dict.fromkeys(LENGTH, "length"), **dict.fromkeys(ANGLE, "angle"), "rad/(N m)": "compliance",
                   "m/N": "compliance"}  # the units identify writes a parameter row in: the set's, SI compliances
PARAMETER_STATUSES = ("estimated", "unidentifiable", "not selected", "fixed")  # identify's _parameter_table
_MM = _number(0)  # an error norm, a sigma that may be 0
_SIGMA = _number(0, above=True)
_ERRORS = {unit: _object({**{f"{k}_{unit}": _MM for k in ("rms", "mean", "max", "p95")}, "n": _whole()})
           for unit in ("mm", "deg")}  # an error block
_PAIR = {unit: _object({"before": check, "after": check}, null=True) for unit, check in _ERRORS.items()}
_COND = _number(1, null=True)  # a condition number; null: infinite
_CORR = _number(-1 - 1e-9, 1 + 1e-9, null=True)  # a correlation (its rounding allowed for); null: no uncertainty
_FLAGGED = _row({"pose": json_string, "target": json_string, "row": _whole(1), "residual_mm": _MM},
                {"kind": _choice(FLAG_KINDS)})
_SAME = _choice(("same", "refit"))
_PARAMETER = _object({"name": json_string, "unit": _choice(tuple(PARAMETER_UNITS)), "nominal": _number(null=True),
                      "estimate": _number(), "std": _number(0, null=True), "status": _choice(PARAMETER_STATUSES)},
                     strict=True)
_POSE_NOISE = _object({**dict.fromkeys(("within", "shared", "within_mm", "shared_mm"), _MM), "rows": _whole(),
                       "poses": _whole()}, dict.fromkeys(("joints_rad", "joints_deg"), _MM), null=True)

#: result.json: the keys a file must have with their checks (the status among them: a failed fit's file with it
#: deleted was read as a good one, sweep 12B), and those it may have (documented "absent before it was written",
#: or left out where there is nothing to say): what ``calib report`` reads, checked before it reads it (the
#: ``selection`` and ``accuracy_map`` blocks by their readers, :func:`_selection` and :func:`_accuracy_map`;
#: ``solver`` and ``model_check`` it does not read: ``calib predict`` checks the latter).
RESULT_REQUIRED = {
    "level": _choice(LEVELS), "status": _choice(("ok", "warning", "failed")),
    "robot": _object({"name": json_string, "convention": _choice(CONVENTIONS), "dof": _whole(1),
                      "joints": json_texts}),
    "instrument": _object({"kind": json_string, "sigma_mm": _SIGMA}, {"sigma_per_m_mm": _number(0)}),
    "counts": _object(dict.fromkeys(("calibration_poses", "calibration_rows", "validation_poses", "validation_rows"),
                                    _whole()), {"targets": json_texts}),
    "calibration": _PAIR["mm"],
    "parameters": _list(_PARAMETER, at_least=1),
    "identifiability": _object({"rank": _whole(), "n_parameters": _whole(), "condition_number": _COND,
                                "tolerance": _number(0),
                                "unidentifiable": _row({"name": json_string, "reason": json_string}),
                                "correlated": _row({"a": json_string, "b": json_string, "rho": _CORR})},
                               {"estimated_condition_number": _COND}),
    "correlation": _object({"names": json_texts, "matrix": _list(_list(_CORR))}),
    "outliers": _FLAGGED,
    "statistics": _object({}, {"sigma_hat": _number(0, null=True), "dof": _number(),
                               "outlier_threshold": _number(0, above=True, null=True), "instrument_sigma_mm": _SIGMA,
                               "validation_sigma_mm": _number(0, above=True, null=True), "pose_noise": _POSE_NOISE}),
    "solver": _object({}),
    "provenance": _object({"command": json_string, "version": json_string, "inputs": _values(json_string)},
                          {"date": json_string}),
}
RESULT_OPTIONAL = {
    "reasons": json_texts, "notes": json_texts, "set": json_string,
    "validation": _PAIR["mm"], "validation_without_flagged": _PAIR["mm"],
    "validation_registration": _object({"frame": _SAME, "targets": _SAME}, {"fitted_targets": json_texts},
                                       null=True),
    "covariance": _object({"names": json_texts, "matrix": _list(_list(_number(null=True)))}, null=True),
    "validation_outliers": _FLAGGED,
    "prediction": _object({**dict.fromkeys(("validation_model_sigma_rms_mm", "validation_predicted_rms_mm",
                                            "noise_sigma_mm", "validation_actual_rms_mm"), _MM),
                           "validation_within_95": _number(0, 1), "validation_rows": _whole()},
                          {"consistent_rows": _whole(), "consistent_within_95": _number(0, 1),
                           "consistent_actual_rms_mm": _MM}, null=True),
    "orientation": _object({}, dict.fromkeys(("calibration", "validation", "validation_without_flagged"),
                                             _PAIR["deg"]), null=True, strict=True),
    "timing": _object({}, dict.fromkeys(("build_s", "solve_s"), _number(0))),
    "observability": _values(_number(null=True), null=True),
    "selection": _object({}, null=True), "accuracy_map": _object({}, null=True), "model_check": _object({}, null=True),
}
RESULT_KEYS = tuple(sorted({**RESULT_REQUIRED, **RESULT_OPTIONAL}))


def _kinds(suffix: str) -> tuple[str, ...]:
    """The unit kinds of a parameter named ``*.suffix`` (a joint zero ``offset``: an angle, or a prismatic
    joint's length)."""
    if suffix == "k":
        return ("compliance",)
    if suffix == "offset":
        return ("length", "angle")
    return ("length",) if suffix in LENGTH_PARAMETERS or suffix in ("tx", "ty", "tz") else ("angle",)


def parameter_kinds(robot: dict, targets) -> dict[str, tuple[str, ...]]:
    """{name: its unit kinds} of every parameter a result.json of ``robot`` (its joints and convention) and
    ``targets`` may list: each joint's, its compliance, the flange's, the measurement-to-base frame's, and each
    target's position and rotation."""
    names = [f"{j}.{p}" for j in robot["joints"] for p in (*JOINT_PARAMETERS[robot["convention"]], "k")]
    names += [f"flange.{p}" for p in FLANGE_PARAMETERS] + list(BASE)
    names += [f"{t}.{c}" for t in targets for c in ("x", "y", "z", "rx", "ry", "rz")]
    return {n: _kinds(n.rpartition(".")[2]) for n in names}


def _row_targets(d: dict) -> list[str]:
    """The targets of result.json: counts.targets, or (a file without it) whatever the parameter rows name that
    is not a joint, the flange or the frame."""
    if "targets" in d["counts"]:
        return d["counts"]["targets"]
    named = dict.fromkeys(p["name"].rpartition(".")[0] for p in d["parameters"])
    return [t for t in named if t not in (*d["robot"]["joints"], "flange", "base")]


def _check_robot(d: dict, path: str) -> None:
    """robot.joints, one name per joint (dof), each once."""
    robot = d["robot"]
    if len(robot["joints"]) != robot["dof"] or len(set(robot["joints"])) != robot["dof"]:
        raise InputError(f"{path}: robot.joints: {len(robot['joints'])} names ({len(set(robot['joints']))} "
                         f"different) for {robot['dof']} joints (robot.dof)")


def _check_parameters(d: dict, path: str) -> None:
    """Each parameter row named once, a parameter of the robot, in a unit of its kind."""
    robot, targets = d["robot"], _row_targets(d)
    kinds = parameter_kinds(robot, targets)
    first = {}
    for i, p in enumerate(d["parameters"]):
        where, name = f"{path}: parameters[{i}]", p["name"]
        if name in first:
            raise InputError(f"{where}.name: {name!r} is the name of parameters[{first[name]}] too")
        first[name] = i
        if name not in kinds:
            raise InputError(f"{where}.name: {name!r} is not a parameter of robot {robot['name']} (joints "
                             f"{', '.join(robot['joints'])}; targets {', '.join(targets)}){closest(name, kinds)}")
        if PARAMETER_UNITS[p["unit"]] not in kinds[name]:
            raise InputError(f"{where}.unit: {p['unit']!r} is not a unit of {name} (a {' or '.join(kinds[name])})")


ZERO_PARAMETERS = ("theta", "d", "offset")  # a joint's zero (the offsets level's parameters): DH angle, slide, URDF


def _frees(level: str, suffix: str) -> bool:
    """Whether ``level`` frees a joint's parameter ``*.suffix`` (:func:`identification.parameters.free_mask`,
    read from the name: a joint zero at the offsets level, any at geometric, compliances at compliance)."""
    rank = LEVELS.index(level)
    return rank >= 3 if suffix == "k" else rank >= 2 or (rank == 1 and suffix in ZERO_PARAMETERS)


def _check_level(d: dict, path: str) -> None:
    """The level is the fit's: every joint parameter estimated is one it frees, and compliance rows are there
    at the compliance level, and at it alone."""
    level, joints = d["level"], set(d["robot"]["joints"]) | {"flange"}
    compliance = [i for i, p in enumerate(d["parameters"]) if p["name"].endswith(".k")]
    if (level == "compliance") != bool(compliance):
        raise InputError(f"{path}: level: {level!r}, but parameters has " + (
            "no compliance row" if not compliance else f"compliance rows (parameters[{compliance[0]}])"))
    for i, p in enumerate(d["parameters"]):
        joint, _, suffix = p["name"].rpartition(".")
        if joint in joints and p["status"] == "estimated" and (joint == "flange" or not _frees(level, suffix)):
            raise InputError(f"{path}: level: {level!r}, but parameters[{i}] {p['name']} is estimated, which that "
                             f"level holds")


def _check_matrices(d: dict, path: str) -> None:
    """correlation (and covariance): a matrix n x n for its n names, the parameters estimated, each once."""
    estimated = {p["name"]: i for i, p in enumerate(d["parameters"]) if p["status"] == "estimated"}
    for key in ("correlation", "covariance"):
        block = d.get(key)
        if block is None:
            continue
        names, matrix, where = block["names"], block["matrix"], f"{path}: {key}"
        if len(matrix) != len(names):
            raise InputError(f"{where}.matrix: {len(matrix)} rows for its {len(names)} names")
        for i, row in enumerate(matrix):
            if len(row) != len(names):
                raise InputError(f"{where}.matrix[{i}]: {len(row)} values for its {len(names)} names")
        for i, name in enumerate(names):
            if name not in estimated or name in names[:i]:
                raise InputError(f"{where}.names[{i}]: {name!r} is " + (
                    "there twice" if name in names[:i] else "not a parameter estimated (in parameters)"))
        if missing := [n for n in estimated if n not in names]:
            raise InputError(f"{where}.names: no {missing[0]!r}, estimated (parameters[{estimated[missing[0]]}])")


def _check_references(d: dict, path: str) -> None:
    """The parameters identifiability names are parameter rows; its rank at most its candidates."""
    ident, names = d["identifiability"], {p["name"] for p in d["parameters"]}
    if ident["rank"] > ident["n_parameters"]:
        raise InputError(f"{path}: identifiability.rank: {ident['rank']}, more than its n_parameters "
                         f"{ident['n_parameters']}")
    refs = [(f"unidentifiable[{i}].name", u["name"]) for i, u in enumerate(ident["unidentifiable"])]
    refs += [(f"correlated[{i}].{k}", c[k]) for i, c in enumerate(ident["correlated"]) for k in ("a", "b")]
    for where, name in refs:
        if name not in names:
            raise InputError(f"{path}: identifiability.{where}: {name!r} is not a parameter (in parameters)")


def _check_sets_counted(d: dict, path: str) -> None:
    """The error figures of the calibration and validation rows present where counts has such rows (sweep 22B:
    a calibration section deleted dropped its lines unsaid)."""
    for name in SETS:
        if d.get(name) is None and d["counts"][f"{name}_rows"] > 0:
            raise InputError(f"{path}: {name}: missing, while counts has {d['counts'][f'{name}_rows']} {name} rows")


#: What the parts of result.json must say of each other, checked in turn once each part is of its kind.
RESULT_AGREEMENTS = (_check_robot, _check_parameters, _check_level, _check_matrices, _check_references,
                     _check_sets_counted)


def check_result_json(d, path: str = "result.json") -> None:
    """InputError unless ``d`` is result.json content as calib identify writes it: no key it does not write,
    every key it must have, each value of its type and range (:data:`RESULT_REQUIRED`,
    :data:`RESULT_OPTIONAL`), the parts agreeing (:data:`RESULT_AGREEMENTS`); the message names ``path``, the
    key path and the problem."""
    if not isinstance(d, dict):
        raise InputError(f"{path}: not a result.json written by calib identify (expected an object)")
    _object(RESULT_REQUIRED, RESULT_OPTIONAL, strict=True, top=True)(d, path)
    for agree in RESULT_AGREEMENTS:
        agree(d, path)


def result_from_json(d: dict, path: str = "result.json") -> CalibrationResult:
    """A :class:`CalibrationResult` from ``result.json`` content (rows empty, models None), checked first
    (:func:`check_result_json`)."""
    check_result_json(d, path)
    try:
        ident = d["identifiability"]
        corr = d["correlation"]
        flagged = lambda rows: tuple(FlaggedRow(str(r["pose"]), str(r["target"]), int(r["row"]),
                                                float(r["residual_mm"]), str(r.get("kind", MODEL_WORD)))
                                     for r in rows)
        return CalibrationResult(
            level=str(d["level"]), status=d["status"], reasons=tuple(map(str, d.get("reasons", []))), robot=dict(d["robot"]), instrument=dict(d["instrument"]),
            counts=dict(d["counts"]), set=str(d.get("set", "")),
            calibration=_pair(d["calibration"]), validation=_pair(d.get("validation")),
            validation_without_flagged=_pair(d.get("validation_without_flagged")),
            validation_registration=d.get("validation_registration"),
            covariance=d.get("covariance"), prediction=d.get("prediction"),
            orientation=None if d.get("orientation") is None else {
                k: _pair(v, "deg") for k, v in d["orientation"].items() if v is not None},
            notes=tuple(map(str, d.get("notes", []))),
            parameters=tuple(ParameterRow(str(p["name"]), str(p["unit"]), p["nominal"], float(p["estimate"]),
                                          p["std"], str(p["status"])) for p in d["parameters"]),
            identifiability=IdentifiabilitySummary(
                int(ident["rank"]), int(ident["n_parameters"]), _float(ident["condition_number"], np.inf),
                float(ident["tolerance"]), tuple((str(u["name"]), str(u["reason"])) for u in ident["unidentifiable"]),
                tuple((str(c["a"]), str(c["b"]), float(c["rho"])) for c in ident["correlated"]),
                None if "estimated_condition_number" not in ident else _float(ident["estimated_condition_number"],
                                                                                np.inf)),
            correlation_names=tuple(map(str, corr["names"])),
            correlation=np.array([[_float(v) for v in row] for row in corr["matrix"]], dtype=float).reshape(
                len(corr["names"]), len(corr["names"])),
            outliers=flagged(d["outliers"]), validation_outliers=flagged(d.get("validation_outliers", [])),
            statistics=dict(d["statistics"]), solver=dict(d["solver"]), timing=dict(d.get("timing", {})),
            provenance=dict(d["provenance"]), observability=dict(d.get("observability") or {}),
            selection=_selection(d.get("selection"), f"{path}: selection"),
            accuracy_map=_accuracy_map(d.get("accuracy_map"), f"{path}: accuracy_map"),
            model_check=d.get("model_check"))
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"{path}: not a result.json written by calib identify ({type(exc).__name__}: {exc})") from None


def read_residuals(path: Path) -> dict[str, RowErrors]:
    """``residuals.csv`` -> "calibration" / "validation" -> :class:`RowErrors` (SI); a value that is not a number
    (or, in the angle columns, ``nan``) or an outlier flag not 0 or 1 is an error naming its row and column."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing file (written by calib identify)")
    try:
        table = list(csv.reader(io.StringIO(read_text(path, "residuals.csv"), newline="")))
    except csv.Error as exc:
        raise InputError(f"{path}: not a residuals.csv written by calib identify ({exc})") from None
    header, rows = (table[0], [r for r in table[1:] if r]) if table else ([], [])  # blank lines skipped
    if not rows or set(RESIDUAL_COLUMNS) - set(header):
        raise InputError(f"{path}: not a residuals.csv written by calib identify (columns "
                         f"{', '.join(RESIDUAL_COLUMNS)})")
    if (bad := next((i for i, r in enumerate(rows) if len(r) != len(header)), None)) is not None:
        raise InputError(field_count_error(path, bad + 2, len(rows[bad]), len(header)))
    text = lambda name: np.array([r[header.index(name)] for r in rows], dtype=object)  # noqa: E731
    sets = text("set")
    unknown = sorted(set(sets) - set(SETS))
    if unknown:
        raise InputError(f"{path}: set {unknown[0]!r} is not one of {', '.join(SETS)}")
    flag = text("outlier")
    bad = np.flatnonzero((flag != "0") & (flag != "1"))
    if len(bad):
        raise InputError(f"{path}: row {bad[0] + 2}, column 'outlier': expected 0 or 1, got {flag[bad[0]]!r}")
    mm = lambda *names: np.column_stack([numeric_column(path, header, rows, n) for n in names]) * 1e-3  # noqa: E731
    before, after = mm("ex_before", "ey_before", "ez_before"), mm("ex_after", "ey_after", "ez_after")
    base, row = mm("x_base", "y_base", "z_base"), numeric_column(path, header, rows, "row")
    if np.any(row != np.round(row)):
        k = int(np.flatnonzero(row != np.round(row))[0])
        raise InputError(f"{path}: row {k + 2}, column 'row': expected a whole number, got {rows[k][header.index('row')]!r}")
    angles = {n: _angle_column(path, header, rows, n) for n in ANGLE_COLUMNS if n in header}
    pose, target = text("pose").astype(str), text("target").astype(str)
    out = {}
    for name in SETS:
        mine = sets == name
        if not mine.any():
            continue
        # a set measured without orientations has nan in the angle columns
        ang = [None if n not in angles or np.isnan(angles[n][mine]).all() else angles[n][mine] for n in ANGLE_COLUMNS]
        out[name] = RowErrors(pose[mine], target[mine], row[mine].astype(int), flag[mine] == "1", before[mine],
                              after[mine], base[mine], *ang)
    return out


def _angle_column(path: Path, header: list[str], rows: list[list[str]], name: str) -> np.ndarray:
    """An angle column (deg in the file) in rad; ``nan`` where the row's file had no orientations."""
    k = header.index(name)
    return np.radians([np.nan if r[k] == "nan" else number_text(r[k], f"{path}: row {i + 2}, column {name!r}")
                       for i, r in enumerate(rows)])


def check_rows_agree(result: CalibrationResult, rows: dict[str, RowErrors], where: str) -> None:
    """InputError unless the error figures of result.json are those of the residuals.csv rows (each pair over
    the rows result.json counts: validation every row, calibration the rows not flagged; to the files'
    rounding): the two files must be of one identification, unedited."""
    for name, pair in (("calibration", result.calibration), ("validation", result.validation)):
        r = rows.get(name)
        if r is None or pair is None:
            continue
        kept = np.ones(len(r), bool) if name == "validation" else ~r.outlier
        for side, stats, e in (("before", pair.before, r.before), ("after", pair.after, r.after)):
            if name == "calibration" and side == "before" and stats.n != kept.sum():
                continue  # written before both sides were over the same rows: the before side is not checkable
            got = ErrorStats.of(np.linalg.norm(e[kept], axis=1))
            if got.n != stats.n:
                raise InputError(f"{where}: its {name} rows give {side} figures over {got.n} rows, result.json over "
                                 f"{stats.n}: the two files are not of one identification (or one was edited)")
            for figure in ("rms_mm", "mean_mm", "p95_mm", "max_mm") if stats.n else ():  # sweep 22B: max edited
                a, b = getattr(got, figure), getattr(stats, figure)
                if not isinstance(b, (int, float)) or abs(a - b) > 1e-5 + 1e-4 * abs(a):
                    raise InputError(f"{where}: its {name} rows give {side} {figure[:-3]} {a:.6g} mm over {got.n} "
                                     f"rows, result.json {b!r}: the two files are not of one identification (or one "
                                     f"was edited)")


def read_result(folder) -> CalibrationResult:
    """The result of an identification folder: ``result.json`` and ``residuals.csv``."""
    folder = Path(folder)
    path = folder / "result.json"
    if not path.is_file():
        raise InputError(f"{path}: missing file (run calib identify first)")
    result = result_from_json(read_json(path, "result.json"), str(path))
    rows = read_residuals(folder / "residuals.csv")
    for name in SETS:
        n, key = len(rows[name]) if name in rows else 0, f"{name}_rows"
        if key in result.counts and n != result.counts[key]:
            raise InputError(f"{folder / 'residuals.csv'}: {n} {name} rows, result.json counts "
                             f"{result.counts[key]}: the two files are not of one identification")
    check_rows_agree(result, rows, str(folder / "residuals.csv"))
    return replace(result, rows=rows)


