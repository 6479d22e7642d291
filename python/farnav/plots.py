"""Matplotlib figures of a tracked sequence, after the paper's Figs. 3, 5, 7, 8 and 9.

Pure functions of numpy arrays returning :class:`matplotlib.figure.Figure` objects on the Agg
canvas (no pyplot, no global state), so they are safe in threads and on machines without a
display. Pixel coordinates are (x, y) = (column, row), zero-based; image plots put row 0 on top.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.spatial.transform import Rotation

DPI = 100
CLASS_STYLES: dict[str, dict] = {
    # marker style per cluster class of clusters.csv; open markers keep the pixels visible
    "star": dict(marker="o", s=90, facecolors="none", edgecolors="#3fd13f", linewidths=1.2),
    "target": dict(marker="s", s=140, facecolors="none", edgecolors="#ff3030", linewidths=1.8),
    "hotspot": dict(marker="^", s=90, facecolors="none", edgecolors="#ffa500", linewidths=1.4),
    "unknown": dict(marker="D", s=70, facecolors="none", edgecolors="#40c0ff", linewidths=1.2),
}


def new_figure(width_in: float, height_in: float, dpi: int = DPI) -> Figure:
    """A figure on its own Agg canvas."""
    fig = Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig: Figure) -> bytes:
    """Render a figure to PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    return buf.getvalue()


def time_axis(t_s: np.ndarray) -> tuple[np.ndarray, str]:
    """Elapsed seconds to a readable unit: (values, axis label)."""
    t = np.asarray(t_s, dtype=float)
    span = float(np.nanmax(t) - np.nanmin(t)) if t.size else 0.0
    for limit, scale, unit in ((180.0, 1.0, "s"), (3 * 3600.0, 60.0, "min"),
                               (3 * 86400.0, 3600.0, "h")):
        if span < limit:
            return t / scale, f"time since first frame ({unit})"
    return t / 86400.0, "time since first frame (days)"


def running_mean(values: np.ndarray, window: int = 100) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start); NaNs are skipped."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    s = np.concatenate([[0.0], np.cumsum(np.where(ok, v, 0.0))])
    c = np.concatenate([[0], np.cumsum(ok)])
    i = np.arange(1, v.size + 1)
    lo = np.maximum(i - window, 0)
    n = c[i] - c[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (s[i] - s[lo]) / n, np.nan)


def euler123_deg(q_b_from_a: np.ndarray) -> np.ndarray:
    """Euler 1-2-3 angles (phi, theta, psi) of the frame rotation from A to B, degrees (n, 3).

    Frame B is frame A turned by phi about x, then theta about the new y, then psi about the
    new z (the paper's convention for Fig. 8). With scipy's active meaning of ``q_b_from_a``
    this is ``Rotation.from_quat(q_b_from_a).inv().as_euler('XYZ')``. Rows with NaN stay NaN;
    angles are unwrapped along the rows so a series never jumps by 360 deg.
    """
    q = np.atleast_2d(np.asarray(q_b_from_a, dtype=float))
    out = np.full((q.shape[0], 3), np.nan)
    ok = np.isfinite(q).all(axis=1)
    if ok.any():
        ang = Rotation.from_quat(q[ok]).inv().as_euler("XYZ")
        out[ok] = np.degrees(np.unwrap(ang, axis=0))
    return out


def display_stretch(image: np.ndarray) -> np.ndarray:
    """Robust asinh stretch of a frame to [0, 1] for display.

    Background and scale come from percentiles of the non-zero pixels, because on-board
    region-of-interest products are exactly 0 outside their windows.
    """
    img = np.asarray(image, dtype=np.float32)
    vals = img[img != 0]
    if vals.size < 16:
        vals = img.ravel()
    lo, hi = np.percentile(vals, [50.0, 99.9]) if vals.size else (0.0, 1.0)
    scale = max(float(hi - lo), 1e-6)
    x = np.clip((img - lo) / scale, 0.0, None)
    return np.clip(np.arcsinh(10.0 * x) / math.asinh(10.0), 0.0, 1.0)


