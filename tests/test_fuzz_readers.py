"""Property-based fuzzing of every reader (hypothesis): random bytes, mutated valid files, random values of every
type for every key. The only outcomes allowed are success or the toolkit's own one-line error (CalibError).

The default run is short (profile ``ci``, set in conftest.py); a long one::

    python -m pytest tests/test_fuzz_readers.py --hypothesis-profile=long
"""

import json
import math
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.errors import CalibError
from calib.iso.recordings import load_iso
from calib.measurements import CELL_SECTIONS, load_set
from calib.report.page import read_iso_json
from calib.result import read_result
from calib.robots.model_file import load_model
from calib.robots.urdf import load_urdf_chain

ROOT = Path(__file__).resolve().parents[1]
SET = ROOT / "data" / "aubo_i5"
MODEL = ROOT / "calib" / "robots" / "models" / "aubo_i5.toml"
SAFE = settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], deadline=None)


def _accept(fn, *args):
    """fn(*args) succeeds or raises the toolkit's own error with a one-line message."""
    try:
        fn(*args)
    except CalibError as exc:
        assert "\n" not in str(exc), str(exc)


def _set_with(files: dict) -> Path:
    d = Path(tempfile.mkdtemp(prefix="fuzz-"))
    for name in ("cell.toml", "poses.csv", "validation.csv"):
        shutil.copy(SET / name, d / name)
    shutil.copytree(SET / "iso", d / "iso")
    for name, content in files.items():
        (d / name).write_bytes(content)
    return d


def _mutate(text: bytes, edits) -> bytes:
    b = bytearray(text)
    for kind, pos, value in edits:
        if not b:
            break
        i = pos % len(b)
        if kind == 0:
            del b[i]
        elif kind == 1:
            b.insert(i, value)
        elif kind == 2:
            b[i] = value
        else:  # duplicate a line
            start = b.rfind(b"\n", 0, i) + 1
            end = b.find(b"\n", i)
            end = len(b) if end < 0 else end
            b[start:start] = b[start:end] + b"\n"
    return bytes(b)


EDITS = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 10 ** 6), st.integers(0, 255)), min_size=1, max_size=8)


@SAFE
@given(st.sampled_from(["cell.toml", "poses.csv", "validation.csv"]), st.binary(max_size=300))
def test_random_bytes_in_a_set_file(name, data):
    d = _set_with({name: data})
    try:
        _accept(load_set, d)
    finally:
        shutil.rmtree(d)


@SAFE
@given(st.sampled_from(["cell.toml", "poses.csv", "validation.csv"]), EDITS)
def test_mutated_set_files(name, edits):
    d = _set_with({name: _mutate((SET / name).read_bytes()[:4000], edits)})
    try:
        _accept(load_set, d)
    finally:
        shutil.rmtree(d)


@SAFE
@given(st.sampled_from(["pose.csv", "path.csv", "commanded.csv", "stabilization.csv", "registration.csv",
                        "path_commanded.csv"]), EDITS)
def test_mutated_iso_recordings(name, edits):
    d = _set_with({f"iso/{name}": _mutate((SET / "iso" / name).read_bytes()[:6000], edits)})
    try:
        _accept(load_iso, d)
    finally:
        shutil.rmtree(d)


@SAFE
@given(st.one_of(st.binary(max_size=200), EDITS.map(lambda e: _mutate(MODEL.read_bytes(), e))))
def test_model_files(data):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "m.toml"
        p.write_bytes(data)
        _accept(load_model, p)


URDF = (b'<?xml version="1.0"?><robot name="r"><link name="base"/><link name="l1"/><link name="tip"/>'
        b'<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.1" rpy="0 0 0"/>'
        b'<axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>'
        b'<joint name="f" type="fixed"><parent link="l1"/><child link="tip"/></joint></robot>')


@SAFE
@given(st.one_of(st.binary(max_size=200), EDITS.map(lambda e: _mutate(URDF, e))))
def test_urdf_files(data):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "r.urdf"
        p.write_bytes(data)
        _accept(load_urdf_chain, p, "base", "tip", ["j1"])


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"


VALUES = st.recursive(
    st.one_of(st.booleans(), st.integers(-10 ** 400, 10 ** 400), st.floats(allow_nan=True, allow_infinity=True),
              st.text(max_size=12), st.sampled_from(["mm", "m", "deg", "rad", "estimate", "aubo_i5", "T1"])),
    lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.sampled_from(["xyz", "rpy", "sigma", "mean"]),
                                                                         inner, max_size=3)),
    max_leaves=8)
KEYS = [(section, key) for section, keys in CELL_SECTIONS.items() for key in (keys or ("T1", "j2.a", "x"))]


@SAFE
@given(st.sampled_from(KEYS), VALUES)
def test_random_values_for_every_key(section_key, value):
    section, key = section_key
    text = (SET / "cell.toml").read_text()
    head = f"[{section}]"
    if head in text:
        lines = [line for line in text.splitlines() if not line.startswith(f"{key} =")]
        text = "\n".join(lines).replace(head, f"{head}\n{json.dumps(key)} = {_toml_value(value)}", 1)
    else:
        text += f"\n{head}\n{json.dumps(key)} = {_toml_value(value)}\n"
    d = _set_with({"cell.toml": text.encode()})
    try:
        _accept(load_set, d)
        _accept(load_iso, d)
    finally:
        shutil.rmtree(d)


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    from calib.cli import main

    out = tmp_path_factory.mktemp("fuzz") / "cal"
    src = tmp_path_factory.mktemp("fuzzset") / "set"
    assert main(["simulate", "ur5", "--out", str(src), "--poses", "15", "--validation", "5"]) == 0
    assert main(["identify", str(src), "--out", str(out), "--quiet"]) == 0
    return out


@SAFE
@given(data=st.data())
def test_result_files_of_an_identification(calibration, data):
    name = data.draw(st.sampled_from(["result.json", "residuals.csv", "iso.json"]))
    original = (calibration / name).read_bytes() if (calibration / name).exists() else b"{}"
    content = data.draw(st.one_of(st.binary(max_size=200), EDITS.map(lambda e: _mutate(original[:3000], e))))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "cal"
        shutil.copytree(calibration, folder)
        (folder / name).write_bytes(content)
        _accept(read_result, folder)
        _accept(read_iso_json, folder / "iso.json")
