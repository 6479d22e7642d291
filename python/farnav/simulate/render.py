"""Detector rendering: pixel-integrated PSF stamps, noise, hot pixels, cosmic rays, ROI extraction.

Images are float64 arrays in DN with rows = y and columns = x; pixel centres at integers. Each
source is drawn only into a small stamp around it, so the cost per frame is set by the full-frame
noise, not by the number of stars.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.special import erf

from .scenario import RoiConfig, SensorConfig, TargetConfig

_SQRT2 = math.sqrt(2.0)
_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def centred_peak_fraction(sigma_px: float | np.ndarray) -> np.ndarray:
    """Fraction of a pixel-integrated Gaussian's flux in its pixel when centred on it."""
    return erf(0.5 / (_SQRT2 * np.asarray(sigma_px, float))) ** 2


def defocus_offsets(radius_px: float) -> np.ndarray:
    """Sample points (m, 2) filling a pillbox of ``radius_px`` evenly (sunflower pattern), px."""
    if radius_px <= 0:
        return np.zeros((1, 2))
    m = int(min(37, max(7, math.ceil(3.0 * radius_px * radius_px))))
    i = np.arange(m)
    r = radius_px * np.sqrt((i + 0.5) / m)
    a = i * _GOLDEN_ANGLE
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)


@dataclass(frozen=True)
class Stamps:
    """Rendered sources: per-source stamps and where they sit in the image.

    Attributes:
        x0, y0: column and row of each stamp's top-left pixel (n,), int.
        values: stamps (n, size, size), DN.
    """

    x0: np.ndarray
    y0: np.ndarray
    values: np.ndarray

    @property
    def peaks(self) -> np.ndarray:
        """Largest pixel of each stamp (n,), DN."""
        if self.values.shape[0] == 0:
            return np.zeros(0)
        return self.values.reshape(self.values.shape[0], -1).max(axis=1)


def render_stamps(x_start: np.ndarray, y_start: np.ndarray, x_end: np.ndarray, y_end: np.ndarray,
                  total_dn: np.ndarray, sigma_px: float, defocus_radius_px: float = 0.0,
                  max_blur_steps: int = 64) -> Stamps:
    """Pixel-integrated Gaussian PSF stamps of point sources moving in a line during the exposure.

    Each pixel gets the PSF integrated over its area (differences of ``erf`` along x and y), for
    samples spaced at most 0.5 px along the motion and, with defocus, over a pillbox.

    Args:
        x_start, y_start: source positions at the start of the exposure (n,), px.
        x_end, y_end: positions at the end (n,), px.
        total_dn: total signal of each source (n,), DN.
        sigma_px: Gaussian sigma, px (one value for the batch).
        defocus_radius_px: pillbox radius convolved with the Gaussian, px.
        max_blur_steps: cap on the samples along the motion.
    """
    xs = np.asarray(x_start, float)
    ys = np.asarray(y_start, float)
    xe = np.asarray(x_end, float)
    ye = np.asarray(y_end, float)
    flux = np.asarray(total_dn, float)
    n = xs.shape[0]
    if n == 0:
        return Stamps(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 1, 1)))
    length = np.hypot(xe - xs, ye - ys)
    k = int(min(max_blur_steps, max(1, math.ceil(float(length.max()) / 0.5))))
    f = (np.arange(k) + 0.5) / k
    sx = xs[:, None] + f[None, :] * (xe - xs)[:, None]          # (n, k)
    sy = ys[:, None] + f[None, :] * (ye - ys)[:, None]
    off = defocus_offsets(defocus_radius_px)                    # (m, 2)
    sx = (sx[:, :, None] + off[None, None, :, 0]).reshape(n, -1)   # (n, s)
    sy = (sy[:, :, None] + off[None, None, :, 1]).reshape(n, -1)
    half_len = 0.5 * min(float(length.max()), 0.5 * max_blur_steps)
    half = int(math.ceil(4.0 * sigma_px + half_len + defocus_radius_px + 1.0))
    size = 2 * half + 1
    cx = np.rint(0.5 * (xs + xe)).astype(int)
    cy = np.rint(0.5 * (ys + ye)).astype(int)
    x0 = cx - half
    y0 = cy - half
    edges = np.arange(size + 1) - 0.5                          # pixel edges relative to x0
    scale = 1.0 / (_SQRT2 * sigma_px)
    ex = erf((edges[None, None, :] + (x0[:, None] - sx)[:, :, None]) * scale)
    ey = erf((edges[None, None, :] + (y0[:, None] - sy)[:, :, None]) * scale)
    px = 0.5 * np.diff(ex, axis=-1)                             # (n, s, size)
    py = 0.5 * np.diff(ey, axis=-1)
    vals = np.einsum("nsr,nsc->nrc", py, px) * (flux / sx.shape[1])[:, None, None]
    return Stamps(x0, y0, vals)