def target_track(t_s: np.ndarray, target_px: np.ndarray, found: np.ndarray, *,
                 width: int, height: int, false_target: np.ndarray | None = None,
                 truth_px: np.ndarray | None = None,
                 truth_visible: np.ndarray | None = None) -> Figure:
    """Fig. 3: measured target position in the image over time.

    Args:
        t_s: seconds since the first frame (n,).
        target_px: reported target (n, 2), pixels.
        found: frames with a reported target (n,).
        width, height: image size, pixels.
        false_target: reported frames that are not hits (n,), when truth is known.
        truth_px, truth_visible: true position (n, 2) and visibility (n,), optional.
    """
    fig = new_figure(7.5, 5.4)
    ax = fig.add_subplot()
    tv, tlabel = time_axis(t_s)
    if truth_px is not None:
        tp = np.array(truth_px, dtype=float)
        if truth_visible is not None:
            tp[~np.asarray(truth_visible, bool)] = np.nan
        ax.plot(tp[:, 0], tp[:, 1], "-", color="0.35", lw=1.0, alpha=0.8, label="truth", zorder=1)
    good = np.asarray(found, bool).copy()
    if false_target is not None:
        good &= ~np.asarray(false_target, bool)
    sc = ax.scatter(target_px[good, 0], target_px[good, 1], c=tv[good], s=6, cmap="viridis",
                    vmin=np.nanmin(tv), vmax=max(np.nanmax(tv), np.nanmin(tv) + 1e-9),
                    label="measured" if false_target is None else "measured (hit)", zorder=2)
    fig.colorbar(sc, ax=ax, label=tlabel)
    if false_target is not None:
        ft = np.asarray(false_target, bool)
        ax.scatter(target_px[ft, 0], target_px[ft, 1], marker="x", s=28, color="#d62728",
                   lw=1.2, label=f"false target ({int(ft.sum())})", zorder=3)
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (column), px")
    ax.set_ylabel("y (row), px")
    ax.set_title("Target position in the image")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return fig


def angle_errors(t_s: np.ndarray, err_x_rad: np.ndarray, err_y_rad: np.ndarray, *,
                 pixel_x_rad: float, pixel_y_rad: float) -> Figure:
    """Fig. 5: x (RA) and y (Dec) angle errors in the camera frame over time, deg and px.

    Args:
        t_s: seconds since the first frame (n,).
        err_x_rad, err_y_rad: errors (n,), rad; NaN where not a hit.
        pixel_x_rad, pixel_y_rad: one pixel, ``atan(1/fx)``, ``atan(1/fy)``, rad.
    """
    fig = new_figure(8.0, 5.4)
    axes = fig.subplots(2, 1, sharex=True)
    tv, tlabel = time_axis(t_s)
    for ax, err, px, name in ((axes[0], err_x_rad, pixel_x_rad, "x (RA)"),
                              (axes[1], err_y_rad, pixel_y_rad, "y (Dec)")):
        deg = np.degrees(err)
        px_deg = math.degrees(px)
        ok = np.isfinite(deg)
        ax.plot(tv[ok], deg[ok], ".", ms=2.5, color="#1f77b4", label=f"{name} error")
        for s in (-1, 1):
            ax.axhline(s * px_deg, color="#d62728", ls="--", lw=1.0,
                       label="±1 px" if s > 0 else None)
        ax.axhline(0.0, color="0.5", lw=0.6)
        lim = max(2.5 * px_deg, float(np.nanpercentile(np.abs(deg[ok]), 99.5)) * 1.1
                  if ok.any() else 0.0)
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"{name} error, deg")
        sec = ax.secondary_yaxis("right", functions=(lambda d, p=px_deg: d / p,
                                                     lambda v, p=px_deg: v * p))
        sec.set_ylabel("px")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel(tlabel)
    axes[0].set_title("Angle error of the target line of sight in the camera frame (hits)")
    return fig


