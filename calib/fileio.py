"""Outputs written whole or not at all, never over the user's data.

A command's output folder ``OUT`` is written into ``OUT.partial`` and renamed into place; an existing ``OUT`` is
first renamed to ``OUT.old`` and removed once the new one is in place. A run killed at any moment leaves either
the previous ``OUT`` or the new one whole (with ``OUT.partial`` and/or ``OUT.old`` beside it); the next run into
``OUT`` notices those, restores ``OUT`` from ``OUT.old`` when ``OUT`` is missing, removes the rest, and says
so. Two runs into one ``OUT`` cannot interleave: the second gets an error (a lock on ``OUT.lock``, released
when the process ends however it ends).

Every folder calib writes holds a marker file ``.calib``: ``--force`` replaces only a folder with that marker,
never user data. An ``OUT`` that is a symbolic link, lies under a file, equals, contains or lies inside one of
the command's inputs is refused before anything is computed (:func:`check_output`). Single output files are
written beside their target and renamed over it (:func:`write_file`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from pathlib import Path

from calib.errors import InputError

MARKER = ".calib"
MARKER_TEXT = "This folder was written by calib; calib replaces it whole when run with --force.\n"


def _notice(message: str) -> None:
    print(f"calib: {message}", file=sys.stderr)


def _absolute(path) -> Path:
    return Path(os.path.abspath(os.fspath(path)))


def _inside(a: Path, b: Path) -> bool:
    """Whether the (resolved) path a is b or lies inside b."""
    return a == b or b in a.parents


NAME_MAX = 255  # bytes of a file name (Linux, macOS, Windows)
BESIDE = len("..partial")  # bytes the name of the temporary beside an output adds to its name


def _check_path(out: Path, inputs, what: str) -> Path:
    """Refusals common to folders and files; returns ``out`` absolute (symbolic links unresolved)."""
    out = _absolute(out)
    if out.is_symlink():
        raise InputError(f"{out}: is a symbolic link; give the {what} itself")
    size = len(os.fsencode(out.name))
    if size + BESIDE > NAME_MAX:  # the output is written beside itself first, as .NAME.partial or NAME.partial
        raise InputError(f"{out.parent / out.name[:40]}...: a name of {size} bytes; with the {BESIDE} calib adds to "
                         f"write it whole, more than the {NAME_MAX} a file name may have: give a shorter name")
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise InputError(f"{out}: lies under {parent}, which is a file, not a folder")
    real = Path(os.path.realpath(out))
    for item in inputs or ():
        if item is None:
            continue
        src = Path(os.path.realpath(_absolute(item)))
        if real == src:
            raise InputError(f"{out}: is an input of this command ({item}); choose another output")
        if _inside(src, real):
            raise InputError(f"{out}: holds an input of this command ({item}); writing there would replace it")
        if src.is_dir() and _inside(real, src):
            raise InputError(f"{out}: lies inside an input folder of this command ({item}); choose another output")
    return out


def is_calib_folder(path: Path) -> bool:
    """Whether ``path`` is a folder calib wrote (it holds the marker)."""
    return path.is_dir() and not path.is_symlink() and (path / MARKER).is_file()


def check_output(out, inputs=(), force: bool = False) -> Path:
    """Refuse an output folder before any work: a symbolic link, under a file, overlapping the ``inputs``
    (files and folders the command reads), an existing file, an existing folder without ``force``, or one that
    calib did not write. Returns ``out`` as an absolute path."""
    out = _check_path(out, inputs, "folder")
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out}: exists and is a file, not a folder")
        if not force:
            raise InputError(f"{out}: output folder exists; use --force to replace it")
        if not is_calib_folder(out):
            raise InputError(f"{out}: was not written by calib (no {MARKER} marker in it): --force replaces only "
                             f"calib's own output folders; remove it yourself or choose another --out")
    return out


@contextlib.contextmanager
def _lock(out: Path):
    """An exclusive lock on ``OUT.lock`` beside ``out`` (InputError when another run holds it)."""
    import fcntl

    lock_path = out.with_name(out.name + ".lock")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError as exc:
        raise InputError(f"{out}: cannot write there: {exc.strerror or exc}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(f"{out}: another calib run is writing it now; wait for it to finish") from None
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                lock_path.unlink()
    finally:
        os.close(fd)


def _remove_folder(folder: Path) -> None:
    """Remove a folder calib wrote, its marker last: a removal cut short (a killed run) leaves a folder still
    known as calib's, which the next run removes in turn (``shutil.rmtree`` alone took the marker first at
    times, and the next run refused the rest as not calib's)."""
    for child in folder.iterdir():
        if child.name != MARKER:
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    shutil.rmtree(folder)


