"""The report pages: ``report.html`` (self-contained: figures embedded, no network) and ``report.md``.

Everything shown comes from a :class:`~calib.result.CalibrationResult` (what ``result.json`` and
``residuals.csv`` hold) and, when the set has ISO 9283 recordings, the ISO characteristics before and after
(the ``iso.json`` layout of ``calib iso``).
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from string import Template

from calib.report import drawing
from calib.iso.characteristics import ISO_KEYS, ROW_TABLES, check_results
from calib.result import ISO_LEFT_OUT, BeforeAfter, CalibrationResult, read_json
from identification.solver import OUTLIER_THRESHOLD
from calib.units import ANGLE, LENGTH

ISO_SECTIONS = (("pose", "Pose accuracy (paper Table 2)", "AP"), ("pose", "Pose repeatability (paper Table 3)", "RP"),
                ("distance", "Distance accuracy and repeatability (paper Table 4)", ""),
                ("path", "Path accuracy and repeatability (paper Table 5)", ""))
ISO_UNITS = {"AP_p": "mm", "RP_l": "mm", "AD_p": "mm", "RD_l": "mm", "AT_p": "mm", "RT_p": "mm", "vAP_p": "mm",
             "AP_a": "deg", "AP_b": "deg", "AP_c": "deg", "RP_a": "deg", "RP_b": "deg", "RP_c": "deg",
             "t_s": "s", "t_max_s": "s", "OV": "mm", "AV": "%", "RV": "%", "FV": "%", "T_v": "s", "CO": "mm",
             "CR": "mm"}


def _f(v, digits=4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, (int,)) and not isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) >= 1e4 or (v != 0 and abs(v) < 1e-3) else f"{v:.{digits}f}"
    return str(v)


def _table(header: list[str], rows: list[list], cls: str = "") -> str:
    """An HTML table in a box that scrolls sideways when it is wider than the page; no header row when every
    header cell is empty."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    thead = f"<thead><tr>{head}</tr></thead>" if any(header) else ""
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_f(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f'<div class="table"><table class="{cls}">{thead}<tbody>{body}</tbody></table></div>'


def _md_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_f(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


FLAG_TEXT = ("Rows beyond {threshold:g} robust sigmas of the calibrated model's residuals. Where a pose measured "
             "several targets, their mutual distances (fixed on a rigid body) test each row without the model, and a "
             "target's repeated readings at one pose must agree: \u201cmeasurement inconsistent\u201d rows fail a "
             "test, \u201cthe model errs here\u201d rows pass the distances; \u201cthe model's word only\u201d rows "
             "could not be tested that way (one target at their pose, or points of one tracked body, whose "
             "distances the instrument fixes) and were flagged on the model's word.")


PATH_TERMS = ("AT_p, RT_p: path accuracy and repeatability (the traces' offset from the commanded path, and their "
              "spread); AV, RV, FV: path velocity accuracy, repeatability and fluctuation, % of the commanded "
              "speed (the traces' mean speed against it, 3 standard deviations of the traces' means, the largest "
              "range of speeds within a trace), the speeds measured along the path over a window T_v (s) as short "
              "as the tracker's noise allows: a fluctuation faster than 1 / T_v is attenuated; CO, CR: corner "
              "overshoot and rounding.")
ISO_AVG = ("Avg rows: the plain mean of each column (of signed values: AD_p's and the orientation errors' can be "
           "near zero when rows err both ways; ISO 9283 scores each row).")
STABILIZATION = ("Stabilization time: from the first sample within the band about the stable position (the mean of "
                 "the last settle window) until the robot stays within it (0 if it never leaves again); mean over "
                 "the cycles, max the longest. Overshoot: the largest distance from the stable position after "
                 "that first entry, when beyond the band (else 0); the largest over the cycles.")
IDENTIFIABILITY = ("Identifiable (rank): the parameters the poses determine (the others' columns are within the "
                   "tolerance of combinations of theirs); free candidates: those the level frees; condition "
                   "number: of the Jacobian with each column scaled to its parameter's typical error (1 mm, 1 "
                   "mrad) and each row to its sigma. The indices are of the kinematic parameters' information "
                   "once the others (frames, targets, compliances) are marginalised, in those units, with singular "
                   "values s_1 >= ... >= s_p and m measured coordinates: O1 = (s_1 ... s_p)^(1/p) / sqrt(m), "
                   "O2 = s_p / s_1, O3 = s_p, O4 = s_p^2 / s_1, O5 = 1 / sum(1 / s_i^2); D = det^(1/p), A = trace "
                   "of the inverse (the summed variances), E = the smallest eigenvalue (calib design's criteria). "
                   "Larger is better, but A.")


def prediction_text(result: CalibrationResult) -> str:
    """One paragraph on the predicted accuracy and how it held on the validation rows ("" without them)."""
    p = result.prediction
    if not p:
        return ""
    but = (f" (without the {p['validation_rows'] - p['consistent_rows']} rows flagged as inconsistent measurements: "
           f"{p['consistent_actual_rms_mm']:.4g} mm RMS, {p['consistent_within_95']:.0%} of {p['consistent_rows']} "
           f"inside)" if "consistent_rows" in p else "")
    jitter = ((result.statistics.get("pose_noise") or {}).get("joints_deg") or 0.0)
    joints = f", and the joints' jitter, {jitter:.2g} deg per joint" if jitter > 0 else ""
    return (f"Predicted accuracy: the calibrated model's own 1-sigma uncertainty over the validation rows is "
            f"{p['validation_model_sigma_rms_mm']:.4g} mm RMS ({p['validation_predicted_rms_mm']:.4g} mm with the "
            f"noise of a row, {p['noise_sigma_mm']:.3g} mm per coordinate{joints}: the declared sigma, or the fit's "
            f"where larger, the instrument's noise and the error a pose's rows share, the robot's repeatability); the "
            f"actual error is {p['validation_actual_rms_mm']:.4g} mm RMS, and "
            f"{p['validation_within_95']:.0%} of the {p['validation_rows']} validation errors lie inside the "
            f"predicted 95 % bound{but} (95 % expected: fewer means errors the model's statistics do not describe, "
            f"such as systematic errors away from the calibration poses).")


def _registration_text(reg: dict | None) -> str:
    """How the validation rows were registered, for the summary table."""
    if not reg:
        return ""
    own = reg.get("fitted_targets") or []  # targets measured only in the validation rows: fitted on them
    own = f"; target{'s' if len(own) > 1 else ''} {', '.join(own)}, measured there only, fitted on them" if own else ""
    if reg["frame"] == "same" and reg["targets"] == "same":
        return "; the calibration's instrument frame and targets" + own
    refit = " and ".join(w for w, k in (("instrument frame", "frame"), ("targets", "targets")) if reg[k] == "refit")
    return f"; {refit} re-registered on the validation rows, kinematics held fixed" + own


def summary_rows(result: CalibrationResult) -> list[list]:
    """Rows (set, when, RMS, mean, p95, max, n) of the before/after error summary, mm."""
    rows = []
    cal = "calibration (the fit's rows)" if result.outliers else "calibration"
    for name, block in ((cal, result.calibration), ("validation (every row)", result.validation),
                        ("validation without the flagged rows", result.validation_without_flagged)):
        if block is None:
            continue
        for when, b in (("before", block.before), ("after", block.after)):
            rows.append([name, when, b.rms_mm, b.mean_mm, b.p95_mm, b.max_mm, b.n])
    return rows


ORIENTATION_ROWS = {"calibration": "calibration", "validation": "validation (every row)",
                    "validation_without_flagged": "validation without the flagged rows"}


def improvement_text(result: CalibrationResult, factor: float) -> str:
    """The summary's improvement factor, saying which rows it is over (every validation row, or the calibration
    rows), and without the flagged validation rows when some are flagged; none at the registration level."""
    if result.level == "registration":  # the before and after are one fit
        return "none: nothing is calibrated at the registration level"
    text = change_text(factor) + (" (validation, every row)" if result.validation else " (calibration rows)")
    w = result.validation_without_flagged if result.validation else None
    if w is not None and w.before.rms_mm and w.after.rms_mm:
        text += f"; {change_text(w.before.rms_mm / w.after.rms_mm)} without the flagged rows"
    return text


def change_text(factor: float) -> str:
    """An improvement factor (before / after) in words: "20x better", "4.03x better", "1.04x worse"."""
    x = factor if factor >= 1 else 1 / factor
    return (f"{x:.0f}x" if x >= 10 else f"{x:.2f}x") + (" better" if factor >= 1 else " worse")


def verdict(headline: BeforeAfter, which: str, sigma_mm: float, repeatability_mm: float | None,
            without_flagged: BeforeAfter | None = None) -> tuple[float, str]:
    """(improvement factor, one-line verdict) comparing the accuracy after calibration (``headline``, the
    ``which`` rows, every one of them; ``without_flagged``: the same without the flagged rows, given beside it)
    with the measured repeatability (ISO RP_l, when recorded) and the instrument's noise floor (sqrt(3) sigma
    per point, ``sigma_mm`` per coordinate)."""
    before, after = headline.before.rms_mm, headline.after.rms_mm
    factor = before / after if after else math.inf
    floor = math.sqrt(3) * sigma_mm
    parts = [f"{which} RMS error {before:.3f} mm -> {after:.3f} mm ({change_text(factor)})"]
    a = None
    if without_flagged is not None:
        b, a = without_flagged.before.rms_mm, without_flagged.after.rms_mm
        k = headline.after.n - without_flagged.after.n
        parts[0] += f", without the {k} flagged row{'s' if k != 1 else ''} {b:.3f} mm -> {a:.3f} mm"

    def times(ref: float) -> str:  # the after figure in multiples of ref, without the flagged rows beside it
        return f"{after / ref:.1f}x" + ("" if a is None else f" (without the flagged rows {a / ref:.1f}x)")
    if repeatability_mm:
        parts.append(f"accuracy after calibration is {times(repeatability_mm)} the measured repeatability "
                     f"(RP_l {repeatability_mm:.3f} mm)")
    parts.append(f"{times(floor)} the instrument's noise floor ({floor:.3f} mm RMS per point)")
    return factor, "; ".join(parts) + "."


def iso_rows(section: str, before: dict, afters: list[tuple[str, dict]], prefix: str = "") -> tuple[list[str], list[list]]:
    """Header and rows of one ISO table, before and each other column (label, results) side by side (the paper's
    layout, with Avg; a label such as "after (predicted)" heads its column); ``prefix`` keeps only the
    characteristics whose names start with it (e.g. "AP")."""
    first = next(t for t in [before] + [a for _, a in afters] if t)  # the re-run's alone when nothing before
    labels = list(dict.fromkeys([*before, *(lab for _, a in afters if a for lab in a)]))
    keys = [k for k in next(iter(first.values())) if k not in ("n", "m") and k.startswith(prefix)]
    after_keys = [(label, a, set(next(iter(a.values())))) for label, a in afters if a]
    header = [section]
    for k in keys:
        unit = ISO_UNITS.get(k, "")
        header += [f"{k} {unit} before"] + [f"{k} {unit} {label}" for label, _, ks in after_keys if k in ks]
    rows = []
    for lab in labels:
        row = [lab]
        for k in keys:
            row.append(_round(before.get(lab, {}).get(k)))
            row += [_round(a.get(lab, {}).get(k)) for _, a, ks in after_keys if k in ks]
        rows.append(row)
    return header, rows


def _round(v, digits: int = 4):
    return round(v, digits) if isinstance(v, float) else v


def stabilization_rows(before: dict, afters: list[tuple[str, dict]]) -> tuple[list[str], list[list]]:
    """Header and rows of the stabilization table, before and each "after" (label, results) side by side."""
    afters = [(label, a) for label, a in afters if a]
    header = ["pose", "band mm", "time s before", "max time s before", "overshoot mm before"]
    for label, _ in afters:
        header += [f"time s {label}", f"max time s {label}", f"overshoot mm {label}"]
    rows = []
    for pose, bands in before.items():
        for band, v in bands.items():
            row = [pose, band, v.get("t_s"), v.get("t_max_s"), v.get("OV")]
            for _, a in afters:
                x = a.get(pose, {}).get(band, {})
                row += [x.get("t_s"), x.get("t_max_s"), x.get("OV")]
            rows.append(row)
    return header, rows


ISO_SAME_FRAME = "before (identified frame)"
ISO_PREDICTED = "after (predicted)"
ISO_MEASURED = "after (measured)"


def iso_block(results: dict) -> dict:
    """The report's ISO input from iso.json content: "before" measured; "afters" [(label, results)]: the
    recordings scored as the prediction is (the nominal model in its identified frame), the calibrated model's
    prediction and the measured re-run with compensated commands, whichever exist."""
    meta = set(ISO_KEYS) - set(ROW_TABLES) - {"vAP", "stabilization"}  # the keys that hold no table
    measured = results.get("compensated")
    reasons = list(results.get("reasons", [])) + [f"re-run: {r}" for r in (measured or {}).get("reasons", [])]
    afters = []
    if results.get("before_identified_frame"):
        afters.append((ISO_SAME_FRAME, results["before_identified_frame"]))
    if results.get("after"):
        afters.append((ISO_PREDICTED, results["after"]))
    if measured:
        afters.append((ISO_MEASURED, {k: v for k, v in measured.items() if k not in meta}))
    info, rerun = results.get("info", {}), (measured or {}).get("info", {})
    frames = [f"{label} {i['frame_source']}" for label, i in (("Before: frame", info), ("Re-run: frame", rerun))
              if i.get("frame_source")]
    if info.get("after_frame"):
        frames.insert(1, f"After (predicted): frame {info['after_frame']}")
    return {"before": {k: v for k, v in results.items() if k not in meta}, "afters": afters, "reasons": reasons,
            "frames": frames, "status": "failed" if "failed" in (results.get("status"), (measured or {}).get("status"))
            else "warning"}


def read_iso_json(path) -> dict | None:
    """The report's ISO input (:func:`iso_block`) from an ``iso.json`` file, or None when there is none."""
    path = Path(path)
    if not path.is_file():
        return None
    return iso_block(check_results(read_json(path, "iso.json"), str(path)))


def _img(name: str, png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode()
    return f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(alt)}" data-name="{name}"><figcaption>{html.escape(alt)}</figcaption></figure>'


def _figure_jobs(result: CalibrationResult) -> dict:
    """{name: (function of calib.report.figures, arguments, alt text)} of the report's figures, the slowest
    (the correlation matrix, a name per parameter) first."""
    cal = result.rows["calibration"]
    val = result.rows.get("validation")
    jobs = {"correlation": ("correlation_heatmap", (list(result.correlation_names), result.correlation),
                            "Correlation matrix of the estimated parameters"),
            "per_pose_calibration": ("per_pose_errors", (cal, "calibration poses"),
                                     "Largest target error per calibration pose, before and after (log scale)"),
            "histogram_calibration": ("histograms", (cal, "calibration rows", False),
                                      "Error histograms, calibration rows (the flagged rows left out, on both sides)")}
    if val is not None and len(val):
        jobs["per_pose_validation"] = ("per_pose_errors", (val, "validation poses", "counted in the figures"),
                                       "Largest target error per validation pose, before and after (log scale)")
        jobs["histogram_validation"] = ("histograms", (val, "validation rows (every row)", True),
                                        "Error histograms, validation rows (every row)")
    jobs["vectors_3d"] = ("error_vectors_3d", (cal, "error vectors after calibration, base frame"),
                          "After-calibration error vectors of the calibration rows over the workspace (base frame)")
    jobs["error_vs_distance"] = ("error_vs_distance", (cal, "error vs distance from the base"),
                                 "Position error of the calibration rows against the distance from the base origin")
    if result.accuracy_map is not None:
        jobs["accuracy_map"] = ("accuracy_map", (result.accuracy_map,),
                                f"Predicted accuracy of the calibrated model at target {result.accuracy_map['target']} "
                                "over the joint space, and where extrapolation begins")
    if result.selection:
        jobs["selection"] = ("selection_curve", (result.selection,),
                             "Model selection: held-out error against the number of parameters estimated")
    return jobs


def start_figures(result: CalibrationResult, drawers: drawing.Drawers) -> Callable[[], dict]:
    """Start drawing the report's figures with ``drawers`` (:mod:`calib.report.drawing`); returns the function
    that waits for them, giving the ``png`` of :func:`build`."""
    return drawers.submit({k: v[:2] for k, v in _figure_jobs(result).items()})


def build(result: CalibrationResult, iso: dict | None = None, png: dict | None = None) -> dict:
    """The report files: {"report.html": str, "report.md": str, "figures/NAME.png": bytes, ...}.

    iso: :func:`iso_block` of an iso.json; png: the figures {name: PNG bytes} drawn by :func:`start_figures`
    (default: drawn here, by workers started for them).
    """
    jobs = _figure_jobs(result)
    if png is None:
        png = drawing.render({k: v[:2] for k, v in jobs.items()})
    alt = {k: v[2] for k, v in jobs.items()}
    figure = lambda name: _img(name, png[name], alt[name])  # noqa: E731
    residual_figures = [k for k in jobs if k not in ("correlation", "accuracy_map", "selection")]

    rep = None
    if iso and iso.get("before", {}).get("pose"):
        rp = [v["RP_l"] for k, v in iso["before"]["pose"].items() if k != "Avg"]
        rep = sum(rp) / len(rp) if rp else None
    stats = result.statistics  # the rows' median sigma (with a distance term, the declared one is at the instrument)
    sigma = (stats.get("validation_sigma_mm") if result.validation else None) or stats.get(
        "instrument_sigma_mm", result.instrument["sigma_mm"])
    factor, line = verdict(result.headline, "validation" if result.validation else "calibration", sigma, rep,
                           result.validation_without_flagged if result.validation else None)
    robot, inst, counts = result.robot, result.instrument, result.counts
    ident = result.identifiability

    h, md = [], ["# Calibration report", ""]
    title = {"ok": "Status: ok (the fit explains the data)", "warning": "Status: warning",
             "failed": "Status: FAILED - do not use this calibration (the reasons below say why)"}[result.status]
    items = "".join(f"<li>{html.escape(r)}</li>" for r in result.reasons)
    h.append(f'<div class="status {result.status}"><strong>{html.escape(title)}</strong>'
             + (f"<ul>{items}</ul>" if items else "") + "</div>")
    md += [f"**{title}**", ""] + [f"- {r}" for r in result.reasons] + ([""] if result.reasons else [])
    h.append("<h2>1. Summary</h2>")
    facts = [["robot", f"{robot['name']} ({robot['convention']}, {robot['dof']} joints)"],
             ["instrument", f"{inst['kind']}, sigma {inst['sigma_mm']:.4g} mm"
              + (f" + {inst['sigma_per_m_mm']:.4g} mm/m of distance" if inst.get("sigma_per_m_mm") else "")
              + " per coordinate"],
             ["calibration", f"{counts['calibration_poses']} poses, {counts['calibration_rows']} target measurements"],
             ["validation", f"{counts['validation_poses']} poses, {counts['validation_rows']} target measurements"
              + _registration_text(result.validation_registration)],
             ["level", result.level], ["improvement factor", improvement_text(result, factor)]]
    noise = result.statistics.get("pose_noise")
    if noise:
        jitter = noise.get("joints_deg") or 0.0  # absent from a result.json written before it was
        joints = (f", and the robot's joints land {jitter:.2g} deg off from pose to pose (1 sigma per joint: "
                  f"its repeatability, which moves each target its own way)" if jitter > 0 else "")
        facts.append(["noise", f"the rows of a pose share {noise['shared_mm']:.3g} mm of error (the robot's "
                      f"repeatability, errors the model lacks) and scatter {noise['within_mm']:.3g} mm about it "
                      f"(1 sigma per coordinate, {noise['poses']} poses with several rows){joints}; the "
                      f"uncertainties allow for {'all three' if joints else 'both'}"])
    h.append(_table(["", ""], facts, "facts"))
    header = ["set", "", "RMS mm", "mean mm", "p95 mm", "max mm", "n"]
    h.append(_table(header, summary_rows(result), "summary"))
    md += ["## 1. Summary", "", _md_table(["", ""], facts), "", _md_table(header, summary_rows(result)), ""]
    if result.orientation:
        oh = ["6-DoF probe orientation", "", "RMS deg", "mean deg", "p95 deg", "max deg", "n"]
        orows = [[ORIENTATION_ROWS.get(name, name), when, b.rms_deg, b.mean_deg, b.p95_deg, b.max_deg, b.n]
                 for name, block in result.orientation.items() for when, b in (("before", block.before),
                                                                               ("after", block.after))]
        h.append(_table(oh, orows, "summary"))
        md += [_md_table(oh, orows), ""]
    h.append(f'<p class="verdict {result.status}">{html.escape(line)}</p>')
    md += [f"**Verdict:** {line}", ""]
    text = prediction_text(result)
    if text:
        h.append(f"<p>{html.escape(text)}</p>")
        md += [text, ""]
    if "accuracy_map" in png:
        h.append(figure("accuracy_map"))
        md += [f"![{alt['accuracy_map']}](figures/accuracy_map.png)", ""]

    h.append("<h2>2. ISO 9283 characteristics</h2>")
    md += ["## 2. ISO 9283 characteristics", ""]
    if iso and iso.get("before"):
        kinds = [label for label, _ in iso["afters"]]
        note = " ".join(["Before: measured."] + ([
            "Before (identified frame): the same recordings scored exactly as the prediction is, with the nominal "
            "model in the frame the registration-only fit identified for it: before and after computed the same "
            "way (the measured before is in the recordings' own frame, which the two columns' ratio would mix "
            "in)."] if ISO_SAME_FRAME in kinds else []) + ([
            "After (predicted): from the calibrated model, positions only (attained = commanded + measured - "
            "calibrated prediction at the recorded joints, each in the calibration's frame: the repeatability "
            "columns RP_l and RD_l are the measured spread again, orientations are not predicted)."]
            if ISO_PREDICTED in kinds else []) + (
            ["After (measured): a re-run of the test with compensated commands."] if ISO_MEASURED in kinds else [])
            + [f"{f}." for f in iso.get("frames", [])] + [ISO_AVG])
        h.append(f"<p>{html.escape(note)}</p>")
        md += [note, ""]
        if iso.get("reasons"):
            items = "".join(f"<li>{html.escape(r)}</li>" for r in iso["reasons"])
            level = "failed" if iso["status"] == "failed" else "warning"
            h.append(f'<div class="status {level}"><strong>ISO recordings: {level}</strong><ul>{items}</ul></div>')
            md += [f"**ISO recordings: {level}**", ""] + [f"- {r}" for r in iso["reasons"]] + [""]
        for key, title, prefix in ISO_SECTIONS:
            if iso["before"].get(key) or any(a.get(key) for _, a in iso["afters"]):  # a table with rows
                hd, rows = iso_rows(key, iso["before"].get(key, {}), [(lab, a.get(key)) for lab, a in iso["afters"]],
                                    prefix)
                h += [f"<h3>{html.escape(title)}</h3>", _table(hd, rows, "iso")]
                md += [f"### {title}", "", _md_table(hd, rows), ""]
                if key == "path":
                    h.append(f"<p>{html.escape(PATH_TERMS)}</p>")
                    md += [PATH_TERMS, ""]
        if "stabilization" in iso["before"]:
            hd, rows = stabilization_rows(iso["before"]["stabilization"],
                                          [(lab, a.get("stabilization")) for lab, a in iso["afters"]])
            h += ["<h3>Stabilization time and overshoot (paper Tables 6-7)</h3>", _table(hd, rows, "iso"),
                  f"<p>{html.escape(STABILIZATION)}</p>"]
            md += ["### Stabilization time and overshoot (paper Tables 6-7)", "", _md_table(hd, rows), "",
                   STABILIZATION, ""]
    else:
        left_out = [n for n in result.notes if n.startswith(ISO_LEFT_OUT)]
        text = " ".join(left_out) if left_out else "The set has no ISO 9283 recordings (iso/)."
        h.append(f"<p>{html.escape(text)}</p>")
        md += [text, ""]

    h.append("<h2>3. Parameters</h2>")
    md += ["## 3. Parameters", ""]
    prow = []
    for p in result.parameters:  # result.json's rows are in the set's units; the report's in mm and degrees
        f = LENGTH[p.unit] * 1e3 if p.unit in LENGTH else ANGLE[p.unit] * 180 / math.pi if p.unit in ANGLE else 1.0
        unit = "mm" if p.unit in LENGTH else "deg" if p.unit in ANGLE else p.unit
        scaled = [None if v is None else v * f for v in (p.nominal, p.estimate, p.std)]
        change = None if p.nominal is None else (p.estimate - p.nominal) * f
        prow.append([p.name, unit, scaled[0], scaled[1], change, scaled[2], p.status])
    ph = ["parameter", "unit", "nominal", "estimate", "change", "std", "status"]
    h.append(_table(ph, prow, "params"))
    md += [_md_table(ph, prow), ""]
    if robot["convention"] == "urdf":
        note = ("URDF placements: roll, pitch, yaw are turns about the placement's own axes after its origin "
                "rotation (0 at the nominal origin); model.toml holds the resulting origin rpy.")
        h.append(f"<p>{html.escape(note)}</p>")
        md += [note, ""]
    obs = [["identifiable (rank)", ident.rank], ["estimated", result.n_estimated],
           ["free candidates", ident.n_parameters],
           ["condition number (scaled), identifiable", ident.condition_number]]
    if ident.estimated_condition_number is not None and result.n_estimated < ident.rank:  # a selection kept fewer
        obs.insert(4, ["condition number (scaled), estimated", ident.estimated_condition_number])
    obs += [[k, v] for k, v in result.observability.items()]
    h += [_table(["identifiability", ""], obs, "facts"), f"<p>{html.escape(IDENTIFIABILITY)}</p>"]
    md += [_md_table(["identifiability", ""], obs), "", IDENTIFIABILITY, ""]
    if result.selection:
        sel = result.selection
        what = "kinematic and compliance" if result.level == "compliance" else "kinematic"
        text = (f"Model selection: {len(sel['kept'])} of {len(sel['kept']) + len(sel['fixed'])} {what} parameters "
                f"estimated, chosen by {sel['method']}; held at nominal: {', '.join(sel['fixed']) or 'none'}.")
        h.append(f"<p>{html.escape(text)}</p>")
        h.append(figure("selection"))
        md += [text, "", f"![{alt['selection']}](figures/selection.png)", ""]
    un = [list(u) for u in ident.unidentifiable]
    if un:
        h += ["<h3>Unidentifiable parameters (fixed at nominal)</h3>", _table(["parameter", "reason"], un)]
        md += ["### Unidentifiable parameters (fixed at nominal)", "", _md_table(["parameter", "reason"], un), ""]
    cc = [list(c) for c in ident.correlated]
    if cc:
        h += ["<h3>Strongly correlated estimates (|rho| > 0.95)</h3>", _table(["a", "b", "rho"], cc)]
        md += ["### Strongly correlated estimates (|rho| > 0.95)", "", _md_table(["a", "b", "rho"], cc), ""]
    h.append(figure("correlation"))
    md += [f"![{alt['correlation']}](figures/correlation.png)", ""]

    h.append("<h2>4. Residuals</h2>")
    md += ["## 4. Residuals", ""]
    flag_header = ["pose", "target", "row", "error after mm", "model-free check"]
    for title, rows in (("Calibration rows excluded from the fit", result.outliers),
                        ("Validation rows flagged (counted in the validation figures)", result.validation_outliers)):
        if not rows:
            continue
        frow = [[o.pose, o.target, o.row, o.residual_mm, o.kind] for o in rows]
        text = FLAG_TEXT.format(threshold=result.statistics.get("outlier_threshold") or OUTLIER_THRESHOLD)
        h += [f"<h3>{title}</h3>", f"<p>{html.escape(text)}</p>", _table(flag_header, frow)]
        md += [f"### {title}", "", text, "", _md_table(flag_header, frow), ""]
    for name in residual_figures:
        h.append(figure(name))
        md.append(f"![{alt[name]}](figures/{name}.png)")
    md.append("")
    for note in result.notes:
        h.append(f"<p class='note'>Note: {html.escape(note)}</p>")
        md.append(f"Note: {note}")

    prov = result.provenance
    h.append("<h2>5. Provenance</h2>")
    pv = [["command", prov["command"]], ["calib version", prov["version"]], ["date", prov.get("date", "")],
          ["set", result.set]] + [[f"sha256 {k}", v] for k, v in prov["inputs"].items()]
    h.append(_table(["", ""], pv, "facts"))
    md += ["", "## 5. Provenance", "", _md_table(["", ""], pv), ""]

    template = Template((resources.files("calib.report") / "template.html").read_text())
    page = template.substitute(title=html.escape(f"Calibration report: {robot['name']}"), body="\n".join(h))
    files = {"report.html": page, "report.md": "\n".join(md) + "\n"}
    files.update({f"figures/{k}.png": v for k, v in png.items()})
    return files
