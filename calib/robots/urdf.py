"""URDF files: robot chains read from them, models written to them, and their collision geometry.

Reading. A chain runs between two links, each placement kept as 6 parameters plus an axis. The URDF is read
with the standard library's XML parser; Pinocchio is kept as the independent reference the result is tested
against. Joints on the path that are fixed, or not in the calibrated list, are held at zero and folded into
the placement of the next calibrated joint (or into the flange after the last one).

Writing (:func:`model_to_urdf`). Each calibrated joint becomes one URDF joint named as in the model (j1..jN),
so that the controller's joint values are the URDF joint positions (Pinocchio's ``q``) unchanged. A joint
transform is split as ``T(i-1, i) = origin * Motion(axis, q)`` with the joint zero folded into the origin
(:func:`calib.robots.kinematics.joint_placements`):

- MDH: ``Rx(alpha) Tx(a) Ry(beta) Rz(theta) Tz(d)`` then ``Rz(sign q)`` (revolute) or ``Tz(sign q)``
  (prismatic): origin = the whole fixed part, axis ``(0, 0, sign)``. Link ``jI_link`` is MDH frame i.
- DH: ``Rz(theta) Tz(d)`` then the motion, then ``Tx(a) Rx(alpha) Ry(beta)``: that tail is carried into the
  next joint's origin (or the flange's). Link ``jI_link`` is DH frame i-1 moved by ``Rz(theta_i) Tz(d_i)``,
  not DH frame i.
- URDF-convention chains: origin = placement * Motion(axis, offset), axis = sign * axis.

Then a fixed joint ``flange_joint`` to link ``flange`` (the flange frame of :func:`calib.robots.kinematics.fk`),
a fixed joint ``<T>_joint`` from ``flange`` to a link ``<T>`` per target (its position, and orientation for
6-vectors). The chain starts at link ``base_link`` (the robot base frame); when the model has a
``measurement_to_base`` and ``measurement_frame`` is set (the default), the root is a link ``measurement``
(the instrument frame) joined to ``base_link`` by the fixed joint ``measurement_to_base``. Joints without
limits: revolute ones are written ``continuous`` (Pinocchio then represents them by (cos, sin): their q
is no longer the joint value), prismatic ones get +-1000 m. ``effort``/``velocity`` are placeholders (0):
not part of the kinematic model. Links carry no inertia or geometry. Numbers are written at full precision,
RPY angles from a decomposition that is exact at the pitch = +-90 deg singularity.

Collision geometry (:func:`load_self_collision`): Pinocchio and its coal backend read the URDF's collision
bodies and meshes into a :class:`calib.robots.collision.SelfCollision`.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from calib.errors import InputError, ModelError
from calib.frames import make_transform, matrix_to_rpy, rpy_to_matrix
from calib.inputs import decode, number_text
from calib.robots.chain import PRISMATIC, REVOLUTE, Chain, Joint
from calib.robots.kinematics import joint_axes, joint_placements
from calib.robots.model import RobotModel

#: Revolute limits beyond this (rad, 16 turns; a model file's bound too) are not a joint's.
MAX_REVOLUTE_LIMIT = 100.0
#: Limits written for a prismatic joint without limits (m).
_PRISMATIC_UNBOUNDED = 1000.0


def _floats(text: str | None, default: str, n: int, where: str) -> np.ndarray:
    """``n`` numbers of an attribute (``default`` when it is absent; an empty one is an error, as urdfdom's)."""
    try:
        vals = np.array([number_text(v, where, ValueError) for v in (default if text is None else text).split()])
    except ValueError:
        raise ModelError(f"{where}: not {n} numbers: {text!r}") from None
    if vals.shape != (n,):
        raise ModelError(f"{where}: expected {n} numbers, got {text!r}")
    if not np.all(np.isfinite(vals)) or np.any(np.abs(vals) > 1e3):
        raise ModelError(f"{where}: expected {n} finite numbers of at most 1000 (m, rad), got {text!r}")
    return vals


def _limit(el, key: str, default: float, where: str) -> float:
    text = el.get(key)
    return default if text is None else number_text(text, f"{where} limit {key}", ModelError)


def _origin(el, where: str) -> np.ndarray:
    o = el.find("origin")
    xyz = _floats(None if o is None else o.get("xyz"), "0 0 0", 3, where + " origin xyz")
    rpy = _floats(None if o is None else o.get("rpy"), "0 0 0", 3, where + " origin rpy")
    return make_transform(rpy_to_matrix(rpy), xyz)


def _placement(T: np.ndarray) -> tuple[float, ...]:
    return tuple(map(float, T[:3, 3])) + tuple(map(float, matrix_to_rpy(T[:3, :3])))


def load_urdf_chain(path, base_link: str, tip_link: str, joints: list[str], name: str | None = None) -> Chain:
    """Chain from ``base_link`` to ``tip_link`` of a URDF file, calibrating the listed ``joints`` in order."""
    path = Path(path)
    try:
        root = ET.fromstring(decode(path.read_bytes(), str(path)))
    except OSError as exc:
        raise ModelError(f"{path}: cannot read URDF: {exc.strerror or exc}") from None
    except ET.ParseError as exc:
        raise ModelError(f"{path}: not a valid URDF (XML): {exc}") from None
    if root.tag != "robot":
        raise ModelError(f"{path}: not a URDF: the root element is <{root.tag}>, not <robot>")
    by_child = {}
    for el in root.findall("joint"):
        joint = el.get("name")
        parent, child = el.find("parent"), el.find("child")
        for tag, node in (("parent", parent), ("child", child)):
            if node is None or not node.get("link"):
                raise ModelError(f"{path}: joint {joint!r} has no <{tag} link=...>")
        if child.get("link") in by_child:
            raise ModelError(f"{path}: link {child.get('link')!r} is the child of two joints "
                             f"({by_child[child.get('link')].get('name')!r} and {joint!r})")
        by_child[child.get("link")] = el
    links = {el.get("name") for el in root.findall("link")}
    for child, el in by_child.items():
        for link in (el.find("parent").get("link"), child):
            if link not in links:
                raise ModelError(f"{path}: joint {el.get('name')!r} names link {link!r}, which has no <link> element")
    for key, link in (("base_link", base_link), ("tip_link", tip_link)):
        if link not in links:
            raise ModelError(f"{path}: {key} {link!r} is not a link of the URDF")
    path_joints = []
    link, seen = tip_link, {tip_link}
    while link != base_link:
        el = by_child.get(link)
        if el is None:
            raise ModelError(f"{path}: tip_link {tip_link!r} does not descend from base_link {base_link!r}")
        path_joints.append(el)
        link = el.find("parent").get("link")
        if link in seen:
            raise ModelError(f"{path}: the links form a cycle through {link!r}: not a tree")
        seen.add(link)
    path_joints.reverse()
    names_on_path = [el.get("name") for el in path_joints]
    for jn in joints:
        if jn not in names_on_path:
            raise ModelError(f"{path}: joint {jn!r} is not on the path {base_link} -> {tip_link}")
    order = [jn for jn in names_on_path if jn in joints]
    if order != list(joints):
        raise ModelError(f"{path}: joints must be listed base to tip, once each: {order}")

    chain_joints = []
    pending = np.eye(4)
    for el in path_joints:
        jname = el.get("name")
        where = f"{path}: joint {jname!r}"
        mimic = el.find("mimic")
        if mimic is not None and el.get("type") != "fixed":
            raise ModelError(f"{where}: mimics joint {mimic.get('joint')!r}: calib models every joint of the chain "
                             f"as independent (a joint left out of the list is held at zero), so a mimic joint "
                             f"cannot be followed; give the URDF without it")
        pending = pending @ _origin(el, where)
        if jname not in joints:
            continue
        jtype = el.get("type")
        if jtype is None:
            raise ModelError(f"{where}: no type attribute (revolute, continuous or prismatic for a calibrated joint)")
        if jtype in ("revolute", "continuous"):
            kind = REVOLUTE
        elif jtype == "prismatic":
            kind = PRISMATIC
        else:
            raise ModelError(f"{where}: type {jtype!r} cannot be calibrated (revolute, continuous or prismatic)")
        ax = el.find("axis")
        axis = _floats(None if ax is None else ax.get("xyz"), "1 0 0", 3, where + " axis")
        if np.linalg.norm(axis) == 0:
            raise ModelError(f"{where}: zero axis")
        axis = axis / np.linalg.norm(axis)
        lim = el.find("limit")
        bounded = lim is not None and jtype != "continuous"
        lower = _limit(lim, "lower", -math.inf, where) if bounded else -math.inf
        upper = _limit(lim, "upper", math.inf, where) if bounded else math.inf
        if lower >= upper:
            raise ModelError(f"{where}: limit lower {lower:g} is not below upper {upper:g}")
        finite_limits = [abs(v) for v in (lower, upper) if math.isfinite(v)]
        if kind == REVOLUTE and max(finite_limits, default=0.0) > MAX_REVOLUTE_LIMIT:
            raise ModelError(f"{where}: limits [{lower:g}, {upper:g}] rad are more than {MAX_REVOLUTE_LIMIT:g} rad "
                             f"from zero: degrees typed where a URDF takes radians?")
        chain_joints.append(Joint(name=jname, kind=kind, lower=lower, upper=upper,
                                  origin=_placement(pending), axis=tuple(map(float, axis))))
        pending = np.eye(4)
    return Chain(name=name or root.get("name", path.stem), convention="urdf", joints=tuple(chain_joints),
                 flange=_placement(pending), source=str(path))


# ---------------------------------------------------------------------------------------------- writing


def _num(v: float) -> str:
    v = float(v)
    return "0" if v == 0 else repr(v)


def _origin_element(parent: ET.Element, T: np.ndarray) -> None:
    rpy = matrix_to_rpy(T[:3, :3])
    ET.SubElement(parent, "origin", xyz=" ".join(_num(v) for v in T[:3, 3]), rpy=" ".join(_num(v) for v in rpy))


def _fixed_joint(robot: ET.Element, name: str, parent: str, child: str, T: np.ndarray) -> None:
    el = ET.SubElement(robot, "joint", name=name, type="fixed")
    _origin_element(el, T)
    ET.SubElement(el, "parent", link=parent)
    ET.SubElement(el, "child", link=child)


def _moving_joint(robot: ET.Element, j: Joint, parent: str, child: str, T: np.ndarray, axis) -> None:
    prismatic = j.kind == PRISMATIC
    bounded = math.isfinite(j.lower) and math.isfinite(j.upper)
    kind = "prismatic" if prismatic else ("revolute" if bounded else "continuous")
    el = ET.SubElement(robot, "joint", name=j.name, type=kind)
    _origin_element(el, T)
    ET.SubElement(el, "parent", link=parent)
    ET.SubElement(el, "child", link=child)
    ET.SubElement(el, "axis", xyz=" ".join(_num(v) for v in axis))
    if kind != "continuous":
        lo = j.lower if math.isfinite(j.lower) else -_PRISMATIC_UNBOUNDED
        hi = j.upper if math.isfinite(j.upper) else _PRISMATIC_UNBOUNDED
        ET.SubElement(el, "limit", lower=_num(lo), upper=_num(hi), effort="0", velocity="0")


def model_to_urdf(model: RobotModel, measurement_frame: bool = True) -> str:
    """The URDF text of a model's chain, flange, targets and (optionally) measurement frame (see the module
    docstring)."""
    chain = model.chain
    pl = joint_placements(chain)
    origins, axes, flange = pl.origins, pl.axes, pl.flange
    links = ["base_link"] + [f"{j.name}_link" for j in chain.joints] + ["flange"] + list(model.targets)
    with_meas = measurement_frame and model.measurement_to_base is not None
    if with_meas:
        links.insert(0, "measurement")
    joints = chain.joint_names + ["flange_joint"] + [f"{t}_joint" for t in model.targets]
    if with_meas:
        joints.append("measurement_to_base")
    for kind, names in (("link", links), ("joint", joints)):
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ModelError(f"{chain.name}: URDF export: {kind} name(s) {', '.join(dup)} used twice (rename the "
                             f"joint or target)")
    robot = ET.Element("robot", name=chain.name)
    robot.append(ET.Comment(f" {chain.name}: kinematics exported by calib from a {chain.convention} chain; joint "
                            f"positions are the controller's joint values (rad / m) "))
    for link in links:
        ET.SubElement(robot, "link", name=link)
    if with_meas:
        _fixed_joint(robot, "measurement_to_base", "measurement", "base_link", model.measurement_to_base)
    parent = "base_link"
    for j, T, axis in zip(chain.joints, origins, axes):
        child = f"{j.name}_link"
        _moving_joint(robot, j, parent, child, T, axis)
        parent = child
    _fixed_joint(robot, "flange_joint", parent, "flange", flange)
    for name, v in model.targets.items():
        T = make_transform(rpy_to_matrix(v[3:6]) if len(v) == 6 else np.eye(3), v[:3])
        _fixed_joint(robot, f"{name}_joint", "flange", name, T)
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


# ---------------------------------------------------------------------------------------------- collision


def load_self_collision(urdf, joint_names, margin: float = 0.01, package_dirs=(), prismatic=None, chain=None):
    """The collision model of ``urdf`` for a chain whose joints are ``joint_names`` (in order; ``prismatic``:
    their kinds, checked against the URDF's when given; ``chain``: the model, whose consecutive joint axes
    must lie as the URDF's do, :func:`_check_axes`, when given).

    Joints are matched by name when every name is in the URDF, else by order when the URDF has exactly that
    many one-degree-of-freedom joints; other URDF joints stay at their neutral value. margin: m.
    package_dirs: folders holding the ``package://`` meshes. InputError for a missing file or mesh, no
    collision geometry, a shape of no or negative size, no pair of bodies that can meet, or joints that cannot
    be matched (or are of another kind). Returns a :class:`calib.robots.collision.SelfCollision`.
    """
    import pinocchio as pin

    from calib.robots.collision import SelfCollision

    path = Path(urdf)
    if not path.is_file():
        raise InputError(f"{path}: missing file (the collision URDF)")
    if not np.isfinite(margin) or margin < 0:
        raise InputError(f"{path}: collision margin must be a finite number >= 0, got {margin!r}")
    said = []  # what urdfdom's parser writes to the process's stderr: its errors become ours, in one line
    try:
        with _native_stderr(said):
            model = pin.buildModelFromUrdf(str(path))
            geometry = pin.buildGeomFromUrdf(model, str(path), pin.GeometryType.COLLISION,
                                             package_dirs=[str(d) for d in package_dirs])
    except (ValueError, RuntimeError, OSError) as exc:
        if _parser_error(said[0]):
            raise InputError(f"{path}: the URDF parser could not read it ({_parser_error(said[0])})") from None
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        bad = _unreadable_mesh(path, package_dirs)
        raise InputError(f"{path}: cannot load its collision geometry ({bad or first}); give the folder holding its "
                         f"meshes (--collision-packages) or a URDF with primitive shapes") from None
    if _parser_error(said[0]):  # parsed on past an element it could not read: not the robot the file describes
        raise InputError(f"{path}: the URDF parser could not read all of it ({_parser_error(said[0])})")
    if geometry.ngeoms < 2:
        raise InputError(f"{path}: fewer than two collision bodies: nothing to check")
    for obj in geometry.geometryObjects:  # a shape of no size checks nothing; a negative one, something else
        g = obj.geometry
        sizes = [float(getattr(g, a)) for a in ("radius", "halfLength") if hasattr(g, a)]
        sizes += list(np.asarray(g.halfSide, float)) if hasattr(g, "halfSide") else []
        if any(not v > 0 for v in sizes):
            raise InputError(f"{path}: collision body {obj.name!r}: a {type(g).__name__.lower()} of size "
                             f"{min(sizes):g} m: shapes need positive sizes")
    index = _joint_index(model, list(joint_names), path)
    if prismatic is not None:
        for name, j, p in zip(joint_names, index, prismatic):
            kind = next(m.shortname() for m in model.joints if m.nq == 1 and m.idx_q == j)
            if kind.startswith("JointModelP") != bool(p):
                raise InputError(f"{path}: the joint matched to {name} is {'prismatic' if not p else 'revolute'} "
                                 f"({kind}), the model's is {'prismatic' if p else 'revolute'}: not this robot")
    if chain is not None:
        _check_axes(model, index, chain, path)
    moved = set(_joint_ids(model, index))

    def ancestors(j: int) -> set[int]:
        out = set()
        while j:
            out.add(j)
            j = model.parents[j]
        return out

    geometry.addAllCollisionPairs()
    for k in reversed(range(len(geometry.collisionPairs))):
        pair = geometry.collisionPairs[k]
        a = geometry.geometryObjects[pair.first].parentJoint
        b = geometry.geometryObjects[pair.second].parentJoint
        # touching by construction (one joint, or a joint and its parent), or placed relative to each other by
        # no joint of the chain (a gripper's two fingers): not a property of the pose
        if a == b or model.parents[a] == b or model.parents[b] == a or not (ancestors(a) ^ ancestors(b)) & moved:
            geometry.removeCollisionPair(pair)
    if not len(geometry.collisionPairs):
        raise InputError(f"{path}: no two collision bodies that can meet (every pair is on one link or on "
                         f"neighbouring links): nothing to check")
    return SelfCollision(model, geometry, index, float(margin), path)


AXES_ANGLE = np.radians(2.0)  # consecutive axes' angle, and their distance, that tell two robots apart: a
AXES_DISTANCE = 0.005  # m: calibration moves them tenths of a degree, tenths of a mm; another arm, centimetres


def _check_axes(model, index: np.ndarray, chain: Chain, path: Path) -> None:
    """InputError unless each pair of consecutive joints of ``chain`` has the angle (its directions' signs
    included: a joint turning the other way) and, for revolute joints, the distance between its axes that the
    URDF's matched joints (positions ``index`` in its q) have: collision checked on another robot's geometry,
    or with a joint turned the other way, is no check of this one. A joint turned the other way whose axis meets
    both neighbours at right angles leaves this geometry as it was (a wrist's j5, say): that one passes."""
    import pinocchio as pin

    data = model.createData()
    q0 = pin.neutral(model)
    pin.forwardKinematics(model, data, q0)
    ids = _joint_ids(model, index)
    points, dirs = [], []
    for jid, i in zip(ids, index):  # the axis: the joint frame's origin, its rotation (or shift) per unit of q
        q1 = q0.copy()
        q1[i] += 0.1
        moved = model.createData()
        pin.forwardKinematics(model, moved, q1)
        R0 = data.oMi[jid].rotation
        turn = R0 @ pin.log3(R0.T @ moved.oMi[jid].rotation) / 0.1  # exact for a rotation about a fixed axis
        shift = (moved.oMi[jid].translation - data.oMi[jid].translation) / 0.1
        dirs.append(turn / np.linalg.norm(turn) if np.linalg.norm(turn) > 0.5 else shift / np.linalg.norm(shift))
        points.append(data.oMi[jid].translation)
    ours = joint_axes(chain)
    for k in range(chain.dof - 1):
        a, b = chain.joints[k], chain.joints[k + 1]
        got = [_pair(np.array(points)[[k, k + 1]], np.array(dirs)[[k, k + 1]]), _pair(ours[0][[k, k + 1]],
                                                                                     ours[1][[k, k + 1]])]
        (ang_u, dist_u), (ang_m, dist_m) = got
        revolute = a.kind != PRISMATIC and b.kind != PRISMATIC
        if abs(ang_u - ang_m) > AXES_ANGLE or (revolute and abs(dist_u - dist_m) > AXES_DISTANCE):
            raise InputError(f"{path}: the axes of the joints matched to {a.name} and {b.name} are "
                             f"{np.degrees(ang_u):.4g} deg and {dist_u * 1e3:.4g} mm apart, the model's "
                             f"{np.degrees(ang_m):.4g} deg and {dist_m * 1e3:.4g} mm: not this robot's URDF (or a "
                             f"joint turns the other way in one of them)")


def _unreadable_mesh(path: Path, package_dirs) -> str | None:
    """The first collision mesh of the URDF at ``path`` that is missing or empty ("mesh FILE: missing" or
    "empty"), its ``package://`` resolved in ``package_dirs``; None when every one is there (the loader's own
    message then stands)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return None
    for mesh in root.iterfind(".//collision/geometry/mesh"):
        name = mesh.get("filename", "")
        if name.startswith("package://"):
            rel = name[len("package://"):]  # <dir>/<package>/<file>, or the package folder itself given
            places = [Path(d) / r for d in package_dirs for r in (rel, rel.split("/", 1)[-1])]
            target = next((p for p in places if p.is_file()), None)
        else:
            target = Path(name[len("file://"):] if name.startswith("file://") else name)
            target = target if target.is_absolute() else path.parent / target
            target = target if target.is_file() else None
        if target is None:
            return f"mesh {name}: missing"
        if target.stat().st_size == 0:
            return f"mesh {name}: empty ({target})"
    return None


def _joint_ids(model, index: np.ndarray) -> list[int]:
    """The Pinocchio joint ids of the one-value joints at positions ``index`` in q."""
    return [next(j for j in range(1, model.njoints) if model.joints[j].nq == 1 and model.joints[j].idx_q == i)
            for i in index]


def _pair(points: np.ndarray, dirs: np.ndarray) -> tuple[float, float]:
    """(angle rad, distance m) between two axes (points (2, 3), unit directions (2, 3)): the common
    perpendicular's length, or for axes within ``AXES_ANGLE`` of parallel (whose common perpendicular may be far
    from the robot) the distance of the second axis's point from the first axis."""
    cross = np.cross(dirs[0], dirs[1])
    angle = float(np.arctan2(np.linalg.norm(cross), dirs[0] @ dirs[1]))
    w = points[1] - points[0]
    if np.linalg.norm(cross) < np.sin(AXES_ANGLE):  # (nearly) parallel, as a URDF's rpy of 3.1416 leaves them:
        return angle, float(np.linalg.norm(np.cross(w, dirs[0])))  # the distance of one axis's point from the other
    return angle, float(abs(w @ cross) / np.linalg.norm(cross))