def _recover(out: Path, notice) -> None:
    """Clean up after a run that was killed while replacing ``out`` (see the module docstring)."""
    old, partial = out.with_name(out.name + ".old"), out.with_name(out.name + ".partial")
    for leftover in (old, partial):
        if leftover.is_symlink() or (leftover.exists() and not leftover.is_dir()):
            raise InputError(f"{leftover}: is in the way of {out} and was not written by calib; remove it")
        if leftover.is_dir() and not is_calib_folder(leftover) and any(leftover.iterdir()):
            raise InputError(f"{leftover}: is in the way of {out} and was not written by calib; remove it")
    if old.is_dir():
        if not out.exists():
            old.rename(out)
            notice(f"restored {out} from {old.name}, left by an interrupted run")
        else:
            _remove_folder(old)
            notice(f"removed {old}, left by an interrupted run")
    if partial.is_dir():
        _remove_folder(partial)
        notice(f"removed {partial}, left by an interrupted run")


def _write_tree(folder: Path, files: dict) -> None:
    for name, content in files.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


def write_folder(out, files: dict[str, str | bytes], force: bool = False, inputs=(), notice=_notice) -> None:
    """Write files (relative name -> text or bytes) as the folder ``out``, all or nothing (module docstring);
    ``inputs``: what the command read (never replaced); ``notice``: where recovery messages go."""
    out = check_output(out, inputs, force)
    with _lock(out):
        _recover(out, notice)
        check_output(out, inputs, force)  # again, under the lock and after the recovery
        partial, old = out.with_name(out.name + ".partial"), out.with_name(out.name + ".old")
        try:
            partial.mkdir()
            (partial / MARKER).write_text(MARKER_TEXT)
            _write_tree(partial, files)
        except OSError as exc:
            shutil.rmtree(partial, ignore_errors=True)
            raise InputError(f"{out}: cannot write: {exc.strerror or exc}") from None
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        if out.exists():
            out.rename(old)
            partial.rename(out)
            _remove_folder(old)
        else:
            partial.rename(out)


def write_files(folder, files: dict[str, str | bytes]) -> None:
    """Write files into an existing folder of calib's (one with its marker), all or nothing, under the folder's
    lock: every file is written beside its target first (a failure removes them all and names the file), then
    each is renamed over its target."""
    folder = _absolute(folder)
    if not is_calib_folder(folder):
        raise InputError(f"{folder}: was not written by calib (no {MARKER} marker in it): only calib's own output "
                         f"folders are written into")
    with _lock(folder):
        written = []
        try:
            for name, content in files.items():
                target = folder / name
                tmp = target.with_name(target.name + ".partial")
                target.parent.mkdir(parents=True, exist_ok=True)
                if target.is_dir() and not target.is_symlink():
                    raise IsADirectoryError(21, "is a folder")
                written.append((tmp, target))
                tmp.write_bytes(content) if isinstance(content, bytes) else tmp.write_text(content)
        except OSError as exc:
            for tmp, _ in written:
                tmp.unlink(missing_ok=True)
            raise InputError(f"{target}: cannot write: {exc.strerror or exc}") from None
        for tmp, target in written:
            tmp.replace(target)


def check_output_file(path, inputs=(), force: bool = False) -> Path:
    """Refuse an output file before any work: a folder, a symbolic link, under a file, one of the inputs, or
    an existing file without ``force``. Returns it absolute."""
    path = _check_path(path, inputs, "file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name")
    if path.exists() and not force:
        raise InputError(f"{path}: exists; use --force to replace it")
    return path


def write_file(path, content: str | bytes, force: bool = False, inputs=()) -> Path:
    """Write one output file whole (:func:`write_output_files`)."""
    return write_output_files({path: content}, force, inputs)[0]


def write_output_files(files: dict, force: bool = False, inputs=()) -> list[Path]:
    """Write output files {path: content}, all or nothing: each checked (:func:`check_output_file`), all
    written beside their targets first (a failure removes every one of them and names the file), then each
    renamed over its target, a replaced file moved aside until all are in (a failure puts them back). Returns
    the paths, absolute."""
    paths = [check_output_file(path, inputs, force) for path in files]
    written = []
    try:
        for path, content in zip(paths, files.values()):
            tmp = path.with_name(f".{path.name}.partial")
            path.parent.mkdir(parents=True, exist_ok=True)
            written.append(tmp)
            tmp.write_bytes(content) if isinstance(content, bytes) else tmp.write_text(content)
    except OSError as exc:
        _remove(written)
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        _remove(written)
        raise
    done = []  # (target, its former content moved aside or None), to put back if a later one fails
    try:
        for tmp, path in zip(written, paths):
            aside = path.with_name(f".{path.name}.old") if path.exists() else None
            if aside is not None:
                path.replace(aside)
            done.append((path, aside))
            tmp.replace(path)
    except OSError as exc:
        for target, aside in reversed(done):
            with contextlib.suppress(OSError):
                aside.replace(target) if aside is not None else target.unlink()
        _remove(written)
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    _remove([aside for _, aside in done if aside is not None])
    return paths


def _remove(paths) -> None:
    for p in paths:
        with contextlib.suppress(OSError):
            p.unlink()
