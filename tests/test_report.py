"""The before/after report: files, numbers against result.json, rendering in headless Chromium."""

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from calib.cli import main
from calib.report.page import verdict
from calib.result import BeforeAfter, ErrorStats, read_residuals
from calib.virtual_cell import simulate_set

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    simulate_set("aubo_i5", base / "set", 25, 10, seed=3, preset="aubo_i5_paper")
    assert main(["identify", str(base / "set"), "--out", str(base / "cal"), "--quiet"]) == 0
    return base / "cal"


def test_identify_writes_the_report_files(out):
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert {"report.html", "report.md", "residuals.csv", "result.json", "model.toml"} <= names
    figs = {n for n in names if n.startswith("figures/")}
    assert {"figures/per_pose_calibration.png", "figures/histogram_validation.png", "figures/vectors_3d.png",
            "figures/error_vs_distance.png", "figures/correlation.png"} <= figs
    for f in figs:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_residuals_csv_matches_result_json(out):
    r = json.loads((out / "result.json").read_text())
    res = read_residuals(out / "residuals.csv")
    for name in ("calibration", "validation"):
        part = res[name]
        for when, err in (("before", part.before), ("after", part.after)):
            keep = ~part.outlier if when == "after" else np.ones(len(part), bool)
            rms = np.sqrt(np.mean(np.sum(err[keep] ** 2, axis=1))) * 1e3
            assert rms == pytest.approx(r[name][when]["rms_mm"], rel=1e-5)


def _residuals_csv_by_the_csv_module(result) -> str:
    """residuals.csv as the csv module writes it, a value at a time: the reference for the fast writer."""
    import csv
    import io

    from calib.result import ANGLE_COLUMNS, RESIDUAL_COLUMNS, SETS, residual_values
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    six = any(r.angle_after is not None for r in result.rows.values())
    w.writerow(RESIDUAL_COLUMNS + (ANGLE_COLUMNS if six else ()))
    for name in SETS:
        r = result.rows.get(name)
        if r is None:
            continue
        values = residual_values(r, six)  # the same numbers; the formatting is what is checked
        for i in range(len(r)):
            w.writerow([name, r.pose[i], r.target[i], int(r.row[i]), int(r.outlier[i])]
                       + [f"{v:.6f}" for v in values[i]])
    return buf.getvalue()


@pytest.mark.parametrize("labels", [None, ('P,1', 'a "b"', "two\nlines", " spaced ", "", "plain")])
def test_residuals_csv_is_what_the_csv_module_writes(out, labels):
    from dataclasses import replace

    from calib.result import read_result, residuals_csv
    result = read_result(out)
    if labels:  # awkward pose and target labels: quoted exactly as the csv module quotes them
        rows = {k: replace(v, pose=np.array([labels[i % len(labels)] for i in range(len(v))]),
                           target=np.array([labels[(i + 1) % len(labels)] for i in range(len(v))]))
                for k, v in result.rows.items()}
        result = replace(result, rows=rows)
    assert residuals_csv(result) == _residuals_csv_by_the_csv_module(result)


def test_markdown_digest_carries_the_summary_numbers(out):
    r = json.loads((out / "result.json").read_text())
    md = (out / "report.md").read_text()
    for name in ("calibration", "validation"):
        for when in ("before", "after"):
            assert f"{r[name][when]['rms_mm']:.4f}" in md
    assert "Verdict:" in md and "x better" in md
    for u in r["identifiability"]["unidentifiable"]:
        assert f"| {u['name']} | {u['reason']} |" in md


def test_verdict_compares_with_repeatability_and_noise_floor():
    stats = lambda rms: ErrorStats(rms, rms, rms, rms, 10)
    factor, line = verdict(BeforeAfter(stats(1.2), stats(0.06)), "validation", 0.01, repeatability_mm=0.03)
    assert factor == pytest.approx(20.0)
    assert "2.0x the measured repeatability" in line
    assert f"{0.06 / (np.sqrt(3) * 0.01):.1f}x the instrument's noise floor" in line
    assert "1.2 mm -> 0.060 mm (20x better)" in line.replace("1.200", "1.2")


