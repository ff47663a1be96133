"""The identification's parameter vector: names, units, reference values, scales, and what each level frees.

Parameter vector (SI): every kinematic parameter of the chain (``j2.a``, ``j3.beta``, ``j1.theta`` ...,
``flange.x``), the measurement-to-base frame (``base.tx .. base.tz`` in m, ``base.rx .. base.rz`` rad:
rotation increments ``R = R0 Rz(rz) Ry(ry) Rx(rx)`` about a reference ``R0``), one position per target
(``T1.x .. T1.z`` in the flange frame, m; plus ``T1.rx .. T1.rz`` for 6-DoF probes, increments about the
target's reference orientation) and one compliance per joint (``j2.k``, rad/(N m)). A level says which are
free; the rest are held at their current values.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from calib.frames import wrap_angle
from calib.robots.chain import (GEOMETRIC, PRISMATIC, ZERO, Chain, length_parameters, parameter_names, parameter_roles,
                                parameter_values)

LEVELS = ("registration", "offsets", "geometric", "compliance")
BASE = ("base.tx", "base.ty", "base.tz", "base.rx", "base.ry", "base.rz")
LENGTH_SCALE = 1e-3  # m: column scaling and prior-free step sizes
ANGLE_SCALE = 1e-3  # rad
COMPLIANCE_SCALE = 1e-5  # rad/(N m)


@dataclass(frozen=True)
class ParameterSet:
    """Names, units, nominal values and scales of the full parameter vector, with index groups."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    nominal: np.ndarray
    scale: np.ndarray
    n_kin: int
    targets: tuple[str, ...]
    target_dim: int  # 3 (SMR) or 6 (6-DoF probe)

    @property
    def size(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @cached_property
    def kin(self) -> slice:
        return slice(0, self.n_kin)

    @cached_property
    def base(self) -> slice:
        return slice(self.n_kin, self.n_kin + 6)

    def target(self, i: int) -> slice:
        start = self.n_kin + 6 + i * self.target_dim
        return slice(start, start + self.target_dim)

    @cached_property
    def compliance(self) -> slice:
        start = self.n_kin + 6 + len(self.targets) * self.target_dim
        return slice(start, self.size)

    def is_target_position(self) -> np.ndarray:
        """(p,) mask of the targets' position coordinates (not their rotations, whose reference is the state's)."""
        mask = np.zeros(self.size, bool)
        for i in range(len(self.targets)):
            mask[self.target(i).start:self.target(i).start + 3] = True
        return mask

    def is_frame(self) -> np.ndarray:
        """(p,) mask of base-frame and target parameters (always estimated)."""
        mask = np.zeros(self.size, bool)
        mask[self.n_kin:self.compliance.start] = True
        return mask


def parameter_set(chain: Chain, targets: dict[str, np.ndarray], target_dim: int) -> ParameterSet:
    """The full parameter vector for a chain and its targets (reference values: nominal chain, zero increments)."""
    kin_names = parameter_names(chain)
    names = list(kin_names) + list(BASE)
    units = ["m" if length else "rad" for length in length_parameters(chain)] + ["m"] * 3 + ["rad"] * 3
    nominal = list(parameter_values(chain)) + [0.0] * 6
    for t, v in targets.items():
        names += [f"{t}.x", f"{t}.y", f"{t}.z"]
        units += ["m"] * 3
        nominal += list(np.asarray(v, float)[:3])
        if target_dim == 6:
            names += [f"{t}.rx", f"{t}.ry", f"{t}.rz"]
            units += ["rad"] * 3
            nominal += [0.0] * 3
    for j in chain.joints:
        names.append(f"{j.name}.k")
        units.append("m/N" if j.kind == PRISMATIC else "rad/(N m)")
        nominal.append(0.0)
    scale = np.array([LENGTH_SCALE if u == "m" else ANGLE_SCALE if u == "rad" else COMPLIANCE_SCALE for u in units])
    return ParameterSet(tuple(names), tuple(units), np.array(nominal, float), scale, len(kin_names),
                        tuple(targets), target_dim)


def within_half_a_turn(ps: ParameterSet, x: np.ndarray) -> np.ndarray:
    """``x`` (p,) with every kinematic angle (a rotation about one axis: a DH angle, a URDF placement's roll,
    pitch or yaw, a revolute joint's zero) moved by whole turns to within half a turn of its nominal value: the
    same model (a fit that wandered a turn away left a joint zero of -360 deg in model.toml)."""
    k = np.flatnonzero(np.array(ps.units[:ps.n_kin]) == "rad")
    out = np.array(x, dtype=float)
    away = k[np.abs(out[k] - ps.nominal[k]) > np.pi]  # the others keep their bits (the evaluation kept for them)
    out[away] = ps.nominal[away] + wrap_angle(out[away] - ps.nominal[away])
    return out


def free_mask(chain: Chain, ps: ParameterSet, level: str) -> np.ndarray:
    """(p,) mask of the parameters a level frees (before identifiability removes the redundant ones).

    registration: base frame and targets; offsets: + joint zeros; geometric: + every parameter with a
    geometric error (:func:`calib.robots.chain.parameter_roles`: Hayati twists instead of ``d`` on nominally
    parallel axes, the 6 placement parameters of URDF joints); compliance: + one compliance per joint.
    """
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; one of {LEVELS}")
    rank = LEVELS.index(level)
    mask = ps.is_frame().copy()
    roles = np.array(parameter_roles(chain))
    mask[:ps.n_kin] = ((rank >= 1) & (roles == ZERO)) | ((rank >= 2) & (roles == GEOMETRIC))
    mask[ps.compliance] = rank >= 3
    return mask
