"""The usual misreadings of a set's rows, and the nominal model's closed-form registration to rows: numpy only
(no model functions, no fit), for ``calib info``'s check of a set before any fit; the verdict's diagnosis of a
failed fit (:func:`calib.workflows.verdict.diagnose`) tries the same misreadings with fitted registrations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from calib.frames import NORM_MEDIAN
from calib.measurements import MeasurementSet
from calib.robots.chain import FAR_FROM_MODEL
from calib.robots.kinematics import fk
from calib.robots.predict import effective_joints
from identification.registration import alternate, carried

EXPLAINS = 0.1  # a misreading explains the rows when it leaves this share of their error (and of the best's)
ROUNDS = 1000  # rounds of the closed-form registration at most (it converges linearly; a round costs sums per
# target, whatever the rows), until no target moves by more than TOL in one
TOL = 1e-9  # m
ROUGH = (300, 1e-6)  # rounds and tolerance of a misreading's registration: it need only tell a tenfold better fit
SAMPLE = 2000  # rows the check of a set registers at most (seeded): its cost does not grow with the set


def readings(mset: MeasurementSet, meas) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The usual misreadings of rows ``meas`` of a set, as (what it would mean, joints, positions) in SI."""
    chain = mset.model.chain
    rev = chain.is_revolute
    deg = np.pi / 180
    name = meas.source.name
    if mset.angle_unit == "deg":
        out = [(f"{name}: the joint values look like radians, cell.toml [units] angle says deg",
                np.where(rev, meas.q / deg, meas.q), meas.xyz)]
    else:
        out = [(f"{name}: the joint values look like degrees, cell.toml [units] angle says rad",
                np.where(rev, meas.q * deg, meas.q), meas.xyz)]
    said = f"cell.toml [units] length says {mset.length_unit}"
    for factor, unit, text in ((1e-3, "mm", f"look like mm, {said}"), (1e3, "m", f"look like m, {said}"),
                               (25.4, "inches", f"look like inches, {said}"),
                               (1 / 25.4, None, "look 25.4 times too large (multiplied by 25.4 once too often, as "
                                                "inches to mm?)")):
        if unit != mset.length_unit:
            out.append((f"{name}: the positions {text}", meas.q, meas.xyz * factor))
    for k in range(chain.dof - 1):
        q = meas.q.copy()
        q[:, [k, k + 1]] = q[:, [k + 1, k]]
        out.append((f"{name}: the joint columns q{k + 1} and q{k + 2} look swapped", q, meas.xyz))
    for k in range(chain.dof):
        q = meas.q.copy()
        q[:, k] = -q[:, k]
        out.append((f"{name}: joint q{k + 1} looks reversed (the controller counts it the other way from the "
                    f"model's axis: a sign convention)", q, meas.xyz))
    return out


def explanations(found: list, given: float, what: str) -> list[str]:
    """The readings ``found`` (rms m, text) that explain the rows, best first: those whose error is at most 1 /
    ``EXPLAINS`` times the best's (a radians set read as degrees registers to 0.31 mm, scaled by 1 / 25.4 to 23 mm:
    the second is no explanation beside the first)."""
    best = min((rms for rms, _ in found), default=0.0)
    return [f"{t} (read that way, {what} {rms * 1e3:.3g} mm RMS; as given, {given * 1e3:.3g} mm)"
            for rms, t in sorted(found) if rms * EXPLAINS <= best]


def explains(rms: float, given: float, mset: MeasurementSet, xyz: np.ndarray) -> bool:
    """Whether a reading explains the rows: ``EXPLAINS`` of the error as given and of the spread of its positions
    xyz (m, 3) about their mean (joints read as radians leave the robot near one posture: its points, scaled
    down too, register to a few mm, as well as the right reading, without explaining any motion), and within
    what a robot can be off its model (:data:`FAR_FROM_MODEL` of its reach)."""
    spread = float(np.sqrt(np.mean(np.sum((xyz - xyz.mean(axis=0)) ** 2, axis=1))))
    return rms < EXPLAINS * min(given, spread) and rms < FAR_FROM_MODEL * mset.model.chain.reach


def registration_errors(mset: MeasurementSet, q: np.ndarray, xyz: np.ndarray, target: np.ndarray,
                        keep: np.ndarray | None = None, rounds: int = ROUNDS, tol: float = TOL) -> np.ndarray:
    """(n,) position error norms (m) of rows (joints q (n, dof) and positions xyz (n, 3), SI; target: (n,)
    indices into the set's targets) registered to the nominal model in closed form on the rows ``keep`` (a mask;
    None: every row): the instrument frame and the targets fitted (:func:`identification.registration.alternate`,
    at most ``rounds`` until no target moves by more than ``tol`` m, from the model's targets), the kinematics
    nominal."""
    model = mset.model
    F = fk(model.chain, effective_joints(model, q))
    keep = np.ones(len(q), bool) if keep is None else keep
    tg = np.array([np.asarray(model.targets[t], dtype=float)[:3] for t in mset.targets])
    Fk = F[keep]
    R, t, tg = alternate(Fk[None, :, :3, :3], Fk[None, :, :3, 3], xyz[keep][None], target[keep][None], tg[None], rounds,
                         tol)
    e = carried(F, tg[0][target]) @ R[0].T + t[0] - xyz
    return np.linalg.norm(e, axis=1)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e ** 2)))