def test_verdict_says_worse_and_quotes_the_rows_without_the_flagged():
    # sweep 7: a failed fit read "1.572 -> 1.632 mm (1.0x better)" in a green box; a set with a flagged gross
    # error quoted only its every-row figure while the status judged the rows without it
    stats = lambda rms, n=10: ErrorStats(rms, rms, rms, rms, n)  # noqa: E731
    _, line = verdict(BeforeAfter(stats(1.572), stats(1.632)), "validation", 0.01, None)
    assert "1.572 mm -> 1.632 mm (1.04x worse)" in line
    _, line = verdict(BeforeAfter(stats(226.9), stats(226.2)), "validation", 0.01, None,
                      BeforeAfter(stats(1.448, 9), stats(0.359, 9)))
    assert "(1.00x better), without the 1 flagged row 1.448 mm -> 0.359 mm" in line
    # sweep 15B: "13059.4x the instrument's noise floor" alone, of the every-row figure the gross error makes
    floor = np.sqrt(3) * 0.01
    assert (f"{226.2 / floor:.1f}x (without the flagged rows {0.359 / floor:.1f}x) the instrument's noise floor"
            in line)


def test_calib_report_rebuilds_from_the_output_folder(out, tmp_path):
    copy = tmp_path / "cal"
    shutil.copytree(out, copy)
    (copy / "report.html").unlink()
    (copy / "report.md").unlink()
    assert main(["report", str(copy)]) == 0
    assert (copy / "report.html").read_text().count("data:image/png;base64,") >= 5
    # the same report as identify wrote, the predicted-accuracy map included (it was left out, sweep 3)
    assert (copy / "report.md").read_text() == (out / "report.md").read_text()
    assert "figures/accuracy_map.png" in (out / "report.md").read_text()


@pytest.mark.parametrize("edit", [
    lambda d: d["parameters"][6].__setitem__("std", "0.01"),
    lambda d: d["instrument"].__setitem__("sigma_per_m_mm", "x"),
    lambda d: d["statistics"].__setitem__("validation_sigma_mm", "0.008"),
    lambda d: d["selection"].pop("method") if d.get("selection") else d.__setitem__("selection", {"x": 1}),
    lambda d: d["selection"]["path"][1].__setitem__("cv_se_mm", 1e308),  # a figure that cannot be drawn
])
def test_a_hand_edited_result_json_is_a_one_line_error_not_a_traceback(out, tmp_path, capsys, edit):
    # sweep 22B: fields of another type, or removed, crashed calib report (exit 1, a traceback) at 7 places;
    # sweep 25L: a value no figure can be drawn with (matplotlib's ValueError in the drawing worker) too
    import json

    copy = tmp_path / "cal"
    shutil.copytree(out, copy)
    d = json.loads((copy / "result.json").read_text())
    edit(d)
    (copy / "result.json").write_text(json.dumps(d))
    before = (copy / "report.html").read_bytes()
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "result.json" in err and "Traceback" not in err, err
    assert (copy / "report.html").read_bytes() == before  # nothing written


@pytest.mark.parametrize("edit, words", [
    (lambda d: d["validation"]["after"].__setitem__("max_mm", 0.001), "its validation rows give after max"),
    (lambda d: d.__setitem__("calibration", None), "calibration: missing, while counts has"),
])
def test_figures_a_result_json_does_not_share_with_its_residuals_are_refused(out, tmp_path, capsys, edit, words):
    # sweep 22B: a max edited below the p95 was printed, and a calibration section deleted dropped its lines
    import json

    copy = tmp_path / "cal"
    shutil.copytree(out, copy)
    d = json.loads((copy / "result.json").read_text())
    edit(d)
    (copy / "result.json").write_text(json.dumps(d))
    assert main(["report", str(copy)]) == 2
    assert words in capsys.readouterr().err


