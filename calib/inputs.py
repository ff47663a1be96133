"""Reading input files strictly: text encodings, TOML, and typed access to TOML tables.

Text files are read as UTF-8, with or without a byte-order mark; anything else (UTF-16, Latin-1, binary) is an
error that names the encoding problem, never a traceback or a silent misreading. TOML tables are read through
:class:`Table`: every key is checked against the keys the format knows (an unknown one is an error naming the
closest valid key, "did you mean 'length'?"), every value against its type and range (booleans are not
numbers, numbers are finite, integers fit a float). Errors are :class:`~calib.errors.InputError` naming the file
and the key.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import tomllib
from pathlib import Path

from calib.errors import InputError

_BOMS = ((b"\xff\xfe\x00\x00", "UTF-32"), (b"\x00\x00\xfe\xff", "UTF-32"), (b"\xff\xfe", "UTF-16"),
         (b"\xfe\xff", "UTF-16"))


def decode(data: bytes, where: str) -> str:
    """The text of a file's bytes: UTF-8 with or without a byte-order mark; InputError naming the encoding
    otherwise (and for binary content)."""
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise InputError(f"{where}: the file is {name} text; save it as UTF-8")
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    if b"\x00" in data:
        raise InputError(f"{where}: not a text file (it holds NUL bytes; UTF-16 or binary?); save it as UTF-8 text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        hint = " (it looks like Latin-1 / Windows-1252)" if _latin1(data) else ""
        raise InputError(f"{where}: line {line}: not UTF-8 text{hint}; save it as UTF-8") from None


def _latin1(data: bytes) -> bool:
    try:
        data.decode("cp1252")
        return True
    except UnicodeDecodeError:
        return False


def present(path) -> bool:
    """Whether a file of a set is there: it exists, or it is a link (a dangling or looping link is a file the
    user put there; reading it is then an error, never an optional file silently absent)."""
    path = Path(path)
    return path.is_symlink() or path.exists()


def missing(path) -> str:
    """Why a path cannot be read as a file: missing, or a link that leads nowhere."""
    path = Path(path)
    return "a link that leads to no file" if path.is_symlink() else "missing file"


def read_text(path, what: str = "file") -> str:
    """The text of a file (see :func:`decode`); InputError when it is missing, a folder or unreadable."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a {what}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: {missing(path)}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return decode(data, str(path))


def read_toml(path) -> dict:
    """A TOML file as a dict; InputError naming the file and the line of a syntax error."""
    path = Path(path)
    text = read_text(path, "TOML file")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    except (OverflowError, ValueError, RecursionError) as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None


def toml_string(text: str) -> str:
    """``text`` as a TOML basic string: JSON's escapes (quotes, backslashes, control characters) are TOML's."""
    return json.dumps(text, ensure_ascii=False)


def toml_key(key: str) -> str:
    """A TOML key: bare when it can be, else a quoted string."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else toml_string(key)


def closest(name: str, known) -> str:
    """`` (did you mean 'x'?)`` for the closest known name, or ``''``."""
    match = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
    return f" (did you mean {match[0]!r}?)" if match else ""


def check_keys(d: dict, known, where: str, what: str = "key") -> None:
    """InputError for the first key of ``d`` not in ``known``, naming the closest valid one."""
    for key in d:
        if key not in known:
            raise InputError(f"{where}: unknown {what} {key!r}{closest(key, known)}; known: {', '.join(known)}")


def is_number(v) -> bool:
    """A TOML or JSON int or float, not a boolean."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def read_json(path, what: str):
    """The content of a JSON file calib wrote (``what`` names it, :func:`read_text`): NaN, Infinity, numbers
    beyond the float range and a key twice in one object refused, as calib never writes them; a one-line
    InputError."""
    try:
        return json.loads(read_text(path, what), parse_constant=_not_finite, parse_float=_finite_float,
                          object_pairs_hook=_unique_keys)
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None


def _unique_keys(pairs: list) -> dict:
    """A JSON object from its (key, value) pairs; a key written twice refused (json would keep the last value
    without a word; calib never writes a key twice)."""
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise ValueError(f"key {key!r} twice in one object")
        seen.add(key)
    return dict(pairs)


def _not_finite(name: str):
    raise ValueError(f"{name} is not a number calib writes (it writes null)")


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"{text} is out of range")
    return v


def json_kind(v) -> str:
    """How a JSON value reads in an error message."""
    return "null" if v is None else "a list" if isinstance(v, list) else "an object" if isinstance(v, dict) \
        else str(v).lower() if isinstance(v, bool) else repr(v)[:40]


def json_object(v, where: str, keys: dict | None = None) -> dict:
    """``v`` checked as a JSON object, with ``keys`` {key: check} each present and passing its check (a function
    of the value and its ``where``, e.g. :func:`json_number`); InputError naming ``where`` and the key."""
    if not isinstance(v, dict):
        raise InputError(f"{where}: expected an object, got {json_kind(v)}")
    for key, check in (keys or {}).items():
        if key not in v:
            raise InputError(f"{where}: missing key {key!r}")
        check(v[key], f"{where}.{key}")
    return v


