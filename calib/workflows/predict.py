"""What a calibrated model predicts, and how sure it is: target positions with their 1-sigma uncertainty from
the covariance of the identification (:mod:`identification.uncertainty`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.inputs import read_text
from calib.robots.model import RobotModel
from calib.robots.predict import predict_positions
from calib.frames import wrap_angle
from calib.robots.chain import length_parameters, parameter_names, parameter_values
from calib.units import ANGLE, LENGTH
from identification.flange import flange_functions
from identification.parameters import parameter_set
from identification.problem import Data, Problem, State
from identification.uncertainty import position_covariances


@dataclass(frozen=True, eq=False)
class Covariance:
    """The covariance of an identification's estimates: parameter names (k,) and matrix (k, k), SI."""

    names: tuple[str, ...]
    matrix: np.ndarray


def _problem(model: RobotModel, q, targets) -> tuple[Problem, State]:
    """The calibrated model as a problem over rows (joints q (n, dof) rad/m, target names (n,)) and its state:
    the model's parameters as the reference values, every increment zero."""
    names = sorted(set(np.asarray(targets).tolist()), key=list(model.targets).index)
    ps = parameter_set(model.chain, {t: np.asarray(model.targets[t])[:3] for t in names}, 3)
    x = ps.nominal.copy()
    T = np.eye(4) if model.measurement_to_base is None else model.measurement_to_base
    x[ps.base] = np.concatenate([T[:3, 3], np.zeros(3)])
    for j in model.chain.joints:
        x[ps.index(f"{j.name}.k")] = model.compliance.get(j.name, 0.0)
    tau = None
    if model.compliance:
        from calib.robots.compliance import gravity_torques

        tau = gravity_torques(model, q)
    data = Data.from_rows(q, np.zeros((len(q), 3)), 1.0, targets, names, tau)
    return Problem(model.chain, ps, data, flange_functions(model.chain)), State(x, T[:3, :3].copy())


def prediction_covariances(model: RobotModel, cov: Covariance, q, targets) -> np.ndarray:
    """(n, 3, 3) covariances (m^2) of the target positions the calibrated ``model`` predicts at joints q (n, dof)
    for target names (n,), in the model's measurement frame, from the identification's covariance (parameters
    that do not move a position, such as a 6-DoF probe's orientation, drop out)."""
    problem, state = _problem(model, np.atleast_2d(np.asarray(q, dtype=float)), targets)
    keep = [i for i, n in enumerate(cov.names) if n in problem.ps.names]
    if cov.names and not keep:
        raise InputError(f"covariance: none of its parameters ({cov.names[0]}, ...) is one of the model's")
    idx = [problem.ps.index(cov.names[i]) for i in keep]
    return position_covariances(problem, state, idx, cov.matrix[np.ix_(keep, keep)])


def differing_estimate(parameters, model: RobotModel, path) -> str | None:
    """The first value of result.json's ``parameters`` rows (kinematic parameters, targets, instrument-to-base
    translation; estimated or not) that is not ``model``'s, or an estimated compliance the model lacks (to 1 nm,
    1 nrad: both files hold the fit's numbers in full; a URDF placement's lengths and joint offset only, its
    rotations being turns from an origin model.toml does not keep), described; None if all agree."""
    values = {f"{t}.{c}": v for t, p in model.targets.items() for c, v in zip("xyz", p[:3])}
    if model.measurement_to_base is not None:
        values |= {f"base.t{c}": v for c, v in zip("xyz", model.measurement_to_base[:3, 3])}
    chain = model.chain
    lengths = length_parameters(chain)
    values |= {n: v for n, v, is_length in zip(parameter_names(chain), parameter_values(chain), lengths)
               if is_length or chain.convention != "urdf" or n.endswith(".offset")}
    values |= {f"{joint}.k": v for joint, v in model.compliance.items()}
    factors = {**LENGTH, **ANGLE, "rad/(N m)": 1.0, "m/N": 1.0}  # compliances: SI in result.json
    try:
        for row in parameters:
            name, unit = str(row["name"]), row["unit"]
            if name.endswith(".k") and name not in values and row["status"] == "estimated":
                return f"{name} (estimated {row['estimate']} {unit}; the model has no [compliance] for it)"
            if name in values and unit in factors:  # every status: a fixed parameter edited moves the model too
                off = float(row["estimate"]) * factors[unit] - values[name]
                if abs(wrap_angle(off) if unit in ANGLE else off) > 1e-9 + 1e-12 * abs(values[name]):
                    return f"{name} ({row['estimate']} {unit}, the model {values[name] / factors[unit]})"
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: parameters: expected [{{name, unit, estimate, status}}, ...] "
                         f"({type(exc).__name__}: {exc})") from None
    return None


#: Joint configurations of the model check (:func:`model_check`): a fixed draw within the limits.
CHECK_CONFIGURATIONS = 8
#: A model whose check positions move this far (m) is not the one the identification wrote.
CHECK_TOLERANCE = 1e-9


