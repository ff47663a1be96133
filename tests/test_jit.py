"""The compiled-code cache (identification/jit.py): hit, miss, corrupt file, concurrent writers, ownership and
permission checks, the key, and the fallback to CasADi's interpreter with its one-line notice."""

import multiprocessing
import os
import platform
import stat
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from identification import jit

HAS_CC = jit.shutil.which("cc") is not None or jit.shutil.which("gcc") is not None
needs_cc = pytest.mark.skipif(not HAS_CC, reason="no C compiler on PATH")


def _function(k: float = 2.0) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function(f"calib_test_{str(k).replace('.', '_')}", [x], [k * ca.sin(x) + x ** 2])


def _value(f):
    return np.array(f(ca.DM([0.1, 0.2, 0.3]))).ravel()


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "jit"
    monkeypatch.setenv("CALIB_JIT_CACHE", str(folder))
    monkeypatch.delenv("CALIB_JIT", raising=False)
    return folder


@needs_cc
def test_miss_then_hit(cache):
    f = _function()
    g, path = jit.build(f)
    assert path.parent == cache and path.is_file()
    assert stat.S_IMODE(os.lstat(cache).st_mode) == 0o700
    np.testing.assert_allclose(_value(g), _value(f), rtol=1e-15)
    mtime = path.stat().st_mtime_ns
    g2, path2 = jit.build(f)  # a hit: loaded, not compiled again
    assert path2 == path and path.stat().st_mtime_ns == mtime
    np.testing.assert_allclose(_value(g2), _value(f), rtol=1e-15)
    _, other = jit.build(_function(3.0))  # another function: another file
    assert other != path and len(list(cache.glob("*.so"))) == 2


@needs_cc
@pytest.mark.parametrize("content", [b"not a shared object", b"\x7fELF\x02\x01\x01" + bytes(50)])
def test_corrupt_or_truncated_file_is_compiled_again(cache, content):
    f = _function(4.0 + len(content))  # a function this process has not loaded yet
    path = jit.secure_folder(cache) / jit.shared_object_name(f)
    path.write_bytes(content)
    os.chmod(path, 0o700)
    g, again = jit.build(f)
    assert again == path and path.read_bytes()[:4] == b"\x7fELF" and len(path.read_bytes()) > 1000
    np.testing.assert_allclose(_value(g), _value(f), rtol=1e-15)


def _build_in_child(folder: str, queue) -> None:
    os.environ["CALIB_JIT_CACHE"] = folder
    g, path = jit.build(_function(5.0))
    queue.put((str(path), _value(g).tolist()))


@needs_cc
def test_concurrent_writers(cache):
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_build_in_child, args=(str(cache), queue)) for _ in range(4)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert len({r[0] for r in results}) == 1  # one file, the same for every writer
    for _, v in results:
        np.testing.assert_allclose(v, _value(_function(5.0)), rtol=1e-15)
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("tmp*"))


def test_a_folder_others_can_write_is_refused(cache):
    cache.mkdir(mode=0o700)
    os.chmod(cache, 0o777)
    with pytest.raises(jit.JitUnavailable, match="writable by group or others"):
        jit.secure_folder(cache)


def test_a_symlinked_folder_is_refused(tmp_path):
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(jit.JitUnavailable, match="symbolic link"):
        jit.secure_folder(link)


@needs_cc
@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0, reason="needs root to plant another user's file")
def test_a_file_owned_by_someone_else_is_never_loaded(cache, capsys):
    f = _function()
    _, path = jit.build(f)
    os.chown(path, 12345, 12345)  # planted by another user
    g, status = jit.compiled(f)
    assert not status.compiled and "owned by uid 12345" in status.reason
    assert g is f  # the interpreter, not the planted code
    assert "owned by uid 12345" in capsys.readouterr().err


def test_the_key_holds_compiler_and_machine(monkeypatch):
    a = jit.cache_key("int f;", "gcc 12")
    assert jit.cache_key("int f;", "clang 17") != a
    monkeypatch.setattr(platform, "machine", lambda: "riscv64")
    assert jit.cache_key("int f;", "gcc 12") != a


