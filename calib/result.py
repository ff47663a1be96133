"""The outcome of an identification, :class:`CalibrationResult`, and its files ``result.json`` and
``residuals.csv``: one writer and one reader for each.

``result.json`` (lengths in mm, angles in the set's units where a parameter is listed, SI otherwise as named)::

    {"level", "status": "ok" | "warning" | "failed", "reasons": [...], "robot": {"name", "convention", "dof",
     "joints"}, "instrument": {"kind", "sigma_mm", "sigma_per_m_mm"}, "counts": {"calibration_poses", "calibration_rows", "validation_poses",
     "validation_rows", "targets"}, "set", "calibration": {"before", "after"}, "validation": null or the same,
     "notes", "parameters": [{"name", "unit", "nominal", "estimate", "std", "status"}], "identifiability":
     {"rank", "n_parameters", "condition_number", "tolerance", "unidentifiable": [{"name", "reason"}],
     "correlated": [{"a", "b", "rho"}]}, "correlation": {"names", "matrix"}, "outliers": [{"pose", "target",
     "row", "residual_mm"}], "validation_outliers": [...], "statistics": {"sigma_hat", "dof",
     "instrument_sigma_mm"}, "solver": {"iterations", "status", "message", "cost_initial", "cost_final",
     "compiled", "before": {"iterations", "status", "cost_final"}}, "timing": {"build_s", "solve_s"},
     "provenance": {"inputs", "version", "command", "date"}, "observability": {...}}

each error block ``{"rms_mm", "mean_mm", "max_mm", "p95_mm", "n"}`` over position error norms. No value is
NaN or infinite: a number that is not finite (an infinite condition number, the correlation of a parameter
without uncertainty) is written as null.

``residuals.csv``: every measured row with its position error before and after calibration, ``set,pose,target,
row,outlier`` then the errors (model minus measured) in the measurement frame ``ex_before,ey_before,ez_before,
ex_after,ey_after,ez_after`` and the measured target position in the calibrated base frame ``x_base,y_base,
z_base``, all in mm.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.inputs import read_text
from calib.robots.model import RobotModel

RESIDUAL_COLUMNS = ("set", "pose", "target", "row", "outlier", "ex_before", "ey_before", "ez_before",
                    "ex_after", "ey_after", "ez_after", "x_base", "y_base", "z_base")
SETS = ("calibration", "validation")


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
        e = np.asarray(err_m, dtype=float) * 1e3
        if e.size == 0:
            return cls(None, None, None, None, 0)
        return cls(float(np.sqrt(np.mean(e ** 2))), float(e.mean()), float(e.max()), float(np.percentile(e, 95)),
                   int(e.size))


@dataclass(frozen=True)
class BeforeAfter:
    """Error statistics before (registration only) and after calibration."""

    before: ErrorStats
    after: ErrorStats


@dataclass(frozen=True)
class ParameterRow:
    """One parameter in the set's units: nominal (None for frames), estimate, std (None unless estimated)."""

    name: str
    unit: str
    nominal: float | None
    estimate: float
    std: float | None
    status: str  # "estimated" | "unidentifiable" | "fixed"


@dataclass(frozen=True)
class FlaggedRow:
    """A row flagged by the outlier rule: labels, 1-based row of its file, error norm (mm)."""

    pose: str
    target: str
    row: int
    residual_mm: float


@dataclass(frozen=True)
class IdentifiabilitySummary:
    """rank (parameters estimated), n_parameters (free candidates), scaled condition number, QR tolerance,
    unidentifiable (name, reason), correlated (a, b, rho) with |rho| > 0.95."""

    rank: int
    n_parameters: int
    condition_number: float
    tolerance: float
    unidentifiable: tuple[tuple[str, str], ...]
    correlated: tuple[tuple[str, str, float], ...]


