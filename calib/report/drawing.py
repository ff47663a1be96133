"""Drawing the report's figures (:mod:`calib.report.figures`) in worker processes.

Drawing is most of a report's time, and importing matplotlib is most of a command's start-up. Where the
platform forks and two CPUs are ours, :class:`Drawers` forks one worker when made: it imports matplotlib and
draws a first figure (the fonts) on the CPU the command leaves free while the command reads its data and fits
(at a lower priority, ``NICE``, so that on a busy machine it takes none of the fit's).
When the figures are asked for, that warm worker forks the others, which start with matplotlib loaded, and
they draw side by side, each taking the next figure as it finishes one, while the command goes on
(:meth:`Drawers.submit`: it writes its other files meanwhile). (Two workers importing matplotlib
from the start would take the command's CPU while it fits.) This module does not import matplotlib: the
command's own process never needs it. Elsewhere (one CPU, no fork) the figures are drawn one after the other
in the calling process.

A job is ``(name of a function of calib.report.figures, arguments)``; the function returns PNG bytes.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import pickle
import struct
import threading
import traceback
import warnings
from collections.abc import Callable

from calib.errors import CalibError

FIGURES = "calib.report.figures"
WORKERS = 2
_INDEX = struct.Struct("<i")  # a job's number in the job pipe: 4 bytes, read atomically from a pipe


def _figures():
    """calib.report.figures, imported with MPLBACKEND out of the environment: the figures are drawn on Agg
    canvases, never through pyplot, and a backend named for interactive use elsewhere (an unknown one would stop
    matplotlib loading) is not theirs to check."""
    saved = os.environ.pop("MPLBACKEND", None)
    try:
        return importlib.import_module(FIGURES)
    finally:
        if saved is not None:
            os.environ["MPLBACKEND"] = saved


#: The drawing worker's (and its forks') niceness above the command's: it imports matplotlib while the command
#: fits, on the CPU the fit leaves free. With one competing CPU-bound process on 2 cores, 12 runs each, the fit's
#: solve_s at 1 000 poses: 51-124 ms at the same priority, 45-100 at +5, 47-58 at +10, against 48-54 quiet; the
#: price, the figures drawn after the fit slower there: the command 2.0-2.3 s, 2.5-2.6, 2.7-2.9 (quiet: 1.5-1.6).
NICE = 10


class FigureError(RuntimeError):
    """A figure the drawing process failed to draw: ``name``, and ``reason`` (the error's last line); the message
    holds the worker's whole traceback."""

    def __init__(self, name: str, trace: str):
        lines = trace.strip().splitlines()
        self.name, self.reason = name, lines[-1] if lines else "no message"
        super().__init__(f"drawing figure {name!r} failed:\n{trace}")


def _draw(function: str, args: tuple) -> bytes:
    with warnings.catch_warnings():  # matplotlib's RuntimeWarnings are no message of the command's (one line on
        warnings.simplefilter("ignore")  # stderr for an error): a figure that cannot be drawn fails, and says why
        return getattr(_figures(), function)(*args)


def _draw_here(name: str, job: tuple) -> bytes:
    """:func:`_draw` in this process, a failure a :class:`FigureError` as from the workers."""
    try:
        return _draw(*job)
    except Exception:  # noqa: BLE001 - whatever matplotlib raises: the figure named, the reason said
        raise FigureError(name, traceback.format_exc()) from None


def _forks_in_parallel() -> bool:
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cpus >= WORKERS and "fork" in multiprocessing.get_all_start_methods()


def _take_and_draw(jobs: list, queue: int) -> dict:
    """{job number: PNG bytes or the traceback text of its failure} of the jobs whose numbers this process
    reads from the pipe ``queue`` until it is empty."""
    out = {}
    while len(data := os.read(queue, _INDEX.size)) == _INDEX.size:
        k = _INDEX.unpack(data)[0]
        try:
            out[k] = _draw(*jobs[k])
        except Exception:  # noqa: BLE001 - a figure's failure goes back to the command, which raises it
            out[k] = traceback.format_exc()
    return out


def _draw_all(jobs: list, workers: int) -> dict:
    """{job number: PNG bytes or traceback text} of ``jobs``, drawn by this process and ``workers - 1`` forks
    of it taking jobs from one pipe."""
    queue, feed = os.pipe()
    for k in range(len(jobs)):
        os.write(feed, _INDEX.pack(k))
    os.close(feed)
    children = []
    for _ in range(min(workers, len(jobs)) - 1):
        back, give = os.pipe()
        pid = os.fork()
        if pid == 0:  # a child: draw, send the figures back, leave without running the parent's cleanup
            code = 1
            try:
                os.close(back)
                with os.fdopen(give, "wb") as f:
                    pickle.dump(_take_and_draw(jobs, queue), f)
                code = 0
            finally:
                os._exit(code)
        os.close(give)
        children.append((pid, back))
    out = _take_and_draw(jobs, queue)
    for pid, back in children:
        with os.fdopen(back, "rb") as f:
            out.update(pickle.load(f))
        os.waitpid(pid, 0)
    os.close(queue)
    return out


def _serve(conn, workers: int, parents) -> None:
    """The first worker: matplotlib imported and its fonts loaded, then each job list received drawn (with
    forks of itself) and sent back, until None, or until the command is gone (killed: ``parents``, its end of
    the pipe the fork copied, is closed here, so that its death ends the pipe)."""
    parents.close()
    os.nice(NICE)  # below the fit it overlaps: on a busy machine the fit keeps its core
    _figures().empty()
    try:
        while (jobs := conn.recv()) is not None:
            conn.send(_draw_all(jobs, workers))
    except (EOFError, OSError):  # the command ended without saying so (its pipe closed, broken or reset)
        pass


class Drawers:
    """The figure workers of one command (``workers`` of them at drawing time, one before), started when made
    (or none where they cannot run in parallel); a context manager: left normally, the worker finishes; left
    by an exception, it is stopped at once."""

    def __init__(self, parallel: bool | None = None, workers: int = WORKERS):
        parallel = _forks_in_parallel() if parallel is None else parallel
        self._process = self._conn = None
        self._pending = None  # the thread sending a batch submitted and not yet collected
        if parallel:
            context = multiprocessing.get_context("fork")
            self._conn, theirs = context.Pipe()
            self._process = context.Process(target=_serve, args=(theirs, workers, self._conn), daemon=True)
            self._process.start()
            theirs.close()

    def submit(self, jobs: dict) -> Callable[[], dict]:
        """Start drawing ``jobs`` {name: (function name, arguments)}; returns the function that waits for them and
        gives {name: PNG bytes}. In the workers if there are (the caller works on meanwhile; one batch at a
        time), else drawn in this process when that function is called."""
        names = list(jobs)
        if self._process is None:
            return lambda: {name: _draw_here(name, jobs[name]) for name in names}
        if self._pending is not None:
            raise RuntimeError("Drawers.submit: the figures submitted before were not collected")
        # sent by a thread: the pipe holds 64 KB, and a worker still loading matplotlib reads nothing yet
        sender = threading.Thread(target=self._send, args=([jobs[n] for n in names],), daemon=True)
        sender.start()
        self._pending = sender

        def collect() -> dict:
            sender.join()
            try:
                drawn = self._conn.recv()
            except EOFError:  # the worker ended without answering (killed, or matplotlib failed to load)
                self._process.join(1.0)
                raise CalibError(f"drawing the report's figures: the drawing process stopped (exit code "
                                 f"{self._process.exitcode}) before it sent them; nothing written") from None
            self._pending = None
            for k, name in enumerate(names):
                if isinstance(drawn[k], str):
                    raise FigureError(name, drawn[k])
            return {name: drawn[k] for k, name in enumerate(names)}
        return collect

    def _send(self, batch: list) -> None:
        try:
            self._conn.send(batch)
        except OSError:  # the worker was stopped (the command failed): nothing to send to
            pass

    def render(self, jobs: dict) -> dict:
        """{name: PNG bytes} of ``jobs`` {name: (function name, arguments)}, in the workers if there are."""
        return self.submit(jobs)()

    def close(self, failed: bool = False) -> None:
        if self._process is not None:
            if failed:
                self._process.terminate()
                if self._pending is not None:  # its send ends (broken pipe) with the worker
                    self._pending.join()
            else:
                if self._pending is not None:  # drawn and never asked for: taken, so that the worker can finish
                    self._pending.join()
                    self._conn.recv()
                self._conn.send(None)
            self._process.join()
            self._conn.close()
            self._process = self._conn = None

    def __enter__(self) -> Drawers:
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(failed=kind is not None)


def render(jobs: dict, drawers: Drawers | None = None) -> dict:
    """{name: PNG bytes} of ``jobs`` (see :meth:`Drawers.render`): with the given workers, else with workers
    started for these figures alone when there are enough of them to gain from it."""
    if drawers is not None:
        return drawers.render(jobs)
    with Drawers(parallel=len(jobs) >= 3 and _forks_in_parallel()) as own:
        return own.render(jobs)
