"""``calib export``: a (calibrated) model as a URDF (:func:`calib.robots.urdf.model_to_urdf`), as its parameter
table and as a table of changes from a nominal model (:mod:`calib.robots.tables`).
"""

from __future__ import annotations

from pathlib import Path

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
                  changes=None, measurement_frame: bool = True) -> list[Path]:
    """Write the requested exports (URDF file, OUT.csv/OUT.md table, CHANGES.csv/CHANGES.md); the paths written."""
    written = []
    if urdf is not None:
        Path(urdf).write_text(model_to_urdf(model, measurement_frame=measurement_frame))
        written.append(Path(urdf))
    for stem, texts in ((table, lambda: parameter_table(model)),
                        (changes, lambda: changes_table(model, changes_nominal))):
        if stem is None:
            continue
        csv_text, md_text = texts()
        csv_path, md_path = table_paths(stem)
        csv_path.write_text(csv_text)
        md_path.write_text(md_text)
        written += [csv_path, md_path]
    return written
