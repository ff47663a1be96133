"""Residuals that drift with the order of the recording: the instrument or the robot moving during it.

A kinematic model explains errors that depend on the pose; a tracker whose stand creeps, or a robot warming up
over an hour, adds an error that depends on *when* a row was measured. The fit absorbs what of it resembles a
kinematic error and leaves the rest in the residuals, where it is blamed on the model. The test here looks for
it there: the residuals (one mean per pose, so that a pose's repeated readings count once) against the time of
each pose (its rows' timestamps, else its place in the file), a straight line per coordinate fitted by least
squares, its slope judged against its standard error. Poses measured one after another resemble each other (a
designed set is in travel order, and an error the model lacks then varies smoothly along it): the standard
error allows for the lag-1 serial correlation of the scatter about the line, ``(1 + rho) / (1 - rho)`` times
the variance of independent scatter (Bartlett's AR(1) factor), so that a smooth unmodelled error, strongly
correlated from pose to pose, does not pass for a trend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POSES = 10  # fewer poses than this: no trend is judged


@dataclass(frozen=True)
class Trend:
    """The line through the residuals against time: ``drift`` (3,) its change from the first pose to the last
    (the residuals' unit), ``z`` (3,) each coordinate's slope in standard errors, the lag-1 serial correlation
    ``rho`` of the scatter about it, and the number of poses."""

    drift: np.ndarray
    z: np.ndarray
    rho: float
    poses: int


def order_trend(e: np.ndarray, time: np.ndarray, pose: np.ndarray) -> Trend | None:
    """The :class:`Trend` of residuals e (m, 3) measured at ``time`` (m,) (s, or row numbers), rows of a pose
    sharing ``pose`` (m,) labels; None with fewer than ``MIN_POSES`` poses or when every pose has one time."""
    labels, inverse = np.unique(pose, return_inverse=True)
    inverse = inverse.ravel()
    n = np.bincount(inverse, minlength=len(labels)).astype(float)
    if len(labels) < MIN_POSES:
        return None
    E = np.stack([np.bincount(inverse, e[:, c], len(labels)) for c in range(3)], axis=1) / n[:, None]
    t = np.bincount(inverse, time, len(labels)) / n
    order = np.argsort(t, kind="stable")
    E, t = E[order], t[order]
    span = t[-1] - t[0]
    if span <= 0:
        return None
    tau = (t - t.mean()) / span
    sxx = float(tau @ tau)
    slope = tau @ (E - E.mean(axis=0)) / sxx  # (3,), per span: the change from the first pose to the last
    u = E - E.mean(axis=0) - np.outer(tau, slope)  # the scatter about the line
    rho = float(np.sum(u[1:] * u[:-1]) / max(np.sum(u * u), 1e-300))
    inflation = (1 + rho) / (1 - rho) if 0 < rho < 1 else (np.inf if rho >= 1 else 1.0)
    s2 = np.sum(u * u, axis=0) / (len(t) - 2)
    se = np.sqrt(inflation * s2 / sxx)
    with np.errstate(divide="ignore", invalid="ignore"):  # a line through every pose: an infinite z
        z = np.where(se > 0, np.abs(slope) / se, np.where(slope != 0, np.inf, 0.0))
    return Trend(slope, z, rho, len(t))