def test_report_gives_parameters_in_mm_and_degrees_whatever_the_set_units(out, tmp_path):
    # sweep 7: a set in m and rad had its parameters reported in rad to 4 decimals (j1.theta 0.0000 rad)
    copy = tmp_path / "cal"
    shutil.copytree(out, copy)
    r = json.loads((copy / "result.json").read_text())
    si = {"mm": ("m", 1e-3), "deg": ("rad", np.pi / 180)}
    for p in r["parameters"]:
        if p["unit"] in si:
            p["unit"], f = si[p["unit"]]
            for k in ("nominal", "estimate", "std"):
                p[k] = None if p[k] is None else p[k] * f
    (copy / "result.json").write_text(json.dumps(r))
    assert main(["report", str(copy)]) == 0
    section = lambda md: md.split("## 3. Parameters")[1].split("\n## ")[0]  # noqa: E731
    assert section((copy / "report.md").read_text()) == section((out / "report.md").read_text())
    assert "| deg |" in section((out / "report.md").read_text())


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium package is not installed")
def test_report_renders_in_headless_chromium(out, tmp_path):
    page = tmp_path / "report.html"
    probe = ("<script>window.addEventListener('load', () => { const imgs = [...document.images];"
             "document.body.dataset.images = imgs.length;"
             "document.body.dataset.loaded = imgs.filter(i => i.complete && i.naturalWidth > 0).length;"
             "document.body.dataset.cells = [...document.querySelectorAll('table.summary td')]"
             ".map(c => c.textContent).join('|'); });</script></body>")
    page.write_text((out / "report.html").read_text().replace("</body>", probe))
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000"]
    dom = subprocess.run([CHROMIUM, *flags, "--dump-dom", page.as_uri()], capture_output=True, text=True,
                         timeout=120).stdout
    images = int(re.search(r'data-images="(\d+)"', dom).group(1))
    loaded = int(re.search(r'data-loaded="(\d+)"', dom).group(1))
    assert images >= 7 and loaded == images
    cells = re.search(r'data-cells="([^"]*)"', dom).group(1).split("|")
    r = json.loads((out / "result.json").read_text())
    assert f"{r['validation']['after']['rms_mm']:.4f}" in cells
    assert f"{r['calibration']['before']['max_mm']:.4f}" in cells
    shot = tmp_path / "shot.png"
    subprocess.run([CHROMIUM, *flags, "--window-size=1200,3000", f"--screenshot={shot}", page.as_uri()],
                   capture_output=True, timeout=120)
    assert shot.stat().st_size > 50_000  # a rendered page, not a blank one


