"""Inverse-kinematics branches: which solution of a pose a joint vector is, as the configuration flags
controllers use.

A 6R arm reaches most poses in up to eight ways (and more with joints of more than one turn of travel); two
neighbouring targets on different ways are a flip of up to 180 deg of a joint at full speed. The ways are
separated by the three singularity surfaces of the arm, so each is named by three signs, computed here for any
6-revolute-joint chain (DH, MDH or URDF) from its joint axes at q (base frame; ``z_i`` the axis of joint i,
``o_i`` a point on it, ``c`` the closest point of axis 5 to axis 6 and ``e`` the closest point of axis 4 to axis 5,
both the wrist centre of a spherical wrist):

- ``shoulder = sign((c - o_1) . (z_1 x z_2))``: on which side of the plane through axis 1 parallel to axis 2 the
  wrist point lies (0: the shoulder singularity, the wrist point on that plane);
- ``elbow = sign(((o_3 - o_2) x (e - o_3)) . z_2)``: the turn from the upper arm to the forearm about axis 2
  (0: the elbow singularity, the arm stretched or folded; on arms whose axis 4 is parallel to axes 2 and 3, as
  the UR's, ``e`` is on axis 4, where the forearm ends);
- ``wrist = sign((z_4 x z_6) . z_5)`` (0: the wrist singularity, axes 4 and 6 aligned).

Joints with more than 360 deg of travel also reach a pose one turn further: ``turn_i = round(q_i / 2 pi)`` names
that (0 for the others). :class:`Branch` holds the four; :func:`unwrap` picks, for such joints, the value nearest to
a reference (the shortest move). The signs are labels of the branch, not a controller's own bits: a program
writer maps them to its controller's (e.g. ABB's cf1, cf4, cf6, cfx) with the model it states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.robots.chain import Chain
from calib.robots.kinematics import joint_placements

FLAG_NAMES = ("shoulder", "elbow", "wrist")
#: Below this (m for the position quantities, rad for the wrist), a flag is 0: at a singularity, no branch.
SINGULAR = 1e-9


@dataclass(frozen=True)
class Branch:
    """The branch of a joint vector: ``flags`` (shoulder, elbow, wrist) in {-1, 0, +1} (None when the chain is
    not 6R) and ``turns`` (dof,) of the joints with more than one turn of travel."""

    flags: tuple[int, int, int] | None
    turns: tuple[int, ...]

    def label(self) -> str:
        """``"+1 -1 +1"`` (and ``" t0,0,0,0,0,1"`` with turns), for files and messages."""
        flags = "" if self.flags is None else " ".join(f"{f:+d}" if f else "0" for f in self.flags)
        turns = "" if not any(self.turns) else " t" + ",".join(map(str, self.turns))
        return (flags + turns).strip() or "-"


def is_6r(chain: Chain) -> bool:
    """Whether the chain has 6 revolute joints (the arms whose branches the flags name)."""
    return chain.dof == 6 and bool(np.all(chain.is_revolute))


def _axes(chain: Chain, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, dof, 3), directions (n, dof, 3)) of the joint axes at q (n, dof), base frame."""
    pl = joint_placements(chain)
    n = len(q)
    R, p = np.broadcast_to(np.eye(3), (n, 3, 3)), np.zeros((n, 3))  # the motion frame of the previous joint
    points, dirs = np.empty((n, chain.dof, 3)), np.empty((n, chain.dof, 3))
    for i, axis in enumerate(pl.axes):
        p = p + R @ pl.origins[i, :3, 3]
        R = R @ pl.origins[i, :3, :3]
        points[:, i], dirs[:, i] = p, R @ axis
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        s, c = np.sin(q[:, i])[:, None, None], np.cos(q[:, i])[:, None, None]
        R = R @ (np.eye(3) + s * K + (1 - c) * (K @ K))  # Rodrigues: the joint's motion
    return points, dirs


def _closest_point(p1, d1, p2, d2) -> np.ndarray:
    """(n, 3) point on line 1 (p1 + t d1) closest to line 2; p1 itself where the lines are parallel."""
    w = p1 - p2
    a, b, c = (d1 * d1).sum(-1), (d1 * d2).sum(-1), (d2 * d2).sum(-1)
    d, e = (d1 * w).sum(-1), (d2 * w).sum(-1)
    den = a * c - b * b
    t = np.where(den > 1e-12, (b * e - c * d) / np.where(den > 1e-12, den, 1.0), 0.0)
    return p1 + t[:, None] * d1


def _triple(a, b, c) -> np.ndarray:
    """(n,) triple products (a x b) . c of (n, 3) rows (np.cross costs ten times more on short arrays)."""
    return ((a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]) * c[:, 0] + (a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]) * c[:, 1]
            + (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) * c[:, 2])


