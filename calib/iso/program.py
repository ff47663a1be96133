"""ISO 9283 test programs: the test cube in the workspace, its poses, paths and joint program.

The ISO 9283 (GB/T 12642) cube, axis-aligned in the robot base frame, centre ``c``, edge ``L``:

- the *measuring plane* is the diagonal plane through the two opposite cube edges parallel to x,
  ``y = -L/2, z = -L/2`` and ``y = +L/2, z = +L/2`` (relative to ``c``); its corners, in order round the
  rectangle, are ``C1 = c + (-L/2, -L/2, -L/2)``, ``C2 = c + (+L/2, -L/2, -L/2)``,
  ``C3 = c + (+L/2, +L/2, +L/2)``, ``C4 = c + (-L/2, +L/2, +L/2)``;
- ``P1`` is the cube centre ``c``; ``P2..P5`` lie on the diagonals of the measuring plane at 10 % of the
  diagonal's length from the corners ``C1..C4``: ``P(k+1) = Ck + 0.1 (C(opposite) - Ck)``;
- every pose has the same commanded orientation ``(a, b, c)`` (``R = Rz(c) Ry(b) Rx(a)``; default
  ``(180, 0, 0)`` deg, the tool pointing down);
- the cycle is ``P1 -> P2 -> P3 -> P4 -> P5``, repeated ``cycles`` times;
- the path test lines are the reference paper's pairs ``P1-P2, P1-P3, P2-P4, P2-P5, P3-P5`` (straight lines,
  TCP orientation held), plus optionally the rectangle ``R1 = P2 -> P3 -> P4 -> P5 -> P2`` (four corners).

Joint solutions come from the model's numerical inverse kinematics (:func:`calib.robots.ik.solve_ik`), within
the joint limits, on one branch for the whole test (:mod:`calib.robots.branches`): ``P1`` nearest to the reference
configuration ``q_ref`` (default: zeros, clipped into the limits; on the given ``branch`` flags when there are),
every other pose on P1's branch, seeded from the pose before it so that the moves between consecutive poses are
the shortest on that branch. A pose the robot cannot reach on that branch raises
:class:`calib.errors.ReachError` naming it and the branches it is reachable on. ``program.csv`` and
``path_program.csv`` give the branch flags beside the joints. A model with joint compliances gets the commands
whose gravity-deflected joints are those solutions (:func:`calib.robots.predict.commanded_joints`).

The TCP is a point in the flange frame (the orientation of the TCP frame is the flange's): by default the
model's first target, else the flange origin.

A sensible cube for the AUBO-i5 (about 0.9 m reach from the shoulder): centre (400, 0, 400) mm, edge 300 mm, tool
down, ``calib iso-program aubo_i5 --cube-center 400,0,400 --cube-size 300 --tcp 0,0,60 --out DIR``; every pose
is reachable within the joint limits on one arm branch (tests/test_iso_program.py), and the virtual cell uses it
(:mod:`calib.iso.virtual`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calib.errors import InputError, ReachError
from calib.frames import matrix_to_rpy, transform_from_xyz_rpy
from calib.robots.chain import PRISMATIC
from calib.robots.branches import flag_columns, flag_tuple, flags, require_flags
from calib.robots.ik import BRANCH_RESTARTS, solve_ik, solve_ik_branches
from calib.robots.model import RobotModel
from calib.robots.predict import commanded_joints, tcp_transform
from calib.tables import look_like_radians, radians_hint
from calib.units import angle_factor, length_factor

#: The reference paper's pose pairs, used for the distance and path tests.
PAPER_PAIRS = (("P1", "P2"), ("P1", "P3"), ("P2", "P4"), ("P2", "P5"), ("P3", "P5"))
#: Default test orientation (rad): the tool pointing down.
TOOL_DOWN = (np.pi, 0.0, 0.0)
#: A sensible default cube for the AUBO-i5 (reach about 0.9 m from the shoulder), m.
AUBO_I5_CUBE = ((0.4, 0.0, 0.4), 0.3)


def cube_corners(center, size) -> np.ndarray:
    """(4, 3) corners C1..C4 of the measuring plane, in order round the rectangle (see module docstring)."""
    c = np.asarray(center, dtype=float)
    h = 0.5 * float(size)
    return c + h * np.array([[-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1]], dtype=float)


def cube_poses(center, size) -> tuple[list[str], np.ndarray]:
    """Labels ``P1..P5`` and their positions (5, 3) in the units of ``center`` and ``size``."""
    if not np.isfinite(size) or size <= 0:
        raise InputError(f"cube size must be a finite number > 0, got {float(size):g}")
    corners = cube_corners(center, size)
    opposite = corners[[2, 3, 0, 1]]
    points = np.vstack([np.asarray(center, dtype=float)[None], corners + 0.1 * (opposite - corners)])
    return [f"P{k + 1}" for k in range(5)], points


@dataclass(frozen=True, eq=False)
class IsoProgram:
    """An ISO 9283 test program in SI units (m, rad), base frame.

    labels: pose names; xyz (p, 3), abc (p, 3): commanded TCP positions and angles; q (p, dof): joint solutions;
    cycles: number of cycles; paths: name -> (k, 3) commanded vertices; path_q: name -> (k, dof) joints at the
    vertices; tcp (3,): TCP in the flange frame; tool (4, 4): the flange-to-TCP transform (the TCP frame's
    orientation is the one commanded by abc); center (3,), size: the cube.
    """

    labels: list[str]
    xyz: np.ndarray
    abc: np.ndarray
    q: np.ndarray
    cycles: int
    paths: dict[str, np.ndarray]
    path_q: dict[str, np.ndarray]
    tcp: np.ndarray
    tool: np.ndarray
    center: np.ndarray
    size: float
    pairs: tuple = field(default=PAPER_PAIRS)

    def pose_index(self, label: str) -> int:
        return self.labels.index(label)

    def target(self, k: int) -> np.ndarray:
        """(4, 4) commanded TCP pose of pose k."""
        return transform_from_xyz_rpy(self.xyz[k], self.abc[k])


def point_tool(tcp) -> np.ndarray:
    """(4, 4) flange-to-TCP transform of a TCP point (orientation of the flange)."""
    return transform_from_xyz_rpy(np.asarray(tcp, dtype=float), np.zeros(3))


def _solve(model: RobotModel, position, abc, tool, seed, label: str, unit: str, L: float, branch=None):
    target = transform_from_xyz_rpy(position, abc)
    where = ", ".join(f"{v / L:.6g}" for v in position)
    return solve_ik(model.chain, target, seed, tool=tool, label=f"{label} at ({where}) {unit}", branch=branch).q


def _on_one_branch(model: RobotModel, xyz, abc, tool, q_ref, labels, unit: str, L: float, branch) -> np.ndarray:
    """(p, dof) joints of the poses on one branch: P1 from q_ref, each pose seeded from the one before. On
    ``branch`` when given; else on the branch of P1's solution from q_ref, or, when a later pose cannot be reached
    on it (a UR reaches some poses on half of its branches only), on P1's other branches nearest to q_ref first;
    the first ReachError when none reaches every pose, or at once when the pose it names is reached on no branch
    from ``BRANCH_RESTARTS`` seeds."""
    chain = model.chain

    def follow(q1):
        """(joints (p, dof), None) from P1's solution q1 on its branch, or (None, (index, seed, error)) of the
        first pose not reached so."""
        ref = flag_tuple(chain, q1)
        q = [q1]
        for k in range(1, len(labels)):
            try:
                q.append(_solve(model, xyz[k], abc[k], tool, q[-1], labels[k], unit, L, ref))
            except ReachError as exc:
                return None, (k, q[-1], exc)
        return np.vstack(q), None

    q1 = _solve(model, xyz[0], abc[0], tool, q_ref, labels[0], unit, L, branch)
    nearest = []  # P1's solutions on each branch, nearest to q_ref first
    if branch is None and flag_tuple(chain, q1) is not None:  # P1 the nearest, not the one a local solve falls into
        nearest = solve_ik_branches(chain, transform_from_xyz_rpy(xyz[0], abc[0]), q_ref, tool=tool)
        q1 = nearest[0].q if nearest else q1
    q, stuck = follow(q1)
    if q is not None:
        return q
    k, seed, first_error = stuck
    if branch is not None or flag_tuple(chain, q1) is None:
        raise first_error
    if not solve_ik(chain, transform_from_xyz_rpy(xyz[k], abc[k]), seed, tool=tool, restarts=BRANCH_RESTARTS,
                    raise_on_failure=False).success:
        raise first_error  # reached on no branch: none of P1's other branches can help
    tried = flag_tuple(chain, q1)
    others = [r for r in nearest if flag_tuple(chain, r.q) != tried]
    for r in others:
        q, _ = follow(r.q)
        if q is not None:
            return q
    rest = (f"and none of {labels[0]}'s {len(others)} other branches reaches every pose either" if others else
            f"{labels[0]} is reached on that branch only")
    raise ReachError(f"{first_error}; {rest}: no one branch holds the whole program (a smaller cube, or another "
                     f"centre)")


def make_program(model: RobotModel, center, size: float, orientation=TOOL_DOWN, cycles: int = 30, tcp=None,
                 q_ref=None, pairs=PAPER_PAIRS, rectangle: bool = False, seeds=None, branch=None) -> IsoProgram:
    """The ISO 9283 test program of ``model`` for a cube (``center`` (3,) m, ``size`` m; see module docstring).

    orientation: (3,) commanded angles a, b, c (rad); cycles: >= 2; tcp: (3,) TCP in the flange frame (m), default
    :func:`calib.robots.predict.tcp_transform` (the first target, with its rotation); q_ref: (dof,) reference
    configuration for ``P1`` (rad / m), default zeros;
    pairs: the straight path lines; rectangle: add the rectangle path ``R1``; seeds: (5, dof) IK seed per
    pose (e.g. the nominal program's joints, so that a calibrated program keeps the same branches), default:
    P1 from ``q_ref``, the others from P1.
    Raises ReachError naming the first pose (or path vertex) the robot cannot reach.
    """
    if isinstance(cycles, bool) or not isinstance(cycles, (int, np.integer)) or cycles < 2:
        raise InputError(f"cycles must be an integer >= 2 (repeatability needs two), got {cycles!r}")
    chain = model.chain
    if branch is not None:
        require_flags(chain, "branch")
    L = length_factor(model.length_unit, "model units")
    unit = model.length_unit
    labels, xyz = cube_poses(center, size)
    abc = np.tile(np.asarray(orientation, dtype=float), (len(labels), 1))
    tool = tcp_transform(model)[1] if tcp is None else point_tool(tcp)
    q_ref = np.zeros(chain.dof) if q_ref is None else np.asarray(q_ref, dtype=float)
    if q_ref.shape != (chain.dof,):
        raise InputError(f"the reference configuration needs {chain.dof} joint values, got {q_ref.size}")
    if seeds is None:
        q = _on_one_branch(model, xyz, abc, tool, q_ref, labels, unit, L, branch)
    else:  # each pose on its seed's branch (e.g. the nominal program's, for a calibrated controller)
        seed_flags = flags(chain, np.asarray(seeds, dtype=float))
        q = np.vstack([_solve(model, xyz[k], abc[k], tool, seeds[k], labels[k], unit, L,
                              None if seed_flags is None else tuple(int(v) for v in seed_flags[k]))
                       for k in range(len(labels))])
    q = commanded_joints(model, q, labels)  # with compliances: the commands the deflected joints reach the poses from
    index = {name: k for k, name in enumerate(labels)}
    paths, path_q = {}, {}
    for a, b in pairs:
        for name in (a, b):
            if name not in index:
                raise InputError(f"path pair {a}-{b}: {name!r} is not a cube pose ({', '.join(labels)})")
        paths[f"{a}-{b}"] = xyz[[index[a], index[b]]]
        path_q[f"{a}-{b}"] = q[[index[a], index[b]]]
    if rectangle:
        order = [1, 2, 3, 4, 1]
        paths["R1"] = xyz[order]
        path_q["R1"] = q[order]
    return IsoProgram(labels, xyz, abc, q, int(cycles), paths, path_q, tool[:3, 3].copy(), tool,
                      np.asarray(center, dtype=float), float(size), tuple(pairs))


# ----------------------------------------------------------------------------------------------
# files


def program_files(program: IsoProgram, model: RobotModel, command: str = "") -> dict[str, str]:
    """The program's files (text), in the model's units: commanded.csv, program.csv, path_commanded.csv,
    path_program.csv, README.md."""
    L = length_factor(model.length_unit, "model units")
    A = angle_factor(model.angle_unit, "model units")
    qf = np.array([L if j.kind == PRISMATIC else A for j in model.chain.joints])
    dl = 6 if model.length_unit == "mm" else 9
    da = 8 if model.angle_unit == "deg" else 10
    dq = 10 if model.angle_unit == "deg" else 12
    dof = model.chain.dof
    qcols = ",".join(f"q{k + 1}" for k in range(dof))

    def fl(v):
        return ",".join(f"{x / L:.{dl}f}" for x in v)

    def fq(v):
        return ",".join(f"{x:.{dq}f}" for x in v / qf)

    commanded = ["pose,x,y,z,a,b,c"]
    for name, p, o in zip(program.labels, program.xyz, program.abc):
        commanded.append(f"{name},{fl(p)}," + ",".join(f"{x / A:.{da}f}" for x in o))
    config = flag_columns(model.chain, program.q)
    steps = [f"step,cycle,pose,{qcols}{config[0]}"]
    step = 0
    for cycle in range(1, program.cycles + 1):
        for k, name in enumerate(program.labels):
            step += 1
            steps.append(f"{step},{cycle},{name},{fq(program.q[k])}{config[k + 1]}")
    path_cmd = ["path,x,y,z"]
    path_prog = [f"path,vertex,{qcols}{config[0]}"]
    for name, vertices in program.paths.items():
        for v in vertices:
            path_cmd.append(f"{name},{fl(v)}")
        vertex_config = flag_columns(model.chain, program.path_q[name])
        for k, qv in enumerate(program.path_q[name]):
            path_prog.append(f"{name},{k + 1},{fq(qv)}{vertex_config[k + 1]}")
    lines = lambda rows: "\n".join(rows) + "\n"
    return {
        "commanded.csv": lines(commanded),
        "program.csv": lines(steps),
        "path_commanded.csv": lines(path_cmd),
        "path_program.csv": lines(path_prog),
        "README.md": _readme(program, model, command, L, A),
    }


def tcp_text(program: IsoProgram, model: RobotModel) -> str:
    """"TCP (x, y, z) mm in the flange frame", and its frame's turn from the flange's when it has one (a 6-DoF
    probe's frame: the orientation commanded is its own), in the model's units."""
    L, A = length_factor(model.length_unit, "model units"), angle_factor(model.angle_unit, "model units")
    text = f"TCP ({', '.join(f'{v / L:.6g}' for v in program.tcp)}) {model.length_unit} in the flange frame"
    if not np.allclose(program.tool[:3, :3], np.eye(3)):
        text += (f", its frame turned rpy ({', '.join(f'{v / A:.6g}' for v in matrix_to_rpy(program.tool[:3, :3]))})"
                 f" {model.angle_unit} from the flange's")
    return text


def _readme(program: IsoProgram, model: RobotModel, command: str, L: float, A: float) -> str:
    lu, au = model.length_unit, model.angle_unit
    c = ", ".join(f"{v / L:.6g}" for v in program.center)
    o = ", ".join(f"{v / A:.6g}" for v in program.abc[0])
    cmd = f"\n    {command}\n" if command else ""
    return (
        f"# ISO 9283 test program ({model.chain.name})\n{cmd}\n"
        f"- Test cube: centre ({c}) {lu}, edge {program.size / L:.6g} {lu}, axis-aligned in the robot base frame.\n"
        f"- P1 at the centre; P2..P5 on the diagonals of the measuring plane (through the cube edges parallel to x at "
        f"y = z = -L/2 and y = z = +L/2) at 10 % of the diagonal from its corners.\n"
        f"- Orientation a, b, c = ({o}) {au} (R = Rz(c) Ry(b) Rx(a)) at every pose; {tcp_text(program, model)}.\n"
        f"- Cycle P1 -> P2 -> P3 -> P4 -> P5, {program.cycles} times: `program.csv` (step,cycle,pose,q1..qN, "
        f"joints in {au}{' / ' + lu if any(j.kind == PRISMATIC for j in model.chain.joints) else ''}).\n"
        f"- Paths (straight lines, orientation held; a polyline per path in `path_commanded.csv`, the joints at its "
        f"vertices in `path_program.csv`): {', '.join(program.paths)}.\n"
        f"- `commanded.csv` (pose,x,y,z,a,b,c) and `path_commanded.csv` (path,x,y,z) go into the measurement set's "
        f"`iso/` folder as they are; record the attained poses there as `iso/pose.csv` "
        f"(cycle,pose,x,y,z[,a,b,c][,q1..qN]), the traces as `iso/path.csv` (path,trace,t,x,y,z) and the "
        f"settling as `iso/stabilization.csv` (trial,pose,t,x,y,z), then run `calib iso SET`.\n"
        f"- Joint solutions: numerical inverse kinematics of the model within its joint limits, P1 nearest to the "
        f"reference configuration, every other pose on P1's branch (the columns shoulder, elbow, wrist: "
        f"calib.robots.branches), each seeded from the pose before it.\n"
    )


def unit_hints(model: RobotModel, orientation, tcp, q_ref) -> list[str]:
    """Warnings for ``calib iso-program``'s options (SI: orientation (3,) rad, tcp (3,) m, q_ref (dof,); None where
    not given) that look written in another unit than the model's: an orientation or reference joints in radians
    under deg, a TCP in m under mm."""
    out = []
    A = angle_factor(model.angle_unit, "model units")
    if orientation is not None and look_like_radians(orientation, A):
        out.append("--orientation: every angle is within +-3.15: they look like radians, and the model's angle "
                   "unit is deg")
    if tcp is not None and model.length_unit == "mm" and 0 < np.linalg.norm(tcp) < 1e-3:
        out.append(f"--tcp: {np.linalg.norm(tcp) * 1e3:.3g} mm from the flange: in m, where the model's length "
                   f"unit is mm?")
    if q_ref is not None and (hint := radians_hint(q_ref[None], model.chain, A, 1, "the model's angle unit")):
        out.append(f"--q-ref: {hint}")
    return out