def test_report_layout_for_narrow_screens_and_paper(out):
    """Wide tables scroll inside their own box, no table has an empty header row, and a print style sheet
    keeps tables and figures whole on A4 pages."""
    page = (out / "report.html").read_text()
    assert page.count('<div class="table"><table') == page.count("<table")
    assert "<thead><tr><th></th><th></th></tr></thead>" not in page
    css = page[page.index("<style>"):page.index("</style>")]
    assert "@media print" in css and "size: A4" in css and "break-inside: avoid" in css
    assert "overflow-x: auto" in css


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium package is not installed")
def test_report_prints_to_pdf_and_fits_600_px(out, tmp_path):
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
             f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000"]
    probe = ("<script>window.addEventListener('load', () => { document.body.dataset.wide = "
             "document.documentElement.scrollWidth; });</script></body>")
    page = tmp_path / "report.html"
    page.write_text((out / "report.html").read_text().replace("</body>", probe))
    dom = subprocess.run([CHROMIUM, *flags, "--window-size=600,2000", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    assert int(re.search(r'data-wide="(\d+)"', dom).group(1)) <= 600  # nothing wider than the window
    pdf = tmp_path / "report.pdf"
    subprocess.run([CHROMIUM, *flags, "--no-pdf-header-footer", f"--print-to-pdf={pdf}", (out / "report.html").as_uri()],
                   capture_output=True, timeout=120)
    data = pdf.read_bytes()
    assert data[:5] == b"%PDF-" and data.count(b"/Type /Page") - data.count(b"/Type /Pages") >= 3


def test_figures_drawn_by_the_workers_are_the_ones_drawn_in_process(out):
    """The forked drawers (one started before the fit, the other forked from it) and the in-process path give
    the same PNG bytes."""
    from calib.report.drawing import Drawers
    from calib.result import read_result

    rows = read_result(out).rows["calibration"]
    jobs = {"hist": ("histograms", (rows, "rows", False)), "dist": ("error_vs_distance", (rows, "d")),
            "blank": ("empty", ())}
    with Drawers(parallel=True) as workers:
        drawn = workers.render(jobs)
    assert drawn == Drawers(parallel=False).render(jobs)


def test_figures_submitted_are_drawn_while_the_caller_goes_on(out):
    """Drawers.submit returns at once; its waiter gives what render gives; a second batch before the first is
    collected is refused; a batch never collected does not keep the workers from finishing."""
    from calib.report.drawing import Drawers
    from calib.result import read_result

    rows = read_result(out).rows["calibration"]
    jobs = {"hist": ("histograms", (rows, "rows", False)), "blank": ("empty", ())}
    with Drawers(parallel=True) as workers:
        wait = workers.submit(jobs)
        with pytest.raises(RuntimeError, match="not collected"):
            workers.submit(jobs)
        assert wait() == Drawers(parallel=False).render(jobs)
        workers.submit(jobs)  # left uncollected
    assert workers._process is None
    with pytest.raises(RuntimeError, match="bad input"), Drawers(parallel=True) as workers:
        workers.submit({f"blank{k}": ("empty", ()) for k in range(2000)})  # more than a pipe holds
        raise RuntimeError("bad input")
    assert workers._process is None  # stopped with a batch still being sent


def test_a_command_process_never_imports_matplotlib():
    """matplotlib (0.5-1 s to import) lives in the drawing workers: the CLI and the identify workflow do not
    import it."""
    code = ("import sys, calib.cli, calib.workflows.identify, calib.report.page; "
            "print('matplotlib' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


def test_drawers_stop_at_once_when_the_command_fails():
    from calib.report.drawing import Drawers

    with pytest.raises(RuntimeError, match="bad input"), Drawers(parallel=True) as workers:
        process = workers._process
        raise RuntimeError("bad input")
    assert workers._process is None
    assert not process.is_alive() and process.exitcode == -15  # terminated, not left to finish


def test_the_drawing_worker_ends_when_the_command_is_killed(tmp_path):
    # sweep 17A: a calib identify killed (SIGKILL, SIGTERM, SIGHUP) left its figure worker running for good, its
    # parent 1, holding the command's stdout and stderr (a caller waiting on them hung): it held the command's
    # end of their pipe too, so the command's death did not end it
    import os
    import time

    code = ("import os\nfrom calib.report.drawing import Drawers\nd = Drawers(parallel=True)\n"
            "print(d._process.pid, flush=True)\nos._exit(9)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    worker = int(done.stdout.split()[0])
    for _ in range(600):  # it loads matplotlib first, then reads the pipe: gone within a minute on any machine
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(worker, 9)
    pytest.fail("the drawing worker outlived the command")


def test_a_figure_that_fails_is_an_error_naming_it():
    from calib.report.drawing import Drawers, FigureError

    with Drawers(parallel=True) as workers:
        with pytest.raises(FigureError, match="drawing figure 'bad' failed"):
            workers.render({"blank": ("empty", ()), "bad": ("histograms", (None, "x"))})
        assert workers.render({"blank": ("empty", ())})["blank"][:4] == b"\x89PNG"  # the workers carry on


def _png_size(png: bytes) -> tuple[int, int]:
    import struct
    return struct.unpack(">II", png[16:24])


@pytest.mark.parametrize("far", [False, True])
def test_figure_png_is_cropped_as_savefig_tight_crops_it(far):
    # figures._png draws once and crops to the inked pixels; the two-pass savefig(bbox_inches="tight") is the
    # reference: the same size within a few pixels (text boxes carry a little blank), the same picture; a text
    # far outside the figure's box falls back to the two-pass save, nothing cut off
    import io

    from matplotlib.figure import Figure

    from calib.report import figures

    def figure():
        fig = Figure(figsize=(5, 3))
        ax = fig.subplots()
        ax.plot([0, 1, 2], [1, 3, 2])
        ax.set_title("title", y=figures.TITLE_Y)
        ax.set_xlabel("x label, mm")
        ax.set_xticks([0, 1, 2], ["a long rotated label", "b", "c"], rotation=90)
        if far:
            fig.text(1.8, 0.5, "far to the right")  # 4 inches beyond the figure's edge
        return fig

    ours = _png_size(figures._png(figure()))
    buf = io.BytesIO()
    figure().savefig(buf, format="png", dpi=100, bbox_inches="tight", pad_inches=figures.PAD)
    reference = _png_size(buf.getvalue())
    assert abs(ours[0] - reference[0]) <= 6 and abs(ours[1] - reference[1]) <= 6
    if far:
        assert ours[0] > 5 * 100 + 3 * 100  # the far text is in the picture


def _residual_cell(folder, column, value):
    """residuals.csv with the first calibration row's ``column`` set to ``value``."""
    lines = (folder / "residuals.csv").read_text().splitlines(True)
    k = lines[0].rstrip("\n").split(",").index(column)
    cells = lines[1].rstrip("\n").split(",")
    cells[k] = value
    lines[1] = ",".join(cells) + "\n"
    (folder / "residuals.csv").write_text("".join(lines))


DELETE = object()


def set_json_value(d, keys, value) -> None:
    """In the JSON content ``d``, the value at the path ``keys`` replaced by ``value`` (a callable: of the old
    value), or deleted (``DELETE``)."""
    inner = d
    for k in keys[:-1]:
        inner = inner[k]
    if value is DELETE:
        del inner[keys[-1]]
    else:
        inner[keys[-1]] = value(inner[keys[-1]]) if callable(value) else value


def _json_edit(folder, keys, value):
    """result.json with the value at ``keys`` replaced, or deleted (``DELETE``) (sweep 7: 13 such edits gave
    tracebacks)."""
    d = json.loads((folder / "result.json").read_text())
    set_json_value(d, keys, value)
    (folder / "result.json").write_text(json.dumps(d))


def _map_broken(folder):
    d = json.loads((folder / "result.json").read_text())
    d["accuracy_map"]["sigma_mm"] = d["accuracy_map"]["sigma_mm"][:-1]
    (folder / "result.json").write_text(json.dumps(d))


def _selection_path_broken(folder):
    d = json.loads((folder / "result.json").read_text())
    d["selection"]["path"] = [{"x": 1}]
    (folder / "result.json").write_text(json.dumps(d))


@pytest.mark.parametrize("edit, message", [
    (_selection_path_broken, "selection: expected"),
    (lambda f: (f / "result.json").write_text(re.sub(r'"sigma_mm": [0-9.e+-]+', '"sigma_mm": NaN',
                                                     (f / "result.json").read_text(), count=1)), "NaN is not a number"),
    (lambda f: (f / "result.json").write_text(re.sub(r'"sigma_mm": [0-9.e+-]+', '"sigma_mm": 1e999',
                                                     (f / "result.json").read_text(), count=1)), "out of range"),
    (lambda f: (f / "result.json").write_text((f / "result.json").read_text().replace('"level": "geometric"',
                                                                                      '"level": "xyz"')), "level: 'xyz' is not one of"),
    (lambda f: (f / "residuals.csv").write_text("".join((f / "residuals.csv").read_text().splitlines(True)[:20])),
     "not of one identification"),
    (lambda f: (f / "residuals.csv").write_text((f / "residuals.csv").read_text().replace("\ncalibration,", "\ncalibrat,", 1)),
     "set 'calibrat'"),
    (lambda f: _residual_cell(f, "ex_before", "-99.0"), "the two files are not of one identification (or one was edited)"),
    (lambda f: _residual_cell(f, "outlier", "x"), "row 2, column 'outlier': expected 0 or 1"),
    (lambda f: _residual_cell(f, "ey_after", "abc"), "row 2, column 'ey_after': not a number"),
    (_map_broken, "accuracy_map: expected"),
    (lambda f: _json_edit(f, ["robot"], []), "result.json: robot: expected an object, got a list"),
    (lambda f: _json_edit(f, ["counts", "validation_rows"], "10"), "counts.validation_rows: expected a whole number"),
    (lambda f: _json_edit(f, ["provenance", "command"], None), "provenance.command: expected a text, got null"),
    (lambda f: _json_edit(f, ["prediction"], "x"), "prediction: expected an object, got 'x'"),
    (lambda f: _json_edit(f, ["calibration", "before", "rms_mm"], "x"), "calibration.before.rms_mm: expected a number"),
    (lambda f: _json_edit(f, ["notes"], "x"), "notes: expected a list of texts"),
    # sweep 10: a key mistyped, and the validation figures deleted (the verdict line then quoted calibration)
    (lambda f: _json_edit(f, ["validatoin"], {}), "unknown key 'validatoin' (did you mean 'validation'?)"),
    (lambda f: _json_edit(f, ["validation"], None), "validation: missing, while counts has"),
    # sweep 12B: a failed fit's status deleted was reported "ok"
    (lambda f: _json_edit(f, ["status"], DELETE), "missing key 'status'"),
])
def test_report_of_a_tampered_folder_is_a_one_line_error(out, tmp_path, capsys, edit, message):
    folder = tmp_path / "copy"
    shutil.copytree(out, folder)
    edit(folder)
    assert main(["report", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_errors_all_exactly_zero_draw_without_warnings():
    # sweep 17A: a set repeating one pose (every error 0 to the last bit) drew its figures with matplotlib's
    # "Data has no positive values, and therefore cannot be log-scaled" on stderr, and the correlation of
    # estimates without uncertainty divided 0 by 0
    import warnings

    from calib.report import figures
    from calib.result import RowErrors
    from identification.identifiability import correlation

    n = 6
    zero = np.zeros((n, 3))
    rows = RowErrors(np.array([f"P{k // 3}" for k in range(n)]), np.array(["T1", "T2", "T3"] * 2),
                     np.arange(2, n + 2), np.zeros(n, bool), zero, zero, np.ones((n, 3)))
    amap = {"target": "T1", "distance_deg": np.ones(4), "sigma_mm": np.zeros(4), "calibration_sigma_mm": np.zeros(2),
            "edge_deg": 1.0}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for png in (figures.per_pose_errors(rows, "x"), figures.error_vs_distance(rows, "x"),
                    figures.accuracy_map(amap)):
            assert png[:4] == b"\x89PNG"
        c = correlation(np.diag([4.0, 0.0]))
    assert c[0, 0] == 1.0 and np.isnan(c[1, 1]) and np.isnan(c[0, 1])


def test_binned_per_pose_statistics_leave_the_flagged_poses_apart():
    """sweep 24B: beyond 150 poses the per-pose figure's bins took their maxima and p95 over every pose, the
    gross errors excluded from the fit among them: 'after' drawn at 10-40 mm over a 0.018 mm fit."""
    from calib.report import figures

    rng = np.random.default_rng(0)
    v = rng.uniform(0.01, 0.03, 1000)
    out = np.zeros(1000, bool)
    out[rng.choice(1000, 150, replace=False)] = True
    v[out] = 30.0
    edges = np.linspace(0, 1000, 61).astype(int)
    q = figures.binned_quantiles(v, ~out, edges)
    assert q.shape == (60, 3) and np.nanmax(q) < 0.03
    for k in (0, 17, 59):  # the statistics of the kept values of the bin, against numpy's own
        i, j = edges[k], edges[k + 1]
        np.testing.assert_allclose(q[k], np.percentile(v[i:j][~out[i:j]], [50, 95, 100]))
    assert np.isnan(figures.binned_quantiles(v, np.zeros(1000, bool), edges)).all()


def test_an_iso_table_only_the_re_run_scored_is_shown():
    # sweep 22A: the recording's paths unscorable (in m under mm), the compensated re-run's scored: Table 5 was
    # dropped with its before column empty
    from calib.report.page import iso_rows

    after = {"P1-P2": {"AT_p": 0.0734, "RT_p": 0.0727, "n": 10}}
    header, rows = iso_rows("path", {}, [("after (measured)", after)])
    assert header == ["path", "AT_p mm before", "AT_p mm after (measured)", "RT_p mm before",
                      "RT_p mm after (measured)"]
    assert rows == [["P1-P2", None, 0.0734, None, 0.0727]]


def test_the_registration_level_claims_no_improvement_and_a_selection_names_the_compliances(tmp_path):
    """sweep 24B: the registration level's summary said '1.00x better' (nothing is calibrated there); a
    selection at the compliance level counted j2.k ... j6.k as 'kinematic parameters'."""
    from calib.measurements import load_set
    from calib.report.page import build, improvement_text
    from calib.virtual_cell import simulate_set
    from calib.workflows.identify import calibrate

    simulate_set("aubo_i5", tmp_path / "s", 30, 10, 4, compliance=True)
    mset = load_set(tmp_path / "s")
    reg = calibrate(mset, level="registration")
    assert improvement_text(reg, 1.0) == "none: nothing is calibrated at the registration level"
    comp = calibrate(mset, level="compliance")
    assert comp.selection is not None
    n = len(comp.selection["kept"]) + len(comp.selection["fixed"])
    assert f"of {n} kinematic and compliance parameters estimated" in build(comp)["report.md"]


def test_a_figure_that_cannot_be_drawn_in_the_command_process_is_one_line_too(out, tmp_path, capsys, monkeypatch):
    """Where the figures are drawn in the command's own process (one CPU, no fork), a figure that fails is the
    same one-line error as from the workers (sweep 25N: matplotlib's exception came up raw there)."""
    import json

    import calib.report.drawing as drawing

    monkeypatch.setattr(drawing, "_forks_in_parallel", lambda: False)
    copy = tmp_path / "cal"
    shutil.copytree(out, copy)
    d = json.loads((copy / "result.json").read_text())
    d["selection"]["path"][1]["cv_se_mm"] = 1e308
    (copy / "result.json").write_text(json.dumps(d))
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "figure 'selection' cannot be drawn" in err, err


def test_the_drawing_worker_runs_below_the_command():
    """The worker imports matplotlib while the command fits: niced, so that a busy machine's CPU goes to the fit
    first (at the same priority the fit's solve_s doubled beside one competing process on 2 cores)."""
    import os

    from calib.report.drawing import NICE, Drawers

    with Drawers(parallel=True) as workers:
        workers.render({"blank": ("empty", ())})  # drawn: the worker is past its start
        worker = os.getpriority(os.PRIO_PROCESS, workers._process.pid)
    assert worker == min(os.getpriority(os.PRIO_PROCESS, 0) + NICE, 19)
