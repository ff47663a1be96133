"""Residuals that drift or jump with the order of the recording: the instrument or the robot moving during it.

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

A tracker bumped, a reflector re-seated in its nest, is a step rather than a line: :func:`order_step` finds the
split of the poses into a first and a last part (at least ``MIN_PART`` poses each) whose means differ most in
standard errors of their difference (the scatter about the two means, the same serial correlation allowed
for). The largest of the n splits is larger than one split's statistic would be by chance; the thresholds the
callers set (5 standard errors) are far above it for independent noise (99 % quantile 3.9 over 60 poses) and
above it for correlated errors up to a pose-to-pose correlation of about 0.8 (:func:`_inflation`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POSES = 10  # fewer poses than this: no trend is judged
MIN_PART = 5  # poses on either side of a step


@dataclass(frozen=True)
class Trend:
    """The line through the residuals against time: ``drift`` (3,) its change from the first pose to the last
    (the residuals' unit), ``z`` (3,) each coordinate's slope in standard errors, the lag-1 serial correlation
    ``rho`` of the scatter about it, and the number of poses."""

    drift: np.ndarray
    z: np.ndarray
    rho: float
    poses: int


def per_pose(e: np.ndarray, time: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(means (n, d), times (n,), labels (n,)) of the rows e (m, d) of each of the n poses (labels ``pose``
    (m,), rows at ``time`` (m,)), in the order of their mean time; None with fewer than ``MIN_POSES`` poses or no
    time span."""
    labels, inverse = np.unique(pose, return_inverse=True)
    inverse = inverse.ravel()
    if len(labels) < MIN_POSES:
        return None
    n = np.bincount(inverse, minlength=len(labels)).astype(float)
    E = np.stack([np.bincount(inverse, e[:, c], len(labels)) for c in range(e.shape[1])], axis=1) / n[:, None]
    t = np.bincount(inverse, time, len(labels)) / n
    order = np.argsort(t, kind="stable")
    return (E[order], t[order], labels[order]) if t.max() > t.min() else None


def _inflation(u: np.ndarray, E: np.ndarray) -> tuple[float, float]:
    """(lag-1 serial correlation rho of the series E (n, d) about its fitted model, u (n, d), pooled over the
    columns, and Bartlett's AR(1) variance factor (1 + rho) / (1 - rho), 1 for rho <= 0). rho from the von
    Neumann ratio, ``1 - var(diff E) / (2 var(u))``, with a robust (median absolute deviation) variance of the
    successive differences of E itself: a step is one large difference among n - 1 and barely moves it. The fitted
    step or line absorbs part of the slow wander of strongly correlated errors, so rho still reads them somewhat
    low: measured null rates of z > 5 (2000 AR(1) series of 60 poses) 0.7 % / 2.1 % / 10 % for the step at phi =
    0.5 / 0.8 / 0.95 (with the plain lag-1 correlation of u: 0.6 / 2.6 / 18 %), 0.1 / 0.5 / 6.9 % for the line;
    over 200 poses at most 3 %. (rho taken about the series' mean instead brings them to 0.1 % but caps a step's z
    near sqrt(n / 2), whatever its size: 5.5 for 60 poses.)"""
    var_u = float(np.mean(np.sum(u * u, axis=1)))
    if var_u == 0:  # the model through every point: no scatter to be correlated
        return 0.0, 1.0
    d = np.diff(E, axis=0)
    var_d = np.sum((1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)) ** 2)
    rho = float(np.clip(1 - var_d / (2 * var_u), -1.0, 1.0))
    return rho, (1 + rho) / (1 - rho) if 0 < rho < 1 else (np.inf if rho >= 1 else 1.0)


def _z(value: np.ndarray, se: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):  # no scatter at all: an infinite z
        return np.where(se > 0, np.abs(value) / se, np.where(value != 0, np.inf, 0.0))


