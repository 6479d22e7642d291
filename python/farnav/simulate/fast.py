"""The fast path of :mod:`farnav.simulate.render`: stamps and readout in Rust (``farnav._core``,
crate ``farnav-sim``).

The same model as the numpy reference of ``render.py`` (``Sensor(fast=True)`` switches to it):
the noiseless stamps agree to rounding, the noise is drawn by Rust's generator seeded from the
frame's numpy generator, so frames are reproducible and statistically equal to the reference,
not byte-equal.
"""

from __future__ import annotations

import numpy as np

from .render import defocus_offsets


def draw_sources(signal_dn: np.ndarray, x_start: np.ndarray, y_start: np.ndarray,
                 x_end: np.ndarray, y_end: np.ndarray, total_dn: np.ndarray, sigma_px: float,
                 defocus_radius_px: float = 0.0, max_blur_steps: int = 64) -> np.ndarray:
    """Add the stamps of a batch of sources to ``signal_dn`` (float64, C-contiguous) in place;
    each stamp's peak (n,), DN. See :func:`farnav.simulate.render.render_stamps`."""
    from .. import _core

    def f(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float64).reshape(-1)

    return _core.sim_draw_stamps(signal_dn, f(x_start), f(y_start), f(x_end), f(y_end),
                                 f(total_dn), float(sigma_px),
                                 np.ascontiguousarray(defocus_offsets(defocus_radius_px)),
                                 float(defocus_radius_px), int(max_blur_steps))


def _readout_args(sensor, exposure_s: float, rng: np.random.Generator) -> tuple[tuple, dict]:
    """The readout's arguments after the image: the sensor's parameters for ``exposure_s`` and
    a seed drawn from ``rng``."""
    c = sensor.cfg
    seed = int(rng.integers(0, 2**63 - 1))
    args = (float(c.gain_dn_per_e), float(c.read_noise_dn), float(c.bias_dn),
            float(c.sky_dn_per_s * exposure_s), float(c.dark_dn_per_s * exposure_s),
            float(sensor.saturation), float(c.cosmic_rays_per_frame), float(c.cosmic_ray_dn),
            float(c.cosmic_ray_max_len_px), np.ascontiguousarray(sensor.hot_x, dtype=np.int64),
            np.ascontiguousarray(sensor.hot_y, dtype=np.int64),
            np.ascontiguousarray(sensor.hot_pixel_values(exposure_s), dtype=np.float64), seed)
    return args, {"vignetting": sensor.vignetting_map, "static_bg": sensor.static_bg}


def read_out(sensor, signal_dn: np.ndarray, exposure_s: float,
             rng: np.random.Generator) -> np.ndarray:
    """``sensor.read_out`` in Rust: the 16-bit frame of an expected signal image.

    The Rust generator's seed is drawn from ``rng``, so the frame is a function of the seed.
    """
    from .. import _core

    args, kw = _readout_args(sensor, exposure_s, rng)
    return _core.sim_read_out(np.ascontiguousarray(signal_dn, dtype=np.float64), *args, **kw)


def new_canvas(width: int, height: int):
    """An empty ``farnav._core.SimCanvas``: a frame's expected signal kept from frame to frame,
    drawn by :func:`draw_on_canvas` and read out (and cleared) by :func:`read_out_canvas`;
    the same frames as :func:`draw_sources` into a zeroed image and :func:`read_out` of it."""
    from .. import _core

    return _core.SimCanvas(int(width), int(height))


def draw_on_canvas(canvas, x_start: np.ndarray, y_start: np.ndarray, x_end: np.ndarray,
                   y_end: np.ndarray, total_dn: np.ndarray, sigma_px: float,
                   defocus_radius_px: float = 0.0, max_blur_steps: int = 64) -> np.ndarray:
    """:func:`draw_sources` onto a canvas; each stamp's peak (n,), DN."""

    def f(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float64).reshape(-1)

    return canvas.draw_stamps(f(x_start), f(y_start), f(x_end), f(y_end), f(total_dn),
                              float(sigma_px),
                              np.ascontiguousarray(defocus_offsets(defocus_radius_px)),
                              float(defocus_radius_px), int(max_blur_steps))


def add_patch_on_canvas(canvas, patch: np.ndarray, x0: int, y0: int) -> None:
    """Add ``patch`` (rows, cols), DN, onto ``canvas`` with its top-left pixel at column ``x0``,
    row ``y0``, clipped at the borders; the blocks it reached are read out."""
    canvas.add_patch(np.ascontiguousarray(patch, dtype=np.float64), int(x0), int(y0))


def read_out_canvas(sensor, canvas, exposure_s: float, rng: np.random.Generator) -> np.ndarray:
    """:func:`read_out` of what was drawn on ``canvas``, which is then clear."""
    args, kw = _readout_args(sensor, exposure_s, rng)
    return canvas.read_out(*args, **kw)
