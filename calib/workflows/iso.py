"""``calib iso``: the ISO 9283 characteristics of a set's recordings, measured, predicted with a calibrated
model, and of a re-run with compensated commands (the ``iso.json`` content of :mod:`calib.iso.tables`).
"""

from __future__ import annotations

from pathlib import Path

from calib.errors import CalibError
from calib.iso.recordings import ISO_DIR, load_iso
from calib.iso.tables import evaluate
from calib.result import ISO_LEFT_OUT
from calib.robots.model import RobotModel
from calib.virtual_cell import COMPENSATED


def iso_results(set_dir, recordings: str = ISO_DIR, model: RobotModel | None = None,
                model_label: str | None = None) -> dict:
    """The iso.json content of ``SET/recordings``; with ``model``, also the characteristics it predicts after
    calibration ("after"). InputError for a problem in the recordings."""
    return evaluate(load_iso(set_dir, recordings), model=model, model_label=model_label)


def identification_iso(set_dir, model: RobotModel) -> tuple[dict | None, str | None]:
    """(iso.json content, warning) for ``calib identify``: the set's ISO recordings measured (iso/), predicted
    with the calibrated model ("after", when the recordings have joint columns) and the measured re-run with
    compensated commands ("compensated", from iso_compensated/) when present. (None, None) without
    recordings; (None, why) when they cannot be scored: the identification is reported without them."""
    set_dir = Path(set_dir)
    if not (set_dir / ISO_DIR).is_dir():
        return None, None
    warning = None
    try:
        iso = load_iso(set_dir)
        with_joints = iso.poses is not None and iso.poses.q is not None
        try:
            results = evaluate(iso, model=model if with_joints else None, model_label="calibrated model")
        except CalibError as exc:  # the calibrated model cannot predict them (a failed fit): measured only
            results, warning = evaluate(iso), f"ISO 9283 predicted after calibration left out: {exc}"
        if (set_dir / COMPENSATED).is_dir():
            results["compensated"] = evaluate(load_iso(set_dir, COMPENSATED))
    except CalibError as exc:
        return None, f"{ISO_LEFT_OUT}: {exc}"
    return results, warning
