"""The robot model file (``.toml``): read, validate, write; the same format for input and calibrated output.

A model file holds a chain (a DH/MDH table, or a reference to a URDF with ``base_link``, ``tip_link`` and the
calibrated ``joints``), optionally the pose of the base in the measurement frame (``[frames]``), target
positions in the flange frame (``[targets]``), joint compliances (``[compliance]``, rad/(N m)) and a link
mass model (``mass``, ``com`` per joint) for gravity deflection. Built-in models live in ``models/`` and are
addressed by name. Values in the file are in its ``[units]``; a :class:`RobotModel` holds SI values.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from calib.errors import InputError, ModelError
from calib.frames import transform_from_xyz_rpy, xyz_rpy_from_transform
from calib.robots.chain import CONVENTIONS, PRISMATIC, REVOLUTE, Chain, Joint
from calib.robots.model import LinkMass, RobotModel
from calib.robots.urdf import load_urdf_chain
from calib.units import angle_factor, length_factor

BUILTIN_DIR = "models"


def builtin_names() -> list[str]:
    """Names of the built-in models."""
    folder = resources.files("calib.robots") / BUILTIN_DIR
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve_model_path(spec: str, base_dir: Path | None = None, where: str = "model") -> Path:
    """Path of a model given as a built-in name or a file path (relative to ``base_dir``)."""
    if spec in builtin_names():
        return Path(str(resources.files("calib.robots") / BUILTIN_DIR / f"{spec}.toml"))
    path = Path(spec)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if path.suffix not in (".toml", ".urdf") or not path.is_file():
        raise InputError(f"{where}: unknown model {spec!r}: neither a built-in ({', '.join(builtin_names())}) "
                         f"nor an existing .toml/.urdf file")
    return path


def load_model(spec: str | Path, base_dir: Path | None = None) -> RobotModel:
    """Read a model by built-in name or path (.toml model file)."""
    path = resolve_model_path(str(spec), base_dir)
    try:
        table = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{path}: cannot read model file: {exc}") from None
    return model_from_table(table, path)


def _number(table: dict, key: str, where: str, default=None) -> float:
    if key not in table:
        if default is None:
            raise ModelError(f"{where}: missing key {key!r}")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ModelError(f"{where}: key {key!r} must be a finite number, got {v!r}")
    return float(v)


def _vector(v, n: tuple[int, ...], where: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) not in n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise ModelError(f"{where}: expected a list of {' or '.join(map(str, n))} finite numbers, got {v!r}")
    return np.array(v, dtype=float)


def _xyz_rpy(v, L: float, A: float, where: str) -> tuple[float, ...]:
    """(x, y, z, roll, pitch, yaw) in SI from ``{xyz, rpy}``, kept as written (no trip through a matrix)."""
    if not isinstance(v, dict) or set(v) - {"xyz", "rpy"}:
        raise ModelError(f"{where}: expected {{xyz = [...], rpy = [...]}}, got {v!r}")
    xyz = _vector(v.get("xyz", [0.0, 0.0, 0.0]), (3,), where + ".xyz") * L
    rpy = _vector(v.get("rpy", [0.0, 0.0, 0.0]), (3,), where + ".rpy") * A
    return tuple(map(float, xyz)) + tuple(map(float, rpy))


def _pose(v, L: float, A: float, where: str) -> np.ndarray:
    p = _xyz_rpy(v, L, A, where)
    return transform_from_xyz_rpy(p[:3], p[3:])


def read_targets(table: dict, L: float, A: float, where: str) -> dict[str, np.ndarray]:
    """``[targets]``: name -> (3,) position (m) or (6,) position + rpy (rad) in the flange frame."""
    out = {}
    for name, v in table.items():
        vec = _vector(v, (3, 6), f"{where} [targets] {name}")
        vec[:3] *= L
        vec[3:] *= A
        out[name] = vec
    return out


def read_units(table: dict, where: str) -> tuple[str, str, float, float]:
    """``[units]`` of a file: (length unit, angle unit, m per unit, rad per unit); defaults mm, deg."""
    units = table.get("units", {})
    lu, au = units.get("length", "mm"), units.get("angle", "deg")
    return lu, au, length_factor(lu, f"{where} [units] length"), angle_factor(au, f"{where} [units] angle")


def chain_from_urdf_spec(spec: dict, base_dir: Path, where: str) -> tuple[Chain, dict]:
    """Chain from ``urdf``/``model`` = path with ``base_link``, ``tip_link``, ``joints`` keys."""
    for key in ("base_link", "tip_link", "joints"):
        if key not in spec:
            raise ModelError(f"{where}: a URDF model needs key {key!r}")
    urdf_path = Path(spec["path"])
    if not urdf_path.is_absolute():
        urdf_path = base_dir / urdf_path
    if not urdf_path.is_file():
        raise InputError(f"{where}: URDF file {str(urdf_path)!r} not found")
    chain = load_urdf_chain(urdf_path, spec["base_link"], spec["tip_link"], list(spec["joints"]),
                            name=spec.get("name"))
    info = {"path": str(urdf_path.resolve()), "base_link": spec["base_link"], "tip_link": spec["tip_link"],
            "joints": list(spec["joints"])}
    return chain, info


def _joint(jt: dict, convention: str, L: float, A: float, where: str) -> Joint:
    if "name" not in jt or not isinstance(jt["name"], str):
        raise ModelError(f"{where}: missing key 'name'")
    kind = jt.get("type", REVOLUTE)
    if kind not in (REVOLUTE, PRISMATIC):
        raise ModelError(f"{where}: type {kind!r} must be 'revolute' or 'prismatic'")
    sign = jt.get("sign", 1)
    if sign not in (1, -1):
        raise ModelError(f"{where}: sign must be 1 or -1, got {sign!r}")
    qf = L if kind == PRISMATIC else A
    lower = _number(jt, "lower", where, -math.inf) * qf
    upper = _number(jt, "upper", where, math.inf) * qf
    if lower >= upper:
        raise ModelError(f"{where}: lower limit must be below upper limit")
    common = dict(name=jt["name"], kind=kind, sign=int(sign), lower=lower, upper=upper)
    if convention == "urdf":
        origin = _xyz_rpy(jt.get("origin", {}), L, A, where + ".origin")
        axis = _vector(jt.get("axis", [0.0, 0.0, 1.0]), (3,), where + ".axis")
        axis = axis / np.linalg.norm(axis)
        return Joint(**common, origin=origin, axis=tuple(axis),
                     offset=_number(jt, "offset", where, 0.0) * qf)
    return Joint(**common, alpha=_number(jt, "alpha", where) * A, a=_number(jt, "a", where) * L,
                 d=_number(jt, "d", where) * L, theta=_number(jt, "theta", where) * A,
                 beta=_number(jt, "beta", where, 0.0) * A)


def model_from_table(table: dict, path: Path) -> RobotModel:
    """Validate a parsed model file; ``path`` names it in errors and anchors relative paths."""
    where = str(path)
    lu, au, L, A = read_units(table, where)
    urdf_info = None
    if "urdf" in table:
        chain, urdf_info = chain_from_urdf_spec({**table, "path": table["urdf"]}, path.parent, where)
        if "joints" in table and table["joints"] and isinstance(table["joints"][0], dict):
            raise ModelError(f"{where}: a URDF model lists joint names, not joint tables")
    else:
        convention = table.get("convention")
        if convention not in CONVENTIONS:
            raise ModelError(f"{where}: key 'convention' must be one of {CONVENTIONS}, got {convention!r}")
        jts = table.get("joints")
        if not isinstance(jts, list) or not jts:
            raise ModelError(f"{where}: no [[joints]] tables")
        joints = tuple(_joint(jt, convention, L, A, f"{where} [[joints]] #{i + 1}") for i, jt in enumerate(jts))
        names = [j.name for j in joints]
        if len(set(names)) != len(names):
            raise ModelError(f"{where}: duplicated joint names in {names}")
        flange = _xyz_rpy(table.get("flange", {}), L, A, f"{where} [flange]")
        chain = Chain(name=str(table.get("name", path.stem)), convention=convention, joints=joints,
                      flange=flange, source=where)
    frames = table.get("frames", {})
    mtb = frames.get("measurement_to_base")
    T = None if mtb is None or mtb == "estimate" else _pose(mtb, L, A, f"{where} [frames] measurement_to_base")
    targets = read_targets(table.get("targets", {}), L, A, where)
    compliance = {}
    for jn, k in table.get("compliance", {}).items():
        if jn not in chain.joint_names:
            raise ModelError(f"{where} [compliance] {jn}: not a joint of the chain")
        compliance[jn] = _number(table["compliance"], jn, f"{where} [compliance]")
    masses = {}
    for jt in table.get("joints", []) if urdf_info is None else []:
        if "mass" in jt:
            com = _vector(jt.get("com", [0.0, 0.0, 0.0]), (3,), f"{where} joint {jt['name']} com") * L
            masses[jt["name"]] = LinkMass(_number(jt, "mass", where), tuple(com))
    return RobotModel(chain=chain, length_unit=lu, angle_unit=au, measurement_to_base=T, targets=targets,
                      compliance=compliance, masses=masses, urdf=urdf_info)


def _fmt(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def _fmt_list(vals) -> str:
    return "[" + ", ".join(_fmt(v) for v in vals) + "]"


def _fmt_pose(T, L: float, A: float) -> str:
    xyz, rpy = xyz_rpy_from_transform(T)
    return _fmt_xyz_rpy(tuple(xyz) + tuple(rpy), L, A)


def _fmt_xyz_rpy(p, L: float, A: float) -> str:
    return f"{{ xyz = {_fmt_list(np.array(p[:3]) / L)}, rpy = {_fmt_list(np.array(p[3:]) / A)} }}"


def _fmt_key(k: str) -> str:
    """A TOML key: bare when it can be, else a quoted string."""
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def model_to_toml(model: RobotModel) -> str:
    """The model file text, in the model's own units, full float precision."""
    L, A = length_factor(model.length_unit, "units"), angle_factor(model.angle_unit, "units")
    c = model.chain
    out = [f"name = {json.dumps(c.name)}", f'convention = "{c.convention}"']
    if model.urdf is not None:
        out.append(f"# joint placements below are the calibrated ones; source URDF: {model.urdf['path']}")
    out += ["", "[units]", f'length = "{model.length_unit}"', f'angle = "{model.angle_unit}"']
    for j in c.joints:
        qf = L if j.kind == PRISMATIC else A
        out += ["", "[[joints]]", f"name = {json.dumps(j.name)}", f'type = "{j.kind}"']
        if c.convention == "urdf":
            out += [f"origin = {_fmt_xyz_rpy(j.origin, L, A)}", f"axis = {_fmt_list(j.axis)}", f"offset = {_fmt(j.offset / qf)}"]
        else:
            out += [f"alpha = {_fmt(j.alpha / A)}", f"a = {_fmt(j.a / L)}", f"d = {_fmt(j.d / L)}",
                    f"theta = {_fmt(j.theta / A)}", f"beta = {_fmt(j.beta / A)}"]
        out.append(f"sign = {j.sign}")
        if math.isfinite(j.lower):
            out.append(f"lower = {_fmt(j.lower / qf)}")
        if math.isfinite(j.upper):
            out.append(f"upper = {_fmt(j.upper / qf)}")
        if j.name in model.masses:
            m = model.masses[j.name]
            out += [f"mass = {_fmt(m.mass)}", f"com = {_fmt_list(np.array(m.com) / L)}"]
    out += ["", "[flange]", f"xyz = {_fmt_list(np.array(c.flange[:3]) / L)}", f"rpy = {_fmt_list(np.array(c.flange[3:]) / A)}"]
    if model.measurement_to_base is not None:
        out += ["", "[frames]", f"measurement_to_base = {_fmt_pose(model.measurement_to_base, L, A)}"]
    if model.targets:
        out += ["", "[targets]"]
        for name, v in model.targets.items():
            scaled = np.concatenate([v[:3] / L, v[3:] / A])
            out.append(f"{_fmt_key(name)} = {_fmt_list(scaled)}")
    if model.compliance:
        out += ["", "[compliance]  # rad/(N m)"]
        out += [f"{_fmt_key(jn)} = {_fmt(k)}" for jn, k in model.compliance.items()]
    return "\n".join(out) + "\n"


def save_model(model: RobotModel, path: Path) -> None:
    """Write the model file."""
    Path(path).write_text(model_to_toml(model))
