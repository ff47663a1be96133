"""File units and their SI factors: the only table of unit names in the toolkit."""

from __future__ import annotations

import math

import numpy as np

from calib.errors import InputError

LENGTH = {"mm": 1e-3, "m": 1.0}
ANGLE = {"deg": math.pi / 180.0, "rad": 1.0}


def length_factor(unit: str, where: str) -> float:
    """SI factor (m per unit) of a length unit; ``where`` names the file and key for the error."""
    if unit not in LENGTH:
        raise InputError(f"{where}: unknown length unit {unit!r} (use 'mm' or 'm')")
    return LENGTH[unit]


def angle_factor(unit: str, where: str) -> float:
    """SI factor (rad per unit) of an angle unit; ``where`` names the file and key for the error."""
    if unit not in ANGLE:
        raise InputError(f"{where}: unknown angle unit {unit!r} (use 'deg' or 'rad')")
    return ANGLE[unit]


def joint_factors(chain, L: float, A: float):
    """(dof,) SI factor of each joint value of a chain: ``L`` (m per unit) for prismatic joints, ``A`` (rad
    per unit) otherwise."""
    return np.array([A if revolute else L for revolute in chain.is_revolute])
