"""Radiometric visibility analysis (the paper's outlook): will the camera see the target and
enough stars along a trajectory, before any image is rendered?

Per time step of a scenario, from the simulator's own geometry and photometry (range, phase
angle, Earth shadow, the shutter control's exposure, the camera, the detector noise):

* the target's expected peak-pixel signal-to-noise ratio: its flux (Lambert sphere,
  ``SequenceSimulator.target_rate_dn_s``) times the exposure times the fraction of a
  pixel-integrated Gaussian (the PSF widened by the target's disc) in its peak pixel, over the
  noise of that pixel (read noise, background and the source's own shot noise);
* the same for every catalog star in the field down to the star identification's magnitude
  limit, the peak fraction lowered by the star's smear along its image motion;
* the verdict: the target is detectable when it is lit, in the field and its peak SNR reaches the
  detection's high threshold ``detect.k_high``; an attitude from stars is possible when at least
  ``attitude.n_min`` catalog stars are detectable.

``farnav visibility SCENARIO OUT`` writes ``OUT/visibility.csv`` and ``OUT/visibility.png``.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import erf

from .config import PipelineConfig
from .simulate.engine import SequenceSimulator, World
from .simulate.render import centred_peak_fraction
from .simulate.scenario import Scenario
from .spec import atomic_write, format_float

COLUMNS = ("day", "frame", "time_utc", "range_m", "phase_angle_deg", "eclipse", "exposure_s",
           "target_mag", "target_in_field", "target_peak_snr", "target_detectable",
           "n_stars_in_field", "n_stars_detectable", "brightest_star_snr", "attitude_possible")
_SQRT2 = math.sqrt(2.0)


def streak_peak_fraction(sigma_px: float | np.ndarray, length_px: float | np.ndarray,
                         n: int = 16) -> np.ndarray:
    """Largest fraction of a source's flux in one pixel when it is smeared along a line of
    ``length_px`` during the exposure (pixel-integrated Gaussian PSF of ``sigma_px``), for a
    source centred on a pixel (the motion along x without loss of generality)."""
    s = np.asarray(sigma_px, float)[..., None]
    length = np.asarray(length_px, float)[..., None]
    u = ((np.arange(n) + 0.5) / n - 0.5) * length      # positions along the streak
    fx = 0.5 * (erf((0.5 - u) / (_SQRT2 * s)) - erf((-0.5 - u) / (_SQRT2 * s)))
    fy = erf(0.5 / (_SQRT2 * s))
    return (fx.mean(axis=-1) * fy[..., 0])


def peak_snr(total_dn: np.ndarray, peak_fraction: np.ndarray, background_dn: float,
             read_noise_dn: float, gain_dn_per_e: float) -> np.ndarray:
    """Peak-pixel SNR: peak signal over the rms of read noise, background and signal shot noise."""
    peak = np.asarray(total_dn, float) * peak_fraction
    noise = np.sqrt(read_noise_dn**2 + gain_dn_per_e * (background_dn + np.maximum(peak, 0.0)))
    return peak / noise


@dataclass
class Visibility:
    """Per time step expectations (arrays of one length; see :data:`COLUMNS`).

    Attributes:
        rows: the CSV rows as dicts of Python values.
        csv_path, png_path: files written, or None.
    """

    rows: list[dict]
    csv_path: Path | None = None
    png_path: Path | None = None

    def column(self, name: str) -> np.ndarray:
        """One column as an array."""
        return np.array([r[name] for r in self.rows])

    def format(self) -> str:
        """A short summary."""
        n = len(self.rows)
        t = int(self.column("target_detectable").sum())
        a = int(self.column("attitude_possible").sum())
        lines = [f"{n} time steps: target detectable in {t} ({100.0 * t / max(n, 1):.1f} %), "
                 f"attitude from stars possible in {a} ({100.0 * a / max(n, 1):.1f} %)"]
        if self.csv_path is not None:
            lines.append(f"  table {self.csv_path}")
        if self.png_path is not None:
            lines.append(f"  plot  {self.png_path}")
        return "\n".join(lines)


def day_visibility(sim: SequenceSimulator, config: PipelineConfig) -> list[dict]:
    """The expectations of every frame of one simulated sequence (no pixels rendered)."""
    w, sc, cam, g = sim.w, sim.sc, sim.w.camera, sim.geom
    se = sc.sensor
    k_high = config.detect.k_high
    n_min = config.attitude.n_min
    mag_limit = min(config.starid.mag_limit, sc.stars.mag_limit)
    rows = []
    for k in range(sim.n_frames):
        e = float(sim.exposure_s[k])
        bg = w.sensor.background_rate() * e
        lit_in_field = bool(sim.target_visible[k])
        snr_t = 0.0
        if sim.target_lit[k] and np.isfinite(sim.target_mag[k]):
            blur = (float(np.hypot(*(sim.target_px1[k] - sim.target_px0[k])))
                    if np.isfinite(sim.target_px0[k]).all() and np.isfinite(sim.target_px1[k]).all()
                    else 0.0)
            frac = (streak_peak_fraction(sim.target_sigma_px[k], blur) if blur > 0
                    else centred_peak_fraction(sim.target_sigma_px[k]))
            snr_t = float(peak_snr(sim.target_rate_dn_s[k] * e, frac, bg, se.read_noise_dn,
                                   se.gain_dn_per_e))
        n_field = n_det = 0
        best = 0.0
        if w.stars is not None and len(w.stars):
            from scipy.spatial.transform import Rotation

            rc = Rotation.from_quat(sim.cam_quat[k])
            bore = rc.inv().apply([0.0, 0.0, 1.0])
            near = np.flatnonzero((w.star_los @ bore > w.cos_fov) & (w.stars.mag <= mag_limit))
            if near.size:
                p_app = w.apparent(w.star_los[near], g, k)
                pm = cam.project(rc.apply(p_app))
                pa = cam.project(Rotation.from_quat(sim.cam_quat0[k]).apply(p_app))
                pb = cam.project(Rotation.from_quat(sim.cam_quat1[k]).apply(p_app))
                ok = np.isfinite(pm).all(1) & cam.in_image(np.nan_to_num(pm, nan=-1e9))
                near, pm, pa, pb = near[ok], pm[ok], pa[ok], pb[ok]
                n_field = int(near.size)
                if n_field:
                    flux = (sc.stars.flux_mag0_dn_per_s * 10.0 ** (-0.4 * w.stars.mag[near]) * e
                            * w.sensor.vignetting_at(pm[:, 0], pm[:, 1]))
                    blur = np.hypot(*(pb - pa).T) if se.motion_blur else np.zeros(n_field)
                    frac = streak_peak_fraction(np.full(n_field, se.psf_sigma_px), blur)
                    snr = peak_snr(flux, frac, bg, se.read_noise_dn, se.gain_dn_per_e)
                    n_det = int(np.sum(snr >= k_high))
                    best = float(snr.max())
        rows.append({
            "day": sim.name or "", "frame": k, "time_utc": sim.frame_time_utc(k),
            "range_m": float(g.range_m[k]),
            "phase_angle_deg": math.degrees(float(sim.phase_rad[k])),
            "eclipse": bool(sim.eclipse[k]), "exposure_s": e,
            "target_mag": float(sim.target_mag[k]), "target_in_field": lit_in_field,
            "target_peak_snr": snr_t,
            "target_detectable": bool(lit_in_field and snr_t >= k_high),
            "n_stars_in_field": n_field, "n_stars_detectable": n_det,
            "brightest_star_snr": best, "attitude_possible": bool(n_det >= n_min),
        })
    return rows


def analyse_visibility(scenario: Scenario, out_dir: str | Path | None = None, *,
                       config: PipelineConfig | None = None,
                       progress: bool = True) -> Visibility:
    """Expected target and star visibility over every time step of ``scenario``.

    Args:
        scenario: the scenario (every day of a campaign scenario).
        out_dir: write ``visibility.csv`` and ``visibility.png`` here; None writes nothing.
        config: the pipeline whose thresholds decide (``detect.k_high``,
            ``starid.mag_limit``, ``attitude.n_min``); default robust.
        progress: progress bar over the days on stderr.
    """
    from tqdm import tqdm

    config = config or PipelineConfig.robust()
    world = World(scenario)
    rows: list[dict] = []
    for day in tqdm(range(len(world.days)), desc="visibility", unit="day",
                    disable=not progress or len(world.days) < 2):
        rows += day_visibility(SequenceSimulator(world, day), config)
    vis = Visibility(rows)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        vis.csv_path = out / "visibility.csv"
        with atomic_write(vis.csv_path) as fh:
            wr = csv.writer(fh, lineterminator="\n")
            wr.writerow(COLUMNS)
            for r in rows:
                wr.writerow([_cell(r[c]) for c in COLUMNS])
        vis.png_path = out / "visibility.png"
        _plot(vis, vis.png_path, config)
    return vis


def _cell(v: object) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return format_float(v) if math.isfinite(v) else ""
    return str(v)


def _plot(vis: Visibility, path: Path, config: PipelineConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(vis.rows))
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ax = axes[0]
    ax.semilogy(x, np.maximum(vis.column("target_peak_snr"), 1e-2), label="target")
    ax.semilogy(x, np.maximum(vis.column("brightest_star_snr"), 1e-2), label="brightest star",
                alpha=0.7)
    ax.axhline(config.detect.k_high, color="k", ls="--", lw=0.8, label="detection k_high")
    ax.set_ylabel("peak SNR")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(x, vis.column("n_stars_detectable"), label="detectable stars")
    ax.plot(x, vis.column("n_stars_in_field"), label="catalog stars in the field", alpha=0.6)
    ax.axhline(config.attitude.n_min, color="k", ls="--", lw=0.8, label="attitude n_min")
    ax.set_ylabel("stars")
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.step(x, vis.column("target_detectable").astype(int) + 2.2, where="mid",
            label="target detectable")
    ax.step(x, vis.column("attitude_possible").astype(int), where="mid",
            label="attitude from stars possible")
    ax.set_yticks([0, 1, 2.2, 3.2], ["no", "yes", "no", "yes"])
    ax.set_xlabel("frame")
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
