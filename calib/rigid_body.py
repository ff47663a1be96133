"""Checks of measured rows that need no kinematic model: targets on one rigid body keep their mutual distances,
and a robot at rest reads the same.

- **Distances.** When a pose measures several targets (reflectors or markers fixed to the tool), the distance
  between two of them is the same at every pose, whatever the robot's kinematics. A row's distance to the other
  target of its pose (to the median of that target's readings there, when it was read several times) is compared
  with the median over the poses; one that departs by more than ``threshold`` robust sigmas is off. The robust
  sigma is 1.4826 x the median absolute deviation of the rows' distances, floored at the instrument's own:
  sqrt(2) x the coordinate sigma of the two rows (the difference of two independent points along their line).
  A row whose distances are mostly off is *measurement inconsistent*: a mis-tracked marker, a reflector swapped
  or a beam break, not a model error. A row of a pose with a single target is not checked this way, nor a pair
  whose distance scatters less than ``DERIVED`` of what two independent readings of the declared sigma would
  (the virtual points of one tracked rigid body: their distances are fixed by construction, the test cannot
  fail).
- **Repeated readings.** The readings of a target repeated at one pose (samples, the robot standing still) must
  agree: a reading whose position departs from their coordinate-wise median, or, for a 6-DoF probe, whose
  orientation departs from their medoid (the reading of least total angle to the others; the medoid's own
  deviation is its angle to the reading nearest it), by more than ``threshold`` robust sigmas is inconsistent
  too. The robust sigma is the median deviation of the file's repeated readings / 1.538 (the median of the norm
  of an isotropic normal 3-vector), floored at what the instrument's noise alone gives: its sigma x sqrt(1 - 1/n)
  for a position (a reading less the mean of n), sqrt(2) x its angle sigma for an orientation (a reading less
  another). With two readings that disagree, both are condemned. Agreeing readings only show that the
  instrument read the same thing again, not that it read the right thing: this test condemns rows, it does not
  clear them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.frames import NORM_MEDIAN
from identification.drift import MIN_PART, order_step, per_pose

THRESHOLD = 5.0  # robust sigmas, the threshold of the fit's own outlier rule
DERIVED = 0.1  # a pair whose distance scatters less than this share of two independent readings' is one body's


@dataclass(frozen=True, eq=False)
class RigidBodyCheck:
    """Per row (m,): ``checked`` (its pose measured another target: the distances test it), ``inconsistent``
    (its distances to the other targets of its pose are off, or it disagrees with its repeated readings);
    ``pairs``: the target pairs compared."""

    checked: np.ndarray
    inconsistent: np.ndarray
    pairs: tuple[tuple[str, str], ...]


def check(pose, target, xyz, sigma, R=None, angle_sigma: float | None = None,
          threshold: float = THRESHOLD) -> RigidBodyCheck:
    """The model-free checks of rows with labels ``pose``, ``target`` (m,), measured positions ``xyz`` (m, 3), m,
    coordinate sigmas ``sigma`` (m,), m, and for 6-DoF rows their orientations ``R`` (m, 3, 3) with the
    instrument's ``angle_sigma`` (rad).

    With two targets at a pose an off distance condemns both rows (nothing tells which moved); with three or
    more, a row is inconsistent when most of its distances are off. A pair whose distance scatters more than
    ``threshold`` times the steadiest pair's (at least the instrument's noise) is off in every row: a target that
    reads wrongly at every pose (a faulty reflector) leaves no row standing out of its own pairs' scatter.
    """
    pose, target = np.asarray(pose).astype(str), np.asarray(target).astype(str)
    xyz, sigma = np.asarray(xyz, float), np.asarray(sigma, float)
    m = len(pose)
    c = _cells(pose, target, xyz)
    names, cell, groups, centre = c.names, c.cell, c.groups, c.centre
    cell_sigma = _cell_sigma(c, sigma)
    off, compared = np.zeros(m, int), np.zeros(m, int)
    measured = []  # (pair, rows, their deviations, floors, robust spread) of the pairs the test can judge
    for a, b, ca, cb in _pairs(c):
        reference = np.median(np.linalg.norm(centre[ca] - centre[cb], axis=1))
        other = np.full(len(centre), -1)  # each cell of a or b: the other target's cell at its pose
        other[ca], other[cb] = cb, ca
        rows = np.flatnonzero(other[cell] >= 0)
        dev = np.abs(np.linalg.norm(xyz[rows] - centre[other[cell[rows]]], axis=1) - reference)
        floor = np.sqrt(sigma[rows] ** 2 + cell_sigma[other[cell[rows]]] ** 2)
        spread = 1.4826 * np.median(dev)
        if spread < DERIVED * np.median(floor):
            continue  # points of one tracked body, not two measurements: the test cannot fail, so says nothing
        measured.append(((names[a], names[b]), rows, dev, floor, spread))
    # a pair whose distance scatters far more than the steadiest pair's (and the noise's): one of its targets reads
    # wrongly in most rows, a faulty reflector (its rows then off in most of their pairs)
    steady = min((max(spread, float(np.median(floor))) for _, _, _, floor, spread in measured), default=0.0)
    for _, rows, dev, floor, spread in measured:
        compared[rows] += 1
        off[rows] += (dev > threshold * np.maximum(spread, floor)) | (len(measured) > 1 and spread > threshold * steady)
    pairs = [pair for pair, *_ in measured]
    checked = compared > 0
    inconsistent = checked & (2 * off > compared)
    inconsistent |= _repeats_disagree(groups, xyz, sigma, R, angle_sigma, threshold)
    return RigidBodyCheck(checked, inconsistent, tuple(pairs))


def noise_ratio(pose, target, xyz, sigma) -> float | None:
    """The instrument's noise in multiples of the declared ``sigma`` (m,), from what no kinematic model enters:
    the readings of a target repeated at one pose (their median deviation from the cell's median, against the
    declared sigma's, ``NORM_MEDIAN`` sigma sqrt(1 - 1/n)), else the distances between two targets of one pose
    over the poses (their robust spread against two independent readings', sqrt(2) sigma; pairs of one tracked
    body, ``DERIVED``, left out); the median over the cells or pairs. None when the rows hold neither."""
    pose, target = np.asarray(pose).astype(str), np.asarray(target).astype(str)
    xyz, sigma = np.asarray(xyz, float), np.asarray(sigma, float)
    c = _cells(pose, target, xyz)
    repeated = [rows for rows in c.groups if rows.shape[1] >= 2]
    if repeated:
        ratio = [np.linalg.norm(xyz[rows] - np.median(xyz[rows], axis=1, keepdims=True), axis=2)
                 / (NORM_MEDIAN * sigma[rows] * np.sqrt(1.0 - 1.0 / rows.shape[1])) for rows in repeated]
        return float(np.median(np.concatenate([r.ravel() for r in ratio])))
    cell_sigma = _cell_sigma(c, sigma)
    ratios = []
    for _, _, ca, cb in _pairs(c):
        d = np.linalg.norm(c.centre[ca] - c.centre[cb], axis=1)
        spread = 1.4826 * np.median(np.abs(d - np.median(d)))
        floor = float(np.median(np.sqrt(cell_sigma[ca] ** 2 + cell_sigma[cb] ** 2)))
        if spread >= DERIVED * floor:
            ratios.append(spread / floor)
    return float(np.median(ratios)) if ratios else None


@dataclass(frozen=True)
class DistanceStep:
    """A step in the distance between two targets over the recording: the pair, the first pose after it, the
    change (m) and its size in standard errors (:func:`identification.drift.order_step`)."""

    pair: tuple[str, str]
    pose: str
    shift: float
    z: float


def distance_steps(pose, target, xyz, sigma, time, threshold: float = THRESHOLD) -> list[DistanceStep]:
    """The target pairs whose distance (between the median readings of each target at each pose they share)
    steps during the recording by more than ``threshold`` standard errors and more than the noise of a distance
    (sqrt(2) x the coordinate sigma): a reflector re-seated or knocked in its nest, a marker moved on its body;
    model-free, as the distances of targets on one rigid body do not depend on the kinematics. Rows labelled
    ``pose``, ``target`` (m,), positions xyz (m, 3) m, coordinate sigmas (m,) m, ``time`` (m,) (s or row numbers).
    Pairs of one tracked body's points (their distances fixed by the instrument, :data:`DERIVED`) are left out."""
    pose, target = np.asarray(pose).astype(str), np.asarray(target).astype(str)
    c = _cells(pose, target, np.asarray(xyz, float))
    t_pose = np.bincount(c.pose_index, np.asarray(time, float)) / np.bincount(c.pose_index)
    noise = float(np.sqrt(2) * np.median(sigma))
    out = []
    for a in range(len(c.names)):
        for b in range(a + 1, len(c.names)):
            both = (c.at[:, a] >= 0) & (c.at[:, b] >= 0)
            d = np.linalg.norm(c.centre[c.at[both, a]] - c.centre[c.at[both, b]], axis=1)
            if len(d) < 2 * MIN_PART or 1.4826 * np.median(np.abs(d - np.median(d))) < DERIVED * noise:
                continue  # too few poses, or one tracked body's points: the distance cannot step
            series = per_pose(d[:, None], t_pose[both], c.poses[both])
            step = None if series is None else order_step(series[0], series[1])
            if step is not None and step.z[0] > threshold and abs(step.shift[0]) > noise:
                out.append(DistanceStep((c.names[a], c.names[b]), str(series[2][step.at]), float(step.shift[0]),
                                        float(step.z[0])))
    return out


@dataclass(frozen=True, eq=False)
class _Cells:
    """The rows of each (pose, target): pose labels (P,), target names (T,), each row's pose index (m,) and cell
    index (m,), the cells' rows (:func:`_groups`), each cell's position (cells, 3) (the median of its readings),
    and ``at`` (P, T) the cell of each pose and target (-1 where not measured)."""

    poses: np.ndarray
    names: list
    pose_index: np.ndarray
    cell: np.ndarray
    groups: list
    centre: np.ndarray
    at: np.ndarray


def _cells(pose: np.ndarray, target: np.ndarray, xyz: np.ndarray) -> _Cells:
    names = sorted(set(target.tolist()))
    poses, pose_index = np.unique(pose, return_inverse=True)
    pose_index = pose_index.ravel()
    cells, cell = np.unique(pose_index * len(names) + np.searchsorted(names, target), return_inverse=True)
    cell = cell.ravel()
    groups = _groups(cell, len(cells))
    centre = np.empty((len(cells), 3))
    for rows in groups:
        centre[cell[rows[:, 0]]] = np.median(xyz[rows], axis=1)
    at = np.full((len(poses), len(names)), -1)
    at[cells // len(names), cells % len(names)] = np.arange(len(cells))
    return _Cells(poses, names, pose_index, cell, groups, centre, at)


def _cell_sigma(c: _Cells, sigma: np.ndarray) -> np.ndarray:
    """(cells,) the largest coordinate sigma of each (pose, target) cell's rows."""
    out = np.zeros(len(c.centre))
    np.maximum.at(out, c.cell, sigma)
    return out


def _pairs(c: _Cells):
    """(a, b, cells of a, cells of b) of every pair of targets measured together at 3 poses or more (a median
    needs a few), the cells at those poses."""
    for a in range(len(c.names)):
        for b in range(a + 1, len(c.names)):
            both = (c.at[:, a] >= 0) & (c.at[:, b] >= 0)
            if both.sum() >= 3:
                yield a, b, c.at[both, a], c.at[both, b]


def _groups(cell: np.ndarray, n_cells: int) -> list[np.ndarray]:
    """The rows of each cell, as stacks of equal-sized cells: arrays (cells, readings) of row indices."""
    order = np.argsort(cell, kind="stable")
    size = np.bincount(cell, minlength=n_cells)
    start = np.cumsum(size) - size
    out = []
    for n in np.unique(size[size > 0]):
        first = start[size == n]
        out.append(order[first[:, None] + np.arange(n)])
    return out


def _repeats_disagree(groups, xyz, sigma, R, angle_sigma, threshold) -> np.ndarray:
    """(m,) rows that depart from the other readings of their (pose, target) (module docstring)."""
    bad = np.zeros(len(xyz), bool)
    repeated = [rows for rows in groups if rows.shape[1] >= 2]
    if not repeated:
        return bad
    dev = [np.linalg.norm(xyz[rows] - np.median(xyz[rows], axis=1, keepdims=True), axis=2) for rows in repeated]
    _condemn(bad, repeated, dev, [sigma[rows] * np.sqrt(1.0 - 1.0 / rows.shape[1]) for rows in repeated], threshold)
    if R is not None:
        R = np.asarray(R, float)
        turn = []
        for rows in repeated:
            Rg = R[rows]  # (cells, n, 3, 3): the angles between every two readings of a cell
            angle = np.arccos(np.clip((np.einsum("gaij,gbij->gab", Rg, Rg) - 1.0) / 2.0, -1.0, 1.0))
            medoid = np.argmin(angle.sum(axis=2), axis=1)
            d = np.take_along_axis(angle, medoid[:, None, None], axis=1)[:, 0]  # each reading's angle to it
            n, own = rows.shape[1], np.arange(len(rows))
            angle[:, np.arange(n), np.arange(n)] = np.inf
            d[own, medoid] = angle[own, medoid].min(axis=1)  # the medoid's own: to the reading nearest it
            turn.append(d)
        # a reading against another: the difference of two, sqrt(2) x the angle sigma
        _condemn(bad, repeated, turn, [np.full(rows.shape, np.sqrt(2.0) * (angle_sigma or 0.0)) for rows in repeated],
                 threshold)
    return bad


def _condemn(bad, repeated, dev, floor, threshold) -> None:
    """Mark in ``bad`` the readings whose deviations ``dev`` (per stack of cells) exceed ``threshold`` robust
    sigmas: the file's median deviation / NORM_MEDIAN, floored at ``floor`` (the deviation's sigma from the
    instrument's noise alone, per coordinate)."""
    scale = np.median(np.concatenate([d.ravel() for d in dev])) / NORM_MEDIAN
    for rows, d, f in zip(repeated, dev, floor):
        bad[rows] |= d > threshold * np.maximum(scale, f)
