"""Self-collision of robot poses, from the collision geometry of a URDF (Pinocchio and its coal backend;
read by :func:`calib.robots.urdf.load_self_collision`).

A candidate pose is kept when no two collision bodies of the robot come closer than a margin, leaving out the
pairs that touch by construction: bodies on the same joint (links welded by fixed joints are merged into it)
and bodies on a joint and its parent, and the pairs no joint of the chain moves relative to each other (a
gripper's fingers: what they do is not the pose's). The URDF's other joints rest at their neutral values, within
their limits. Joint values are the robot's own joint readings, in the URDF's
convention (for the built-in AUBO-i5 model, the same as AUBO's URDF).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class SelfCollision:
    """A robot's collision model: Pinocchio model and geometry, and where each design joint goes in its q.

    index: (dof,) position in Pinocchio's q of each joint of the design's chain; margin: clearance (m) below
    which two bodies count as colliding; source: the URDF, for messages.
    """

    model: object
    geometry: object
    index: np.ndarray
    margin: float
    source: Path

    @property
    def pairs(self) -> int:
        return len(self.geometry.collisionPairs)

    def free(self, q: np.ndarray) -> np.ndarray:
        """(n,) True where the pose q (n, dof) (rad / m) keeps every checked pair apart by the margin."""
        import pinocchio as pin

        data, gdata = self.model.createData(), pin.GeometryData(self.geometry)
        for request in gdata.collisionRequests:
            request.security_margin = self.margin
        rest = np.clip(pin.neutral(self.model), self.model.lowerPositionLimit, self.model.upperPositionLimit)
        full = np.tile(rest, (len(q), 1))  # the joints off the chain at rest, within their limits
        full[:, self.index] = q
        return np.array([not pin.computeCollisions(self.model, data, self.geometry, gdata, x, True) for x in full])
