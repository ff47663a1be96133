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

import functools
import threading
from dataclasses import dataclass

import casadi as ca
import numpy as np

from calib.robots.chain import Chain
from calib.robots.kinematics import joint_axes_symbolic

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


def _closest_point(p1, d1, p2, d2):
    """Point on line 1 (p1 + t d1) closest to line 2 (SX 3-vectors); p1 itself where the lines are parallel."""
    w = p1 - p2
    a, b, c = ca.dot(d1, d1), ca.dot(d1, d2), ca.dot(d2, d2)
    d, e = ca.dot(d1, w), ca.dot(d2, w)
    den = a * c - b * b
    return p1 + ca.if_else(den > 1e-12, (b * e - c * d) / den, 0.0) * d1


class _FlagQuantities:
    """q (n, dof) -> (n, 3) the shoulder, elbow and wrist quantities of the module docstring (m, m^2, 1), from
    the joint axes at q (base frame: each joint's fixed placement, then its motion about its axis), as a CasADi
    function: many configurations in one call, one (what an IK solve asks after each attempt) through a buffer
    in place (20 us with the signs; numpy spent 350 on its small arrays, a converted call 100)."""

    def __init__(self, chain: Chain):
        q = ca.SX.sym("q", chain.dof)
        o, z = joint_axes_symbolic(chain, q)
        c = _closest_point(o[4], z[4], o[5], z[5])
        e = _closest_point(o[3], z[3], o[4], z[4])
        shoulder = ca.dot(ca.cross(z[0], z[1]), c - o[0])
        elbow = ca.dot(ca.cross(o[2] - o[1], e - o[2]), z[1])
        wrist = ca.dot(ca.cross(z[3], z[5]), z[4])
        self._f = ca.Function("flag_quantities", [q], [ca.vertcat(shoulder, elbow, wrist)])
        self._q, self._v = np.empty(chain.dof), np.empty(3)
        self._buffer, self._evaluate = self._f.buffer()
        self._buffer.set_arg(0, memoryview(self._q))
        self._buffer.set_res(0, memoryview(self._v))
        self._lock = threading.Lock()

    def __call__(self, q: np.ndarray) -> np.ndarray:
        if len(q) != 1:
            return np.asarray(self._f(q.T)).reshape(3, len(q)).T if len(q) else np.zeros((0, 3))
        with self._lock:  # one buffer per chain: threads take turns
            self._q[:] = q[0]
            self._evaluate()
            return self._v[None].copy()


@functools.lru_cache(maxsize=32)
def _flag_quantities(chain: Chain) -> _FlagQuantities:
    return _FlagQuantities(chain)


def flags(chain: Chain, q) -> np.ndarray | None:
    """(n, 3) signs (shoulder, elbow, wrist) of joint vectors q (n, dof) (see the module docstring); None when
    the chain is not 6R."""
    if not is_6r(chain):
        return None
    v = _flag_quantities(chain)(np.atleast_2d(np.asarray(q, dtype=float)))
    return np.where(np.abs(v) < SINGULAR, 0, np.sign(v)).astype(int)


def multi_turn(chain: Chain) -> np.ndarray:
    """(dof,) mask of the joints with more than one turn (2 pi) of travel (unbounded ones included)."""
    return chain.is_revolute & ((chain.upper - chain.lower) > 2 * np.pi + 1e-9)


def turns(chain: Chain, q) -> np.ndarray:
    """(n, dof) ``round(q / 2 pi)`` of the multi-turn joints (0 for the others)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    return np.where(multi_turn(chain), np.round(q / (2 * np.pi)), 0).astype(int)


def flag_tuple(chain: Chain, q) -> tuple[int, int, int] | None:
    """The flags (shoulder, elbow, wrist) of one joint vector q (dof,) as a tuple (None when the chain is not
    6R): the branch a motion or a list of targets stays on."""
    f = flags(chain, q)
    return None if f is None else tuple(int(v) for v in f[0])


def branch(chain: Chain, q) -> Branch:
    """The :class:`Branch` of one joint vector q (dof,)."""
    return Branch(flag_tuple(chain, q), tuple(int(v) for v in turns(chain, q)[0]))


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


def require_flags(chain: Chain, where: str) -> None:
    """InputError naming ``where`` unless ``chain`` is 6R: other chains have no shoulder, elbow and wrist flags,
    and any solution would count as on a branch given for them."""
    from calib.errors import InputError

    if not is_6r(chain):
        raise InputError(f"{where}: {chain.name} is not a 6-axis arm of revolute joints: it has no shoulder, elbow "
                         f"and wrist flags (give reference joints instead)")


def parse_flags(text: str, where: str, chain: Chain | None = None) -> tuple[int, int, int]:
    """``"+1,-1,+1"`` (or ``"+1 -1 +1"``) -> the flags; InputError naming ``where`` otherwise, and when
    ``chain`` is given and is not 6R (:func:`require_flags`)."""
    from calib.errors import InputError

    if chain is not None:
        require_flags(chain, where)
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
