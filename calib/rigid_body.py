"""A check of measured rows that needs no kinematic model: targets on one rigid body keep their mutual distances.

When a pose measures several targets (reflectors or markers fixed to the tool), the distance between two of them
is the same at every pose, whatever the robot's kinematics. A row whose distances to the other targets of its
pose depart from their medians over the file by more than ``threshold`` robust sigmas is *measurement
inconsistent*: a mis-tracked marker, a reflector swapped or a beam break, not a model error. A row of a pose
with a single target cannot be checked this way.

The robust sigma of a distance is 1.4826 x the median absolute deviation over the poses, floored at the
instrument's own: sqrt(2) x the coordinate sigma of the two rows (the difference of two independent points
along their line).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

THRESHOLD = 5.0  # robust sigmas, the threshold of the fit's own outlier rule


@dataclass(frozen=True, eq=False)
class RigidBodyCheck:
    """Per row (m,): ``checked`` (its pose measured another target), ``inconsistent`` (its distances to the
    other targets of its pose are off); ``pairs``: the target pairs compared."""

    checked: np.ndarray
    inconsistent: np.ndarray
    pairs: tuple[tuple[str, str], ...]


def check(pose, target, xyz, sigma, threshold: float = THRESHOLD) -> RigidBodyCheck:
    """The rigid-body check of rows with labels ``pose``, ``target`` (m,), measured positions ``xyz`` (m, 3), m,
    and coordinate sigmas ``sigma`` (m,), m.

    With two targets at a pose an off distance condemns both rows (nothing tells which moved); with three or
    more, a row is inconsistent when most of its distances are off.
    """
    pose, target = np.asarray(pose).astype(str), np.asarray(target).astype(str)
    xyz, sigma = np.asarray(xyz, float), np.asarray(sigma, float)
    m = len(pose)
    names = sorted(set(target.tolist()))
    poses, pose_index = np.unique(pose, return_inverse=True)
    # row index per (pose, target); -1 where that target was not measured at that pose
    at = np.full((len(poses), len(names)), -1)
    t_index = np.searchsorted(names, target)
    at[pose_index, t_index] = np.arange(m)
    off = np.zeros(m, int)
    compared = np.zeros(m, int)
    pairs = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            both = (at[:, a] >= 0) & (at[:, b] >= 0)
            if both.sum() < 3:  # a median needs a few poses
                continue
            ia, ib = at[both, a], at[both, b]
            d = np.linalg.norm(xyz[ia] - xyz[ib], axis=1)
            dev = np.abs(d - np.median(d))
            floor = np.sqrt(sigma[ia] ** 2 + sigma[ib] ** 2)
            scale = np.maximum(1.4826 * np.median(dev), floor)
            bad = dev > threshold * scale
            for rows in (ia, ib):
                compared[rows] += 1
                off[rows] += bad
            pairs.append((names[a], names[b]))
    checked = compared > 0
    inconsistent = checked & (2 * off > compared)
    return RigidBodyCheck(checked, inconsistent, tuple(pairs))
