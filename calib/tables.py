"""CSV and XLSX tables as every reader of the toolkit reads them: header and rows of text, numeric columns,
joint columns in a model's units. Errors name the file, the row (1-based, header = row 1) and the column. And
the rows of the CSV files the toolkit writes (:func:`csv_rows`).
"""

from __future__ import annotations

import csv
import io
import re
from operator import itemgetter
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.inputs import missing, number_text, read_text
from calib.robots.chain import Chain
from calib.units import joint_factors

_JOINT_COLUMN = re.compile(r"q(\d+)$")


MAX_FIELD = 1 << 16  # characters in one field: a joint value or a label is far shorter


def read_table(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header and rows (strings) of a CSV file (UTF-8, with or without a byte-order mark), or of the first
    sheet of an .xlsx file (a sheet's row shorter than the header: its last cells empty). A CSV row with fewer
    fields than the header, a row with more non-empty fields than the header (trailing empty ones are ignored),
    an empty interior row, a duplicated or empty column name, a field over 64 K characters, a comment line (a data
    row commented out with '#' too) or a separator other than the comma is an error naming the row."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a table file")
    if not path.is_file():
        raise InputError(f"{path}: {missing(path)}")
    if path.suffix == ".xlsx":
        rows = _xlsx_rows(path)
    else:
        text = read_text(path, "CSV file")
        lines = text.splitlines()
        if lines and max(map(len, lines)) > MAX_FIELD:
            big = next(i for i, line in enumerate(lines) if len(line) > MAX_FIELD)
            raise InputError(f"{path}: line {big + 1}: over {MAX_FIELD} characters: not a table of measurements")
        rows, reader, line = [], csv.reader(io.StringIO(text, newline="")), 0
        try:
            for row in reader:
                if reader.line_num > line + 1 and any("\n" in f or "\r" in f for f in row):
                    raise InputError(f"{path}: line {line + 1}: a quoted field runs over {reader.line_num - line} "
                                     f"lines (an unmatched '\"'?): a table of measurements has one row per line")
                rows.append(row)
                line = reader.line_num
        except csv.Error as exc:
            raise InputError(f"{path}: not a valid CSV file: {exc}") from None
    while rows and not "".join(rows[-1]).strip():
        rows.pop()  # trailing blank lines; interior ones are errors so that row numbers stay the file's
    if not rows:
        raise InputError(f"{path}: empty file")
    blank = [not "".join(r).strip() for r in rows]
    if any(blank):
        raise InputError(f"{path}: row {blank.index(True) + 1}: empty row (delete it or fill it in)")
    filled = [sum(bool(c.strip()) for c in r) for r in rows]
    for i, r in enumerate(rows):  # '#...': a comment, a data row commented out with all its fields too (it was
        # read as a label '#5'); a header '#...' only with fewer fields than the next row ('#pose,q1,...' is a
        # header, misnamed)
        if r[0].lstrip().startswith("#") and (i > 0 or len(rows) > 1 and filled[0] < filled[1]):
            raise InputError(f"{path}: row {i + 1} is a comment ({r[0].strip()[:40]!r}...): a table holds a header and "
                             f"data rows only; remove the comment lines")
    header = [h.strip() for h in rows[0]]
    if len(header) == 1:
        for sep, name in ((";", "semicolons"), ("\t", "tabs"), ("|", "bars")):
            if sep in header[0]:
                raise InputError(f"{path}: the header {header[0][:60]!r} is separated by {name}: calib reads "
                                 f"comma-separated tables (a spreadsheet's 'CSV (comma delimited)' export)")
    seen = set()
    for k, h in enumerate(header):
        if not h:
            raise InputError(f"{path}: column {k + 1} of the header has no name")
        if h in seen:
            raise InputError(f"{path}: duplicated column {h!r}")
        seen.add(h)
    if path.suffix == ".xlsx":  # a sheet's row ends at its last filled cell: the cells after it are empty
        rows[1:] = [r + [""] * (len(header) - len(r)) for r in rows[1:]]
    for i, r in enumerate(rows[1:]):
        if len(r) < len(header) or len(r) > len(header) and any(c.strip() for c in r[len(header):]):
            raise InputError(field_count_error(path, i + 2, len(r), len(header)))
    return header, rows[1:]


def field_count_error(path: Path, row: int, fields: int, columns: int) -> str:
    """The error of a table's row (its number in the file, header = row 1) with ``fields`` fields against the
    header's ``columns``: the one message of every table reader, for a row too long and one too short."""
    why = ("a comma too many, or a decimal comma?" if fields > columns else
           "a field missing, or the row cut short? an empty value is an empty field between commas")
    return f"{path}: row {row}: {fields} fields, the header has {columns} ({why})"


def _xlsx_rows(path: Path) -> list[list[str]]:
    import zipfile

    import openpyxl

    try:
        book = openpyxl.load_workbook(path, read_only=True, data_only=True)
        try:
            sheet = book.worksheets[0]
            return [["" if v is None else str(v) for v in r] for r in sheet.iter_rows(values_only=True)]
        finally:
            book.close()
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, IndexError, TypeError) as exc:
        raise InputError(f"{path}: not a readable .xlsx workbook ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # noqa: BLE001 - openpyxl raises many kinds on a damaged file; all mean the same here
        raise InputError(f"{path}: not a readable .xlsx workbook ({type(exc).__name__})") from None


def _column(rows: list[list[str]], k: int) -> list[str]:
    """Field k of every row (read_table gives every row a field for every column)."""
    return list(map(itemgetter(k), rows))


def numeric_column(path: Path, header: list[str], rows: list[list[str]], name: str) -> np.ndarray:
    """A column as floats; a non-numeric, NaN or infinite value is an error naming row and column."""
    texts = _column(rows, header.index(name))
    try:
        out = np.array(texts, dtype=float)  # numpy parses the whole column at once; Python's float() names the row
    except ValueError:
        out = None
    joined = "".join(texts)  # numpy reads "1_000" as 1000 and other scripts' digits ("１２") as numbers
    if out is None or not np.isfinite(out).all() or "_" in joined or not joined.isascii():
        # one by one, as number_text reads them: the first bad value named; a column numpy does not parse whole
        # but Python does value by value (a space character numpy does not strip) is those values
        out = np.array([number_text(raw.strip(), f"{path}: row {i + 2}, column {name!r}")
                        for i, raw in enumerate(texts)], dtype=float)
    return out


def text_column(path: Path, header: list[str], rows: list[list[str]], name: str) -> np.ndarray:
    """A column of labels (stripped); an empty cell is an error naming row and column."""
    out = [text.strip() for text in _column(rows, header.index(name))]
    if "" in out:
        raise InputError(f"{path}: row {out.index('') + 2}, column {name!r}: empty label")
    return np.array(out, dtype=object)


def require_columns(path: Path, header: list[str], names) -> None:
    """Error naming the first of ``names`` missing from ``header``."""
    for name in names:
        if name not in header:
            shown = [h if len(h) <= 30 else h[:27] + "..." for h in header[:12]]
            raise InputError(f"{path}: missing column {name!r} (columns: {', '.join(shown)}"
                             f"{f', ... {len(header)} in all' if len(header) > 12 else ''})")


def has_joint_columns(header: list[str]) -> bool:
    """Whether the header has joint columns q1, q2, ..."""
    return any(_JOINT_COLUMN.match(h) for h in header)


def joint_columns(path: Path, header: list[str], dof: int) -> list[str]:
    """The joint columns q1..qN, checked against the model's number of joints (q01 is not q1)."""
    odd = [h for h in header if _JOINT_COLUMN.match(h) and h != f"q{int(h[1:])}"]
    if odd:
        raise InputError(f"{path}: column {odd[0]!r}: joint columns are named q1..q{dof}, without leading zeros")
    found = sorted((int(m.group(1)) for h in header if (m := _JOINT_COLUMN.match(h))))
    expected = list(range(1, dof + 1))
    if found != expected:
        raise InputError(f"{path}: the model has {dof} joints, expected columns q1..q{dof}, "
                         f"found {', '.join(f'q{k}' for k in found) or 'none'}")
    return [f"q{k}" for k in expected]


EDGE = 0.01  # of a joint's range: a value this little beyond a limit is a joint at its limit, read as it is


def check_limits(path: Path, q: np.ndarray, rows: np.ndarray, chain: Chain, L: float, A: float,
                 margin: float = 0.0, widen: str = "") -> None:
    """Joint values (SI) outside the chain's limits widened by ``margin`` (file units): error naming the row,
    the joint and the limit, and, for a value within ``EDGE`` of the joint's range beyond it, how to widen them
    (``widen``: the option or key, "" for no word)."""
    lo, hi = chain.lower, chain.upper
    f = joint_factors(chain, L, A)
    if (first := outside_limits(q, chain, margin * f)) is not None:
        i, k = first
        excess = max(lo[k] - q[i, k], q[i, k] - hi[k])
        edge = (f" (by {excess / f[k]:.3g}: a joint at its limit can read a little beyond it; {widen} widens the "
                f"limits)" if widen and excess <= EDGE * (hi[k] - lo[k]) else "")
        raise InputError(f"{path}: row {rows[i]}, column 'q{k + 1}': {q[i, k] / f[k]:.6g} is outside the joint "
                         f"limits [{lo[k] / f[k]:.6g}, {hi[k] / f[k]:.6g}] of {chain.joints[k].name}{edge}"
                         f"{degrees_hint(q, chain, A) if chain.is_revolute[k] else ''}")  # a length is no angle


def outside_limits(q: np.ndarray, chain: Chain, margin=0.0) -> tuple[int, int] | None:
    """(row, joint) of the first joint value of q (n, dof) (SI) outside the chain's limits widened by ``margin``
    (SI, scalar or (dof,)), or None."""
    bad = (q < chain.lower - (1e-9 + margin)) | (q > chain.upper + (1e-9 + margin))
    return tuple(map(int, np.argwhere(bad)[0])) if bad.any() else None


MAX_JOINT = 100.0  # rad (16 turns) or m: a joint value beyond is not a reading


def degrees_hint(q: np.ndarray, chain: Chain, A: float) -> str:
    """A hint for joint values (SI) outside the limits: ``"; ... look like degrees ..."`` when the file's angle
    unit is rad, every revolute value read as degrees is within the limits, and some read as radians is more than
    a turn beyond them (a joint without limits: +-``MAX_JOINT``), else ``""``. The first alone holds for any
    radians (as degrees they are near 0); a joint at its stop, or another robot's limits, is beyond by a fraction
    of a turn."""
    rev = chain.is_revolute
    if A != 1.0 or not rev.any():
        return ""
    v, lo, hi = q[:, rev], chain.lower[rev], chain.upper[rev]
    deg = v * (np.pi / 180)  # the factor first: v * pi overflows for a value near the largest float
    inside = (deg >= lo - 1e-9) & (deg <= hi + 1e-9)
    far = (v < np.maximum(lo, -MAX_JOINT) - 2 * np.pi) | (v > np.minimum(hi, MAX_JOINT) + 2 * np.pi)
    return "; the joint values look like degrees, and the [units] angle is rad" if inside.all() and far.any() else ""


def look_like_radians(angles: np.ndarray, A: float) -> bool:
    """Whether orientation angles (SI, rad) read in degrees (``A``: rad per the file's unit) look like radians:
    every one of the file's numbers within +-pi, some above 0.5 (a list of tool orientations that all keep
    within 3 deg of the axes is rarer than one written in radians)."""
    v = np.abs(np.asarray(angles, dtype=float)) / A
    return A != 1.0 and v.size > 0 and 0.5 < v.max() <= np.pi + 1e-6


def radians_hint(q: np.ndarray, chain: Chain, A: float, rows: int = 2, unit: str = "the [units] angle") -> str:
    """A warning for joint values (SI) read in degrees that look like radians (every revolute value within
    +-pi of the file's numbers, or within the joint's limits read as radians where those reach further, up to
    +-2 pi: a UR5's +-360 deg; some of them above 0.5; over a range a calibration's poses never keep to), or
    ``""``; q (n, dof), n >= ``rows`` (one pose alone says little of a set; one reference pose is all there is);
    ``unit``: where the degrees were said."""
    rev = chain.is_revolute
    if A == 1.0 or not rev.any() or len(q) < rows:
        return ""
    v = np.abs(q[:, rev]) / A  # the file's numbers
    reach = np.maximum(np.abs(chain.lower[rev]), np.abs(chain.upper[rev]))
    bound = np.clip(np.where(np.isfinite(reach), reach, np.pi), np.pi, 2 * np.pi) + 1e-6  # rad, per joint
    return (f"every revolute joint value is within +-{np.ceil(bound.max() * 100) / 100:.2f}: they look like radians, "
            f"and {unit} is deg" if np.all(v <= bound) and v.max() > 0.5 else "")


def check_unique(path: Path, labels: list[str], column: str) -> None:
    """Error naming the rows and the ``column`` of the first label given twice (the rows are named by it)."""
    first = {}
    for i, label in enumerate(labels):
        if first.setdefault(label, i) < i:
            raise InputError(f"{path}: row {i + 2}, column {column!r}: {label!r} is given twice (row {first[label] + 2})")


def check_pose_joints(path, pose, q: np.ndarray) -> None:
    """InputError naming the first row whose joints q (n, dof) differ from those of its pose label's first row
    (a pose is one configuration, its rows the targets or readings measured there)."""
    _, first, which = np.unique(np.asarray(pose), return_index=True, return_inverse=True)
    differ = np.abs(q - q[first[which.ravel()]]).max(axis=1, initial=0.0) > 1e-12  # against the pose's first row
    if (bad := np.flatnonzero(differ)).size:
        i, j = bad[0], first[which.ravel()[bad[0]]]
        raise InputError(f"{path}: row {i + 2}: pose {str(pose[i])!r} has joint values that disagree with row "
                         f"{j + 2}")


def read_joints(path: Path, header: list[str], rows: list[list[str]], chain: Chain, L: float, A: float,
                margin: float | None = 0.0) -> np.ndarray:
    """(n, dof) joint values (SI) of the columns q1..qN, given in the file's units (L m and A rad per unit
    of length and angle); checked against the chain's limits widened by ``margin`` (file units; None: not
    checked). A table without rows is an error."""
    cols = joint_columns(path, header, chain.dof)
    if not rows:
        raise InputError(f"{path}: no data rows")
    q = np.column_stack([numeric_column(path, header, rows, c) for c in cols]) * joint_factors(chain, L, A)
    if margin is not None:
        check_limits(path, q, np.arange(2, len(rows) + 2), chain, L, A, margin)
    return q


def _csv_field(text: str) -> str:
    """``text`` as the csv module writes a field (minimal quoting: quoted where it holds a comma, a quote or a
    line break, quotes doubled)."""
    return '"' + text.replace('"', '""') + '"' if any(c in text for c in ',"\r\n') else text


def _quoted(labels) -> list[str]:
    """The labels (n,) as csv fields, each distinct label quoted once (labels repeat over the rows)."""
    distinct, inverse = np.unique(np.asarray(labels).astype(str), return_inverse=True)
    fields = [_csv_field(v) for v in distinct.tolist()]
    return [fields[k] for k in inverse.ravel().tolist()]


def csv_rows(labels: list, values: np.ndarray, digits: int = 6) -> list[str]:
    """CSV lines (no line ends) of n rows: the ``labels`` columns (each (n,) of labels or whole numbers, written
    as the csv module writes them), then the ``values`` (n, k) with ``digits`` decimals. One format per line:
    the values formatted one at a time were most of a large file's writing time."""
    fmt = ",".join(["%s"] * len(labels) + [f"%.{digits}f"] * values.shape[1])
    return [fmt % (*t, *v) for t, v in zip(zip(*(_quoted(c) for c in labels)), values.tolist())]


MAX_DISTANCE = 1000.0  # m: no instrument of the kind measures beyond this


def positions(path, header, rows, columns, L: float, origin: str, hint: str) -> np.ndarray:
    """(n, 3) positions (m) of three columns in file units (L m each), each within ``MAX_DISTANCE`` of
    ``origin`` (an error naming the row, ending with ``hint``, otherwise)."""
    xyz = np.column_stack([numeric_column(path, header, rows, c) for c in columns]) * L
    far = np.abs(xyz).max(axis=1) > MAX_DISTANCE  # before any square can overflow
    far[~far] = np.linalg.norm(xyz[~far], axis=1) > MAX_DISTANCE
    if (bad := np.flatnonzero(far)).size:
        raise InputError(f"{path}: row {bad[0] + 2}: position ({', '.join(f'{v / L:.6g}' for v in xyz[bad[0]])}) is "
                         f"more than {MAX_DISTANCE:g} m from {origin}: {hint}")
    return xyz