def _sign(v: np.ndarray) -> np.ndarray:
    return np.where(np.abs(v) < SINGULAR, 0, np.sign(v)).astype(int)


def flags(chain: Chain, q) -> np.ndarray | None:
    """(n, 3) signs (shoulder, elbow, wrist) of joint vectors q (n, dof) (see the module docstring); None when
    the chain is not 6R."""
    if not is_6r(chain):
        return None
    q = np.atleast_2d(np.asarray(q, dtype=float))
    o, z = _axes(chain, q)
    c = _closest_point(o[:, 4], z[:, 4], o[:, 5], z[:, 5])
    e = _closest_point(o[:, 3], z[:, 3], o[:, 4], z[:, 4])
    shoulder = _triple(z[:, 0], z[:, 1], c - o[:, 0])
    elbow = _triple(o[:, 2] - o[:, 1], e - o[:, 2], z[:, 1])
    wrist = _triple(z[:, 3], z[:, 5], z[:, 4])
    return np.stack([_sign(shoulder), _sign(elbow), _sign(wrist)], axis=1)


def multi_turn(chain: Chain) -> np.ndarray:
    """(dof,) mask of the joints with more than one turn (2 pi) of travel (unbounded ones included)."""
    return chain.is_revolute & ((chain.upper - chain.lower) > 2 * np.pi + 1e-9)


def turns(chain: Chain, q) -> np.ndarray:
    """(n, dof) ``round(q / 2 pi)`` of the multi-turn joints (0 for the others)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    return np.where(multi_turn(chain), np.round(q / (2 * np.pi)), 0).astype(int)


def branch(chain: Chain, q) -> Branch:
    """The :class:`Branch` of one joint vector q (dof,)."""
    f = flags(chain, q)
    return Branch(None if f is None else tuple(int(v) for v in f[0]), tuple(int(v) for v in turns(chain, q)[0]))


def same_flags(a, b) -> bool:
    """Whether two flag triples agree (0, a singularity, agrees with either sign)."""
    if a is None or b is None:
        return True
    return all(x == y or x == 0 or y == 0 for x, y in zip(a, b))


def unwrap(chain: Chain, q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """q (dof,) with each multi-turn joint moved by whole turns to the value nearest to ``ref`` that stays within
    the limits: the shortest move from ``ref`` to the same pose on the same flags."""
    q = np.array(q, dtype=float)
    for i in np.flatnonzero(multi_turn(chain)):
        k = np.round((ref[i] - q[i]) / (2 * np.pi))
        for cand in (k, k - 1, k + 1):
            v = q[i] + cand * 2 * np.pi
            if chain.lower[i] - 1e-12 <= v <= chain.upper[i] + 1e-12 and abs(v - ref[i]) <= np.pi + 1e-9:
                q[i] = v
                break
    return q


def parse_flags(text: str, where: str) -> tuple[int, int, int]:
    """``"+1,-1,+1"`` (or ``"+1 -1 +1"``) -> the flags; InputError naming ``where`` otherwise."""
    from calib.errors import InputError

    parts = text.replace(",", " ").split()
    try:
        vals = tuple(int(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3 or any(v not in (-1, 1) for v in vals):
        raise InputError(f"{where}: expected three signs shoulder,elbow,wrist like +1,-1,+1, got {text!r}")
    return vals


def flag_columns(chain: Chain, q) -> list[str]:
    """CSV text to append to a header and to each row of joint vectors q (n, dof): ``",shoulder,elbow,wrist"``
    and ``",+1,-1,+1"`` per row; empty strings for a chain that is not 6R."""
    f = flags(chain, q)
    if f is None:
        return [""] * (len(np.atleast_2d(q)) + 1)
    return ["," + ",".join(FLAG_NAMES)] + ["," + ",".join(f"{v:+d}" if v else "0" for v in row) for row in f]


def branch_changes(chain: Chain, q) -> list[tuple[int, str, str]]:
    """Where a sequence of joint vectors q (n, dof) changes branch: (index, branch before, branch at index) for
    each row whose flags differ from the previous row's (a singularity, flag 0, matches either), and each row
    where a joint moves by more than half a turn (a multi-turn joint's jump to another turn). [] on one branch."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    f = flags(chain, q)
    out = []
    for k in range(1, len(q)):
        before, now = (None, None) if f is None else (tuple(f[k - 1]), tuple(f[k]))
        jump = np.abs(q[k] - q[k - 1])[chain.is_revolute].max(initial=0.0) > np.pi
        if not same_flags(before, now) or jump:
            out.append((k, branch(chain, q[k - 1]).label(), branch(chain, q[k]).label()))
    return out