def test_compile_failure_falls_back_with_one_notice(cache, monkeypatch, capsys):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    jit._compiler.cache_clear()
    jit._WARNED.clear()
    f = _function(7.0)
    g, status = jit.compiled(f)
    assert g is f and not status.compiled and "no C compiler" in status.reason
    g2, _ = jit.compiled(_function(8.0))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("calib: warning: compiled CasADi functions unavailable")
    with pytest.raises(jit.JitUnavailable):
        jit.compiled(f, compile=True)
    jit._compiler.cache_clear()


def test_turned_off(monkeypatch):
    monkeypatch.setenv("CALIB_JIT", "0")
    f = _function()
    g, status = jit.compiled(f)
    assert g is f and status == jit.JitStatus(False)


@needs_cc
def test_result_json_says_whether_the_code_was_compiled(tmp_path):
    """calib identify records the compiled state in result.json (solver.compiled); off with CALIB_JIT=0."""
    import json

    from calib.cli import main

    assert main(["simulate", "ur5", "--out", str(tmp_path / "s"), "--poses", "15", "--validation", "0"]) == 0
    env = dict(os.environ, CALIB_JIT="0")
    out = subprocess.run([sys.executable, "-m", "calib.cli", "identify", str(tmp_path / "s"), "--quiet", "--out",
                          str(tmp_path / "o")], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "o" / "result.json").read_text())["solver"]["compiled"] is False
    assert main(["identify", str(tmp_path / "s"), "--quiet", "--out", str(tmp_path / "o2")]) == 0
    assert json.loads((tmp_path / "o2" / "result.json").read_text())["solver"]["compiled"] is True


@needs_cc
def test_flange_functions_load_through_the_link_without_being_built(cache, monkeypatch):
    # a second process (a new FlangeFunctions) finds the shared objects by the chain and the code, without
    # building the expression graphs; any change to the chain misses; a stale or doubtful link is a miss
    from dataclasses import replace

    from calib.robots.model_file import load_model
    from identification.flange import FlangeFunctions

    chain = load_model("ur5").chain
    first = FlangeFunctions(chain)
    q = np.linspace(0.1, 0.6, 6)
    args = [q, np.zeros(6), np.zeros(first.n_kin), np.zeros(6),
            first.trig(np.zeros(first.n_kin))]
    expected = [np.array(v) for v in first.function("flange")(*args)]
    links = sorted(cache.glob("*.link"))
    assert len(links) == 2 and all(stat.S_IMODE(os.lstat(p).st_mode) == 0o600 for p in links)

    built = []
    original = FlangeFunctions._symbolic
    monkeypatch.setattr(FlangeFunctions, "_symbolic", lambda self, n: built.append(n) or original(self, n))
    again = FlangeFunctions(chain)
    got = [np.array(v) for v in again.function("flange")(*args)]
    assert built == [] and again.compiled
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)

    moved = replace(chain, joints=(replace(chain.joints[0], d=chain.joints[0].d + 1e-12),) + chain.joints[1:])
    FlangeFunctions(moved).function("flange")
    assert built == ["flange", "flange_jacobian"]  # another chain: built (and its own links written)

    built.clear()
    for p in cache.glob("*.so"):  # the shared objects gone: the links are stale, the functions built again
        p.unlink()
    FlangeFunctions(chain).function("flange")
    assert sorted(built) == ["flange", "flange_jacobian"]

    built.clear()
    for p in links:
        p.write_text("../../elsewhere/evil_0123456789abcdef01234567.so")  # not a file of the cache
    FlangeFunctions(chain).function("flange")
    assert sorted(built) == ["flange", "flange_jacobian"]

    built.clear()
    for p in links:
        os.chmod(p, 0o666)  # writable by others: not trusted
    FlangeFunctions(chain).function("flange")
    assert sorted(built) == ["flange", "flange_jacobian"]
    assert all(stat.S_IMODE(os.lstat(p).st_mode) == 0o600 for p in links)  # written again, private
