"""The verdict on an identification: ``ok``, ``warning`` or ``failed``, with reasons in plain language (a failed
one's failures first, then its warnings), and the diagnosis of the usual mistakes when a fit does not explain its
data.

Thresholds, and why (sigma_hat is the RMS of the residuals in units of the declared instrument sigma):

- **failed** when the calibration rows' RMS error after the fit exceeds 2 % of the robot's reach (10-30 mm for
  arms of 0.5-1.5 m; uncalibrated robots are 0.5-10 mm off their models, the IRB 120's 5.3 mm the worst of the
  datasets): at every level, the registration-only one included, whose residual is otherwise the robot's
  inaccuracy and no failure.
- **failed** when sigma_hat > 30 (levels above registration; at the registration level a **warning** from 3 on,
  naming the nominal model's inaccuracy): the fit does not explain the data. For 6-DoF rows, sigma_hat of the
  positions and of the orientations apart, the larger judged (orientations that fit must not hide positions).
  Virtual cells give 0.9-1.2; the real datasets 2-7 (their declared sigmas leave out the robot's repeatability:
  UR5 4.8, IRB 120 2.6, TIAGo 2.2-2.7, IRB 120 at level offsets 7.0); joint values in the wrong unit, swapped
  joint columns, shuffled rows or another robot's data give hundreds to tens of thousands. 30 sits a factor 4
  above the worst valid case and far below the broken ones.
- **warning** when 3 < sigma_hat <= 30: the residuals are larger than the instrument's declared noise (the
  robot's repeatability, unmodelled errors, or too small a sigma): the figures hold, the uncertainties are
  scaled by sigma_hat.
- With several rows per pose (targets, a tracker's repeated samples at rest), the residuals are split into
  the error a pose's rows share and the rest (:class:`identification.solver.PoseNoise`): when the rest is
  within the declared sigma, the warning says the excess is shared per pose (repeatability between poses,
  errors the model lacks), which more rows per pose would not reduce.
- **warning** when sigma_hat < 0.3: the declared sigma is too pessimistic, or the lengths are in another unit
  (positions read in inches as mm fit a scaled-down robot at sigma_hat 0.06).
- Validation rows that a model-free test shows to be wrong measurements (:mod:`calib.rigid_body`, or errors no
  robot model could make: beyond 2 % of the reach or 10 deg) give a **warning** naming them; the validation
  tests below then judge the other rows (the headline still counts every row).
- Validation poses that repeat calibration poses (joints within ``REPEAT_DEG`` RMS: the same commanded posture)
  measure the robot's repeatability, not its accuracy away from the calibration: a **warning** names them and the
  validation tests below judge the other poses (all of them repeats: a warning that the validation is none).
- **warning** when the share of validation errors inside the predicted 95 % bound (model and noise) is one a
  correct uncertainty gives with probability below ``COVERAGE_P`` (binomial, one trial per validation pose: the
  rows of a pose share the robot's error there, and as independent rows 15 readings of 20 poses warned in a
  sixth of clean cells): the uncertainties describe the noise, not the errors away from the calibration poses.
- **failed** when the validation error after calibration is above the error before and above twice the noise
  floor (sqrt(3) sigma per point): the calibration made the robot worse where it was checked; and when it is
  more than 10 times the calibration rows' error (and the noise floor, and the error its own covariance and
  noise predict there): the model does not predict the robot away from its training rows (the real datasets:
  1.0-2.6 times, TIAGo on another day included; a validation file in other units: hundreds). A fit with few
  coordinates per parameter follows its rows closely and predicts others no better than its uncertainty says:
  that is a poorly determined model (the redundancy warning below), not a failed one.
- **failed** when an estimated length moves more than 10 % of the robot's reach from nominal (the real datasets:
  at most 1 %, TIAGo's URDF placements 14 mm): the fit absorbed a unit or model mistake into the links;
  **warning** when an angle moves more than 10 deg (real data: at most 6.3 deg): a joint zero or direction
  convention that differs from the model's.
- **failed** when the level frees kinematic parameters and the data identify none of them (every pose at one
  configuration, all joints at zero); **warning** when they identify fewer than random poses of the same robot
  would (the generic rank), naming the parameters lost.
- **warning** when an estimated kinematic parameter's standard deviation exceeds 1 mm or 1 mrad (the data
  determine it worse than the errors a calibration corrects), when the scaled condition number exceeds 1000
  (columns of 1 mm / 1 mrad, rows / sigma: the weakest combination is known 1000x worse than the strongest),
  when a compliance's standard deviation is as large as its estimate (it is not determined), above 1e-5 rad/(N m)
  or 1e-7 m/N (a real joint's whole compliance) with the estimate within 3 of them of 0 (the poses hardly load the
  joint, the estimate is none's), or it is negative by
  more than 2 standard deviations (no joint is stiffer than rigid: it absorbs other errors), when an estimate
  sits at a bound of [bounds], when there are fewer than 3 measured coordinates per estimated parameter (a fit
  with fewer measurements than parameters, and one more to estimate the noise, is refused by the solver), when
  more than 10 % of the calibration rows were excluded as gross errors (the robust start finds up to just under
  half; a recording with that many is suspect even when the rest fits; when the excluded rows fit the model in
  one other instrument frame, within 3 times the kept rows' error, it says so: a second station), when a
  validation re-registered on its own rows (``[validation] frame = "refit"``, or targets) has fewer than 3
  coordinates per refitted parameter
  (the refit absorbs the error the figure should show; fewer coordinates than parameters are refused), and
  when the solver stopped before converging.
- **warning** when the measured positions drift from the model with the order of the recording (levels above
  registration; :func:`drift_warning`): a line through each pose's mean residual against its time (poses.csv's
  ``t``, else the row order) beyond ``DRIFT_TREND`` = 5 standard errors (the value of the ISO drift tests;
  serial correlation allowed for) and beyond a point's noise (sqrt 3 sigma) over the recording. Chosen before
  looking at data; the real datasets give at most 2.2 standard errors (TIAGo; IRB 120 0.5, UR5 0.4, the
  bundled set 1.4), virtual cells with their poses sorted by a joint and an unmodelled compliance none, a
  tracker creeping 0.05 mm over 60 poses 10-16. The same for a jump between a first and a last part of the
  poses (a tracker bumped: 0.3 mm from pose 43 of 60, 51 standard errors; the sweep's clean virtual and real
  sets none), and for a step of one joint's zero, each pose's own zero correction of each joint as the series
  (a joint re-homed: q2 0.05 deg from pose 31 of 60, 16-22 standard errors on three robots; the step must fit
  better than a line, and a joint that follows the recording's order is named as the other explanation: poses
  sorted by q2 with an unmodelled compliance gave a 7-9 standard error "step" of q3's zero).
- **warning** when the distance between two targets steps during the recording (:func:`distance_step_warnings`,
  model-free: :func:`calib.rigid_body.distance_steps`, beyond 5 standard errors and a distance's noise): a
  reflector re-seated or knocked in its nest (T2 0.05-0.5 mm from pose 31 of 60: 12-46 standard errors; it was
  read as the robot's repeatability, or the rows of the other seat excluded on the model's word).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.special import betainc

from calib.frames import apply_transform, register_points, so3_log
from calib.measurements import DEFAULT_ANGLE_SIGMA, MeasurementSet
from calib.misreadings import explaining
from calib.result import BeforeAfter
from calib.robots.chain import FAR_FROM_MODEL, LENGTH_CHANGE_FAIL, ZERO, parameter_roles
from calib.units import ANGLE
from identification.candidates import joint_box
from calib.rigid_body import distance_steps, noise_ratio
from identification.drift import Trend, order_step, per_pose, series_trend
from identification.parameters import free_mask, parameter_set
from identification.problem import Data, Problem, State
from identification.solver import (MAX_OUTLIER_SHARE, REDUNDANCY, Fit, identifiability, identify,
                                   kept_rows_per_target)

SIGMA_HAT_WARN = 3.0
SIGMA_HAT_FAIL = 30.0
SIGMA_HAT_LOW = 0.3
OTHER_FRAME = 10.0  # validation rows this many times farther from the nominal model than the calibration rows
# (both registered in the calibration's frame): another frame, or the targets placed anew
NEGATIVE_SIGMAS = 2.0  # a compliance this many sigmas below zero is not a joint's (a stiff one's: 2 % of the time)
VALIDATION_FAIL = 10.0
ANGLE_CHANGE_WARN = np.radians(10.0)
EXCLUDED_WARN = 0.1  # share of the calibration rows excluded as outliers above which the recording is suspect
CONDITION_WARN = 1000.0
COVERAGE_P = 1e-3  # a share inside the 95 % bound this unlikely (binomial) says the uncertainties are wrong
REPEAT_DEG = 0.1  # RMS joint distance below which a validation pose is a calibration pose commanded again
MIN_OTHER_FRAME = 6  # excluded rows: fewer say nothing of a frame of their own
JACOBIAN_ROWS = 20000  # rows whose Jacobian is formed at once by the joint-zero step test
DRIFT_TREND = 5.0  # standard errors of a residual trend with the recording's order beyond which it is a drift
FOLLOWS_ORDER = 0.9  # |correlation| of a joint with the recording's order beyond which a trend may be its error
NOISE_FLOOR = 3.0  # times the noise of a point (sqrt 3 sigma): a registration within it leaves no misreading to find
STD_WARN = 1e-3  # m or rad: 1 mm, 1 mrad
#: A compliance's 1-sigma beyond which it is poorly determined: about a real joint's whole compliance (a cobot's
#: joints 1e-6 to 5e-5 rad/(N m); a linear axis's 1e-8 to 1e-7 m/N).
COMPLIANCE_STD_WARN = {"rad/(N m)": 1e-5, "m/N": 1e-7}
SIGNIFICANT = 3.0  # sigmas from 0 within which such a compliance's estimate says nothing (a wrist's 8.6e-5 +- 2.5e-5
# rad/(N m) does; 0.141 +- 0.086 does not)
AT_BOUND = "sits at a bound of [bounds]"
OK, WARNING, FAILED = "ok", "warning", "failed"
AS_NOISE = (" as noise (an error the model lacks is not: away from the calibration poses they may be "
            "optimistic)")  # what scaling the uncertainties by the residuals does and does not cover


def has_masses(model) -> bool:
    """Whether the model gives gravity torques (:func:`calib.robots.compliance.has_mass_model`; Pinocchio is
    imported only when asked)."""
    from calib.robots.compliance import has_mass_model

    return has_mass_model(model)


def generic_identifiable(problem: Problem, state: State, free: np.ndarray, model, n_poses: int, seed: int = 0):
    """The names of the parameters ``n_poses`` random poses within the joint limits identify at ``state`` of
    the ``free`` mask: what the chain can identify at all, to compare the data's rank with. model: the robot
    model (its mass model gives the gravity torques of compliance data)."""
    chain, ps, d = problem.chain, problem.ps, problem.data
    lo, hi = joint_box(chain)
    q = np.repeat(np.random.default_rng(seed).uniform(lo, hi, size=(n_poses, chain.dof)), len(ps.targets), axis=0)
    tau = None
    if d.tau is not None:
        from calib.robots.compliance import gravity_torques

        tau = gravity_torques(model, q)
    R = None if d.R is None else np.broadcast_to(np.eye(3), (len(q), 3, 3))
    data = Data(q, np.zeros((len(q), 3)), np.full(len(q), float(np.median(d.sigma))),
                np.tile(np.arange(len(ps.targets)), n_poses), tau, R, d.angle_sigma)
    ident = identifiability(Problem(chain, ps, data, problem.fun), state, free)
    return [ps.names[i] for i in ident.estimated]


def assess(mset: MeasurementSet, level: str, problem: Problem, before: Fit, after: Fit, calibration, validation,
           free: np.ndarray, bounds, identified=None, consistent=None, n_inconsistent: int = 0,
           refit: tuple[int, int] | None = None, predicted: float | None = None,
           repeats: tuple[int, int, BeforeAfter | None] | None = None,
           coverage: tuple[float, int, int, int] | None = None,
           unflagged: tuple[int, BeforeAfter] | None = None) -> tuple[str, list[str]]:
    """(status, reasons) of an identification (see the module docstring). calibration, validation: the
    :class:`~calib.result.BeforeAfter` error statistics (validation over every row, None without validation
    rows); identified: the parameters the data identify (before a model selection left some out; default
    ``after.estimated``); consistent: the validation statistics without its ``n_inconsistent`` rows that a
    model-free test shows to be wrong measurements (those judge the model; the others are reported); refit:
    (coordinates, parameters) of the least redundant part (all rows with every refitted parameter, or one
    refitted target's rows with its offset) of the re-registration on the validation rows, or None;
    predicted: the validation rows' RMS error (mm) the fit's covariance and noise predict, or None; repeats:
    (validation poses that repeat calibration poses, validation poses, the statistics of the other poses' rows
    or None when there are none), or None when no validation pose repeats one; coverage: (share of the
    validation errors inside the predicted 95 % bound, rows, poses, rows flagged as inconsistent measurements
    left out of them), or None; unflagged: (the flagged rows among
    those the verdict judges, the statistics of the others), or None: said beside a validation that fails, for
    what the failure rests on (the flagged rows still count)."""
    identified = after.estimated if identified is None else identified
    ps = problem.ps
    empty = np.flatnonzero(kept_rows_per_target(problem, after.weights)[0] == 0)  # every row excluded: not estimated
    failed, warn = [], []
    fits = channels(problem, after)
    s, channel = worst_channel(fits)
    reach_mm = problem.chain.reach * 1e3
    if calibration.after.rms_mm is not None and calibration.after.rms_mm > FAR_FROM_MODEL * reach_mm:
        failed.append(f"the model is {calibration.after.rms_mm:.4g} mm RMS from the data, more than "
                      f"{FAR_FROM_MODEL:.0%} of the robot's reach ({reach_mm:.0f} mm): not the error of a robot "
                      f"against its model")
    if level == "registration":  # the nominal model's residual is the robot's inaccuracy: the answer, no failure
        if s > SIGMA_HAT_WARN:  # but no fit that explains its data either
            warn.append(f"registration only: the nominal model's residuals are {s:.3g} times the instrument's "
                        f"declared sigma, the robot's inaccuracy against its nominal model (nothing is calibrated "
                        f"at this level)")
    elif not np.isfinite(s) or s > SIGMA_HAT_FAIL:
        noisy = sigma_hint(mset, s) is not None  # diagnose() says more
        failed.append(f"the fit does not explain the data: the residuals{channel} are {s:.3g} times the "
                      f"instrument's declared sigma (more than {SIGMA_HAT_FAIL:g} means a wrong model, unit or "
                      + ("column, or a declared sigma far too small)" if noisy else "column, not noise)"))
    elif s > SIGMA_HAT_WARN:
        noise = after.pose_noise
        if noise is not None and noise.within <= SIGMA_HAT_WARN:
            text = (f"the residuals{channel} are {s:.3g} times the instrument's declared sigma, but the rows of a "
                    f"pose scatter only {noise.within:.3g} times it about their common error: the rest, "
                    f"{noise.shared * np.median(problem.data.sigma) * 1e3:.3g} mm per coordinate"
                    + (f" and the joints landing {np.degrees(noise.joints):.2g} deg off (1 sigma per joint)"
                       if noise.joints > 0 else "")
                    + f", is shared by a pose's rows (the robot's repeatability between poses, or errors the model "
                    f"lacks), and more samples or targets per pose do not average it out; the uncertainties allow "
                    f"for it{AS_NOISE}")
        else:
            text = (f"the residuals{channel} are {s:.3g} times the instrument's declared sigma: more than noise (the "
                    f"robot's repeatability, unmodelled errors, or too small a sigma); "
                    + ("uncertainties are scaled by it" if noise is None else "the uncertainties allow for it")
                    + AS_NOISE)
        if level == "offsets":  # the next level first: the joint zeros are seldom a robot's only error
            text += ("; the offsets level estimates the joint zeros only: link lengths and twists (--level "
                     "geometric) may be the unmodelled error")
        elif level == "geometric" and has_masses(mset.model):
            text += "; the model has masses: joint compliance (--level compliance) may be the unmodelled error"
        warn.append(text)
    elif s < SIGMA_HAT_LOW:
        warn.append(f"the residuals are only {s:.2g} times the instrument's declared sigma: the declared sigma is "
                    f"too large, or the positions are not in the declared length unit")
    a = fits.get("orientations")
    if level != "registration" and a is not None and a < SIGMA_HAT_LOW <= s:  # the positions not low: not said above
        what = ("the declared angle_sigma" if mset.instrument.angle_sigma else
                f"the default angle_sigma ({DEFAULT_ANGLE_SIGMA:g} rad: none in [instrument])")
        warn.append(angle_sigma_hint(mset, a) or
                    f"the residuals of the orientations are only {a:.2g} times {what}: it is too large (the "
                    f"orientations then weigh too little in the fit), or not in [units] angle")
    warn += distance_step_warnings(mset.calibration)  # model-free: before the exclusions it often explains
    excluded = len(after.outliers)
    if after.unexplained:  # the rounds stopped: too many rows beyond the threshold to be outliers
        warn.append(f"{after.unexplained} of {problem.m - excluded} calibration rows lie beyond the outlier threshold "
                    f"of the fit, more than outliers can be ({MAX_OUTLIER_SHARE:.0%} in a round): the model lacks an "
                    f"error, or the data hold one (none of them excluded)")
    if excluded > EXCLUDED_WARN * problem.m:
        config = problem.configuration
        held = len(set(config[list(after.outliers)].tolist()))
        where = (f", at {held} of {len(set(config.tolist()))} configurations (postures read again counted once)"
                 if held < excluded // max(1, len(ps.targets)) else "")
        warn.append(f"{excluded} of {problem.m} calibration rows ({excluded / problem.m:.0%}) were excluded as gross "
                    f"errors{where}: the fit rests on the rest; check the recording (mis-tracked markers, a swapped "
                    f"reflector, wrong rows) before trusting it" + _another_frame(mset, problem, after))
    # what the poses identify first: a pose set that identifies nothing explains the failures that follow
    kin_free = free[:ps.n_kin].any()
    kin_est = identified[identified < ps.n_kin]
    if kin_free:
        if len(kin_est) == 0:
            failed.append(f"these poses identify none of the {level} level's kinematic parameters (every pose at "
                          f"one configuration, or the joints do not move)")
        else:
            # at the state the data's rank was taken at (the after fit's start): fitted tilts of a SCARA's parallel
            # axes lift a structural degeneracy (the targets' z against base.tz) just over the tolerance
            names = generic_identifiable(problem, before.state, free, mset.model, max(30, ps.size))
            gone = {ps.names[i] for j in empty for i in range(ps.size)[ps.target(j)]}  # the fit's note says so
            names = [n for n in names if n not in gone]
            if len(identified) < len(names):
                lost = sorted(set(names) - {ps.names[i] for i in identified})
                warn.append(f"these poses identify {len(identified)} parameters where varied poses of this "
                            f"robot identify {len(names)}; not identified: {_listed(lost)}")
    # the validation rows' noise floor (sqrt(3) sigma per point, their median sigma: with a distance term the
    # declared sigma alone is the noise at the instrument, not at the robot)
    floor = float(np.sqrt(3) * np.median((mset.validation if validation is not None else mset.calibration).sigma)
                  * 1e3)
    if validation is not None and n_inconsistent:
        warn.append(f"{n_inconsistent} validation rows are inconsistent measurements (see the flagged rows): the "
                    f"every-row figure, {validation.after.rms_mm:.4g} mm RMS, counts them; without them "
                    f"{consistent.after.rms_mm:.4g} mm, the figure the verdict judges")
        validation = consistent
    if validation is not None and repeats is not None:
        k, n, fresh = repeats
        same = f"repeat calibration poses (joints within {REPEAT_DEG:g} deg RMS)"
        if fresh is None:
            warn.append(f"all {n} validation poses {same}: the validation measures the robot's repeatability "
                        f"there, not its accuracy elsewhere")
        else:
            warn.append(f"{k} of {n} validation poses {same}, where the validation measures repeatability: the "
                        f"verdict judges the other {n - k}, {fresh.before.rms_mm:.4g} -> {fresh.after.rms_mm:.4g} mm "
                        f"RMS ({validation.before.rms_mm:.4g} -> {validation.after.rms_mm:.4g} mm with the repeats)")
            validation = fresh
    where = "" if repeats is None or repeats[2] is None else \
        f" at the {repeats[1] - repeats[0]} validation poses that are not calibration poses"
    if validation is not None and validation.after.n:
        va, vb, ca = validation.after.rms_mm, validation.before.rms_mm, calibration.after.rms_mm
        cb = calibration.before.rms_mm
        elsewhere = ""  # a validation recorded anew is judged in the calibration's frame unless told otherwise
        if mset.validation_frame == "same" and vb > OTHER_FRAME * max(cb, floor):
            elsewhere = (f"; registered in the calibration's frame the validation rows are {vb:.4g} mm from the "
                         f"nominal model, its own rows {cb:.4g} mm: recorded in another frame, or with the targets "
                         f"placed anew? ([validation] frame = \"refit\" re-registers them)")
        elif mset.validation_frame == "same" and mset.validation_targets == "same":  # sweep 16A: re-mounted targets
            elsewhere = ("; if the validation rows were recorded anew (the instrument moved, the targets re-mounted), "
                         "[validation] frame = \"refit\" (and targets = \"refit\") re-registers them")
        unknown = [ps.targets[j] for j in empty if ps.targets[j] in set(mset.validation.target)]  # held at nominal
        rests = ("" if not unknown else
                 f" (target{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} not estimated, every calibration "
                 f"row of {'them' if len(unknown) > 1 else 'it'} excluded: {'their' if len(unknown) > 1 else 'its'} "
                 f"validation rows predicted at the nominal position)")
        rests += ("" if not unflagged or not unflagged[0] or unflagged[1].after.n == 0 else
                 f" (without its {unflagged[0]} flagged rows, which count: {unflagged[1].before.rms_mm:.4g} -> "
                 f"{unflagged[1].after.rms_mm:.4g} mm)")
        if va > vb and va > 2 * floor:
            failed.append(f"the validation error does not improve{where}: {vb:.4g} mm RMS before, {va:.4g} mm "
                          f"after{rests}{elsewhere}")
        elif va > VALIDATION_FAIL * max(ca, floor, predicted or 0.0):
            failed.append(f"the calibrated model does not predict the validation rows{where}: {va:.4g} mm RMS there, "
                          f"{ca:.4g} mm on the calibration rows"
                          + ("" if predicted is None else f" and {predicted:.4g} mm predicted by its uncertainty")
                          + rests + elsewhere)
    if coverage is not None and (text := coverage_warning(*coverage)):
        warn.append(text)
    if refit is not None and refit[0] < REDUNDANCY * refit[1]:
        warn.append(f"the validation rows' frame or targets were re-registered with {refit[1]} parameters on "
                    f"{refit[0]} coordinates (its least redundant part), fewer than {REDUNDANCY} per parameter: the "
                    f"re-registration absorbs much of the error the validation should show (its figure is "
                    f"optimistic)")
    reach = problem.chain.reach
    kin = [i for i in after.estimated if i < ps.n_kin]
    change = {ps.names[i]: after.state.x[i] - ps.nominal[i] for i in kin}
    far = [n for i, n in zip(kin, change) if ps.units[i] == "m" and abs(change[n]) > LENGTH_CHANGE_FAIL * reach]
    turned = [n for i, n in zip(kin, change) if ps.units[i] == "rad" and abs(change[n]) > ANGLE_CHANGE_WARN]
    if far:
        failed.append(f"link lengths moved more than {LENGTH_CHANGE_FAIL:.0%} of the robot's reach from nominal ("
                      + _listed([f"{n} {change[n] * 1e3:+.4g} mm" for n in far])
                      + "): no robot is built that far from its model: a unit, model or data mistake")
    if turned:
        warn.append(f"angles moved more than {np.degrees(ANGLE_CHANGE_WARN):.0f} deg from nominal ("
                    + _listed([f"{n} {np.degrees(change[n]):+.3g} deg" for n in turned])
                    + "): more than calibration errors; do the controller's joint zeros or directions differ from "
                      "the model's?")
    std = after.std
    poor = [(ps.names[i], std[k]) for k, i in enumerate(after.estimated)
            if i < ps.n_kin and std[k] > STD_WARN]
    if poor:
        unit = lambda n: "mm" if ps.units[ps.index(n)] == "m" else "mrad"
        warn.append("poorly determined (1 sigma above 1 mm / 1 mrad): "
                    + _listed([f"{n} +- {v * 1e3:.3g} {unit(n)}" for n, v in poor]))
    cond = after.identifiability.condition_number
    if cond > CONDITION_WARN:
        warn.append(f"poorly conditioned: scaled condition number {cond:.3g} (above {CONDITION_WARN:g}); more "
                    f"varied poses, or fewer parameters, would determine the estimates better")
    for k, i in enumerate(after.estimated):
        if not ps.compliance.start <= i < ps.compliance.stop:
            continue
        x = after.state.x[i]
        whole = COMPLIANCE_STD_WARN["m/N" if ps.units[i] == "m/N" else "rad/(N m)"]
        if std[k] >= abs(x):
            warn.append(f"{ps.names[i]} = {x:.3g} +- {std[k]:.2g} {ps.units[i]}: not determined by these poses (its "
                        f"uncertainty is as large as the estimate)")
            continue
        if std[k] > whole and abs(x) < SIGNIFICANT * std[k]:
            warn.append(f"{ps.names[i]} = {x:.3g} +- {std[k]:.2g} {ps.units[i]}: poorly determined (1 sigma above "
                        f"{whole:g} {ps.units[i]}, a real joint's whole compliance, and the estimate within "
                        f"{SIGNIFICANT:g} sigma of 0): the poses hardly load this joint, its estimate is no joint's "
                        f"stiffness")
        if x + NEGATIVE_SIGMAS * std[k] < 0:
            warn.append(f"{ps.names[i]} = {x:.3g} +- {std[k]:.2g} {ps.units[i]}: negative by {-x / std[k]:.2g} sigma, "
                        f"a joint stiffer than rigid: the compliance absorbs other errors (the mass model, the "
                        f"geometry), not the joint's deflection")
    at_bound = []
    if bounds is not None:
        lo, hi = bounds
        for i in after.estimated:
            x = after.state.x[i]
            if np.isfinite(lo[i]) and abs(x - lo[i]) <= 1e-9 * max(1.0, abs(lo[i])) or \
                    np.isfinite(hi[i]) and abs(x - hi[i]) <= 1e-9 * max(1.0, abs(hi[i])):
                at_bound.append(f"{ps.names[i]} {AT_BOUND}: the data want it beyond")
    warn += at_bound
    m = problem.distinct_coordinates(after.weights)
    if m < REDUNDANCY * len(after.estimated):
        warn.append(f"{m} measured coordinates (a target's repeated readings at a pose counted once) for "
                    f"{len(after.estimated)} estimated parameters, fewer than {REDUNDANCY} per parameter: the "
                    f"estimates and their uncertainties rest on little redundancy")
    if level != "registration" and (text := drift_warning(mset, problem, after, level)):
        warn.append(text)
    if after.status != "converged" and after.status != "stalled":
        warn.append(f"the solver stopped before converging ({after.message})")
    if failed:  # a bound the data push against is the likely why: first; the warnings after (rows excluded, few
        # coordinates: often the cause a failure does not name)
        return FAILED, at_bound + failed + [w for w in warn if w not in at_bound]
    return (WARNING, warn) if warn else (OK, [])


def drift_warning(mset: MeasurementSet, problem: Problem, fit: Fit, level: str = "geometric") -> str | None:
    """A warning when the calibration rows' residuals (measured - modelled, measurement frame) drift or jump with
    the order of the recording (:mod:`identification.drift`: the rows' ``t`` when the file has it, else their row
    numbers): a line, or a step between a first and a last part of the poses, beyond ``DRIFT_TREND`` standard
    errors and beyond a point's noise (sqrt 3 sigma), or a step of one joint's zero (:func:`_zero_step`); the
    largest in standard errors is said, with a joint that follows that order (an error the model lacks that
    grows with it would look the same). None otherwise."""
    meas, kept = mset.calibration, fit.weights > 0
    e = (problem.data.xyz - problem.predict(fit.state)[0])[kept]
    time = (meas.row if meas.t is None else meas.t)[kept].astype(float)
    labels = meas.pose[kept]
    series = per_pose(e, time, labels)
    if series is None:
        return None
    floor = float(np.sqrt(3) * np.median(problem.data.sigma[kept]))
    trend, step = series_trend(series[0], series[1]), order_step(series[0], series[1])
    found = [(x.z.max(), x) for x, size in ((trend, trend.drift), (step, None if step is None else step.shift))
             if x is not None and x.z.max() > DRIFT_TREND and np.linalg.norm(size) > floor]
    if (zero := _zero_step(problem, fit, time, labels)) is not None:
        found.append((zero[0].z[zero[1]], zero))  # (step, its column, the parameter, the pose labels)
    if not found:
        return None
    z, x = max(found, key=lambda f: f[0])
    order = "t" if meas.t is not None else "row number"
    sized = f"{z:.3g} standard errors, serial correlation allowed for"
    follows = _follows_order(mset.model.chain, meas.q[kept], time, labels)
    if isinstance(x, tuple):  # a joint's zero
        st, c, k, poses = x
        name, joint = problem.ps.names[k], problem.ps.names[k].rsplit(".", 1)[0]
        shift = (f"{np.degrees(st.shift[c]):+.3g} deg" if problem.ps.units[k] == "rad" else
                 f"{st.shift[c] * 1e3:+.3g} mm")
        what = (f"joint {joint}'s zero ({name}) steps at pose {poses[st.at]} (in {order} order): {shift} between the "
                f"{st.at} poses before and the {st.poses - st.at} from it on ({sized})")
        cause = ("the robot re-homed, or an encoder slipped, during the recording"
                 + (" (or the instrument turned about the first axis)" if joint == problem.chain.joints[0].name else "")
                 + "; the model holds one zero per joint, and the fit sits between the two")
    else:
        size = x.drift if isinstance(x, Trend) else x.shift
        axes = ", ".join(f"{a} {d * 1e3:+.3g}" for a, d in zip("xyz", size))
        if isinstance(x, Trend):
            what = (f"the measured positions drift from the model with the order of the recording ({order}): "
                    f"{np.linalg.norm(size) * 1e3:.3g} mm from the first of {x.poses} poses to the last")
            cause = "the instrument or the robot moved during the recording (a tracker's stand, the robot warming up)"
        else:
            what = (f"the measured positions jump from the model at pose {series[2][x.at]} (in {order} order): the "
                    f"{x.poses - x.at} poses from it on are {np.linalg.norm(size) * 1e3:.3g} mm off the {x.at} "
                    f"before")
            cause = ("the instrument moved during the recording (a tracker bumped, its stand settling) or the robot "
                     "was re-homed; the fitted frame sits between the two parts")
        what = f"{what} ({axes} mm; {sized})"
        cause += (", which no parameter of this level explains (--level geometric, which frees more, may: it is "
                  "worth a try first)" if level in ("registration", "offsets") else
                  ", which no kinematic parameter explains")
        cause += "; check the tracker's reference points before and after"
    if follows:  # the poses swept along a joint: an error the model lacks is the first suspect
        return f"{what}: {follows}; or {cause}"
    return f"{what}: {cause}"


def _another_frame(mset: MeasurementSet, problem: Problem, fit: Fit) -> str:
    """The clause saying that the rows the fit excluded agree with the model among themselves in another
    instrument frame (their own rigid registration onto the model's positions leaves them within 3 times the
    kept rows' RMS error, or the noise): a second station, the tracker moved between parts of the recording;
    "" when they do not (or are too few, or in one line, to say)."""
    out = fit.outliers
    if len(out) < MIN_OTHER_FRAME:
        return ""
    model_xyz = problem.predict(fit.state)[0]
    P, Q = model_xyz[out], problem.data.xyz[out]
    if np.linalg.svd(P - P.mean(axis=0), compute_uv=False)[1] < 1e-3 * problem.chain.reach:
        return ""
    T = register_points(P, Q)
    rms = float(np.sqrt(np.mean(np.sum((Q - apply_transform(T, P)) ** 2, axis=1))))
    kept = fit.weights > 0
    own = float(np.sqrt(np.mean(np.sum((problem.data.xyz[kept] - model_xyz[kept]) ** 2, axis=1))))
    floor = float(np.sqrt(3) * np.median(problem.data.sigma[kept]))
    if rms > 3 * max(own, floor):
        return ""
    angle = float(np.degrees(np.linalg.norm(so3_log(T[:3, :3]))))
    poses = sorted(set(mset.calibration.pose[out].tolist()), key=list(mset.calibration.pose).index)
    return (f"; the {len(out)} excluded rows ({len(poses)} poses, {poses[0]} to {poses[-1]}) agree with the model "
            f"among themselves in another instrument frame ({np.linalg.norm(T[:3, 3]) * 1e3:.4g} mm and {angle:.3g} "
            f"deg from the fitted one; {rms * 1e3:.3g} mm RMS in it): a second instrument station, or the tracker "
            f"moved between parts of the recording, rather than gross errors (measure the stations' common "
            f"reference points to join them)")


def _follows_order(chain, q: np.ndarray, time: np.ndarray, labels: np.ndarray) -> str:
    """The clause naming a joint whose values follow the order of the recording (|correlation| with the poses'
    times above ``FOLLOWS_ORDER``): poses swept along it, where an error the model lacks that grows with the joint
    looks like a drift or a step (the first suspect then); "" when none does. q (m, dof), time (m,), labels (m,):
    the rows'."""
    _, first = np.unique(labels, return_index=True)
    q, t = q[first], time[first]
    moving = np.ptp(q, axis=0) > 0
    r = np.zeros(q.shape[1])
    r[moving] = [abs(np.corrcoef(t, q[:, j])[0, 1]) for j in np.flatnonzero(moving)]
    j = int(np.argmax(r))
    if r[j] <= FOLLOWS_ORDER:
        return ""
    return (f"{chain.joints[j].name} follows the order of the recording (correlation {r[j]:.2f}): an error the "
            f"model lacks that grows with it looks the same")


def _zero_step(problem: Problem, fit: Fit, time: np.ndarray, labels: np.ndarray):
    """(Step, its column, the zero's parameter index, pose labels) of the largest step in any joint's zero over
    the recording, when it is beyond
    ``DRIFT_TREND`` standard errors, beyond what one pose determines (1 sigma of its own estimate) and a better
    fit than a line in time (a smooth unmodelled error along poses ordered by a joint is no re-homing), else None.
    Each pose's zero correction of each joint alone, ``-sum J_j^T r / sum J_j^T J_j`` over its rows (weighted
    residuals and the joint zero's Jacobian column at the fit), is the series (:func:`identification.drift.
    order_step`): a joint re-homed mid-recording moves the residuals in a direction that changes with the pose,
    which their mean does not show. time, labels: those of the rows the fit kept."""
    kept = np.flatnonzero(fit.weights > 0)
    cols = np.flatnonzero(np.array(parameter_roles(problem.chain)) == ZERO)
    ev = problem.evaluate(fit.state, fit.weights)
    r = ev.r.reshape(problem.m, problem.n_res)[kept, :3]
    b, a = np.empty((len(kept), len(cols))), np.empty((len(kept), len(cols)))
    for lo in range(0, len(kept), JACOBIAN_ROWS):  # a chunk of rows' Jacobian at a time: memory bounded
        rows = kept[lo:lo + JACOBIAN_ROWS]
        J = ev.jacobian_rows(rows).reshape(len(rows), problem.n_res, -1)[:, :3, cols]
        b[lo:lo + len(rows)] = np.einsum("mic,mi->mc", J, r[lo:lo + len(rows)])
        a[lo:lo + len(rows)] = np.einsum("mic,mic->mc", J, J)
    rows_per_pose = np.bincount(np.unique(labels, return_inverse=True)[1].ravel())  # before they are the poses'
    series = per_pose(np.hstack([b, a]), time, labels)
    if series is None:
        return None
    means, t, poses = series
    B, A = means[:, :len(cols)], means[:, len(cols):]
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(A > 0, -B / A, 0.0)
        own = np.median(1 / np.sqrt(A * np.median(rows_per_pose)), axis=0)  # one pose's 1 sigma, per joint
    step = order_step(delta, t)
    if step is None:
        return None
    big = (step.z > DRIFT_TREND) & (np.abs(step.shift) > own) & (step.versus_line < 1)  # a step, not a slope
    if not big.any():
        return None
    c = int(np.argmax(np.where(big, step.z, -np.inf)))
    return step, c, int(cols[c]), poses


def distance_step_warnings(meas) -> list[str]:
    """Warnings for targets whose mutual distances step during the recording (:func:`calib.rigid_body.
    distance_steps`, model-free): a target whose distances to every other step together is named, else each pair."""
    steps = distance_steps(meas.pose, meas.target, meas.xyz, meas.sigma, meas.row if meas.t is None else meas.t,
                           DRIFT_TREND)
    if not steps:
        return []
    names = sorted(set(meas.target.astype(str).tolist()))
    out, said = [], set()
    for name in names:
        mine = [s for s in steps if name in s.pair]
        if len(names) > 2 and len(mine) == len(names) - 1:  # every distance of this target stepped
            others = ", ".join(f"{s.pair[1] if s.pair[0] == name else s.pair[0]} {s.shift * 1e3:+.3g}" for s in mine)
            out.append(f"{meas.source.name}: target {name}'s distances to the other targets change during the "
                       f"recording ({others} mm, from pose {mine[0].pose} on; {min(s.z for s in mine):.3g} standard "
                       f"errors or more): {name} re-seated or knocked in its nest, or moved on the tool; the rows "
                       f"before and after measure two offsets (model-free: targets on one tool keep their "
                       f"distances)")
            said.update(s.pair for s in mine)
    for s in steps:
        if s.pair not in said:
            out.append(f"{meas.source.name}: the distance between {s.pair[0]} and {s.pair[1]} changes by "
                       f"{s.shift * 1e3:+.3g} mm from pose {s.pose} on ({s.z:.3g} standard errors): a target re-seated "
                       f"or knocked in its nest during the recording (model-free: targets on one tool keep their "
                       f"distances)")
    return out


def _listed(items: list[str], most: int = 6) -> str:
    return ", ".join(items[:most]) + (f" and {len(items) - most} more" if len(items) > most else "")


# ---------------------------------------------------------------------------------------------- diagnosis


def _nominal_fit(mset: MeasurementSet, level: str, q: np.ndarray, xyz: np.ndarray):
    """(problem, fit) of the nominal model at ``level`` (no outlier rounds) to the calibration rows read with
    joints q and positions xyz (positions only); None where no fit can be made (that reading explains nothing)."""
    meas = replace(mset.calibration, q=q, xyz=xyz, quat=None)
    model = mset.model
    ps = parameter_set(model.chain, {t: model.targets[t] for t in mset.targets}, 3)
    problem = Problem(model.chain, ps, meas.data(mset.targets))
    try:
        return problem, identify(problem, State(ps.nominal.copy()), free_mask(model.chain, ps, level),
                                 outlier_threshold=None)
    except Exception:  # noqa: BLE001 - a reading that cannot even be fitted explains nothing
        return None


def _registration_rms(mset: MeasurementSet, q: np.ndarray, xyz: np.ndarray) -> float:
    """RMS position error (m) of a registration-only fit (frame and targets) of the nominal model to the
    calibration rows read with joints q and positions xyz."""
    done = _nominal_fit(mset, "registration", q, xyz)
    return np.inf if done is None else _rms(done[0].predict(done[1].state)[0] - xyz)


def _level_sigma_hat(mset: MeasurementSet, level: str) -> float:
    """sigma_hat of a fit at ``level`` of the nominal model to the calibration rows' positions."""
    done = _nominal_fit(mset, level, mset.calibration.q, mset.calibration.xyz)
    return np.inf if done is None else float(done[1].sigma_hat)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def channels(problem: Problem, fit: Fit) -> dict[str, float]:
    """{"": sigma_hat} of a fit; for 6-DoF rows {"positions": .., "orientations": ..}, each channel's sigma_hat
    (its residuals over its share of the degrees of freedom)."""
    if not problem.six_dof:
        return {"": fit.sigma_hat}
    r = problem.residuals(fit.state, fit.weights).reshape(problem.m, 6)[fit.weights > 0]
    share = 1.0 - len(fit.estimated) / max(r.size, 1)  # degrees of freedom per coordinate
    return {name: float(np.sqrt(np.sum(r[:, c] ** 2) / max(share * r[:, c].size, 1e-300)))
            for name, c in (("positions", slice(0, 3)), ("orientations", slice(3, 6)))}


def worst_channel(fits: dict[str, float]) -> tuple[float, str]:
    """(sigma_hat, " of the positions" or " of the orientations", "" for position rows) of the larger of
    :func:`channels`' ``fits``: the orientations, often well within their sigma, must not hide positions that
    are not."""
    s, name = max((v, k) for k, v in fits.items())
    return s, f" of the {name}" if name else ""


def angle_sigma_hint(mset: MeasurementSet, s: float) -> str | None:
    """When the orientations fit to ``s`` times a declared [instrument] angle_sigma, far from 1, and to a plausible
    multiple of it read in the other angle unit (a value in rad written under deg, or the reverse): the
    sentence that says so; None otherwise."""
    declared = mset.instrument.angle_sigma
    if declared is None or not np.isfinite(s):
        return None
    value, unit = declared / ANGLE[mset.angle_unit], mset.angle_unit
    for other, factor in ANGLE.items():
        read = s * ANGLE[unit] / factor  # the same residuals against the value read in the other unit
        if other != unit and SIGMA_HAT_LOW <= read <= SIGMA_HAT_WARN:
            return (f"{mset.path / 'cell.toml'} [instrument] angle_sigma = {value:g} ([units] angle {unit}): the "
                    f"orientations fit to {s:.3g} times it, to {read:.3g} times it read in {other}: is it written "
                    f"in {other}?")
    return None


def coverage_warning(share: float, rows: int, poses: int, left_out: int = 0) -> str | None:
    """The warning when a ``share`` of the validation ``rows`` inside the predicted 95 % bound is one a correct
    uncertainty gives with probability below ``COVERAGE_P``; None otherwise. Its rows share the robot's error
    at a pose, so they are not ``rows`` independent trials: the share is tested as if over ``poses`` (the
    effective number of trials when a pose's rows move together; the test is then conservative). left_out: the
    rows not judged, flagged as inconsistent measurements."""
    if _binomial_cdf(round(share * poses), poses, 0.95) >= COVERAGE_P:
        return None
    but = f" (the {left_out} flagged as inconsistent measurements left out)" if left_out else ""
    return (f"only {share:.0%} of the {rows} validation errors{but} lie inside the predicted 95 % bound: the predicted "
            f"uncertainties describe the noise, not the errors away from the calibration poses (the predicted "
            f"accuracy is optimistic)")


def _binomial_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p): the regularized incomplete beta function I_(1-p)(n - k, k + 1)."""
    return 1.0 if k >= n else float(betainc(n - k, k + 1, 1.0 - p))


def sigma_hint(mset: MeasurementSet, sigma_hat: float) -> str | None:
    """The sentence asking whether the declared sigma is too small, when the calibration rows' own scatter by a
    test no kinematic model enters (:func:`calib.rigid_body.noise_ratio`: a target's repeated readings, or the
    distances between the targets of a pose) is more than ``SIGMA_HAT_WARN`` times it and at least half the
    fit's ``sigma_hat``; None otherwise (a wrong model misses the rows, the readings still agree)."""
    cal = mset.calibration
    r = noise_ratio(cal.pose, cal.target, cal.xyz, cal.sigma)
    if r is None or r <= SIGMA_HAT_WARN or r < sigma_hat / 2:
        return None
    sigma = float(np.median(cal.sigma))
    repeated = len(set(zip(cal.pose.tolist(), cal.target.tolist()))) < len(cal)
    what = ("a target's repeated readings at one pose scatter" if repeated
            else "the distances between the targets of a pose scatter over the poses")
    return (f"{cal.source.name}: {what} {r:.3g} times what the declared sigma gives (a test no robot model enters), "
            f"about as much as the fit misses the model ({sigma_hat:.3g} times): is the declared sigma "
            f"({sigma * 1e3:.3g} mm) too small? About {r * sigma * 1e3:.3g} mm would fit")


def diagnose(mset: MeasurementSet, model, level: str, explained: bool = False,
             orientations: float | None = None, kept: np.ndarray | None = None,
             sigma_hat: float | None = None) -> list[str]:
    """Plain-language causes of a failed fit at ``level``: each usual misreading (:func:`calib.misreadings.readings`)
    of the calibration rows whose registration-only fit leaves less than a tenth of the error of the rows as given
    (and less than a robot can be off its model), best first; the same for the validation rows with the calibrated
    ``model``; for a 6-DoF set, the positions' fit when it explains them and the orientations' does not; at the
    offsets level, the geometric level's fit when it explains the rows; where the readings scatter, by a test no
    kinematic model enters, far beyond the declared sigma and about as much as the fit's residuals (its
    ``sigma_hat``), the sigma (:func:`sigma_hint`); else a line saying none explains it.
    ``orientations``: the fit's orientation sigma_hat (6-DoF rows), for :func:`angle_sigma_hint` (before a misread
    orientation is suggested). kept: (n,) mask of the calibration rows the fit kept (None: every row): the fits
    that judge the model leave out the rows it excluded as outliers (a misreading is sought in every row).
    Nothing when the nominal model already registers to the noise (no misreading to find); only the misreadings when
    the fit ``explained`` its calibration rows (the failure is elsewhere: the reasons say where)."""
    cal = mset.calibration
    given = _registration_rms(mset, cal.q, cal.xyz)
    if given <= NOISE_FLOOR * np.sqrt(3) * float(np.median(cal.sigma)):
        return []
    out = explaining(mset, cal, given, lambda q, xyz: _registration_rms(mset, q, xyz), "the nominal model registers to")
    val = mset.validation
    if val is not None and not out:
        from calib.robots.predict import predict_positions

        keep = np.array([t in model.targets for t in val.target])
        if keep.any():
            predict = lambda q: predict_positions(model, q[keep], val.target[keep])
            v_given = _rms(predict(val.q) - val.xyz[keep])
            out = explaining(mset, val, v_given, lambda q, xyz: _rms(predict(q) - xyz[keep]),
                             "the calibrated model predicts them to", keep)
    if out or explained:
        return out
    if cal.quat is not None and level != "registration":
        if orientations is not None and (hint := angle_sigma_hint(mset, orientations)):
            return [hint]
        s = _level_sigma_hat(mset, level)
        if s <= SIGMA_HAT_FAIL:
            return [f"{cal.source.name}: the positions alone fit at this level to {s:.3g} times the declared "
                    f"sigma, the orientations do not: are the probe's orientations read as written (quaternion "
                    f"order qw,qx,qy,qz, the angle unit, the probe's frame)?"]
    rows, left_out, judged = "every row", "", mset
    if kept is not None and not kept.all() and kept.any():
        n = int(np.count_nonzero(~kept))
        rows, left_out = f"every row but the {n} the fit excluded", f", the {n} rows the fit excluded left out"
        judged = replace(mset, calibration=cal.subset(kept))
        given = _registration_rms(judged, judged.calibration.q, judged.calibration.xyz)
    if level == "offsets":
        s = _level_sigma_hat(judged, "geometric")
        if s <= SIGMA_HAT_FAIL:
            return [f"the offsets level estimates the joint zeros only; a geometric fit (link lengths and twists "
                    f"too; {rows}, the positions only) leaves {s:.3g} times the declared sigma: this "
                    f"robot's errors are more than its zeros (--level geometric)"]
    if sigma_hat is not None and (hint := sigma_hint(mset, sigma_hat)):
        return [hint]
    return [f"none of the usual mistakes (angle unit, length unit, swapped neighbouring joint columns, a reversed "
            f"joint) explains the data either (as given, the nominal model registers to {given * 1e3:.3g} mm RMS"
            f"{left_out}): are the rows in order, and is this the robot's data and model?"]