def check(mset: MeasurementSet, meas, threshold: float = 5.0, far: bool = True) -> tuple[float, float, int, list[str]]:
    """(the nominal model's closed-form registration RMS over every row and without the rows beyond
    ``threshold`` robust sigmas of it (registered again without them), m; how many those are; what would explain
    the rows better) of the rows ``meas`` of a set (at most ``SAMPLE`` of them, seeded), before any fit: the
    misreadings of :func:`readings` whose registration of every row leaves a tenth of the error as given
    (:func:`explains`), best first, and, when none does and the error is beyond what a robot can be off its
    model, a line saying so (unless not ``far``). The robust sigma of a coordinate: the median error norm / 1.538."""
    rows = np.arange(len(meas))
    if len(rows) > SAMPLE:
        rows = np.sort(np.random.default_rng(0).choice(rows, SAMPLE, replace=False))
    index = {t: k for k, t in enumerate(mset.targets)}
    target = np.array([index[t] for t in meas.target[rows]])
    q, xyz = meas.q[rows], meas.xyz[rows]
    e = registration_errors(mset, q, xyz, target)
    given = _rms(e)
    out = e > threshold * np.median(e) / NORM_MEDIAN
    kept = _rms(registration_errors(mset, q, xyz, target, ~out)[~out]) if out.any() and not out.all() else given
    said = explaining(mset, meas, given, lambda qq, xx: _rms(registration_errors(mset, qq[rows], xx[rows], target,
                                                                                  None, *ROUGH)),
                      "the nominal model registers to", rows)
    reach = mset.model.chain.reach
    if far and not said and kept > FAR_FROM_MODEL * reach:
        said = [f"{meas.source.name}: the nominal model registers to {kept * 1e3:.4g} mm RMS, more than "
                f"{FAR_FROM_MODEL:.0%} of the robot's reach ({reach * 1e3:.4g} mm), and none of the usual "
                f"misreadings explains it: is this the robot's model, and are the rows read as written?"]
    return given, kept, int(out.sum()), said


def explaining(mset: MeasurementSet, meas, given: float, rms_of, what: str, rows=slice(None)) -> list[str]:
    """What would explain rows ``meas`` better, best first (:func:`explanations`): the misreadings of
    :func:`readings` whose error ``rms_of(q, xyz)`` (m, of the rows read that way, SI) :func:`explains` them
    against ``given``, the spread judged over the ``rows`` (an index or mask) that error is of."""
    found = [(rms, text) for text, q, xyz in readings(mset, meas)
             if explains(rms := rms_of(q, xyz), given, mset, xyz[rows])]
    return explanations(found, given, what)


def preflight(s: MeasurementSet) -> tuple[str | None, list[str]]:
    """(what the nominal model's closed-form registration to a set's calibration rows reaches, or None without
    rows; what would explain the rows better) (:func:`check`): ``calib info``'s check of a set before any fit, and
    ``calib import``'s of the set it writes. Rows any model registers to exactly give no figure. The validation
    rows are checked for the same misreadings on their own (registered in their own frame, whichever
    ``[validation] frame`` says): the readings that explain them follow the calibration rows'; no "none
    explains it" line (a few validation poses register less well alone: the UR5's 108 mm, where its
    calibration rows reach 1.4)."""
    found_v = []
    if s.validation is not None and len(s.validation):
        v = s.validation.subset(np.isin(s.validation.target, list(s.model.targets)))
        alone = replace(s, calibration=v)
        if len(v) and 3 * len(v) > 6 + 3 * len(alone.targets):
            found_v = check(alone, v, far=False)[3]
    if s.calibration is None or not len(s.calibration):
        return None, found_v
    coords, params = 3 * len(s.calibration), 6 + 3 * len(s.targets)
    if coords <= params:  # any model registers to them exactly: no figure to give
        return (f"too few rows to check: {coords} coordinates for the registration's {params} parameters (the "
                f"frame's 6, the targets' 3 each): any model fits them exactly"), found_v
    every, kept, out, found = check(s, s.calibration)
    without = f"; {out} rows beyond 5 robust sigmas of it left out (every row: {every / s.L:.4g})" if out else ""
    weak = (f"; only {coords - params} coordinates beyond the registration's {params} parameters: the figure "
            f"flatters the model" if coords < 2 * params else "")
    return (f"the nominal model registers to {kept / s.L:.4g} {s.length_unit} RMS (the frame and the targets "
            f"fitted to the rows in closed form, the kinematics nominal: where a calibration starts{without}{weak})",
            found + found_v)