def json_number(v, where: str, null: bool = False):
    """``v`` checked as a JSON number (or null, with ``null``)."""
    if (v is None and null) or is_number(v):
        return v
    raise InputError(f"{where}: expected a number, got {json_kind(v)}")


def json_string(v, where: str) -> str:
    """``v`` checked as a JSON string."""
    if not isinstance(v, str):
        raise InputError(f"{where}: expected a text, got {json_kind(v)}")
    return v


def json_texts(v, where: str) -> list:
    """``v`` checked as a JSON list of texts."""
    if not isinstance(v, list):
        raise InputError(f"{where}: expected a list of texts, got {json_kind(v)}")
    for i, x in enumerate(v):
        json_string(x, f"{where}[{i}]")
    return v


def number_text(text: str, where: str, error=InputError) -> float:
    """The finite number a text field holds; ``error`` (InputError by default) naming ``where`` otherwise."""
    try:
        if "_" in text or not text.isascii():  # Python reads "1_000" as 1000 and other scripts' digits: no
            raise ValueError(text)  # instrument or controller writes those
        v = float(text)
    except ValueError:
        raise error(f"{where}: not a number: {text!r}") from None
    if not math.isfinite(v):
        raise error(f"{where}: expected a finite number, got {text!r}")
    return v


def finite(v, where: str, lo: float = -math.inf, hi: float = math.inf, *, low_open: bool = False) -> float:
    """``v`` as a finite float within [lo, hi] (``low_open``: > lo); InputError naming ``where`` otherwise."""
    if not is_number(v):  # a TOML value as TOML writes it: true, not True
        raise InputError(f"{where}: expected a number, got {str(v).lower() if isinstance(v, bool) else repr(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise InputError(f"{where}: number out of range: {v}") from None
    if not math.isfinite(x):
        raise InputError(f"{where}: expected a finite number, got {v!r}")
    if x < lo or x > hi or (low_open and x == lo):
        low = f"> {lo:g}" if low_open else f">= {lo:g}"
        bounds = (f"{low} and <= {hi:g}" if math.isfinite(hi) else low) if math.isfinite(lo) else f"<= {hi:g}"
        raise InputError(f"{where}: expected a number {bounds}, got {v!r}")
    return x


class Table:
    """A TOML table read strictly: ``Table(d, where, known)`` checks the keys; accessors check the values.

    ``where`` names the file and the table (``"cell.toml [instrument]"``); ``known`` the keys the format
    has (None: any).
    """

    def __init__(self, d, where: str, known=None):
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a table, got {d!r}")
        self.d, self.where = d, where
        if known is not None:
            check_keys(d, known, where)

    def __contains__(self, key: str) -> bool:
        return key in self.d

    def key(self, key: str) -> str:
        """How an error names a key of this table: ``cell.toml [units] length``."""
        return f"{self.where} {key}"

    def get(self, key: str, default=None):
        return self.d.get(key, default)

    def table(self, key: str, known=None, required: bool = False) -> Table:
        """A sub-table (empty when absent and not required)."""
        where = f"{self.where} [{key}]" if not self.where.endswith("]") else f"{self.where}.{key}"
        if key not in self.d:
            if required:
                raise InputError(f"{self.where}: missing table [{key}]")
            return Table({}, where, known)
        return Table(self.d[key], where, known)

    def number(self, key: str, default=None, lo: float = -math.inf, hi: float = math.inf, *,
               low_open: bool = False) -> float | None:
        """A finite number within [lo, hi] (``low_open``: > lo); ``default`` when absent (None: required)."""
        if key not in self.d:
            if default is None:
                raise InputError(f"{self.where}: missing key {key!r}")
            return default
        return finite(self.d[key], self.key(key), lo, hi, low_open=low_open)

    def string(self, key: str, default: str | None = None, choices=None) -> str:
        """A string, one of ``choices`` when given; ``default`` when absent (None: required)."""
        if key not in self.d:
            if default is None:
                raise InputError(f"{self.where}: missing key {key!r}")
            return default
        v = self.d[key]
        if not isinstance(v, str):
            raise InputError(f"{self.key(key)}: expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise InputError(f"{self.key(key)}: expected one of {', '.join(map(repr, choices))}, got {v!r}"
                             f"{closest(v, choices)}")
        return v

    def vector(self, key: str, sizes: tuple[int, ...], default=None, bound: float = math.inf) -> list[float] | None:
        """A list of finite numbers (|x| <= bound) of one of the ``sizes``; ``default`` when absent."""
        if key not in self.d:
            if default is None:
                raise InputError(f"{self.where}: missing key {key!r}")
            return default
        return vector(self.d[key], sizes, self.key(key), bound)


def vector(v, sizes: tuple[int, ...], where: str, bound: float = math.inf) -> list[float]:
    """``v`` as a list of finite numbers (|x| <= bound) of one of the ``sizes``."""
    if not isinstance(v, list) or len(v) not in sizes:
        count = (f"{sizes[0]} to {sizes[-1]}" if len(sizes) > 2 and list(sizes) == list(range(sizes[0], sizes[-1] + 1))
                 else " or ".join(map(str, sizes)))
        raise InputError(f"{where}: expected a list of {count} numbers, got {v!r}")
    return [finite(x, f"{where}[{i}]", -bound, bound) for i, x in enumerate(v)]
