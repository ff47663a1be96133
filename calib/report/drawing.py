"""Drawing the report's figures (:mod:`calib.report.figures`) in two worker processes.

Drawing is most of a report's time, and importing matplotlib is most of a command's start-up. Where the
platform forks and two CPUs are ours, :class:`Drawers` forks two workers that import matplotlib and draw a first
figure (the fonts) while the command reads its data and fits; the figures are then drawn side by side. This
module does not import matplotlib: the command's own process never needs it. Elsewhere (one CPU, no fork)
the figures are drawn one after the other in the calling process.

A job is ``(name of a function of calib.report.figures, arguments)``; the function returns PNG bytes.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os

FIGURES = "calib.report.figures"
WORKERS = 2


def _draw(function: str, args: tuple) -> bytes:
    return getattr(importlib.import_module(FIGURES), function)(*args)


def _warm() -> None:
    """A worker's start: matplotlib imported and its fonts loaded by drawing an empty figure."""
    importlib.import_module(FIGURES).empty()


def _forks_in_parallel() -> bool:
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cpus >= WORKERS and "fork" in multiprocessing.get_all_start_methods()


class Drawers:
    """The figure workers of one command (two, or ``workers``), started when made (or none where they cannot
    run in parallel); a context manager: left normally, the workers finish; left by an exception, they are
    stopped at once."""

    def __init__(self, parallel: bool | None = None, workers: int = WORKERS):
        parallel = _forks_in_parallel() if parallel is None else parallel
        self._pool = multiprocessing.get_context("fork").Pool(workers, initializer=_warm) if parallel else None

    def render(self, jobs: dict) -> dict:
        """{name: PNG bytes} of ``jobs`` {name: (function name, arguments)}, in the workers if there are."""
        if self._pool is None:
            return {name: _draw(f, args) for name, (f, args) in jobs.items()}
        pending = {name: self._pool.apply_async(_draw, (f, args)) for name, (f, args) in jobs.items()}
        return {name: p.get() for name, p in pending.items()}

    def close(self, failed: bool = False) -> None:
        if self._pool is not None:
            if failed:
                self._pool.terminate()
            else:
                self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> Drawers:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        self.close(failed=kind is not None)


def render(jobs: dict, drawers: Drawers | None = None) -> dict:
    """{name: PNG bytes} of ``jobs`` (see :meth:`Drawers.render`): with the given workers, else with workers
    started for these figures alone when there are enough of them to gain from it."""
    if drawers is not None:
        return drawers.render(jobs)
    with Drawers(parallel=len(jobs) >= 3 and _forks_in_parallel()) as own:
        return own.render(jobs)
