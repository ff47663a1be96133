"""``calib export``: a (calibrated) model as a URDF (:func:`calib.robots.urdf.model_to_urdf`), as its parameter
table and as a table of changes from a nominal model (:mod:`calib.robots.tables`).
"""

from __future__ import annotations

from pathlib import Path

from calib.errors import InputError
from calib.fileio import write_output_files
from calib.robots.model import RobotModel
from calib.robots.tables import changes_table, parameter_table
from calib.robots.urdf import model_to_urdf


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