@dataclass(frozen=True, eq=False)
class RowErrors:
    """Position errors of every row of one file (SI, m): labels (n,), 1-based file rows (n,), outlier flags (n,),
    errors model minus measured before and after (n, 3) in the measurement frame, and the measured position
    in the calibrated base frame (n, 3)."""

    pose: np.ndarray
    target: np.ndarray
    row: np.ndarray
    outlier: np.ndarray
    before: np.ndarray
    after: np.ndarray
    base: np.ndarray

    def __len__(self) -> int:
        return len(self.pose)

    def subset(self, keep) -> RowErrors:
        return RowErrors(*(getattr(self, f)[keep] for f in ("pose", "target", "row", "outlier", "before", "after",
                                                              "base")))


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
    validation: BeforeAfter | None
    notes: tuple[str, ...]
    parameters: tuple[ParameterRow, ...]
    identifiability: IdentifiabilitySummary
    correlation_names: tuple[str, ...]
    correlation: np.ndarray  # (k, k)
    outliers: tuple[FlaggedRow, ...]
    validation_outliers: tuple[FlaggedRow, ...]
    statistics: dict  # sigma_hat, dof, instrument_sigma_mm
    solver: dict  # iterations, status, message, cost_initial, cost_final, compiled, before {...}
    timing: dict  # build_s, solve_s
    provenance: dict  # inputs {file: sha256}, version, command, date
    observability: dict  # O1..O5, D, A, E of the calibration poses ({} at level registration)
    rows: dict = field(default_factory=dict)  # "calibration" / "validation" -> RowErrors
    model: RobotModel | None = None
    before_model: RobotModel | None = None

    def parameter(self, name: str) -> ParameterRow:
        """The parameter row named ``name`` (KeyError if absent)."""
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def headline(self) -> BeforeAfter:
        """The figures the verdict quotes: validation when there is one, else calibration."""
        return self.validation or self.calibration

    def to_json(self) -> dict:
        """The ``result.json`` content (see the module docstring)."""
        stats = lambda s: {"rms_mm": s.rms_mm, "mean_mm": s.mean_mm, "max_mm": s.max_mm, "p95_mm": s.p95_mm,
                           "n": s.n}
        pair = lambda b: None if b is None else {"before": stats(b.before), "after": stats(b.after)}
        flagged = lambda rows: [{"pose": r.pose, "target": r.target, "row": r.row, "residual_mm": r.residual_mm}
                                for r in rows]
        ident = self.identifiability
        return {
            "level": self.level, "status": self.status, "reasons": list(self.reasons), "robot": self.robot, "instrument": self.instrument, "counts": self.counts,
            "set": self.set, "calibration": pair(self.calibration), "validation": pair(self.validation),
            "notes": list(self.notes),
            "parameters": [{"name": p.name, "unit": p.unit, "nominal": p.nominal, "estimate": p.estimate,
                            "std": p.std, "status": p.status} for p in self.parameters],
            "identifiability": {
                "rank": ident.rank, "n_parameters": ident.n_parameters, "condition_number": ident.condition_number,
                "tolerance": ident.tolerance,
                "unidentifiable": [{"name": n, "reason": r} for n, r in ident.unidentifiable],
                "correlated": [{"a": a, "b": b, "rho": rho} for a, b, rho in ident.correlated]},
            "correlation": {"names": list(self.correlation_names),
                            "matrix": np.round(self.correlation, 6).tolist()},
            "outliers": flagged(self.outliers), "validation_outliers": flagged(self.validation_outliers),
            "statistics": self.statistics, "solver": self.solver, "timing": self.timing,
            "provenance": self.provenance, "observability": self.observability,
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


def residuals_csv(result: CalibrationResult) -> str:
    """The text of ``residuals.csv`` (see the module docstring)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RESIDUAL_COLUMNS)
    for name in SETS:
        r = result.rows.get(name)
        if r is None:
            continue
        values = np.hstack([r.before, r.after, r.base]) * 1e3
        for i in range(len(r)):
            w.writerow([name, r.pose[i], r.target[i], int(r.row[i]), int(r.outlier[i])]
                       + [f"{v:.6f}" for v in values[i]])
    return buf.getvalue()


def _stats(d, where: str) -> ErrorStats:
    try:
        return ErrorStats(d["rms_mm"], d["mean_mm"], d["max_mm"], d["p95_mm"], int(d["n"]))
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: expected {{rms_mm, mean_mm, max_mm, p95_mm, n}}") from None


def _pair(d, where: str) -> BeforeAfter | None:
    if d is None:
        return None
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected {{before, after}}")
    return BeforeAfter(_stats(d.get("before"), f"{where}.before"), _stats(d.get("after"), f"{where}.after"))


def _float(v, default=np.nan) -> float:
    """A number of result.json (null: ``default``, for what was not finite)."""
    return default if v is None else float(v)


def result_from_json(d: dict, path: str = "result.json") -> CalibrationResult:
    """A :class:`CalibrationResult` from ``result.json`` content (rows empty, models None)."""
    if not isinstance(d, dict):
        raise InputError(f"{path}: not a result.json written by calib identify (expected an object)")
    try:
        ident = d["identifiability"]
        corr = d["correlation"]
        flagged = lambda rows: tuple(FlaggedRow(str(r["pose"]), str(r["target"]), int(r["row"]),
                                                float(r["residual_mm"])) for r in rows)
        status = d.get("status", "ok")
        if status not in ("ok", "warning", "failed"):
            raise InputError(f"{path}: status {status!r} is not ok, warning or failed")
        return CalibrationResult(
            level=str(d["level"]), status=status, reasons=tuple(map(str, d.get("reasons", []))), robot=dict(d["robot"]), instrument=dict(d["instrument"]),
            counts=dict(d["counts"]), set=str(d.get("set", "")),
            calibration=_pair(d["calibration"], f"{path}: calibration"),
            validation=_pair(d.get("validation"), f"{path}: validation"),
            notes=tuple(map(str, d.get("notes", []))),
            parameters=tuple(ParameterRow(str(p["name"]), str(p["unit"]), p["nominal"], float(p["estimate"]),
                                          p["std"], str(p["status"])) for p in d["parameters"]),
            identifiability=IdentifiabilitySummary(
                int(ident["rank"]), int(ident["n_parameters"]), _float(ident["condition_number"], np.inf),
                float(ident["tolerance"]), tuple((str(u["name"]), str(u["reason"])) for u in ident["unidentifiable"]),
                tuple((str(c["a"]), str(c["b"]), float(c["rho"])) for c in ident["correlated"])),
            correlation_names=tuple(map(str, corr["names"])),
            correlation=np.array([[_float(v) for v in row] for row in corr["matrix"]], dtype=float).reshape(
                len(corr["names"]), len(corr["names"])),
            outliers=flagged(d["outliers"]), validation_outliers=flagged(d.get("validation_outliers", [])),
            statistics=dict(d["statistics"]), solver=dict(d["solver"]), timing=dict(d.get("timing", {})),
            provenance=dict(d["provenance"]), observability=dict(d.get("observability") or {}))
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"{path}: not a result.json written by calib identify ({type(exc).__name__}: {exc})") from None


def read_residuals(path: Path) -> dict[str, RowErrors]:
    """``residuals.csv`` -> "calibration" / "validation" -> :class:`RowErrors` (SI)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing file (written by calib identify)")
    try:
        rows = list(csv.DictReader(io.StringIO(read_text(path, "residuals.csv"), newline="")))
    except csv.Error as exc:
        raise InputError(f"{path}: not a residuals.csv written by calib identify ({exc})") from None
    if not rows or set(RESIDUAL_COLUMNS) - set(rows[0]) or any(None in r.values() for r in rows):
        raise InputError(f"{path}: not a residuals.csv written by calib identify (columns "
                         f"{', '.join(RESIDUAL_COLUMNS)})")
    out = {}
    for name in SETS:
        part = [r for r in rows if r["set"] == name]
        if not part:
            continue
        try:
            col = lambda *names: np.array([[float(r[n]) for n in names] for r in part]) * 1e-3
            out[name] = RowErrors(np.array([r["pose"] for r in part]), np.array([r["target"] for r in part]),
                                  np.array([int(r["row"]) for r in part]), np.array([r["outlier"] == "1" for r in part]),
                                  col("ex_before", "ey_before", "ez_before"), col("ex_after", "ey_after", "ez_after"),
                                  col("x_base", "y_base", "z_base"))
        except (TypeError, ValueError) as exc:
            raise InputError(f"{path}: a {name} row is not a residuals.csv row ({exc})") from None
    return out


def read_result(folder) -> CalibrationResult:
    """The result of an identification folder: ``result.json`` and ``residuals.csv``."""
    folder = Path(folder)
    path = folder / "result.json"
    if not path.is_file():
        raise InputError(f"{path}: missing file (run calib identify first)")
    try:
        d = json.loads(read_text(path, "result.json"))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None
    return replace(result_from_json(d, str(path)), rows=read_residuals(folder / "residuals.csv"))
