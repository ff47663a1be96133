"""Outputs written whole or not at all (calib/fileio.py): a failure after any file, a run killed at any moment,
two concurrent runs, leftovers of a killed run, and Ctrl-C; the previous output always survives whole."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from calib import fileio
from calib.cli import main
from calib.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
FILES = {f"f{k}.txt": f"new {k}\n" for k in range(6)} | {"sub/g.bin": b"\x00\x01"}


def tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def previous(tmp_path):
    out = tmp_path / "out"
    fileio.write_folder(out, {"old.txt": "old\n", "f0.txt": "old 0\n"})
    return out, tree(out)


@pytest.mark.parametrize("k", range(len(FILES) + 1))
def test_a_failure_after_any_file_keeps_the_previous_output(previous, monkeypatch, k):
    out, before = previous
    real = fileio._write_tree

    def failing(folder, files):
        items = list(files.items())
        real(folder, dict(items[:k]))
        raise RuntimeError("injected")

    monkeypatch.setattr(fileio, "_write_tree", failing)
    with pytest.raises(RuntimeError):
        fileio.write_folder(out, FILES, force=True)
    assert tree(out) == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]  # no .partial, .old, .lock


def test_a_full_disk_keeps_the_previous_output(previous, monkeypatch):
    out, before = previous
    real = Path.write_text

    def full(self, *a, **k):
        if self.name == "f3.txt":
            raise OSError(28, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(InputError, match="No space left on device"):
        fileio.write_folder(out, FILES, force=True)
    assert tree(out) == before


KILLER = """
import sys, time
from calib import fileio
real = fileio._write_tree
def slow(folder, files):
    for name, content in files.items():
        real(folder, {name: content})
        time.sleep(0.02)
