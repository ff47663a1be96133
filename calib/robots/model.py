"""Robot models as data: a kinematic chain plus what calibration attaches to it (frames, targets, compliance,
link masses). SI values; the file units are remembered for writing. File formats live in
:mod:`calib.robots.model_file` (TOML) and :mod:`calib.robots.urdf`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib.robots.chain import Chain


@dataclass(frozen=True)
class LinkMass:
    """Mass (kg) and centre of mass (m, in the joint's link frame) of the link a joint moves."""

    mass: float
    com: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A chain plus what calibration attaches to it; SI values, file units remembered for writing.

    measurement_to_base: (4, 4) pose of the robot base in the measurement frame, or None; targets: name ->
    (3,) position (m) or (6,) position + rpy (rad) in the flange frame; compliance: joint name -> rad/(N m)
    (m/N for prismatic joints); masses: joint name -> the link it moves (the gravity model of compliance);
    urdf: {"path", "base_link", "tip_link", "joints"} when the chain was read from a URDF.
    """

    chain: Chain
    length_unit: str = "mm"
    angle_unit: str = "deg"
    measurement_to_base: np.ndarray | None = None
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    compliance: dict[str, float] = field(default_factory=dict)
    masses: dict[str, LinkMass] = field(default_factory=dict)
    urdf: dict | None = None

    def with_chain(self, chain: Chain) -> RobotModel:
        return replace(self, chain=chain)

    @property
    def files(self) -> tuple[Path, ...]:
        """The files the model was read from (its model file, the URDF that file reads): what no output of a
        command reading the model may replace."""
        out = []
        for name in (self.chain.source, self.urdf["path"] if self.urdf else None):
            if name and Path(name).is_file() and Path(name) not in out:
                out.append(Path(name))
        return tuple(out)
