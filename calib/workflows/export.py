"""``calib export``: a (calibrated) model as a URDF (:func:`calib.robots.urdf.model_to_urdf`), as its parameter
table and as a table of changes from a nominal model (:mod:`calib.robots.tables`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.fileio import write_output_files
from calib.robots.model import RobotModel
from calib.robots.tables import changes_table, parameter_table
from calib.robots.urdf import model_to_urdf


DEFLECTION_POSES = 1000  # random poses within the joint limits the left-out deflection is measured over


def deflection_left_out(model: RobotModel, n: int = DEFLECTION_POSES) -> tuple[float, float]:
    """(RMS, max) in m of how far the model's first target (the flange without targets) moves, over ``n`` seeded
    random poses within the joint limits (:func:`identification.candidates.joint_box`), when its gravity
    deflection (``[compliance]``) is left out: what an exported URDF or DH table, which hold no compliance, lose
    against the model itself."""
    from calib.robots.predict import predict_positions

    from identification.candidates import joint_box

    q = np.random.default_rng(0).uniform(*joint_box(model.chain), (n, model.chain.dof))
    target = next(iter(model.targets), None)
    points = replace(model, targets={target: model.targets[target]} if target else {"flange": np.zeros(3)},
                     measurement_to_base=None)
    name = [target or "flange"] * n
    d = np.linalg.norm(predict_positions(points, q, name) - predict_positions(replace(points, compliance={}), q, name),
                       axis=1)
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def table_paths(out) -> tuple[Path, Path]:
    """(OUT.csv, OUT.md) for an output stem (a trailing .csv or .md is dropped)."""
    out = Path(out)
    if out.suffix in (".csv", ".md"):
        out = out.with_suffix("")
    return out.with_name(out.name + ".csv"), out.with_name(out.name + ".md")


def write_exports(model: RobotModel, *, urdf=None, table=None, changes_nominal: RobotModel | None = None,
                  changes=None, measurement_frame: bool = True, force: bool = False, inputs=()) -> list[Path]:
    """Write the requested exports (URDF file, OUT.csv/OUT.md table, CHANGES.csv/CHANGES.md), all or nothing
    (:func:`calib.fileio.write_output_files`: none may be an input, or exist without ``force``). Returns the
    paths written."""
    texts = []  # (path, text): a list, so that two exports of one name are seen
    if urdf is not None:
        texts.append((Path(urdf), model_to_urdf(model, measurement_frame=measurement_frame)))
    for stem, make in ((table, lambda: parameter_table(model)), (changes, lambda: changes_table(model, changes_nominal))):
        if stem is not None:
            texts += list(zip(table_paths(stem), make()))
    seen = {}
    for path, _ in texts:
        if seen.setdefault(path.resolve(), path) is not path:
            raise InputError(f"{path}: two exports would write this file; give them different names")
    return write_output_files(dict(texts), force, inputs)