@contextmanager
def _native_stderr(said: list):
    """Collect into ``said`` (one string) what native code writes to file descriptor 2 while the block runs."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            said.append(tmp.read().decode("utf-8", "replace"))


def _parser_error(text: str) -> str:
    """The first ``Error:`` message of urdfdom's output, or ''."""
    errors = [line.split("Error:", 1)[1].strip() for line in text.splitlines() if line.strip().startswith("Error:")]
    return errors[0] if errors else ""


def _joint_index(model, names: list[str], path: Path) -> np.ndarray:
    """Positions in q of the chain's joints (see :func:`load_self_collision`)."""
    one_dof = [j for j in range(1, model.njoints) if model.joints[j].nq == 1]
    by_name = {model.names[j]: model.joints[j].idx_q for j in one_dof}
    if all(n in by_name for n in names):
        return np.array([by_name[n] for n in names])
    if len(one_dof) == len(names):
        return np.array([model.joints[j].idx_q for j in one_dof])
    missing = [n for n in names if n not in by_name]
    continuous = [n for n in missing if n in model.names and model.joints[model.getJointId(n)].nq == 2]
    if continuous:  # Pinocchio's continuous joint holds (cos, sin): not one value to set from a joint reading
        raise InputError(f"{path}: joint {continuous[0]} is continuous in the URDF: the collision check does not "
                         f"handle continuous joints (give it limits, type revolute, in a copy of the URDF)")
    raise InputError(f"{path}: its joints ({', '.join(by_name)}) do not match the model's: "
                     f"{', '.join(missing)} not found, and it has {len(one_dof)} one-axis joints, not {len(names)}")