def star_counts(t_s: np.ndarray, n_stars: np.ndarray, *, window: int = 100,
                n_stars_visible: np.ndarray | None = None) -> Figure:
    """Fig. 7: stars identified per image and their running mean over ``window`` images."""
    fig = new_figure(8.0, 3.8)
    ax = fig.add_subplot()
    tv, tlabel = time_axis(t_s)
    if n_stars_visible is not None:
        ax.plot(tv, n_stars_visible, "-", color="0.55", lw=0.9, label="visible (truth)")
    ax.plot(tv, n_stars, ".", ms=2.5, color="#d62728", label="detected stars per image")
    ax.plot(tv, running_mean(n_stars, window), "-", color="#1f4fb4", lw=1.6,
            label=f"mean of {window} images")
    ax.set_xlabel(tlabel)
    ax.set_ylabel("number of stars")
    ax.set_ylim(bottom=0)
    ax.set_title("Stars detected per image")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return fig


def euler_series(t_s: np.ndarray, series: Mapping[str, np.ndarray], *, title: str,
                 styles: Mapping[str, dict] | None = None,
                 error_arcsec: Mapping[str, np.ndarray] | None = None,
                 unit: str = "deg") -> Figure:
    """Figs. 8 and 9: Euler 1-2-3 angles of quaternion series over time.

    Args:
        t_s: seconds since the first frame (n,).
        series: label -> quaternions (n, 4) or (4,) for a constant, passed to
            :func:`euler123_deg`.
        title: figure title.
        styles: label -> matplotlib line keywords.
        error_arcsec: label -> angle error (n,), arcsec, drawn in an extra bottom panel.
        unit: ``"deg"`` or ``"arcsec"`` for the angle panels.
    """
    scale = {"deg": 1.0, "arcsec": 3600.0}[unit]
    n_panels = 3 + (1 if error_arcsec else 0)
    fig = new_figure(8.0, 1.9 * n_panels + 0.6)
    axes = fig.subplots(n_panels, 1, sharex=True)
    tv, tlabel = time_axis(t_s)
    styles = styles or {}
    for label, q in series.items():
        q = np.asarray(q, dtype=float)
        ang = euler123_deg(q if q.ndim == 2 else np.broadcast_to(q, (tv.size, 4)).copy())
        kw = dict(lw=1.2)
        kw.update(styles.get(label, {}))
        for k in range(3):
            axes[k].plot(tv, ang[:, k] * scale, label=label, **kw)
    for k, name in enumerate(("phi (1: x)", "theta (2: y)", "psi (3: z)")):
        axes[k].set_ylabel(f"{name}, {unit}", fontsize=9)
        axes[k].grid(alpha=0.3)
        axes[k].ticklabel_format(axis="y", useOffset=False)
    axes[0].legend(loc="upper right", fontsize=8)
    if error_arcsec:
        ax = axes[3]
        for label, e in error_arcsec.items():
            ax.plot(tv, e, lw=1.2, label=label, **styles.get(label + " error", {}))
        ax.set_ylabel("error, arcsec", fontsize=9)
        ax.set_ylim(bottom=0.0)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel(tlabel)
    axes[0].set_title(title)
    return fig