fileio._write_tree = slow
fileio.write_folder(sys.argv[1], {f"f{k}.txt": f"new {k}\\n" for k in range(20)}, force=True)
"""


@pytest.mark.parametrize("delay", [0.05, 0.15, 0.25, 0.35, 0.45, 0.6, 1.0])
def test_a_run_killed_at_any_moment_leaves_one_output_whole(previous, delay):
    out, before = previous
    p = subprocess.Popen([sys.executable, "-c", KILLER, str(out)], env=ENV)
    time.sleep(delay)
    p.kill()
    p.wait()
    new = {".calib": fileio.MARKER_TEXT.encode()} | {f"f{k}.txt": f"new {k}\n".encode() for k in range(20)}
    old, partial = out.with_name("out.old"), out.with_name("out.partial")
    if out.exists():
        assert tree(out) in (before, new)
    else:
        assert old.exists() and tree(old) == before  # killed between the two renames
    notices = []
    fileio.write_folder(out, {"x.txt": "x\n"}, force=True, notice=notices.append)  # the next run recovers
    assert tree(out) == {".calib": fileio.MARKER_TEXT.encode(), "x.txt": b"x\n"}
    assert not old.exists() and not partial.exists()
    if not (out.exists() and not notices):
        assert all("interrupted run" in n for n in notices)


def test_leftovers_are_restored_or_removed_with_a_line(previous):
    out, before = previous
    old = out.with_name("out.old")
    out.rename(old)  # as if killed between the renames: only out.old is left
    out.with_name("out.partial").mkdir()
    notices = []
    with pytest.raises(InputError, match="exists; use --force"):
        fileio.write_folder(out, FILES, notice=notices.append)
    assert tree(out) == before  # restored, and not replaced without --force
    assert any("restored" in n for n in notices) and any("removed" in n for n in notices)


def test_a_leftover_that_is_not_ours_is_not_touched(previous):
    out, before = previous
    theirs = out.with_name("out.old")
    theirs.mkdir()
    (theirs / "thesis.tex").write_text("mine\n")
    with pytest.raises(InputError, match="not written by calib"):
        fileio.write_folder(out, FILES, force=True)
    assert (theirs / "thesis.tex").read_text() == "mine\n" and tree(out) == before


def test_two_runs_into_one_output_cannot_interleave(previous):
    out, before = previous
    with fileio._lock(fileio._absolute(out)):
        with pytest.raises(InputError, match="another calib run is writing it"):
            fileio.write_folder(out, FILES, force=True)
    assert tree(out) == before


def test_force_never_replaces_user_data_or_goes_through_a_symlink(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "data.csv").write_text("1,2\n")
    with pytest.raises(InputError, match="not written by calib"):
        fileio.write_folder(mine, FILES, force=True)
    link = tmp_path / "link"
    target = tmp_path / "target"
    fileio.write_folder(target, {"a.txt": "a\n"})
    link.symlink_to(target)
    with pytest.raises(InputError, match="symbolic link"):
        fileio.write_folder(link, FILES, force=True)
    assert (mine / "data.csv").read_text() == "1,2\n" and tree(target)["a.txt"] == b"a\n"


def test_single_files_are_written_whole_and_not_over_inputs(tmp_path):
    f = tmp_path / "in.csv"
    f.write_text("x\n")
    with pytest.raises(InputError, match="is an input"):
        fileio.write_file(f, "y\n", force=True, inputs=[f])
    with pytest.raises(InputError, match="exists; use --force"):
        fileio.write_file(f, "y\n")
    fileio.write_file(f, "y\n", force=True)
    assert f.read_text() == "y\n" and sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]


def test_ctrl_c_during_identify_exits_130_and_leaves_nothing(tmp_path):
    assert main(["simulate", "aubo_i5", "--out", str(tmp_path / "set"), "--poses", "400", "--validation", "20",
                 "--seed", "5"]) == 0
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "calib.cli", "identify", str(tmp_path / "set"), "--out", str(out)],
                         env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stderr:  # progress lines: the fit has started
        if line.startswith("after:"):
            break
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert err.strip().splitlines()[-1] == "calib identify: interrupted; nothing written"
    assert "Traceback" not in err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["set"]


def test_write_files_into_a_calib_folder_all_or_nothing(tmp_path):
    from calib.fileio import MARKER, write_files

    folder = tmp_path / "out"
    folder.mkdir()
    with pytest.raises(InputError, match="no .calib marker"):  # a folder of the user's is never written into
        write_files(folder, {"a.txt": "new"})
    (folder / MARKER).write_text("calib\n")
    (folder / "a.txt").write_text("old")
    (folder / "b.txt").mkdir()  # the second file cannot be written: the first is not replaced either
    with pytest.raises(InputError, match="b.txt: cannot write"):
        write_files(folder, {"a.txt": "new", "b.txt": "new", "c/d.png": b"new"})
    assert (folder / "a.txt").read_text() == "old"
    assert sorted(p.name for p in folder.iterdir()) == [MARKER, "a.txt", "b.txt"]  # nothing half-written
    write_files(folder, {"a.txt": "new", "c/d.png": b"\x89"})
    assert (folder / "a.txt").read_text() == "new" and (folder / "c" / "d.png").read_bytes() == b"\x89"


def test_a_name_too_long_for_its_temporary_is_refused_before_any_work(tmp_path):
    # a 250-byte folder name: legal, but OUT.partial is not; the fit ran, then failed naming OUT.partial (sweep 5)
    from calib.errors import InputError
    from calib.fileio import check_output, check_output_file

    for check in (check_output, check_output_file):
        with pytest.raises(InputError, match="a name of 250 bytes"):
            check(tmp_path / ("x" * 250))
        check(tmp_path / ("y" * 246))  # fits with the temporary's suffix


@pytest.mark.parametrize("stage", ["write", "rename"])
def test_output_files_are_written_all_or_nothing(tmp_path, monkeypatch, stage):
    # sweep 7: export --urdf A --table B left A written when B could not be; compensate likewise its CSV
    a, b = tmp_path / "a.csv", tmp_path / "b.txt"
    a.write_text("old a")
    real_write, real_replace = Path.write_text, Path.replace

    def write_text(self, *args, **kw):
        if stage == "write" and self.name == ".b.txt.partial":
            raise OSError(28, "No space left on device")
        return real_write(self, *args, **kw)

    def replace(self, target):
        if stage == "rename" and Path(target) == b:
            raise OSError(1, "Operation not permitted")
        return real_replace(self, target)

    monkeypatch.setattr(Path, "write_text", write_text)
    monkeypatch.setattr(Path, "replace", replace)
    with pytest.raises(InputError, match="b.txt: cannot write"):
        fileio.write_output_files({a: "new a", b: "new b"}, force=True)
    assert a.read_text() == "old a" and not b.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]
    monkeypatch.undo()
    fileio.write_output_files({a: "new a", b: "new b"}, force=True)
    assert (a.read_text(), b.read_text()) == ("new a", "new b") and len(list(tmp_path.iterdir())) == 2


def _urdf_model(folder: Path) -> Path:
    """A model file reading a URDF beside it (both inputs of any command given the model)."""
    from calib.robots.model_file import load_model
    from calib.robots.urdf import model_to_urdf

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "arm.urdf").write_text(model_to_urdf(load_model("aubo_i5"), measurement_frame=False))
    (folder / "arm.toml").write_text('urdf = "arm.urdf"\nbase_link = "base_link"\ntip_link = "flange"\n'
                                     'joints = ["j1", "j2", "j3", "j4", "j5", "j6"]\n')
    return folder / "arm.toml"


def test_no_output_replaces_the_urdf_a_model_file_reads(tmp_path, capsys):
    # sweep 9: export, predict and compensate overwrote it (exit 0, the model file then broken), simulate into
    # the folder holding it deleted it; only the model file itself was an input
    model = _urdf_model(tmp_path / "m")
    urdf = model.parent / "arm.urdf"
    before = urdf.read_bytes()
    (tmp_path / "j.csv").write_text("pose,q1,q2,q3,q4,q5,q6\nA,0,10,20,30,40,50\n")
    (tmp_path / "t.csv").write_text("name,x,y,z\nA,300,100,400\n")
    for argv in (["export", str(model), "--urdf", str(urdf)],
                 ["predict", str(model), str(tmp_path / "j.csv"), "--target", "flange", "--out", str(urdf)],
                 ["compensate", str(model), str(tmp_path / "t.csv"), "--nominal", str(model), "--out", str(urdf)],
                 ["simulate", str(model), "--out", str(model.parent), "--poses", "5"]):
        assert main([*argv, "--force"]) == 2
        assert "input of this command" in capsys.readouterr().err
        assert urdf.read_bytes() == before


def test_the_api_simulation_keeps_its_inputs_and_checks_its_controller(tmp_path):
    # sweep 9: calib.simulate deleted the model file it read (the CLI refused), wrote a UR5 cell's re-run with an
    # AUBO-i5's commands, ignored a controller without iso, and took a controller's name for a model (traceback)
    import calib

    model = _urdf_model(tmp_path / "m")
    with pytest.raises(InputError, match="holds an input"):
        calib.simulate(str(model), model.parent, poses=5, validation=0, force=True)
    assert model.is_file() and (model.parent / "arm.urdf").is_file()
    with pytest.raises(InputError, match="robot 'aubo_i5'.*the cell's robot is 'ur5'"):
        calib.simulate("ur5", tmp_path / "s", poses=5, validation=0, iso=True, iso_controller="aubo_i5")
    with pytest.raises(InputError, match="needs --iso"):
        calib.simulate("ur5", tmp_path / "s", poses=5, validation=0, iso_controller="ur5")
    with pytest.raises(InputError, match="--poses 5.5"):
        calib.simulate("ur5", tmp_path / "s", poses=5.5)
    assert not (tmp_path / "s").exists()


def test_a_removal_cut_short_keeps_the_folder_calibs(tmp_path, monkeypatch):
    # CI: a run killed while removing OUT.old (shutil.rmtree took the marker first) left a folder the next run
    # refused as "not written by calib"; the marker now goes last
    from pathlib import Path

    folder = tmp_path / "out.old"
    fileio.write_folder(folder, {f"f{k}.txt": "x\n" for k in range(5)})
    unlink = Path.unlink
    calls = []

    def killed(self, *args, **kwargs):
        calls.append(self.name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return unlink(self, *args, **kwargs)

    monkeypatch.setattr(Path, "unlink", killed)
    with pytest.raises(KeyboardInterrupt):
        fileio._remove_folder(folder)
    monkeypatch.undo()
    assert fileio.MARKER not in calls and fileio.is_calib_folder(folder)
