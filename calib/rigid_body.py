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
    more, a row is inconsistent when most of its distances are off.
    """
    pose, target = np.asarray(pose).astype(str), np.asarray(target).astype(str)
    xyz, sigma = np.asarray(xyz, float), np.asarray(sigma, float)
    m = len(pose)
    names = sorted(set(target.tolist()))
    poses, pose_index = np.unique(pose, return_inverse=True)
    t_index = np.searchsorted(names, target)
    cells, cell = np.unique(pose_index.ravel() * len(names) + t_index, return_inverse=True)
    cell = cell.ravel()
    groups = _groups(cell, len(cells))
    centre = np.empty((len(cells), 3))  # each (pose, target)'s position: the median of its readings
    for rows in groups:
        centre[cell[rows[:, 0]]] = np.median(xyz[rows], axis=1)
    cell_sigma = np.zeros(len(cells))
    np.maximum.at(cell_sigma, cell, sigma)
    at = np.full((len(poses), len(names)), -1)  # the (pose, target) cell; -1 where not measured
    at[cells // len(names), cells % len(names)] = np.arange(len(cells))
    off, compared = np.zeros(m, int), np.zeros(m, int)
    pairs = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            both = (at[:, a] >= 0) & (at[:, b] >= 0)
            if both.sum() < 3:  # a median needs a few poses
                continue
            ca, cb = at[both, a], at[both, b]
            reference = np.median(np.linalg.norm(centre[ca] - centre[cb], axis=1))
            other = np.full(len(cells), -1)  # each cell of a or b: the other target's cell at its pose
            other[ca], other[cb] = cb, ca
            rows = np.flatnonzero(other[cell] >= 0)
            dev = np.abs(np.linalg.norm(xyz[rows] - centre[other[cell[rows]]], axis=1) - reference)
            floor = np.sqrt(sigma[rows] ** 2 + cell_sigma[other[cell[rows]]] ** 2)
            spread = 1.4826 * np.median(dev)
            if spread < DERIVED * np.median(floor):
                continue  # points of one tracked body, not two measurements: the test cannot fail, so says nothing
            compared[rows] += 1
            off[rows] += dev > threshold * np.maximum(spread, floor)
            pairs.append((names[a], names[b]))
    checked = compared > 0
    inconsistent = checked & (2 * off > compared)
    inconsistent |= _repeats_disagree(groups, xyz, sigma, R, angle_sigma, threshold)
    return RigidBodyCheck(checked, inconsistent, tuple(pairs))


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