def annotated_frame(image: np.ndarray, *, clusters: Mapping[str, np.ndarray] | None = None,
                    reported_px: Sequence[float] | None = None,
                    truth_px: Sequence[float] | None = None, title: str = "") -> Figure:
    """One frame with its clusters marked by class, the reported target and the truth.

    Args:
        image: 2-D frame.
        clusters: class (star / target / hotspot / unknown) -> positions (k, 2), pixels.
        reported_px: the reported target (x, y), pixels, or None.
        truth_px: the true target (x, y), pixels, or None.
        title: axes title.
    """
    h, w = image.shape
    width_in = 8.0
    fig = new_figure(width_in, min(max(width_in * h / w * 0.92 + 0.8, 2.5), 9.0))
    ax = fig.add_subplot()
    ax.imshow(display_stretch(image), cmap="gray", origin="upper", interpolation="nearest",
              extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    for cls, pts in (clusters or {}).items():
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        if pts.size:
            ax.scatter(pts[:, 0], pts[:, 1], label=f"{cls} ({len(pts)})",
                       **CLASS_STYLES.get(cls, CLASS_STYLES["unknown"]))
    if reported_px is not None:
        ax.scatter([reported_px[0]], [reported_px[1]], marker="+", s=260, color="#ff40ff",
                   lw=1.6, label="reported target")
    if truth_px is not None:
        ax.scatter([truth_px[0]], [truth_px[1]], marker="x", s=160, color="#ffff40", lw=1.4,
                   label="true target")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xlabel("x (column), px")
    ax.set_ylabel("y (row), px")
    ax.set_title(title, fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.7)
    return fig


def navigation_errors(t_s: np.ndarray, err_rtn_m: np.ndarray, sigma_rtn_m: np.ndarray,
                      range_err_pct: np.ndarray, *, maneuver_t_s: np.ndarray | None = None,
                      eclipse: np.ndarray | None = None) -> Figure:
    """Fig. 10: relative navigation errors R, T, N (m) with their 3-sigma bounds and the range
    error (%) over time; maneuvers as vertical lines, eclipses shaded.

    Args:
        t_s: seconds since the first row (n,).
        err_rtn_m: estimate minus truth, RTN (n, 3), NaN without an estimate.
        sigma_rtn_m: 1-sigma per axis (n, 3).
        range_err_pct: signed range error in percent of the true range (n,).
        maneuver_t_s: maneuver times, seconds since the first row.
        eclipse: rows in eclipse (n,).
    """
    t, tlabel = time_axis(t_s)
    scale = (t[-1] / t_s[-1]) if len(t) > 1 and t_s[-1] else 1.0
    fig = new_figure(8.0, 8.0)
    axes = fig.subplots(4, 1, sharex=True)
    names = ("R", "T", "N")
    for k, ax in enumerate(axes[:3]):
        ax.plot(t, err_rtn_m[:, k], color="tab:blue", lw=0.8, label="error")
        ax.plot(t, 3 * sigma_rtn_m[:, k], color="tab:red", lw=0.8, ls="--", label="±3 sigma")
        ax.plot(t, -3 * sigma_rtn_m[:, k], color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel(f"{names[k]} error (m)")
        lim = np.nanpercentile(np.abs(np.r_[err_rtn_m[:, k], 3 * sigma_rtn_m[:, k]]), 98) \
            if np.isfinite(err_rtn_m[:, k]).any() else 1.0
        ax.set_ylim(-1.3 * lim, 1.3 * lim)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[3].plot(t, range_err_pct, color="tab:green", lw=0.8)
    axes[3].axhline(0.0, color="k", lw=0.5)
    axes[3].set_ylabel("range error (%)")
    if np.isfinite(range_err_pct).any():
        lim = np.nanpercentile(np.abs(range_err_pct), 98)
        axes[3].set_ylim(-1.3 * lim, 1.3 * lim)
    axes[3].set_xlabel(tlabel)
    for ax in axes:
        if maneuver_t_s is not None:
            for tm in np.asarray(maneuver_t_s, float) * scale:
                ax.axvline(tm, color="tab:purple", lw=0.8, alpha=0.7)
        if eclipse is not None and np.any(eclipse):
            ax.fill_between(t, 0, 1, where=np.asarray(eclipse, bool), color="0.85",
                            transform=ax.get_xaxis_transform(), step="mid", lw=0)
        ax.grid(alpha=0.3)
    return fig
