"""``calib import FORMAT``: a measurement set from instrument and robot files (:mod:`calib.importers`), checked
by loading it as any set is before it is written."""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

from calib.errors import InputError
from calib.importers import FORMATS, cell_toml, leica_tscan, points_csv, qualisys_static
from calib.measurements import load_set

DEFAULT_SIGMA = {"leica-tscan": 0.015, "qualisys-static": 0.0005}  # set units: AT960 mm; mocap m (0.5 mm)
KIND = {"leica-tscan": "Leica laser tracker (tscan export)", "qualisys-static": "Qualisys motion capture",
        "points-csv": "3-D point measurements"}


OPTIONS = {"model": "--model", "base_link": "--base-link", "tip_link": "--tip-link", "joints": "--urdf-joints",
           "limit_margin": "--limit-margin"}  # the [robot] keys the options write
# what a set's errors say of its cell.toml, said of the import's inputs and options, which wrote it
SAID_OF_INPUTS = (
    ("cell.toml [instrument] sigma:", "--sigma (1-sigma per coordinate, the input's length unit):"),
    ('the length unit in cell.toml [units] looks wrong; try length = "mm"',
     "the positions were read in m and look like mm (another unit in the input than its format or column names say?)"),
    ('the length unit in cell.toml [units] looks wrong; try length = "m"',
     "the positions were read in mm and look like m (another unit in the input than its format or column names say?)"),
    ("and the [units] angle is rad", "and they were read as rad"),
    ("and the [units] angle is deg", "and they were read as deg"),
)


@dataclass(frozen=True)
class ImportOptions:
    """What each format needs beyond its files (see ``calib import --help``)."""

    model: str  # built-in name, model file or URDF
    validation: tuple[Path, ...] = ()  # recordings that validate (qualisys-static, points-csv)
    joints: Path | None = None  # leica-tscan: the robot's joints file
    sigma: float | None = None  # instrument 1-sigma per coordinate, the set's length unit
    kind: str | None = None
    probe_angles: str | None = None  # leica-tscan: "rad" | "deg" | None (positions only)
    probe_turn_deg: float = 0.0
    hold_out_every: int | None = None  # leica-tscan: every N-th pose to validation.csv
    markers: tuple[int, ...] = (1,)  # qualisys-static: the virtual points used as targets M1..
    joint_columns: tuple[str, ...] = ()  # qualisys-static: default the model's joint names
    validation_target: str | None = None  # points-csv: the name of a validation file's single point
    base_link: str | None = None  # URDF models
    tip_link: str | None = None
    urdf_joints: tuple[str, ...] = ()
    limit_margin: float | None = None


def _robot(o: ImportOptions) -> tuple[dict, object]:
    """The [robot] table and the loaded nominal model."""
    path = Path(o.model)
    if path.suffix == ".urdf":
        if not (o.base_link and o.tip_link and o.urdf_joints):
            raise InputError(f"--model {o.model}: a URDF needs --base-link, --tip-link and --urdf-joints")
        robot = {"model": str(path.resolve()), "base_link": o.base_link, "tip_link": o.tip_link,
                 "joints": list(o.urdf_joints)}
    else:
        robot = {"model": str(path.resolve()) if path.exists() else o.model}
    if o.limit_margin is not None:
        robot["limit_margin"] = o.limit_margin
    with tempfile.TemporaryDirectory() as tmp:  # load the model as the set will; errors name the options
        Path(tmp, "cell.toml").write_text(cell_toml(robot, "m", "rad", "check", 1e-3, ["T"]))
        try:
            model = load_set(tmp, require_poses=False).model
        except InputError as exc:
            text = str(exc).replace(str(Path(tmp, "cell.toml")) + " ", "")
            for key, option in OPTIONS.items():
                text = text.replace(f"[robot] {key}", option)
            for said, meant in SAID_OF_INPUTS:
                text = text.replace(said, meant)
            raise InputError(text.replace(tmp + "/", "")) from None
    return robot, model


