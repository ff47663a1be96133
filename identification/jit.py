"""Compiled CasADi functions: C code generation, a C compiler, and a disk cache of the shared objects.

The C code CasADi generates for a function is compiled once with ``$CC`` (default ``cc``, else ``gcc``) and
kept in a cache folder, named by a hash of the code, the compiler flags, the CasADi version, the compiler's
identity (path and ``--version``) and the machine (``platform.machine()``, ``sys.platform``); later builds of
the same function load it. The compiled code evaluates the same expression graph (no fast-math, no FMA
contraction).

The cache folder is ``$CALIB_JIT_CACHE``, else ``$XDG_CACHE_HOME/calib/jit`` (``~/.cache/calib/jit``), else
``<tmp>/calib-jit-<uid>``. A shared object is loaded into the process and run, so the folder must be the
user's own: it is created with mode 0700, and a folder or file that is a symlink, is owned by another user,
or is writable by group or others is refused (never loaded). A file that fails to load (truncated, corrupt)
is replaced by a fresh compilation. Concurrent writers are safe: each compiles in a private temporary folder
and renames its result into place atomically. A small link file (:func:`remember`, :func:`find`) records which
shared object a function built from given inputs compiled to, so that a later run loads it without building
the function's expression graph and generating its code (0.1 s for the flange functions); it is keyed by a
hash of everything the function is made from, held to the same checks, and any doubt is a miss.

``CALIB_JIT=0`` turns compilation off. When compilation is wanted but fails, the function is evaluated by
CasADi's virtual machine (4-10x slower): said once per reason on stderr, and recorded in the
:class:`JitStatus` that callers report.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import re
import shutil
import stat
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

# -O1: the flange Jacobian's generated code (70 KB of straight-line C) compiles in 0.8-0.9 s against 1.3 s at
# -O2, which a first run waits for, and evaluates 4 % slower (9.4 against 9.0 ms for 5 000 poses, best of 15)
FLAGS = ("-O1", "-fPIC", "-shared", "-ffp-contract=off")
_WARNED: set[str] = set()


class JitUnavailable(RuntimeError):
    """Compilation or loading failed; the message says why."""


@dataclass(frozen=True)
class JitStatus:
    """Whether a function runs as compiled C, and why not when it does not."""

    compiled: bool
    reason: str | None = None  # None when compiled, or when compilation was turned off (``CALIB_JIT=0``)
    path: str | None = None  # the shared object loaded


def enabled() -> bool:
    """Whether compilation is wanted (``CALIB_JIT`` is not ``0``)."""
    return os.environ.get("CALIB_JIT", "1") != "0"


def wanted(compile: bool | None) -> bool:
    """Whether a function is to be compiled: ``compile`` True or False as given, None unless ``CALIB_JIT=0``."""
    return enabled() if compile is None else compile


def cache_folders() -> list[Path]:
    """The cache folders to try, in order (see the module docstring)."""
    env = os.environ.get("CALIB_JIT_CACHE")
    if env:
        return [Path(env)]
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return [Path(root) / "calib" / "jit", Path(tempfile.gettempdir()) / f"calib-jit-{uid}"]


def _owned_and_private(st: os.stat_result) -> str | None:
    """Why a file or folder (its lstat) must not be trusted, or None."""
    if stat.S_ISLNK(st.st_mode):
        return "is a symbolic link"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"is owned by uid {st.st_uid}, not by this user"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return "is writable by group or others"
    return None


def secure_folder(folder: Path) -> Path:
    """``folder``, created with mode 0700 if absent; JitUnavailable when it cannot be trusted."""
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        folder.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(folder)
    except OSError as exc:
        raise JitUnavailable(f"cache folder {folder}: {exc.strerror or exc}") from None
    if not stat.S_ISDIR(st.st_mode) and not stat.S_ISLNK(st.st_mode):
        raise JitUnavailable(f"cache folder {folder}: not a folder")
    why = _owned_and_private(st)
    if why:
        raise JitUnavailable(f"cache folder {folder} {why}: refused")
    return folder


@functools.lru_cache(maxsize=4)
def _compiler(cc_name: str) -> tuple[str, str]:
    """(path, identity) of a C compiler; JitUnavailable when there is none."""
    cc = shutil.which(cc_name) or (shutil.which("gcc") if cc_name == "cc" else None)
    if cc is None:
        raise JitUnavailable(f"no C compiler ({cc_name}{', gcc' if cc_name == 'cc' else ''}) on PATH")
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise JitUnavailable(f"C compiler {cc}: {exc}") from None
    return cc, f"{os.path.realpath(cc)} {out.splitlines()[0] if out else ''}"


def cache_key(source: str, compiler_identity: str) -> str:
    """Hash naming a compiled function: its code, the flags, CasADi, the compiler and the machine."""
    parts = [source, " ".join(FLAGS), ca.__version__, compiler_identity, platform.machine(), sys.platform]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:24]


def _compile(cc: str, source: str, folder: Path, target: Path) -> None:
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        c_file, out = Path(tmp) / "f.c", Path(tmp) / "f.so"
        c_file.write_text(source)
        try:
            subprocess.run([cc, *FLAGS, str(c_file), "-o", str(out), "-lm"], check=True, capture_output=True,
                           timeout=300)
        except subprocess.CalledProcessError as exc:
            first = (exc.stderr or b"").decode(errors="replace").strip().splitlines()
            raise JitUnavailable(f"{cc} failed: {first[0] if first else exc}") from None
        except (OSError, subprocess.SubprocessError) as exc:
            raise JitUnavailable(f"{cc}: {exc}") from None
        os.chmod(out, 0o700)
        os.replace(out, target)  # atomic: concurrent builds of the same code are harmless


def _load(name: str, path: Path) -> ca.Function:
    """The compiled function in ``path``, if the file can be trusted and loads."""
    st = os.lstat(path)
    why = _owned_and_private(st)
    if why or not stat.S_ISREG(st.st_mode):
        raise JitUnavailable(f"compiled function {path} {why or 'is not a regular file'}: refused")
    try:
        return ca.external(name, str(path))
    except RuntimeError as exc:
        raise ValueError(str(exc).strip().splitlines()[0] if str(exc).strip() else "cannot load") from None


def _generate(f: ca.Function) -> tuple[str, str, str]:
    """(compiler, C source, shared-object file name) of a function."""
    cc, identity = _compiler(os.environ.get("CC") or "cc")
    gen = ca.CodeGenerator(f"{f.name()}.c", {"with_header": False})
    gen.add(f)
    source = gen.dump()
    return cc, source, f"{f.name()}_{cache_key(source, identity)}.so"


def shared_object_name(f: ca.Function) -> str:
    """The cache's file name for ``f`` (its key); JitUnavailable without a compiler."""
    return _generate(f)[2]


