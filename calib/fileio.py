"""Output folders written whole or not at all."""

from __future__ import annotations

import shutil
from pathlib import Path

from calib.errors import InputError


def write_folder(out, files: dict[str, str | bytes], force: bool = False) -> None:
    """Write files (relative name -> text or bytes) into the folder ``out``, all or nothing.

    The files are staged in a sibling folder and renamed into place; an existing ``out`` is an error
    unless ``force``, in which case it is replaced only once the new folder is complete.
    """
    out = Path(out)
    if out.exists() and not force:
        raise InputError(f"{out}: output folder exists; use --force to replace it")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        for name, content in files.items():
            path = tmp / name
            path.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, bytes):
                path.write_bytes(content)
            else:
                path.write_text(content)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(out.name + ".old")
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old)
    else:
        tmp.rename(out)


def write_files(folder, files: dict[str, str | bytes]) -> None:
    """Write files (relative name -> text or bytes) into an existing folder, each replaced whole (written
    beside it, then renamed over it)."""
    folder = Path(folder)
    for name, content in files.items():
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".partial")
        tmp.write_bytes(content) if isinstance(content, bytes) else tmp.write_text(content)
        tmp.replace(target)
