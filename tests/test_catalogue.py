"""The catalogue of bad inputs and misuse (experiments/catalogue.py), case by case, against the contract: one line
on stderr naming the file and the row or key, exit status 2 (3 for a failed fit, with its diagnosis; 130 when
interrupted), no traceback, the inputs byte-identical, no output left behind; hangs, a full disk and Ctrl-C in
a subprocess."""

import contextlib
import io
import os
from pathlib import Path

import pytest

import catalogue
from calib.cli import main

CASES = catalogue.cases()
SUBPROCESS = {c.name for c in CASES if c.group == "hang" or c.fsize is not None or c.signal_after is not None
              or c.env}  # an environment of its own: a process of its own


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("catalogue")
    out = {"aubo": root / "aubo"}
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["simulate", "aubo_i5", "--out", str(out["aubo"]), "--poses", "30", "--validation", "10",
                     "--seed", "3", "--iso"]) == 0
    return out


def _in_process(case, base, work, monkeypatch, capsys):
    set_dir, tmp, argv = catalogue.prepare(case, base, work)
    argv = ["--poses" if a == "{N}" else a for a in argv]
    before = catalogue.hashes(set_dir)
    outputs = [o.format(set=set_dir, out=tmp / "out", tmp=tmp) for o in case.outputs]
    monkeypatch.chdir(tmp)
    capsys.readouterr()
    try:
        rc = main(argv)  # an exception escaping here is a traceback: the test fails with it
    except SystemExit as exc:  # the option parser's errors
        rc = exc.code
    err = capsys.readouterr().err
    return catalogue.classify(case, rc, err, set_dir, tmp, before, outputs), err


@pytest.mark.parametrize("case", [c for c in CASES if c.name not in SUBPROCESS], ids=lambda c: c.name)
def test_case(case, base, tmp_path, monkeypatch, capsys):
    outcome, err = _in_process(case, base, tmp_path / "work", monkeypatch, capsys)
    assert outcome.startswith("correct"), f"{outcome}: {err}"


@pytest.mark.parametrize("case", [c for c in CASES if c.name in SUBPROCESS and c.base == "aubo"], ids=lambda c: c.name)
def test_case_in_a_subprocess(case, base, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(Path(catalogue.HERE).parent), "OPENBLAS_NUM_THREADS": "1"}
    outcome, last = catalogue.run_case(case, base, tmp_path / "work", env, "--poses")
    assert outcome.startswith("correct"), f"{outcome}: {last}"
