"""The detection job and its peers: the same clusters found by scipy, OpenCV and SEP.

Every implementation returns the same dict of 1-D arrays: x, y (intensity-weighted centre over
the cluster's pixels with the background B subtracted, eq. 1), weighted_size (sum of I - B in
intensity units, eq. 2), n_pixels. A cluster is an 8-connected set of pixels > t_low holding at
least one pixel > t_high (the paper's hysteresis). Thresholds and B are raw pixel values. Also
the memory-pass floor L (:func:`count_above`) and the centroid agreement on isolated clusters
that shows the peers do farnav's job.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .cases import _import_core

# Detection thresholds of the comparison, background sigmas: the core's auto defaults.
K_LOW, K_HIGH = 3.0, 6.0
_EIGHT = np.ones((3, 3), dtype=bool)


def _single_thread_peers() -> None:
    import cv2

    cv2.setNumThreads(1)


@dataclass(frozen=True)
class Thresholds:
    """Raw-value thresholds and background of the comparison.

    Attributes:
        t_low: low threshold I1 * saturation, raw pixel value (half-integer: no ties).
        t_high: high threshold I2 * saturation, raw pixel value.
        background: background level B subtracted before centroiding, raw pixel value.
        saturation: full scale, raw pixel value.
    """

    t_low: float
    t_high: float
    background: float
    saturation: float

    def core_detect_config(self) -> dict:
        """The ``detect`` table that makes ``farnav._core.detect`` do this same job."""
        return {"threshold": "fixed", "i1": self.t_low / self.saturation,
                "i2": self.t_high / self.saturation, "background": "global",
                "subtract_background": True, "min_pixels": 1}


def thresholds_for(frame: np.ndarray, saturation: float) -> Thresholds:
    """Global background (median) and noise (MAD) of a frame, thresholds at K_LOW, K_HIGH sigma.

    Thresholds are put on half-integers so that ``value > t`` cannot tie for integer frames
    whichever way an implementation scales it.
    """
    sample = frame[::4, ::4].astype(np.float64).ravel()
    sample = sample[sample != 0]
    b = float(np.median(sample))
    sigma = max(1.4826 * float(np.median(np.abs(sample - b))), 1.0)
    return Thresholds(math.floor(b + K_LOW * sigma) + 0.5, math.floor(b + K_HIGH * sigma) + 0.5,
                      b, float(saturation))


def native_threshold(frame: np.ndarray, t: float):
    """``t`` as a scalar of ``frame``'s dtype, giving ``frame > result`` the same mask as ``frame > t``.

    With a Python float, NumPy compares an integer frame in float64 and converts every pixel
    first. For integer frames ``v > t`` is ``v > floor(t)`` (clipped to the dtype's range); for
    float frames the threshold is rounded to the dtype (exact for the half-integer thresholds of
    :func:`thresholds_for` below 2**23).
    """
    dt = frame.dtype
    if np.issubdtype(dt, np.integer):
        info = np.iinfo(dt)
        return dt.type(min(max(math.floor(t), info.min), info.max)) if t >= info.min else None
    return dt.type(t)


def count_above(frame: np.ndarray, t: float) -> int:
    """Pixels of ``frame`` above ``t``: the memory-pass floor L, one compare a pixel."""
    k = native_threshold(frame, t)
    return int(frame.size) if k is None else int(np.count_nonzero(frame > k))


def _above(frame: np.ndarray, t: float) -> np.ndarray:
    k = native_threshold(frame, t)
    return np.ones(frame.shape, dtype=bool) if k is None else frame > k


def _moments(frame: np.ndarray, labels: np.ndarray, n_labels: int, th: Thresholds) -> dict:
    """Hysteresis by label maximum and bincount moments over a label image (0 = background)."""
    flat_lab = labels.ravel()
    flat_img = frame.ravel()
    # A label whose maximum exceeds t_high is exactly a label owning a pixel above t_high.
    keep = np.zeros(n_labels + 1, dtype=bool)
    keep[flat_lab[np.flatnonzero(_above(flat_img, th.t_high))]] = True
    keep[0] = False
    idx = np.flatnonzero(flat_lab)
    lab = flat_lab[idx]
    w = flat_img[idx].astype(np.float64) - th.background
    ys, xs = np.divmod(idx, frame.shape[1])
    m = n_labels + 1
    s = np.bincount(lab, weights=w, minlength=m)
    sx = np.bincount(lab, weights=w * xs, minlength=m)
    sy = np.bincount(lab, weights=w * ys, minlength=m)
    npx = np.bincount(lab, minlength=m)
    s, sx, sy, npx = s[keep], sx[keep], sy[keep], npx[keep]
    return {"x": sx / s, "y": sy / s, "weighted_size": s / th.saturation, "n_pixels": npx}


def detect_scipy(frame: np.ndarray, th: Thresholds) -> dict:
    """Peer P1: ``scipy.ndimage.label`` (8-connected), hysteresis by label max, bincount moments."""
    from scipy import ndimage

    labels, n = ndimage.label(_above(frame, th.t_low), structure=_EIGHT)
    return _moments(frame, labels, n, th)


def detect_opencv(frame: np.ndarray, th: Thresholds) -> dict:
    """Peer P2: OpenCV ``connectedComponentsWithStats`` (8-connected) and the same moments."""
    import cv2

    mask = _above(frame, th.t_low).view(np.uint8)
    n, labels, _stats, _centroids = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                                     ltype=cv2.CV_32S)
    return _moments(frame, labels, n - 1, th)


def sep_input(frame: np.ndarray, th: Thresholds) -> np.ndarray:
    """The background-subtracted float32 image SEP is given (prepared outside the timing)."""
    return frame.astype(np.float32) - np.float32(th.background)


def detect_sep(data_sub: np.ndarray, th: Thresholds) -> dict:
    """Peer P3: ``sep.extract`` at t_low on the background-subtracted image, kept if peak > t_high.

    No filter kernel, no deblending, no cleaning, ``minarea=1``: SEP then labels the pixels above
    the threshold (8-connected) and returns their barycentre and isophotal flux, the same job.
    """
    import sep

    obj = sep.extract(data_sub, th.t_low - th.background, minarea=1, filter_kernel=None,
                      deblend_cont=1.0, clean=False)
    keep = obj["peak"] > th.t_high - th.background
    o = obj[keep]
    return {"x": o["x"], "y": o["y"], "weighted_size": o["flux"] / th.saturation,
            "n_pixels": o["npix"]}


def detect_farnav(frame: np.ndarray, th: Thresholds, core=None,
                  capacities: dict | None = None) -> dict:
    """farnav's detection (``_core.detect``) with the same fixed thresholds."""
    core = core or _import_core()
    clusters, _stats = core.detect(frame, th.saturation, th.core_detect_config(), capacities)
    return {k: np.asarray(clusters[k]) for k in ("x", "y", "weighted_size", "n_pixels")}


def isolated(det: dict, width: int, height: int, min_sep_px: float = 12.0,
             border_px: float = 6.0, min_pixels: int = 3) -> np.ndarray:
    """Indices of clusters with no other cluster within ``min_sep_px`` and off the border."""
    x, y = np.asarray(det["x"]), np.asarray(det["y"])
    if x.size == 0:
        return np.zeros(0, dtype=int)
    d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
    np.fill_diagonal(d2, np.inf)
    ok = ((d2.min(axis=1) > min_sep_px ** 2) if x.size > 1 else np.ones(1, bool))
    ok &= (x > border_px) & (x < width - 1 - border_px)
    ok &= (y > border_px) & (y < height - 1 - border_px)
    ok &= np.asarray(det["n_pixels"]) >= min_pixels
    return np.flatnonzero(ok)


def centroid_agreement(reference: dict, other: dict, width: int,
                       height: int) -> tuple[float, int, int]:
    """Largest centroid difference between ``other`` and ``reference`` on isolated stars.

    Returns:
        (max |dxy| in px, isolated clusters compared, isolated clusters with no counterpart
        within 1 px).
    """
    iso = isolated(reference, width, height)
    ox, oy = np.asarray(other["x"]), np.asarray(other["y"])
    worst, missing = 0.0, 0
    for i in iso:
        if ox.size == 0:
            missing += 1
            continue
        d = np.hypot(ox - reference["x"][i], oy - reference["y"][i])
        j = int(np.argmin(d))
        if d[j] > 1.0:
            missing += 1
            continue
        worst = max(worst, float(d[j]))
    return worst, int(iso.size), missing