def _check_joints(chain) -> np.ndarray:
    """(CHECK_CONFIGURATIONS, dof) joint values (rad / m), a fixed draw within the limits
    (:func:`identification.candidates.joint_box`)."""
    from identification.candidates import joint_box

    return np.random.default_rng(0).uniform(*joint_box(chain), (CHECK_CONFIGURATIONS, chain.dof))


def model_check(model: RobotModel) -> dict:
    """result.json's ``model_check``: the positions (m, measurement frame) the calibrated model predicts for its
    targets in turn at fixed joint configurations (SI), by which a model.toml edited after the identification
    (a joint's sign, the flange, the convention, a parameter fixed or estimated, the frame) is told from the one
    the identification's covariance belongs to."""
    q = _check_joints(model.chain)
    targets = [list(model.targets)[k % len(model.targets)] for k in range(len(q))] if model.targets else []
    return {"q": q.tolist(), "targets": targets,
            "positions_m": predict_positions(model, q, targets).tolist() if targets else []}


def _check_model(block, model: RobotModel, path) -> None:
    """InputError when ``model`` does not predict result.json's ``model_check`` positions (to
    ``CHECK_TOLERANCE``): a model.toml edited after the identification, whose covariance it then is not."""
    try:
        q = np.array(block["q"], dtype=float).reshape(-1, model.chain.dof)
        targets = [str(t) for t in block["targets"]]
        recorded = np.array(block["positions_m"], dtype=float).reshape(len(targets), 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: model_check: expected {{q, targets, positions_m}} ({type(exc).__name__}: "
                         f"{exc})") from None
    if len(q) != len(targets) or not targets:
        raise InputError(f"{path}: model_check: {len(q)} joint configurations for {len(targets)} targets")
    another = "the covariance of another model (give the result.json written beside this model.toml)"
    if missing := [t for t in targets if t not in model.targets]:
        raise InputError(f"{path}: model_check: target {missing[0]!r} is not in this model's [targets]: {another}")
    off = np.linalg.norm(predict_positions(model, q, targets) - recorded, axis=1)
    if not np.all(off <= CHECK_TOLERANCE):
        worst = float(np.max(np.where(np.isfinite(off), off, np.inf)))
        raise InputError(f"{path}: this model predicts the identification's check positions (model_check) up to "
                         f"{worst * 1e3:.4g} mm from where the model it wrote did: a model.toml edited since (a "
                         f"joint's sign, the flange, the frame, a parameter)? {another}")


PLAUSIBLE_STD = 1e3  # m or rad (SI): a standard deviation no identification gives


def read_covariance(path, model: RobotModel) -> Covariance | None:
    """The ``covariance`` block of a result.json (None when the file or the block is absent), checked to be of
    ``model``'s robot (its name and joints, as result.json's ``robot`` records them) and a covariance
    (symmetric, positive semi-definite, of the model's parameters, with plausible variances)."""
    import json

    path = Path(path)
    if not path.is_file():
        return None
    try:
        d = json.loads(read_text(path, "result.json"))
        block, robot = d.get("covariance"), d.get("robot") or {}
    except (json.JSONDecodeError, AttributeError) as exc:
        raise InputError(f"{path}: not a result.json written by calib identify ({exc})") from None
    if block is None:
        return None
    if not isinstance(robot, dict):
        raise InputError(f"{path}: robot: expected a table of name and joints, got {robot!r}")
    chain = model.chain
    if robot.get("name") != chain.name or robot.get("joints") != chain.joint_names:
        raise InputError(f"{path}: the identification of robot {robot.get('name')!r} (joints "
                         f"{robot.get('joints')}), not of this model's {chain.name!r} ({chain.joint_names})")
    if robot.get("convention", chain.convention) != chain.convention:
        raise InputError(f"{path}: an identification in the {robot.get('convention')!r} convention, this model is "
                         f"{chain.convention!r}: the covariance of another model (give the result.json written "
                         f"beside this model.toml)")
    differs = differing_estimate(d.get("parameters"), model, path)
    if differs is None and d.get("model_check") is not None:
        _check_model(d["model_check"], model, path)
    if differs is not None:
        raise InputError(f"{path}: an identification whose {differs} is not this model's: the covariance of "
                         f"another fit (give the result.json written beside this model.toml)")
    try:
        names = tuple(map(str, block["names"]))
        matrix = np.array(block["matrix"], dtype=float).reshape(len(names), len(names))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: covariance: expected {{names, matrix}} ({exc})") from None
    if not np.all(np.isfinite(matrix)):
        raise InputError(f"{path}: covariance: not finite")
    known = set(parameter_set(chain, {t: np.asarray(v)[:3] for t, v in model.targets.items()}, 6).names)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise InputError(f"{path}: covariance: parameter {unknown[0]!r} is not one of this model's")
    if np.abs(np.diag(matrix)).max(initial=0.0) > PLAUSIBLE_STD ** 2:
        k = int(np.argmax(np.abs(np.diag(matrix))))
        raise InputError(f"{path}: covariance: the variance of {names[k]} is {matrix[k, k]:.3g} (SI): no "
                         f"calibration's estimate is known to worse than {PLAUSIBLE_STD:g} m or rad")
    scale = max(float(np.abs(matrix).max(initial=0.0)), 1e-300)
    if np.abs(matrix - matrix.T).max(initial=0.0) > 1e-9 * scale or \
            np.linalg.eigvalsh(0.5 * (matrix + matrix.T)).min(initial=0.0) < -1e-9 * scale:
        raise InputError(f"{path}: covariance: not symmetric positive semi-definite")
    return Covariance(names, matrix)


def _result_dict(path) -> dict | None:
    import json

    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def failed_identification(path) -> str | None:
    """The first reason of a failed identification when ``path`` is a result.json of status "failed" (the
    model.toml beside it is that fit's), else None (no such file, another status, not a result.json)."""
    d = _result_dict(path)
    if d is None or d.get("status") != "failed":
        return None
    reasons = d.get("reasons")
    return str(reasons[0]) if isinstance(reasons, list) and reasons else "no reason recorded"


def beyond_noise(path) -> float | None:
    """The residuals' sigma_hat (in declared sigmas) of the identification whose result.json is ``path`` when
    it is above the verdict's ``SIGMA_HAT_WARN``: the fit left more than noise, and its predicted sigma (the
    parameters' uncertainty, scaled by it as noise) leaves out whatever error the model lacks; None otherwise
    (virtual cells with an unmodelled error: actual / predicted 2.4-3.2 at hidden poses, sweep 15A)."""
    from calib.workflows.verdict import SIGMA_HAT_WARN

    statistics = (_result_dict(path) or {}).get("statistics")
    s = statistics.get("sigma_hat") if isinstance(statistics, dict) else None
    return float(s) if isinstance(s, (int, float)) and s > SIGMA_HAT_WARN else None


MAP_POSES = 300  # joint configurations drawn over the joint limits for the accuracy map
MAP_SEED = 0


EDGE_SAMPLE = 2000  # calibration poses whose nearest-neighbour distance estimates the edge


def _nearest(q: np.ndarray, ref: np.ndarray, skip: np.ndarray | None = None) -> np.ndarray:
    """(n,) RMS joint distance (rad) of each row of q (n, dof) to its nearest row of ref (k, dof); ``skip``
    (n,): for each row of q, a row of ref not to count (itself, when q is drawn from ref). In blocks of rows, by
    |a - b|^2 = |a|^2 + |b|^2 - 2 a.b: memory stays bounded for any k."""
    out = np.empty(len(q))
    rr = np.einsum("ij,ij->i", ref, ref)
    block = max(1, 2 ** 22 // max(len(ref), 1))
    for start in range(0, len(q), block):
        a = q[start:start + block]
        d2 = np.einsum("ij,ij->i", a, a)[:, None] + rr[None, :] - 2 * a @ ref.T
        if skip is not None:
            d2[np.arange(len(a)), skip[start:start + block]] = np.inf
        out[start:start + block] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out / np.sqrt(q.shape[1])


def accuracy_map(model: RobotModel, cov: Covariance, q_cal: np.ndarray, target: str,
                 q_val: np.ndarray | None = None) -> dict:
    """The predicted accuracy over the joint space, for the report: for ``MAP_POSES`` configurations drawn
    uniformly within the joint limits (seeded) and for the validation poses ``q_val``, the RMS joint distance to
    the nearest calibration pose (deg; a prismatic joint's travel counts as the turn that moves a point at the
    robot's reach as far) and the model's predicted 1-sigma (mm) at ``target``; the same 1-sigma at
    up to ``EDGE_SAMPLE`` calibration poses; ``edge_deg``: the 95th percentile of their distances to their
    nearest neighbour among the calibration poses, where extrapolation begins."""
    from identification.uncertainty import sigma_of

    chain = model.chain
    lo = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    q = np.random.default_rng(MAP_SEED).uniform(lo, hi, (MAP_POSES, chain.dof))
    sig = lambda qq: sigma_of(prediction_covariances(model, cov, qq, [target] * len(qq))) * 1e3
    pick = np.random.default_rng(MAP_SEED).permutation(len(q_cal))[:EDGE_SAMPLE]
    # rad per joint unit: a prismatic joint's travel counts as the turn that moves a point at the reach as far
    turn = np.where(chain.is_revolute, 1.0, 1.0 / chain.reach)
    deg = lambda a, b, skip=None: np.degrees(_nearest(a * turn, b * turn, skip))  # noqa: E731
    out = {"target": target, "distance_deg": deg(q, q_cal), "sigma_mm": sig(q),
           "calibration_sigma_mm": sig(q_cal[pick]), "edge_deg": 0.0}
    if len(q_cal) > 1:
        out["edge_deg"] = float(np.percentile(deg(q_cal[pick], q_cal, pick), 95))
    if q_val is not None and len(q_val):
        out["validation_distance_deg"] = deg(q_val, q_cal)
        out["validation_sigma_mm"] = sig(q_val)
    return out
