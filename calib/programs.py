"""Robot programs that run a list of joint poses on the controller: URScript, ABB RAPID, KUKA KRL.

Each pose is a joint move at a safe default speed, preceded by a comment with the pose's name as the CSV files
give it, and followed by the wait the measurement needs (the tracker measures a robot at rest). The joint values
are written in the controller's units (URScript: rad; RAPID and KRL: deg) and as the model takes them: the
built-in models follow their controllers' zeros and directions (README, "Robot programs"), so the values are
the controller's readings, unchanged. Only 6-axis arms with revolute joints are written.

- ``urscript``: ``movej([q1, ..., q6], a=A, v=V)`` (rad/s^2, rad/s), then ``sleep(WAIT)``, in a function
  ``calib_poses()`` that the script calls.

A list run several times (the ISO 9283 cycles) is one loop around the poses.
- ``rapid``: a module ``CalibPoses`` with a ``CONST jointtarget`` per pose (robax in deg, external axes 9E9)
  and ``MoveAbsJ ..., v100, fine, tool0; WaitTime WAIT;`` in ``PROC main()``.
- ``krl``: ``DEF <name>()``, the name of its .src file (KUKA's controller loads a program whose DEF is named as
  its file), with axis velocity and acceleration in percent, ``PTP {A1 .., A6 ..}`` and ``WAIT SEC WAIT`` per
  pose.
"""

from __future__ import annotations

import re

import numpy as np

from calib.errors import InputError
from calib.robots.chain import REVOLUTE
from calib.robots.model import RobotModel

KINDS = ("urscript", "rapid", "krl")
SUFFIX = {"urscript": ".script", "rapid": ".mod", "krl": ".src"}
WAIT_S = 3.0  # s at rest before the next move: the arm settles, the tracker averages its samples
UR_SPEED, UR_ACCEL = 0.25, 0.5  # rad/s, rad/s^2: about 14 deg/s
ABB_SPEED = "v100"  # speeddata: 100 mm/s TCP, the slow end of the predefined ones
KUKA_PERCENT = 10  # % of the axes' maximum velocity and acceleration
DIGITS = 6  # decimals of the joint values


def _check(model: RobotModel, kind: str) -> None:
    if kind not in KINDS:
        raise InputError(f"--program: unknown kind {kind!r}; one of {', '.join(KINDS)}")
    chain = model.chain
    if chain.dof != 6 or any(j.kind != REVOLUTE for j in chain.joints):
        raise InputError(f"--program {kind}: {chain.name} is not a 6-axis arm of revolute joints; the programs "
                         f"are written for those only")


RESERVED = frozenset((  # RAPID's and KRL's reserved words (case-insensitive): no KRL DEF name
    "alias and anin anout axis backward bool brake b_and b_exor b_not b_or case char circ connect const continue "
    "decl def defdat default deffct delay distance div do e6axis e6pos else elseif end enddat endfct endfor endfunc "
    "endif endloop endmodule endproc endrecord endswitch endtest endtrap endundo endwhile enum error exit exor ext "
    "extfct false for frame from func global goto halt if import inout int interrupt is lin local loop maximum "
    "minimum mod module noview nostepin not off on or pers pos prio proc ptp public pulse raise readonly real "
    "record repeat resume retry return sec signal step struc switch sysmodule test then to trap trigger true "
    "trynext undo until var viewonly wait when while with xor").split())


def _identifier(name: str, k: int, used: set) -> str:
    """A RAPID / KRL identifier for a pose name: letters, digits and '_', starting with a letter, <= 24
    characters, unique (the comment above the move keeps the name as it is)."""
    base = re.sub(r"[^A-Za-z0-9_]", "_", name)[:20] or f"p{k + 1}"
    base = base if base[0].isalpha() else f"p{base}"
    out, n = base, 1
    while out.lower() in used:
        n += 1
        out = f"{base}_{n}"
    used.add(out.lower())
    return out


def _comment(name: str) -> str:
    return " ".join(str(name).splitlines())


