"""Report figures, each returned as PNG bytes; errors shown in mm. Matplotlib's object-oriented API
(:class:`matplotlib.figure.Figure`): no pyplot, no global backend, nothing left open."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.figure import Figure

from calib.result import RowErrors

BEFORE, AFTER, OUTLIER = "#c0504d", "#1f77b4", "#ff7f0e"


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def _mm(res: RowErrors):
    """(before, after, base) of the rows in mm."""
    return res.before * 1e3, res.after * 1e3, res.base * 1e3


def per_pose_errors(res: RowErrors, title: str) -> bytes:
    """Bars of the largest target error per pose, before and after; outlier poses marked and labelled."""
    poses = list(dict.fromkeys(res.pose))
    before, after, _ = _mm(res)
    nb = np.linalg.norm(before, axis=1)
    na = np.linalg.norm(after, axis=1)
    b = np.array([nb[res.pose == p].max() for p in poses])
    a = np.array([na[res.pose == p].max() for p in poses])
    out = np.array([res.outlier[res.pose == p].any() for p in poses])
    x = np.arange(len(poses))
    fig = Figure(figsize=(10, 3.2))
    ax = fig.subplots()
    ax.bar(x - 0.2, b, 0.4, color=BEFORE, label="before (registration only)")
    ax.bar(x + 0.2, a, 0.4, color=AFTER, label="after")
    for k in np.flatnonzero(out):
        ax.bar(x[k] + 0.2, a[k], 0.4, color=OUTLIER)
        ax.annotate(f"outlier {poses[k]}", (x[k], max(a[k], b[k])), rotation=90, fontsize=7, va="bottom", ha="center")
    ax.set_yscale("log")
    ax.set_xlabel("pose (measurement order)")
    ax.set_ylabel("largest target error, mm")
    ax.set_title(title)
    step = max(1, len(poses) // 25)
    ax.set_xticks(x[::step], [poses[k] for k in x[::step]], rotation=90, fontsize=7)
    ax.legend(fontsize=8)
    return _png(fig)


def histograms(res: RowErrors, title: str) -> bytes:
    """Histograms of the error norms before and after (outliers excluded from 'after')."""
    before, after, _ = _mm(res)
    nb = np.linalg.norm(before, axis=1)
    na = np.linalg.norm(after[~res.outlier], axis=1)
    fig = Figure(figsize=(9, 3))
    axes = fig.subplots(1, 2)
    for ax, v, c, lab in ((axes[0], nb, BEFORE, "before"), (axes[1], na, AFTER, "after")):
        ax.hist(v, bins=30, color=c)
        ax.set_xlabel(f"{lab}: position error, mm")
        ax.set_ylabel("rows")
        ax.axvline(np.sqrt(np.mean(v ** 2)), color="k", lw=1, ls="--", label=f"RMS {np.sqrt(np.mean(v ** 2)):.3f}")
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return _png(fig)


def error_vectors_3d(res: RowErrors, title: str) -> bytes:
    """After-calibration error vectors at the measured positions (base frame), scaled for visibility."""
    fig = Figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    keep = ~res.outlier
    _, after, base = _mm(res)
    p, e = base[keep], after[keep]
    scale = 0.1 * np.ptp(p, axis=0).max() / max(np.linalg.norm(e, axis=1).max(), 1e-12)
    ax.quiver(p[:, 0], p[:, 1], p[:, 2], e[:, 0] * scale, e[:, 1] * scale, e[:, 2] * scale, color=AFTER, lw=0.8)
    if res.outlier.any():
        q = base[res.outlier]
        ax.scatter(q[:, 0], q[:, 1], q[:, 2], color=OUTLIER, s=30, label="outliers")
        ax.legend(fontsize=8)
    ax.set_xlabel("x, mm")
    ax.set_ylabel("y, mm")
    ax.set_zlabel("z, mm")
    ax.set_title(f"{title}\n(arrows x{scale:.0f})", fontsize=10)
    return _png(fig)


def error_vs_distance(res: RowErrors, title: str) -> bytes:
    """Error norms against the distance of the target from the base origin."""
    before, after, base = _mm(res)
    r = np.linalg.norm(base, axis=1)
    fig = Figure(figsize=(6, 3.2))
    ax = fig.subplots()
    ax.scatter(r, np.linalg.norm(before, axis=1), s=8, color=BEFORE, label="before")
    keep = ~res.outlier
    ax.scatter(r[keep], np.linalg.norm(after[keep], axis=1), s=8, color=AFTER, label="after")
    if res.outlier.any():
        ax.scatter(r[~keep], np.linalg.norm(after[~keep], axis=1), s=20, color=OUTLIER, label="outliers")
    ax.set_yscale("log")
    ax.set_xlabel("distance from the base origin, mm")
    ax.set_ylabel("position error, mm")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _png(fig)


def correlation_heatmap(names: list[str], matrix) -> bytes:
    """Correlation matrix of the estimates as a heat map (-1 .. 1)."""
    C = np.asarray(matrix, float)
    n = len(names)
    size = min(12, 3 + 0.22 * n)
    fig = Figure(figsize=(size, size))
    ax = fig.subplots()
    im = ax.imshow(C, cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(n), names, rotation=90, fontsize=6)
    ax.set_yticks(range(n), names, fontsize=6)
    fig.colorbar(im, ax=ax, shrink=0.7, label="correlation")
    ax.set_title("correlation of the estimates")
    return _png(fig)