def order_trend(e: np.ndarray, time: np.ndarray, pose: np.ndarray) -> Trend | None:
    """The :class:`Trend` of residuals e (m, 3) measured at ``time`` (m,) (s, or row numbers), rows of a pose
    sharing ``pose`` (m,) labels; None with fewer than ``MIN_POSES`` poses or when every pose has one time."""
    series = per_pose(e, time, pose)
    return None if series is None else series_trend(series[0], series[1])


def series_trend(E: np.ndarray, t: np.ndarray) -> Trend:
    """The :class:`Trend` of pose means E (n, d) at times t (n,), in time order (:func:`per_pose`)."""
    tau = (t - t.mean()) / (t[-1] - t[0])
    sxx = float(tau @ tau)
    slope = tau @ (E - E.mean(axis=0)) / sxx  # (3,), per span: the change from the first pose to the last
    u = E - E.mean(axis=0) - np.outer(tau, slope)  # the scatter about the line
    rho, inflation = _inflation(u, E)
    s2 = np.sum(u * u, axis=0) / (len(t) - 2)
    # a column without scatter is an exact line, whatever rho says (inf x 0 is not a variance)
    var = inflation * s2 if np.isfinite(inflation) else np.where(s2 > 0, np.inf, 0.0)
    return Trend(slope, _z(slope, np.sqrt(var / sxx)), rho, len(t))


@dataclass(frozen=True)
class Step:
    """The largest step in a series of pose means: the first pose after it (``at``, its index in time order), the
    ``shift`` (d,) of the later poses' mean from the earlier ones', each coordinate's shift in
    standard errors ``z`` (d,), the serial correlation ``rho`` of the scatter about the two means, the number
    of poses, and ``versus_line`` (d,): each coordinate's sum of squares about the two means over that about
    the least-squares line in time (below 1: a step fits the series better than a line; a smooth variation, as
    an unmodelled error along poses ordered by a joint, fits a line as well or better)."""

    at: int
    shift: np.ndarray
    z: np.ndarray
    rho: float
    poses: int
    versus_line: np.ndarray


def order_step(E: np.ndarray, t: np.ndarray) -> Step | None:
    """The :class:`Step` of pose means E (n, d) at times t (n,) (:func:`per_pose`) of largest total z^2 over the
    splits with ``MIN_PART`` poses on either side; None when there are fewer than twice that."""
    n = len(E)
    if n < 2 * MIN_PART:
        return None
    k = np.arange(MIN_PART, n - MIN_PART + 1)  # the first pose after the step
    E = E - E.mean(axis=0)  # centred: the running sums' squares cancel less
    c, c2 = np.cumsum(E, axis=0), np.cumsum(E * E, axis=0)
    before, after = c[k - 1] / k[:, None], (c[-1] - c[k - 1]) / (n - k)[:, None]
    sse = c2[-1] - k[:, None] * before ** 2 - (n - k)[:, None] * after ** 2  # (splits, d) about the two means
    se = np.sqrt(np.maximum(sse, 0.0) / (n - 2) * (1 / k + 1 / (n - k))[:, None])
    z = _z(after - before, se)
    best = int(np.argmax(np.sum(np.minimum(z, 1e150) ** 2, axis=1)))  # an exact step (no scatter) first
    at = int(k[best])
    u = E - np.where(np.arange(n)[:, None] < at, before[best], after[best])
    rho, inflation = _inflation(u, E)
    tau = t - t.mean()
    line = E - E.mean(axis=0) - np.outer(tau, tau @ (E - E.mean(axis=0)) / max(float(tau @ tau), 1e-300))
    with np.errstate(divide="ignore", invalid="ignore"):
        versus = np.sum(u * u, axis=0) / np.sum(line * line, axis=0)
    with np.errstate(invalid="ignore"):  # an exact step in a coordinate (z inf) stays one whatever rho says
        zs = np.where(np.isinf(z[best]), z[best], z[best] / np.sqrt(inflation))
    return Step(at, after[best] - before[best], zs, rho, n, np.where(np.isfinite(versus), versus, 1.0))