def program(kind: str, names, q: np.ndarray, model: RobotModel, title: str = "calib poses",
            wait_s: float = WAIT_S, cycles: int = 1, stem: str = "poses") -> str:
    """The text of a ``kind`` program moving through joint poses q (n, 6) (rad) named ``names`` (n,), waiting
    ``wait_s`` seconds at each, the whole list ``cycles`` times (a loop); ``title`` heads its comments; ``stem``:
    its file's name without the suffix (:func:`program_name`), KRL's DEF name."""
    _check(model, kind)
    if kind == "krl" and (not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,23}", stem) or stem.lower() in RESERVED):
        raise InputError(f"--program krl: the file name {stem + SUFFIX[kind]!r} is the program's DEF name, which KRL "
                         f"wants of letters, digits and '_', starting with a letter, at most 24 characters, and no "
                         f"reserved word (END, PTP, ...)")
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if len(q) != len(names):
        raise ValueError("one name per pose")
    title = _comment(title)
    fmt = lambda v: f"{round(float(v), DIGITS) + 0.0:.{DIGITS}f}"  # noqa: E731 - no "-0.000000"
    loop = f", {cycles} cycles" if cycles > 1 else ""
    if kind == "urscript":
        lines = [f"# {title}", f"# {model.chain.name}: {len(q)} poses{loop}, joint values in rad, movej at "
                 f"{UR_SPEED} rad/s, {wait_s:g} s at rest at each", "def calib_poses():"]
        body = []
        for name, row in zip(names, q):
            body += [f"# {_comment(name)}", f"movej([{', '.join(fmt(v) for v in row)}], a={UR_ACCEL}, v={UR_SPEED})",
                     f"sleep({wait_s:g})"]
        if cycles > 1:
            body = ["cycle = 0", f"while cycle < {cycles}:"] + [f"  {b}" for b in body] + ["  cycle = cycle + 1", "end"]
        lines += [f"  {b}" for b in body] + ["end", "calib_poses()"]
        return "\n".join(lines) + "\n"
    deg = np.degrees(q)
    used: set = set()
    ids = [_identifier(str(n), k, used) for k, n in enumerate(names)]
    if kind == "rapid":
        lines = ["MODULE CalibPoses", f"  ! {title}",
                 f"  ! {model.chain.name}: {len(q)} poses{loop}, robax in deg, MoveAbsJ at {ABB_SPEED}, fine, "
                 f"{wait_s:g} s at rest at each"]
        for ident, row in zip(ids, deg):
            lines.append(f"  CONST jointtarget j{ident} := [[{','.join(fmt(v) for v in row)}],"
                         f"[9E9,9E9,9E9,9E9,9E9,9E9]];")
        body = []
        for name, ident in zip(names, ids):
            body += [f"! {_comment(name)}", f"MoveAbsJ j{ident}\\NoEOffs, {ABB_SPEED}, fine, tool0;",
                     f"WaitTime {wait_s:g};"]
        if cycles > 1:
            body = [f"FOR cycle FROM 1 TO {cycles} DO"] + [f"  {b}" for b in body] + ["ENDFOR"]
        lines += ["  PROC main()"] + [f"    {b}" for b in body] + ["  ENDPROC", "ENDMODULE"]
        return "\n".join(lines) + "\n"
    lines = [f"DEF {stem}()", f"; {title}",
             f"; {model.chain.name}: {len(q)} poses{loop}, axes in deg, PTP at {KUKA_PERCENT} % of the axes' "
             f"velocity, {wait_s:g} s at rest at each", "DECL INT I", "DECL INT CYCLE", "BAS(#INITMOV, 0)",
             "FOR I = 1 TO 6", f"  $VEL_AXIS[I] = {KUKA_PERCENT}", f"  $ACC_AXIS[I] = {KUKA_PERCENT}", "ENDFOR"]
    body = []
    for name, row in zip(names, deg):
        axes = ", ".join(f"A{k + 1} {fmt(v)}" for k, v in enumerate(row))
        body += [f"; {_comment(name)}", f"PTP {{AXIS: {axes}}}", f"WAIT SEC {wait_s:g}"]
    if cycles > 1:
        body = [f"FOR CYCLE = 1 TO {cycles}"] + [f"  {b}" for b in body] + ["ENDFOR"]
    lines += body + ["END"]
    return "\n".join(lines) + "\n"


def program_name(kind: str, stem: str = "poses") -> str:
    """The file name of a program: ``stem`` and the controller's suffix (.script, .mod, .src)."""
    return stem + SUFFIX[kind]

