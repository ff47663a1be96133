"""calib: robot kinematic calibration with a laser tracker.

The public API (everything else is internal and may change):

- :func:`load_set`, :func:`load_model`: a measurement set folder, a robot model (built-in name or file);
- :func:`predict`: target positions a model predicts for joint values (measurement frame);
- :func:`identify`: calibrate a set, before (registration only) and after, -> :class:`CalibrationResult`;
- :func:`read_result`: the result of an identification folder written by ``calib identify``;
- :func:`iso_characteristics`: ISO 9283 / GB/T 12642 characteristics of a set's recordings (``iso.json``);
- :func:`design`: measurement poses chosen for observability;
- :func:`simulate`: a virtual cell's measurement set (a true robot with known errors, a tracker's noise).

Units: files and reports use the units they declare (mm and degrees usual); every array in the API is SI
(metres, radians), every ``*_mm`` figure is in millimetres.

Example::

    import calib
    result = calib.identify(calib.load_set("data/aubo_i5"))
    print(result.validation.after.rms_mm)
"""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["CalibrationResult", "design", "identify", "iso_characteristics", "load_model", "load_set", "predict",
           "read_result", "simulate"]


def load_set(path):
    """The measurement set in folder ``path`` (cell.toml, poses.csv, [validation.csv], [iso/]), validated and
    in SI: a :class:`calib.measurements.MeasurementSet`. InputError naming file, row and key otherwise."""
    from calib.measurements import load_set as _load

    return _load(path)


def load_model(spec):
    """A robot model by built-in name (``aubo_i5``, ``ur5``, ``abb_irb120``, ...) or path (.toml model file):
    a :class:`calib.robots.model.RobotModel` (SI values)."""
    from calib.robots.model_file import load_model as _load

    return _load(spec)


def predict(model, q, targets):
    """(n, 3) positions (m) of the targets ``targets`` (n names, or one name for every row) at joint values
    ``q`` (n, dof) (rad / m) as the instrument sees them: in the measurement frame when ``model`` (a
    RobotModel, a name or a path) has ``measurement_to_base``, else in the robot base frame; with the
    model's joint compliances."""
    import numpy as np

    from calib.errors import InputError
    from calib.robots.predict import predict_positions
    from calib.tables import outside_limits

    if not hasattr(model, "chain"):
        model = load_model(model)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    dof = model.chain.dof
    if q.ndim != 2 or q.shape[1] != dof:
        raise InputError(f"q: shape {q.shape}, expected (n, {dof}) joint values of {model.chain.name}")
    if not np.isfinite(q).all():
        raise InputError(f"q: row {int(np.flatnonzero(~np.isfinite(q).all(axis=1))[0])} holds a value that is not "
                         f"finite")
    if (bad := outside_limits(q, model.chain)) is not None:  # the model says nothing beyond its limits
        raise InputError(f"q: row {bad[0]}, joint {model.chain.joints[bad[1]].name}: {q[bad]:.6g} (rad / m) is "
                         f"outside its limits")
    names = [targets] * len(q) if isinstance(targets, str) else list(targets)
    if len(names) != len(q):
        raise InputError(f"targets: {len(names)} names for {len(q)} rows of q (one name per row, or one for all)")
    return predict_positions(model, q, names)


def identify(mset, level: str = "geometric", *, select: str = "auto", keep_outliers: bool = False,
             outlier_threshold: float = 5.0, verbose: bool = False):
    """Calibrate a measurement set (a loaded set or its folder) at ``level`` ("registration", "offsets",
    "geometric", "compliance"): the registration-only fit of the nominal model (before), then the level's fit
    with identifiability analysis, model selection (``select="auto"``: the kinematic parameters whose set predicts
    held-out poses best, at the geometric and compliance levels; ``"none"``: every identifiable one), outlier
    rounds (rows beyond ``outlier_threshold`` robust sigmas, unless ``keep_outliers``) and statistics. Returns a :class:`CalibrationResult` (errors in mm, the calibrated
    model in ``.model``)."""
    from calib.measurements import MeasurementSet
    from calib.workflows.identify import calibrate

    if not isinstance(mset, MeasurementSet):
        mset = load_set(mset)
    return calibrate(mset, level=level, keep_outliers=keep_outliers, outlier_threshold=outlier_threshold,
                     verbose=verbose, select=select)


def read_result(folder):
    """The :class:`CalibrationResult` of an identification folder (result.json, residuals.csv; or the path of
    its result.json), with the calibrated model of ``model.toml`` beside them in ``.model`` (None without one;
    ``.before_model`` is None)."""
    from dataclasses import replace
    from pathlib import Path

    from calib.result import read_result as _read

    folder = Path(folder)
    folder = folder.parent if folder.name == "result.json" and folder.is_file() else folder
    result = _read(folder)
    return replace(result, model=load_model(folder / "model.toml")) if (folder / "model.toml").is_file() else result


def iso_characteristics(set_path, model=None, recordings: str = "iso") -> dict:
    """ISO 9283 characteristics of ``SET/recordings`` (mm, deg; laid out as ``iso.json``: "pose", "distance",
    "path", "stabilization" tables with an "Avg" row); with a calibrated ``model`` (a RobotModel, a name or a
    path), also those it predicts after calibration ("after")."""
    from calib.workflows.iso import iso_results

    label = None if model is None or not isinstance(model, str) else model
    if isinstance(model, str):
        model = load_model(model)
    return iso_results(set_path, recordings, model, label)


def design(source, n: int, criterion: str = "D", method: str = "exchange", **options):
    """``n`` measurement poses for ``source`` (a model name or file, or a measurement set folder), chosen to
    maximise ``criterion`` (O1..O5, D, A, E, I) by ``method`` (greedy, exchange, relaxation, random); options
    as :func:`calib.workflows.design.design`. Returns a :class:`calib.workflows.design.Design`: the poses
    ``.q`` (n, dof) rad / m and the design.json content ``.result``."""
    from calib.workflows.design import design as _design

    return _design(str(source), n, criterion=criterion, method=method, **options)


def simulate(model: str, out, poses: int = 100, validation: int = 50, seed: int = 0, preset: str = "default",
             **options):
    """Write a virtual measurement set into folder ``out``: ``poses`` calibration and ``validation``
    validation poses of a true robot drawn around ``model`` (built-in name or file) with the error sizes of
    ``preset``, seen through a laser tracker's noise (seeded; byte-identical files for a seed). options:
    ``compliance``, ``iso``, ``iso_controller``, ``force`` (:func:`calib.virtual_cell.simulate_set`). Returns
    the :class:`calib.virtual_cell.VirtualCell` (the truth)."""
    from pathlib import Path

    from calib.virtual_cell import simulate_set

    return simulate_set(model, Path(out), poses, validation, seed, preset=preset, **options)


def __getattr__(name: str):
    if name == "CalibrationResult":
        from calib.result import CalibrationResult

        return CalibrationResult
    raise AttributeError(f"module 'calib' has no attribute {name!r}")