_LINKED = re.compile(r"[A-Za-z0-9_]+_[0-9a-f]{24}\.so")


def _link_name(function_name: str, digest: str) -> str:
    """The link file of a function built from inputs hashed to ``digest``: keyed like a shared object (flags,
    CasADi, compiler, machine), so that any change to those misses."""
    return f"{function_name}_{cache_key(digest, _compiler(os.environ.get('CC') or 'cc')[1])}.link"


def find(function_name: str, digest: str) -> tuple[ca.Function, Path] | None:
    """(the compiled function, its shared object) recorded by :func:`remember` for ``digest`` (a hash of
    everything that determines the function: its builder's code and inputs), loaded without building the
    function; None on any miss (no compiler, no link, a link or file not to be trusted, a file gone)."""
    try:
        link = _link_name(function_name, digest)
    except JitUnavailable:
        return None
    for folder in cache_folders():
        try:
            path = secure_folder(folder) / link
            st = os.lstat(path)
            if _owned_and_private(st) or not stat.S_ISREG(st.st_mode):
                continue
            target = path.read_text().strip()
            if _LINKED.fullmatch(target) and (path.parent / target).is_file():
                return _load(function_name, path.parent / target), path.parent / target
        except (JitUnavailable, ValueError, OSError):
            continue
    return None


def remember(function_name: str, digest: str, shared_object: Path) -> None:
    """Record that the function of ``digest`` is compiled in ``shared_object`` (a file of the cache), for
    :func:`find`; written whole (a temporary file renamed into place). Nothing when it cannot be written: the
    link only saves the next run the building of the function."""
    try:
        link = shared_object.parent / _link_name(function_name, digest)
        fd, tmp = tempfile.mkstemp(dir=shared_object.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(shared_object.name)
        os.replace(tmp, link)
    except (JitUnavailable, OSError):
        pass


def build(f: ca.Function) -> tuple[ca.Function, Path]:
    """(``f`` compiled, its shared object), loaded from the cache or compiled into it on a miss;
    JitUnavailable when that fails in every cache folder. The file is replaced, never rewritten in place,
    so that processes running the old one are not disturbed."""
    cc, source, name = _generate(f)
    reasons = []
    for folder in cache_folders():
        try:
            folder = secure_folder(folder)
            target = folder / name
            if target.exists() or target.is_symlink():
                try:
                    return _load(f.name(), target), target
                except ValueError:  # truncated or corrupt: compile it again over it
                    target.unlink(missing_ok=True)
            if sys.stderr.isatty():  # a person waits: say why (once per function and process)
                print(f"calib: compiling {f.name()} for this machine, once (cached in {folder}) ...",
                      file=sys.stderr, flush=True)
            _compile(cc, source, folder, target)
            return _load(f.name(), target), target
        except (JitUnavailable, ValueError, OSError) as exc:
            reasons.append(str(exc))
    raise JitUnavailable("; ".join(reasons))


def compiled_all(functions: list[ca.Function], compile: bool | None = None) -> list[tuple[ca.Function, JitStatus]]:
    """:func:`compiled` of several functions at once: the compilers of the ones not in the cache run side by
    side (a first run on a new machine waits for the longest, not for their sum)."""
    if len(functions) < 2:
        return [compiled(f, compile) for f in functions]
    with ThreadPoolExecutor(max_workers=len(functions)) as pool:
        return list(pool.map(lambda f: compiled(f, compile), functions))


def compiled(f: ca.Function, compile: bool | None = None) -> tuple[ca.Function, JitStatus]:
    """(function, status): ``f`` compiled when wanted and possible, else ``f`` itself (CasADi's VM).

    compile: True requires compiled code (JitUnavailable otherwise), False never compiles, None (default)
    compiles unless ``CALIB_JIT=0``, falling back to the VM with a one-line notice on stderr.
    """
    if not wanted(compile):
        return f, JitStatus(False)
    try:
        g, path = build(f)
        return g, JitStatus(True, path=str(path))
    except JitUnavailable as exc:
        if compile:
            raise
        reason = str(exc)
        if reason not in _WARNED:
            _WARNED.add(reason)
            print(f"calib: warning: compiled CasADi functions unavailable ({reason}); using CasADi's interpreter "
                  f"(4-10x slower)", file=sys.stderr)
        return f, JitStatus(False, reason)