def add_stamps(image: np.ndarray, stamps: Stamps) -> None:
    """Add stamps into ``image`` (float, rows x cols) in place, clipping at the borders."""
    if stamps.values.shape[0] == 0:
        return
    h, w = image.shape
    n, size, _ = stamps.values.shape
    rr = stamps.y0[:, None, None] + np.arange(size)[None, :, None]
    cc = stamps.x0[:, None, None] + np.arange(size)[None, None, :]
    rr, cc = np.broadcast_arrays(rr, cc)
    ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    flat = (rr[ok] * w + cc[ok])
    image.ravel()[:] += np.bincount(flat, weights=stamps.values[ok], minlength=h * w)


class Sensor:
    """The detector: fixed defects and background maps, then per-frame exposure and readout.

    Args:
        cfg: sensor configuration.
        width, height: image size, px.
        saturation: full-scale value, DN.
        hot_rng: generator for the fixed hot pixels (drawn once for the whole sequence).
        fast: draw and read out in Rust (``farnav._core``) rather than with this module's numpy
            reference; the same distributions, not the same bytes.
    """

    def __init__(self, cfg: SensorConfig, width: int, height: int, saturation: float,
                 hot_rng: np.random.Generator, *, fast: bool = False):
        self.cfg = cfg
        self.fast = bool(fast)
        self.width, self.height = width, height
        self.saturation = float(saturation)
        yy, xx = np.mgrid[0:height, 0:width].astype(float)
        cxm, cym = 0.5 * (width - 1), 0.5 * (height - 1)
        r2 = ((xx - cxm) ** 2 + (yy - cym) ** 2) / (cxm * cxm + cym * cym)
        self.vignetting_map = 1.0 - cfg.vignetting * r2 if cfg.vignetting > 0 else None
        static = np.zeros((height, width))
        if cfg.gradient_dn > 0:
            a = math.radians(cfg.gradient_angle_deg)
            proj = (xx - cxm) * math.cos(a) + (yy - cym) * math.sin(a)
            static += cfg.gradient_dn * (proj - proj.min()) / max(np.ptp(proj), 1e-9)
        if cfg.glow_dn > 0:
            d = np.hypot(xx, yy) / (0.5 * math.hypot(width, height))
            static += cfg.glow_dn * np.exp(-d * d)
        self.static_bg = static if (cfg.gradient_dn > 0 or cfg.glow_dn > 0) else None
        self.hot_x, self.hot_y, self.hot_level = self._draw_hot_pixels(hot_rng)

    def _draw_hot_pixels(self, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        c = self.cfg
        n = c.n_hot_pixels
        x = rng.integers(2, self.width - 3, size=n)
        y = rng.integers(2, self.height - 3, size=n)
        level = rng.uniform(c.hot_min_dn, c.hot_max_dn, size=n)
        pair = rng.random(n) < c.hot_pair_fraction
        xs = list(x)
        ys = list(y)
        lv = list(level)
        for i in np.flatnonzero(pair):
            xs.append(x[i] + 1)  # the neighbour to the right, a little dimmer
            ys.append(y[i])
            lv.append(0.6 * level[i])
        return np.asarray(xs, int), np.asarray(ys, int), np.asarray(lv, float)

    def canvas(self):
        """A zeroed expected-signal image for one frame, to :meth:`draw` on and
        :meth:`read_out`: with the fast renderer its ``SimCanvas`` (kept from frame to frame,
        cleared by the readout), otherwise a numpy array (height, width), DN."""
        if self.fast:
            from .fast import new_canvas

            if getattr(self, "_canvas", None) is None:
                self._canvas = new_canvas(self.width, self.height)
            self._canvas.clear()
            return self._canvas
        return np.zeros((self.height, self.width))

    def draw(self, signal_dn, x_start: np.ndarray, y_start: np.ndarray,
             x_end: np.ndarray, y_end: np.ndarray, total_dn: np.ndarray,
             sigma_px: float) -> np.ndarray:
        """Add the pixel-integrated stamps of a batch of sources to ``signal_dn`` (an array or
        :meth:`canvas`) in place (:func:`render_stamps`, :func:`add_stamps`); returns each
        stamp's peak (n,), DN."""
        if not isinstance(signal_dn, np.ndarray):
            from .fast import draw_on_canvas

            return draw_on_canvas(signal_dn, x_start, y_start, x_end, y_end, total_dn, sigma_px,
                                  self.cfg.defocus_radius_px)
        if self.fast:
            from .fast import draw_sources

            return draw_sources(signal_dn, x_start, y_start, x_end, y_end, total_dn, sigma_px,
                                self.cfg.defocus_radius_px)
        st = render_stamps(x_start, y_start, x_end, y_end, total_dn, sigma_px,
                           self.cfg.defocus_radius_px)
        add_stamps(signal_dn, st)
        return st.peaks

    def add_patch(self, signal_dn, patch: np.ndarray, x0: int, y0: int) -> None:
        """Add ``patch`` (rows, cols), DN, to ``signal_dn`` (an array or :meth:`canvas`) in
        place with its top-left pixel at column ``x0``, row ``y0``, clipped at the borders."""
        if not isinstance(signal_dn, np.ndarray):
            from .fast import add_patch_on_canvas

            add_patch_on_canvas(signal_dn, patch, x0, y0)
            return
        h, w = signal_dn.shape
        ph, pw = patch.shape
        ys, xs = max(0, y0), max(0, x0)
        ye, xe = min(h, y0 + ph), min(w, x0 + pw)
        if ye > ys and xe > xs:
            signal_dn[ys:ye, xs:xe] += patch[ys - y0:ye - y0, xs - x0:xe - x0]

    def hot_pixel_values(self, exposure_s: float) -> np.ndarray:
        """Hot pixel signal for one exposure: a fixed level plus a part growing with time, DN."""
        return self.hot_level + self.cfg.hot_rate_dn_per_s * exposure_s

    def background_rate(self) -> float:
        """Mean diffuse + dark background rate at the image centre, DN/s."""
        return self.cfg.sky_dn_per_s + self.cfg.dark_dn_per_s

    def noise_sigma(self, exposure_s: float) -> float:
        """Noise rms of the flat background at the image centre, DN."""
        bg = self.background_rate() * exposure_s
        return math.sqrt(self.cfg.read_noise_dn**2 + self.cfg.gain_dn_per_e * bg)

    def vignetting_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Optical transmission at pixel positions (1 without vignetting)."""
        if self.cfg.vignetting <= 0:
            return np.ones_like(np.asarray(x, float))
        cxm, cym = 0.5 * (self.width - 1), 0.5 * (self.height - 1)
        r2 = ((np.asarray(x) - cxm) ** 2 + (np.asarray(y) - cym) ** 2) / (cxm * cxm + cym * cym)
        return np.clip(1.0 - self.cfg.vignetting * r2, 0.0, 1.0)

    def read_out(self, signal_dn, exposure_s: float, rng: np.random.Generator) -> np.ndarray:
        """Turn an expected source signal (DN, vignetting applied; an array or a
        :meth:`canvas`) into a 16-bit frame.

        Source photons get exact Poisson noise; the smooth background gets the Gaussian limit of
        its shot noise plus read noise (identical in distribution to far below the read noise).
        Then bias, hot pixels and cosmic rays are added, and the result quantised and clipped at
        full scale.
        """
        if not isinstance(signal_dn, np.ndarray):
            from .fast import read_out_canvas

            return read_out_canvas(self, signal_dn, exposure_s, rng)
        if self.fast:
            from .fast import read_out

            return read_out(self, signal_dn, exposure_s, rng)
        c = self.cfg
        g = c.gain_dn_per_e
        h, w = signal_dn.shape
        img = signal_dn.copy()
        flat = img.ravel()
        nz = np.flatnonzero(flat > 0.0)
        if nz.size:
            flat[nz] = rng.poisson(flat[nz] / g) * g
        sky = c.sky_dn_per_s * exposure_s
        dark = c.dark_dn_per_s * exposure_s
        noise = rng.standard_normal((h, w))
        if self.vignetting_map is None and self.static_bg is None:
            bg = sky + dark
            img += bg + c.bias_dn + noise * math.sqrt(c.read_noise_dn**2 + g * bg)
        else:
            bg = sky * (self.vignetting_map if self.vignetting_map is not None else 1.0) + dark
            if self.static_bg is not None:
                bg = bg + self.static_bg
            img += bg + c.bias_dn + noise * np.sqrt(c.read_noise_dn**2 + g * bg)
        if self.hot_x.size:
            np.add.at(img, (self.hot_y, self.hot_x), self.hot_pixel_values(exposure_s))
        self._add_cosmic_rays(img, rng)
        np.rint(img, out=img)
        np.clip(img, 0.0, self.saturation, out=img)
        return img.astype(np.uint16)

    def _add_cosmic_rays(self, img: np.ndarray, rng: np.random.Generator) -> None:
        c = self.cfg
        if c.cosmic_rays_per_frame <= 0:
            return
        count = int(rng.poisson(c.cosmic_rays_per_frame))
        h, w = img.shape
        for _ in range(count):
            x = rng.uniform(0, w - 1)
            y = rng.uniform(0, h - 1)
            length = rng.uniform(0.0, c.cosmic_ray_max_len_px)
            ang = rng.uniform(0.0, 2.0 * math.pi)
            m = max(1, int(math.ceil(length / 0.5)) + 1)
            t = np.linspace(0.0, length, m)
            xi = np.clip(np.rint(x + t * math.cos(ang)).astype(int), 0, w - 1)
            yi = np.clip(np.rint(y + t * math.sin(ang)).astype(int), 0, h - 1)
            pix = np.unique(yi * w + xi)
            img.ravel()[pix] += c.cosmic_ray_dn * rng.uniform(0.5, 1.5, size=pix.size)


def draw_target(sensor: Sensor, signal_dn: np.ndarray, start: np.ndarray, end: np.ndarray,
                total_dn: float, sigma_px: float, cfg: TargetConfig) -> float:
    """Add the target's image to ``signal_dn`` in place; returns the charge spilled, DN.

    Without ``cfg.overflow_frac`` this is one :meth:`Sensor.draw`. With it, the image is drawn
    into a patch first; whatever lies above full well (``saturation - bias_dn``) is cut off,
    and ``overflow_frac`` of it is spread around the target as a Gaussian of sigma
    ``hypot(sigma_px, cfg.overflow_sigma_px)`` (blooming), smeared along the same motion.

    Args:
        sensor: the detector.
        signal_dn: expected signal image (an array or :meth:`Sensor.canvas`), DN.
        start, end: the target's image position at the exposure's start and end (2,), px.
        total_dn: the target's total signal, DN.
        sigma_px: width of its image, px.
        cfg: target settings.
    """
    start = np.asarray(start, float)
    end = np.asarray(end, float)
    if cfg.overflow_frac <= 0:
        sensor.draw(signal_dn, start[:1], start[1:2], end[:1], end[1:2],
                    np.array([total_dn]), sigma_px)
        return 0.0
    blur = float(np.hypot(*(end - start)))
    half = math.ceil(4.0 * sigma_px + 0.5 * blur + sensor.cfg.defocus_radius_px + 2.0)
    mid = 0.5 * (start + end)
    x0 = int(np.rint(mid[0])) - half
    y0 = int(np.rint(mid[1])) - half
    size = 2 * half + 1
    patch = np.zeros((size, size))
    off = np.array([x0, y0], float)
    s, e = start - off, end - off
    sensor.draw(patch, s[:1], s[1:2], e[:1], e[1:2], np.array([total_dn]), sigma_px)
    well = sensor.saturation - sensor.cfg.bias_dn
    excess = float(np.sum(np.clip(patch - well, 0.0, None)))
    np.minimum(patch, well, out=patch)
    sensor.add_patch(signal_dn, patch, x0, y0)
    spill = cfg.overflow_frac * excess
    if spill > 0:
        sensor.draw(signal_dn, start[:1], start[1:2], end[:1], end[1:2], np.array([spill]),
                    math.hypot(sigma_px, cfg.overflow_sigma_px))
    return spill


def _local_maxima_above(image: np.ndarray, above_thr: np.ndarray) -> np.ndarray:
    """Flat indices, ascending, of the pixels where ``above_thr`` (a threshold's mask) holds and
    that are at least as bright as their eight neighbours: ``image == maximum_filter(image, 3,
    mode="nearest")`` there (at the borders the replicated edge adds no other value), looked up
    for the few pixels above the threshold only instead of filtering the whole frame."""
    above = np.flatnonzero(above_thr.ravel())
    if above.size == 0:
        return above
    w = image.shape[1]
    padded = np.pad(image, 1, mode="edge")
    y, x = np.divmod(above, w)
    v = image.ravel()[above]
    keep = np.ones(above.size, bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy != 1 or dx != 1:
                keep &= padded[y + dy, x + dx] <= v
    return above[keep]


def roi_extract(image: np.ndarray, cfg: RoiConfig, floor_dn: float,
                noise_sigma_dn: float) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """Keep windows around the brightest local maxima and set every other pixel to exactly 0.

    Windows are ``size_px`` wide and start ``size_px // 2`` rows above their maximum (with
    ``cfg.anchor = "top"``: ``cfg.top_margin_px`` rows above the first row of the object, the
    connected pixels above the threshold around the maximum); only the first
    ``min(size_px, max_rows)`` rows are kept, so taller objects lose their bottom rows (VBS).
    A maximum within half a window of a brighter chosen one does not get its own window, nor,
    with ``cfg.per_object``, one connected to a chosen one through pixels above the threshold.
    Of equal maxima (a saturated plateau) the first in row-major order anchors the window.

    Args:
        image: the full frame (uint16).
        cfg: ROI settings.
        floor_dn: background level (bias + sky + dark), DN.
        noise_sigma_dn: background noise, DN.

    Returns:
        The ROI frame (same dtype) and the windows as (x0, y0, x1, y1), half-open.
    """
    h, w = image.shape
    thr = floor_dn + cfg.threshold_sigma * noise_sigma_dn
    above_thr = image > thr
    cand = _local_maxima_above(image, above_thr)
    out = np.zeros_like(image)
    windows: list[tuple[int, int, int, int]] = []
    if cand.size == 0:
        return out, windows
    vals = image.ravel()[cand]
    order = np.lexsort((cand, -vals.astype(np.int64)))  # brightest first, then row-major
    half = cfg.size_px // 2
    chosen: list[tuple[int, int]] = []
    labels = None
    taken: set[int] = set()
    tops: list = []
    if cfg.per_object or cfg.anchor == "top":
        lab_img, _ = ndimage.label(above_thr, structure=np.ones((3, 3), bool))
        if cfg.anchor == "top":
            tops = ndimage.find_objects(lab_img)
        labels = lab_img.ravel()
    rows = min(cfg.size_px, cfg.max_rows)
    for idx in cand[order]:
        y, x = divmod(int(idx), w)
        if any(abs(x - cx) <= half and abs(y - cy) <= half for cx, cy in chosen):
            continue
        lab = int(labels[idx]) if labels is not None else 0
        if cfg.per_object:
            if lab in taken:
                continue
            taken.add(lab)
        chosen.append((x, y))
        top = y - half
        if cfg.anchor == "top":
            top = tops[lab - 1][0].start - cfg.top_margin_px
        x0, y0 = max(0, x - half), max(0, top)
        x1 = min(w, x - half + cfg.size_px)
        y1 = min(h, top + rows)
        out[y0:y1, x0:x1] = image[y0:y1, x0:x1]
        windows.append((x0, y0, x1, y1))
        if len(chosen) >= cfg.n_windows:
            break
    return out, windows