def import_files(fmt: str, inputs: list[Path], o: ImportOptions) -> tuple[dict[str, str], dict[str, tuple]]:
    """(the files of the set (cell.toml, poses.csv, validation.csv) imported from ``inputs``, and for each CSV
    file where each of its rows came from) (see the module :mod:`calib.importers`)."""
    if fmt not in FORMATS:
        raise InputError(f"calib import: unknown format {fmt!r}; one of {', '.join(FORMATS)}")
    same = [v for v in o.validation if any(v.resolve() == p.resolve() for p in inputs if p.exists())]
    if same:
        raise InputError(f"--validation {same[0]}: the calibration recording itself; a validation is another "
                         f"recording (another session or set of poses)")
    robot, model = _robot(o)
    dof = model.chain.dof
    if fmt == "leica-tscan":
        if len(inputs) != 1 or o.joints is None or o.validation:
            raise InputError("leica-tscan: one tracker export and --joints FILE (hold poses out with "
                             "--hold-out-every N; there is no separate validation file)")
        cal, val = leica_tscan(inputs[0], o.joints, dof, o.probe_angles, o.probe_turn_deg, o.hold_out_every)
        length, angle = "mm", "rad"
        extra = {"angle_sigma": 0.0002} if o.probe_angles else {}
    elif fmt == "qualisys-static":
        columns = list(o.joint_columns) or (model.urdf["joints"] if model.urdf else model.chain.joint_names)
        if len(columns) != dof:
            raise InputError(f"--joint-columns: {len(columns)} names for the model's {dof} joints")
        if len(inputs) != 1 or len(o.validation) > 1:
            raise InputError("qualisys-static: one training recording, and at most one --validation recording")
        cal = qualisys_static(inputs[0], columns, list(o.markers), "A")
        val = qualisys_static(o.validation[0], columns, list(o.markers), "B") if o.validation else None
        length, angle, extra = "m", "rad", {}
    else:
        if len(inputs) != 1 or len(o.validation) > 1:
            raise InputError("points-csv: one calibration file, and at most one --validation file")
        prismatic = tuple(k + 1 for k in range(dof) if not model.chain.is_revolute[k])
        cal, length, angle = points_csv(inputs[0], dof, "C", prismatic=prismatic)
        val = None
        if o.validation:
            val, vl, va = points_csv(o.validation[0], dof, "V", o.validation_target, prismatic)
            if (vl, va) != (length, angle):
                raise InputError(f"{o.validation[0]}: units {vl}/{va} differ from {inputs[0]}'s {length}/{angle}")
        extra = {}
    sigma = o.sigma if o.sigma is not None else DEFAULT_SIGMA.get(fmt)
    if sigma is None:
        raise InputError(f"{fmt}: the instrument's uncertainty is not in the files: give --sigma "
                         f"(1-sigma per coordinate, {length})")
    targets = list(dict.fromkeys([r[1] for r in cal.rows] + ([r[1] for r in val.rows] if val else [])))
    files = {"cell.toml": cell_toml(robot, length, angle, o.kind or KIND[fmt], sigma, targets, extra),
             "poses.csv": cal.csv()}
    origins = {"poses.csv": cal.origin}
    if val is not None:
        files["validation.csv"], origins["validation.csv"] = val.csv(), val.origin
    return files, origins


def check_set(files: dict[str, str], out: Path, inputs=(), origins: dict[str, tuple] | None = None):
    """Load the imported set from a scratch folder, as ``calib info`` would: input files that do not make a
    valid set are refused before anything is written; the error names the ``inputs``, the file of the set
    ``out`` that would not load (which is not written) and, for a row of it, the input line it came from
    (``origins``: per CSV file, each row's, as :func:`import_files` gives them). Returns the loaded set (its
    files in the scratch folder, gone: for what was read of them)."""
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in files.items():
            Path(tmp, name).write_text(text)
        try:
            mset = load_set(tmp)
        except InputError as exc:
            sources = ", ".join(str(p) for p in inputs) or "the input"
            text = str(exc).replace(tmp + "/", "").replace(tmp, str(out))

            if named := re.search(r"\b(poses\.csv|validation\.csv): row \d+", text):  # its rows' input lines
                rows = (origins or {}).get(named.group(1), ())

                def source(m: re.Match) -> str:  # header = row 1
                    k = int(m.group(1)) - 2
                    return m.group(0) + (f" (from {rows[k]})" if 0 <= k < len(rows) else "")

                text = text[:named.start()] + re.sub(r"\brow (\d+)", source, text[named.start():])
            raise InputError(f"{sources}: the set made from it would not load (nothing written to {out}): "
                             + _said_of_inputs(text)) from None
        return replace(mset, path=out, warnings=[_said_of_inputs(w.replace(tmp + "/", "").replace(tmp, str(out)))
                                                 for w in mset.warnings])


def _said_of_inputs(text: str) -> str:
    """A set's error or warning about its cell.toml, said of the import's options and inputs that wrote it."""
    for key, option in OPTIONS.items():
        text = text.replace(f"[robot] {key}", option)
    for said, meant in SAID_OF_INPUTS:
        text = text.replace(said, meant)
    return text


