"""``farnav bench``: farnav's core against the memory-pass floor and against peer detectors.

Every figure is a ratio of medians taken in one process, on the same frames, in one run, so that
the machine and its load cancel out. The frames are rendered by :mod:`farnav.simulate` (the VBS
camera at 752 x 580, 16-bit PNG, with stars, the target, hot pixels and cosmic rays; and the same
star density at 2048 x 2048 and 4096 x 4096 through the simulator's ``pixel_scale`` camera
resizing, which keeps the VBS pixel angle so the field of view, and the star count, grow with
the area).

Rows (per frame, one core):

- ``L``  the memory-pass floor: ``np.count_nonzero(frame > t)`` on the same array, with ``t`` a
  scalar of the frame's own dtype (:func:`native_threshold`), so that the pass is one compare a
  pixel.
- ``Lf`` the same with ``t`` a Python float, as earlier runs timed it: NumPy then converts every
  pixel to float64 before comparing, which makes the "floor" 2-3 times slower than a pass.
- ``D``  ``farnav._core.detect`` with fixed thresholds: hysteresis labelling, centroids, sizes.
- ``Da`` ``farnav._core.detect`` with the default config (auto thresholds, local background).
- ``E``  ``FrameProcessor.process_frame`` over the sequence (the whole per-frame pipeline).
- ``E6``, ``E9`` the same with a Hp <= 6 and a Hp <= 9 catalog (the sky index).
- ``P1`` ``scipy.ndimage.label`` + hysteresis by label maximum + bincount centroids.
- ``P2`` OpenCV ``connectedComponentsWithStats`` + the same hysteresis and centroids.
- ``P3`` ``sep.extract`` at the same threshold (no filter, no deblending, no cleaning).
- ``T``  ``farnav track`` on a PNG sequence end to end, against decoding the frames alone.

Cases are interleaved (round ``r`` calls each case once on the round's frame, in a new random
order each round) with the garbage collector off, so slow phases of a shared machine hit every
case alike.
Peers get their background and thresholds computed outside the timed region, which only favours
them. Run ``python -m farnav.bench --help`` for the options.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import gc
import io
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

# Single-threaded kernels. These only take effect before numpy, scipy or OpenCV start their
# pools, which ``import farnav`` already does: :func:`main` re-executes itself with them set.
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
for _var in _THREAD_VARS:
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from .camera import Camera  # noqa: E402
from .errors import FarnavError  # noqa: E402
from .spec import TELEMETRY_COLUMNS, atomic_write, julian_epoch_year  # noqa: E402

PRESET = "far-16km"
VBS_SIZE = (752, 580)
BIG_SIZES = ((2048, 2048), (4096, 4096))
# Detection thresholds of the comparison, background sigmas: the core's auto defaults.
K_LOW, K_HIGH = 3.0, 6.0
_EIGHT = np.ones((3, 3), dtype=bool)

# Figures to reach (issue "performance harness"): (row key, ratio text, op, limit).
TARGETS = {
    "E/L": ("E <= 1.5 x L (752x580)", "<=", 1.5),
    "P1/D": ("P1 >= 10 x D", ">=", 10.0),
    "P2/D": ("P2 >= 6 x D", ">=", 6.0),
    "P3/D": ("P3 >= 15 x D", ">=", 15.0),
    "T": ("T <= 1.25 x decode-only", "<=", 1.25),
    "scale": ("E per px 4096^2 <= 1.3 x 752x580", "<=", 1.3),
    "E9/E6": ("E(Hp<=9) <= 1.2 x E(Hp<=6)", "<=", 1.2),
    "rss": ("peak RSS <= 1.10 x RSS at frame 1000", "<=", 1.10),
    "centroid": ("peer centroids within 0.05 px of farnav", "<=", 0.05),
}


# --------------------------------------------------------------------------------------------
# Timing


@dataclass(frozen=True)
class Stat:
    """Median and quartiles of one timed case, nanoseconds per call."""

    median_ns: float
    q1_ns: float
    q3_ns: float
    n: int

    @classmethod
    def of(cls, samples_ns: np.ndarray) -> Stat:
        s = np.asarray(samples_ns, dtype=float)
        q1, med, q3 = np.percentile(s, [25, 50, 75])
        return cls(float(med), float(q1), float(q3), int(s.size))

    @property
    def iqr_ns(self) -> float:
        """Inter-quartile range, ns."""
        return self.q3_ns - self.q1_ns


@dataclass
class Case:
    """One timed callable on frame index ``i``; ``prepare(i)`` runs untimed just before it."""

    run: Callable[[int], object]
    prepare: Callable[[int], None] | None = None


def time_interleaved(cases: dict[str, Case], n_items: int, reps: int,
                     warmup: int, order: Sequence[int] | None = None,
                     progress: str | None = None) -> dict[str, Stat]:
    """Median time per call of each case, interleaved round by round on the same items.

    Round ``r`` runs every case once on item ``r % n_items``, or on ``order[r % len(order)]``
    when an order is given (the ping-pong order of :class:`SequenceRunner`, so that the
    pipeline cases, which step through the sequence, see the round's frame too). The cases run
    in a new random order each round (seeded, reproducible): with a fixed cyclic order, each
    case would always follow the same case and run in its cache shadow (E after SEP, say).
    ``progress``: the label of a progress bar over the rounds on stderr (None: no bar); it is
    drawn between rounds, never inside a timed call.
    """
    from tqdm import tqdm

    names = list(cases)
    samples = {k: np.empty(reps, dtype=np.int64) for k in names}
    clock = time.perf_counter_ns
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        rng = np.random.default_rng(20261214)
        bar = tqdm(total=warmup + reps, desc=progress, unit="round", leave=False,
                   mininterval=0.5, disable=progress is None)
        for r in range(warmup + reps):
            bar.update(1)
            i = order[r % len(order)] if order else r % n_items
            for k in rng.permutation(len(names)):
                name = names[k]
                case = cases[name]
                if case.prepare is not None:
                    case.prepare(i)
                t0 = clock()
                case.run(i)
                dt = clock() - t0
                if r >= warmup:
                    samples[name][r - warmup] = dt
        bar.close()
    finally:
        if was_enabled:
            gc.enable()
    return {k: Stat.of(v) for k, v in samples.items()}


# --------------------------------------------------------------------------------------------
# Machine


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(build: str | None = None) -> dict[str, str]:
    """CPU model, cores, OS, Python, the versions of the libraries compared, the farnav commit
    of the source tree and, when given, a note on how the extension was built."""
    info = {
        "cpu": _cpu_model(),
        "cores": str(os.cpu_count()),
        "usable cores": str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity")
        else str(os.cpu_count()),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    for mod in ("scipy", "cv2", "sep", "PIL"):
        try:
            info[{"cv2": "opencv", "PIL": "pillow"}.get(mod, mod)] = __import__(mod).__version__
        except Exception:  # a missing peer is reported, not fatal
            info[mod] = "missing"
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    if rev:
        info["farnav commit"] = rev
    if build:
        info["farnav._core"] = build
    if os.environ.get("OPENBLAS_CORETYPE"):
        info["OPENBLAS_CORETYPE"] = os.environ["OPENBLAS_CORETYPE"] + " (irrelevant: no BLAS here)"
    return info


def _single_thread_peers() -> None:
    import cv2

    cv2.setNumThreads(1)


# --------------------------------------------------------------------------------------------
# The detection job and its peers
#
# Every implementation returns the same dict of 1-D arrays: x, y (intensity-weighted centre over
# the cluster's pixels with the background B subtracted, eq. 1), weighted_size (sum of I - B in
# intensity units, eq. 2), n_pixels. A cluster is an 8-connected set of pixels > t_low holding at
# least one pixel > t_high (the paper's hysteresis). Thresholds and B are raw pixel values.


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


def _import_core():
    try:
        from . import _core
    except ImportError as exc:
        raise FarnavError("the Rust extension farnav._core is not built "
                          "(pip install -e . builds it)") from exc
    return _core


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


# --------------------------------------------------------------------------------------------
# Frames


@dataclass
class FrameSet:
    """Frames of one simulated sequence with what the pipeline needs besides the pixels.

    Attributes:
        seq_dir: the sequence directory.
        camera: camera model of ``camera.toml``.
        q_cam_from_body: a-priori mount (x, y, z, w).
        frames: decoded frames, 2-D uint16.
        t_j2000_s: exposure mid-times, TT s since J2000.0.
        q_body_from_j2000: spacecraft attitudes (n, 4), (x, y, z, w).
        v_j2000_mps: orbital velocities (n, 3), m/s, NaN rows when unknown.
        hotspots: known hot pixels (k, 2), px, or None.
        render_s: wall time of the simulator, s (0 when reused).
        capacities: core capacities for this size (None: the core's defaults).
    """

    seq_dir: Path
    camera: Camera
    q_cam_from_body: np.ndarray
    frames: list[np.ndarray]
    t_j2000_s: np.ndarray
    q_body_from_j2000: np.ndarray
    v_j2000_mps: np.ndarray
    hotspots: np.ndarray | None
    render_s: float = 0.0
    capacities: dict | None = None

    @property
    def label(self) -> str:
        return f"{self.camera.width}x{self.camera.height}"

    @property
    def n_px(self) -> int:
        return self.camera.width * self.camera.height


def _scenario(size: tuple[int, int], n_frames: int, seed: int):
    from . import simulate

    sc = simulate.preset_scenario(PRESET)
    sc = simulate.override(sc, seed=seed, n_frames=n_frames)
    if tuple(size) != VBS_SIZE:
        sc = simulate.replace(sc, camera={"width": int(size[0]), "height": int(size[1]),
                                          "scale_mode": "pixel_scale"})
    return sc


def render(out_dir: Path, size: tuple[int, int], n_frames: int, seed: int) -> tuple[Path, float]:
    """Render (or reuse) a ``far-16km`` sequence of ``n_frames`` at ``size``; (dir, seconds)."""
    from . import simulate

    done = out_dir / ".bench-complete"
    if done.is_file() and done.read_text(encoding="utf-8").strip() == f"{size} {n_frames} {seed}":
        return _seq_dir(out_dir), 0.0
    if out_dir.exists():
        shutil.rmtree(out_dir)
    t0 = time.perf_counter()
    written = simulate.simulate(_scenario(size, n_frames, seed), out_dir, progress=False)
    dt = time.perf_counter() - t0
    seq = Path(written[0]) if written else _seq_dir(out_dir)
    done.write_text(f"{size} {n_frames} {seed}\n", encoding="utf-8")
    return seq, dt


def _seq_dir(out_dir: Path) -> Path:
    if (out_dir / "telemetry.csv").is_file():
        return out_dir
    for p in sorted(out_dir.rglob("telemetry.csv")):
        return p.parent
    raise FarnavError(f"{out_dir}: no sequence (telemetry.csv) was rendered")


def load_frame_set(seq_dir: Path, max_frames: int | None = None, render_s: float = 0.0) -> FrameSet:
    """Decode the first ``max_frames`` frames of a sequence (as ``farnav track`` reads them)."""
    from .sequence import Sequence

    seq = Sequence.open(seq_dir)
    n = len(seq) if max_frames is None else min(max_frames, len(seq))
    recs = seq.frames[:n]
    v = np.array([r.v_j2000_mps if r.v_j2000_mps is not None else (np.nan,) * 3 for r in recs],
                 dtype=np.float64).reshape(-1, 3)
    return FrameSet(seq.root, seq.camera, np.asarray(seq.q_cam_from_body, dtype=np.float64),
                    [seq.read_frame(i) for i in range(n)],
                    np.array([r.t_j2000_s for r in recs]),
                    np.array([r.q_body_from_j2000 for r in recs], dtype=np.float64).reshape(-1, 4),
                    v, seq.hotspots if len(seq.hotspots) else None, render_s)


# --------------------------------------------------------------------------------------------
# The pipeline


def load_catalog(mag_limit: float | None, t_j2000_s: float):
    """Hipparcos stars at the epoch of ``t_j2000_s``: to ``mag_limit``, or, for None, the depth
    ``farnav track`` loads for the default config."""
    from .config import PipelineConfig
    from .pipeline import load_star_catalog

    if mag_limit is None:
        return load_star_catalog(PipelineConfig.robust(), t_j2000_s)
    from .catalog import load_hipparcos

    return load_hipparcos(mag_limit=mag_limit, epoch_jyear=julian_epoch_year(t_j2000_s))


def capacities_for(n_px: int, n_clusters: int = 0) -> dict | None:
    """Core capacities for a frame size; None (the core's defaults, as ``farnav track`` uses)
    at the VBS size.

    The tracker's cost matrix is ``max_clusters ** 2`` doubles, so the cluster capacity follows
    the clusters actually found (``n_clusters``, next power of two of twice that), not the area.
    """
    f = n_px / (VBS_SIZE[0] * VBS_SIZE[1])
    if f <= 1.0:
        return None
    k = int(math.ceil(f))
    max_clusters = 1024
    while max_clusters < 2 * n_clusters:
        max_clusters *= 2
    return {"max_clusters": max_clusters, "max_runs": 65536 * k, "max_stars": 1024 * k,
            "max_hot": 4096}


def count_clusters(frame: np.ndarray, saturation: float) -> int:
    """Clusters the default detector finds on ``frame`` with room for all of them."""
    core = _import_core()
    _c, stats = core.detect(frame, saturation, None,
                            {"max_clusters": 1 << 16, "max_runs": max(65536, frame.size // 4)})
    return int(stats["n_found"])


def make_processor(fs: FrameSet, stars, config: dict | None = None):
    """A ``farnav._core.FrameProcessor`` built as :class:`farnav.pipeline.Pipeline` builds it."""
    core = _import_core()
    from .config import PipelineConfig
    from .pipeline import core_camera, core_catalog

    cfg = config if config is not None else PipelineConfig.robust().to_core_dict()
    fp = core.FrameProcessor(cfg, core_camera(fs.camera), core_catalog(stars),
                             np.asarray(fs.q_cam_from_body, dtype=np.float64), fs.capacities)
    if fs.hotspots is not None and len(fs.hotspots):
        fp.set_hotspots(np.ascontiguousarray(fs.hotspots, dtype=np.float64).reshape(-1, 2))
    return fp


class SequenceRunner:
    """Feeds a FrameSet to a FrameProcessor in an endless ping-pong order.

    Frame ``k`` is item ``k`` of 0, 1, ..., n-1, n-2, ..., 1, 0, 1, ...: the attitude stays
    continuous at the turns, and time keeps increasing by one cadence per call, so the tracker
    sees an ordinary, endless sequence.
    """

    def __init__(self, fs: FrameSet, processor):
        self.fs = fs
        self.fp = processor
        self.k = 0
        n = len(fs.frames)
        self.order = list(range(n)) + list(range(n - 2, 0, -1)) if n > 2 else list(range(n))
        dt = np.diff(fs.t_j2000_s)
        self.cadence_s = float(np.median(dt)) if dt.size else 1.0

        self._v = [None if np.any(np.isnan(v)) else np.ascontiguousarray(v)
                   for v in fs.v_j2000_mps]
        self._q = [np.ascontiguousarray(q) for q in fs.q_body_from_j2000]

    def step(self):
        """Process the next frame; returns the FrameResult."""
        i = self.order[self.k % len(self.order)]
        t = float(self.fs.t_j2000_s[0]) + self.k * self.cadence_s
        self.k += 1
        return self.fp.process_frame(self.fs.frames[i], t, self._q[i], self._v[i])


# --------------------------------------------------------------------------------------------
# Per-frame measurements at one size


@dataclass
class SizeResult:
    """Medians of every per-frame case at one frame size.

    ``stats`` holds the pipeline group (L, D, Da, E, E6, E9, interleaved together) and the
    peers P1-P3; ``peer_stats`` the peer group (L, D, Da, P1, P2, P3, interleaved together),
    from which the P ratios are taken (None: the P ratios come from ``stats``).
    """

    label: str
    n_px: int
    n_frames: int
    reps: int
    stats: dict[str, Stat]
    clusters_median: float
    stars_median: float
    centroid_max_px: dict[str, float] = field(default_factory=dict)
    centroid_n: int = 0
    notes: list[str] = field(default_factory=list)
    peer_stats: dict[str, Stat] | None = None

    def ratio_stats(self, num: str) -> dict[str, Stat]:
        """The group a ratio with numerator ``num`` is taken in."""
        return self.peer_stats if num.startswith("P") and self.peer_stats else self.stats


def measure_size(fs: FrameSet, reps: int, warmup: int, catalogs: dict[str, object],
                 with_peers: bool = True, progress: bool = False) -> SizeResult:
    """Time L, D, Da, E (and E6, E9 when given) and the peers on the same frames; ``progress``:
    a progress bar over the rounds of each group."""
    core = _import_core()
    _single_thread_peers()
    sat = fs.camera.saturation
    th = thresholds_for(fs.frames[0], sat)
    frames = fs.frames
    n = len(frames)
    det_cfg = th.core_detect_config()
    # The floor's threshold in the frames' dtype, converted outside the timing like the peers'.
    k_low = native_threshold(frames[0], th.t_low)
    caps = fs.capacities
    det_caps = None if caps is None else {k: caps[k] for k in ("max_clusters", "max_runs")}
    default_det = None  # the core's own defaults: auto thresholds, local background
    sep_data = [sep_input(f, th) for f in frames] if with_peers else []

    # Two groups, each interleaved round by round on the same frames: the pipeline with the
    # floor and farnav's detection, and the peers with the same. The pipeline processes a
    # sequence, its state warm from one frame to the next, as in `farnav track` or on board;
    # timed between the peers' calls (SEP's 14 ms of allocations and passes), its per-frame
    # state would start cold every frame, a cost no sequence sees.
    base_cases = {
        "L": Case(lambda i: np.count_nonzero(frames[i] > k_low) if k_low is not None
                  else count_above(frames[i], th.t_low)),
        "D": Case(lambda i: core.detect(frames[i], sat, det_cfg, det_caps)),
        "Da": Case(lambda i: core.detect(frames[i], sat, default_det, det_caps)),
    }
    cases: dict[str, Case] = dict(base_cases)
    # The floor as runs before 2026-12-14 timed it (a float threshold: NumPy converts every pixel
    # to float64 first), kept for comparison with those results.
    cases["Lf"] = Case(lambda i: np.count_nonzero(frames[i] > float(th.t_low)))
    peer_cases: dict[str, Case] = dict(base_cases)
    if with_peers:
        import sep

        sep.set_extract_pixstack(max(300_000, fs.n_px // 4))
        sep.set_sub_object_limit(max(1024, fs.n_px // 256))
        peer_cases["P1"] = Case(lambda i: detect_scipy(frames[i], th))
        peer_cases["P2"] = Case(lambda i: detect_opencv(frames[i], th))
        peer_cases["P3"] = Case(lambda i: detect_sep(sep_data[i], th))
    runners: dict[str, SequenceRunner] = {}
    for key, stars in catalogs.items():
        runners[key] = SequenceRunner(fs, make_processor(fs, stars))
        cases[key] = Case(lambda i, r=runners[key]: r.step())

    # The same-job check on this size's first frame, shown in the output.
    ref = detect_farnav(frames[0], th, core, det_caps)
    agree: dict[str, float] = {}
    n_iso = 0
    if with_peers:
        peers = {"P1": detect_scipy(frames[0], th), "P2": detect_opencv(frames[0], th),
                 "P3": detect_sep(sep_data[0], th)}
        for k, det in peers.items():
            worst, n_iso, missing = centroid_agreement(ref, det, fs.camera.width, fs.camera.height)
            agree[k] = worst if missing == 0 else float("inf")

    # Every case on the frame the pipeline runners are at: each runner is called once a round
    # from round 0, so its call r processes order[r % len(order)].
    order = next(iter(runners.values())).order if runners else None
    bar = (lambda group: f"{fs.label} {group}") if progress else (lambda group: None)
    stats = time_interleaved(cases, n, reps, warmup, order, progress=bar("pipeline"))
    peer_stats = None
    if with_peers:
        peer_stats = time_interleaved(peer_cases, n, reps, warmup, order, progress=bar("peers"))
        stats.update({k: v for k, v in peer_stats.items() if k.startswith("P")})
    key_e = "E" if "E" in runners else next(iter(runners), None)
    n_cl, n_st = [], []
    if key_e is not None:
        r = SequenceRunner(fs, make_processor(fs, catalogs[key_e]))
        for _ in range(n):
            res = r.step()
            n_cl.append(res.n_clusters)
            n_st.append(res.n_stars)
    notes = []
    _c, dstats = core.detect(frames[0], sat, det_cfg, det_caps)
    if dstats.get("cluster_overflow") or dstats.get("run_overflow"):
        notes.append(f"{fs.label}: detect capacity overflow on frame 0 ({dstats})")
    return SizeResult(fs.label, fs.n_px, n, reps, stats,
                      float(np.median(n_cl)) if n_cl else float("nan"),
                      float(np.median(n_st)) if n_st else float("nan"), agree, n_iso, notes,
                      peer_stats)


# --------------------------------------------------------------------------------------------
# T: end to end against decoding


@dataclass
class TrackResult:
    """Wall times of ``farnav track`` and of decoding the same frames alone, seconds (medians).

    Attributes:
        n_frames: frames of the sequence.
        track_cli_s: ``farnav -q track SEQ -o OUT`` in a fresh interpreter, end to end
            (start-up, catalog, decoding, pipeline, results file).
        track_lib_s: ``track_sequence`` called in this process (one run).
        decode_serial_s: ``Sequence.read_frame`` over every frame, one thread (one run).
        decode_parallel_s: the same with as many threads as ``track_sequence`` decodes with.
        workers: decoder threads of ``track_sequence``.
        core_s: time inside the core during ``track_sequence`` (its own summary).
        runs: repetitions of the CLI and the parallel decode the medians are taken over.
    """

    n_frames: int
    track_cli_s: float
    track_lib_s: float
    decode_serial_s: float
    decode_parallel_s: float
    workers: int
    core_s: float
    runs: int

    @property
    def ratio(self) -> float:
        """End-to-end ``farnav track`` over decoding alone with the same threads."""
        return self.track_cli_s / self.decode_parallel_s


def _decode_all(seq, workers: int) -> None:
    idx = range(len(seq))
    if workers <= 1:
        for i in idx:
            seq.read_frame(i)
        return
    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(seq.read_frame, idx):
            pass


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    # Not resolved: the children import the same farnav (and extension) as this process does.
    src = str(Path(os.path.abspath(__file__)).parents[1])
    env["PYTHONPATH"] = os.pathsep.join([src] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH")
                                                else []))
    return env


def measure_track(seq_dir: Path, runs: int, work: Path) -> TrackResult:
    """Wall times of ``farnav track`` (CLI) and of decoding alone with the same threads, median
    over ``runs`` interleaved repetitions; the in-process call and the 1-thread decode once.

    One untimed decode pass first warms the page cache, so every case reads from memory.
    """
    from .sequence import Sequence
    from .track import track_sequence

    seq = Sequence.open(seq_dir)
    out = work / "bench-results.csv"
    env = _child_env()
    _decode_all(seq, 1)
    t0 = time.perf_counter()
    summary = track_sequence(seq_dir, results_path=out, progress=False)
    lib = time.perf_counter() - t0
    workers = int(summary.workers)
    t0 = time.perf_counter()
    _decode_all(seq, 1)
    ser = time.perf_counter() - t0
    cli, par = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "farnav", "-q", "track", str(seq_dir), "-o",
                        str(out)], check=True, env=env, stdout=subprocess.DEVNULL)
        cli.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _decode_all(seq, workers)
        par.append(time.perf_counter() - t0)
    return TrackResult(len(seq), float(np.median(cli)), lib, ser, float(np.median(par)), workers,
                       float(summary.core_time_s), runs)


# --------------------------------------------------------------------------------------------
# Memory: RSS over a long run


def _rss_kib() -> tuple[int, int]:
    """(VmRSS, VmHWM) of this process, KiB."""
    rss = hwm = 0
    try:
        with open("/proc/self/status", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1])
                elif line.startswith("VmHWM:"):
                    hwm = int(line.split()[1])
    except OSError:
        import psutil

        m = psutil.Process().memory_info()
        rss = hwm = m.rss // 1024
    return rss, hwm


@dataclass
class MemoryResult:
    """RSS of one long tracking run, measured in a fresh process.

    Attributes:
        what: what was run.
        n_frames: frames processed.
        rss_at_1000_kib: VmRSS after frame 1000, KiB (placed in time for ``track_sequence``).
        rss_max_after_kib: largest VmRSS sampled after frame 1000, KiB.
        hwm_end_kib: VmHWM (the process's peak RSS) at the end, KiB.
        seconds: wall time of the run, s.
    """

    what: str
    n_frames: int
    rss_at_1000_kib: int
    rss_max_after_kib: int
    hwm_end_kib: int
    seconds: float

    @property
    def ratio(self) -> float:
        """Peak RSS after frame 1000 over the RSS at frame 1000."""
        return self.rss_max_after_kib / max(self.rss_at_1000_kib, 1)


def memory_run(seq_dir: Path, n_frames: int, n_distinct: int, out_csv: Path) -> MemoryResult:
    """FrameProcessor over ``n_frames`` frames (ping-pong over ``n_distinct`` decoded frames),
    each result written as a ``results.csv`` row as it comes; VmRSS sampled every 100 frames.
    """
    fs = load_frame_set(seq_dir, n_distinct)
    stars = load_catalog(None, float(fs.t_j2000_s[0]))
    runner = SequenceRunner(fs, make_processor(fs, stars))
    try:
        from .track import _results_row as row_of  # the writer path of farnav track
    except ImportError:  # pragma: no cover - fall back to the required columns
        def row_of(frame, time_utc, r):
            return [frame, time_utc, int(r.target_found), r.target_x, r.target_y]
    rss_1000 = 0
    rss_max = 0
    t0 = time.perf_counter()
    with open(out_csv, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        for k in range(n_frames):
            r = runner.step()
            w.writerow(row_of(f"frames/{k:06d}.png", "", r))
            if (k + 1) % 100 == 0:
                rss, _hwm = _rss_kib()
                if k + 1 == 1000:
                    rss_1000 = rss
                if k + 1 >= 1000:
                    rss_max = max(rss_max, rss)
    dt = time.perf_counter() - t0
    _rss, hwm_end = _rss_kib()
    return MemoryResult("FrameProcessor + results rows, in-memory frames", n_frames, rss_1000,
                        rss_max, hwm_end, dt)


def memory_track_run(seq_dir: Path, out_csv: Path) -> MemoryResult:
    """``track_sequence`` over a long sequence with VmRSS sampled every 20 ms by a thread.

    Frame 1000 is placed in time by the loop's own start and end (constant frame rate).
    """
    import threading

    from .track import track_sequence

    samples: list[tuple[float, int]] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            samples.append((time.perf_counter(), _rss_kib()[0]))
            stop.wait(0.02)

    th = threading.Thread(target=sample, daemon=True)
    t_start = time.perf_counter()
    th.start()
    try:
        summary = track_sequence(seq_dir, results_path=out_csv, progress=False)
    finally:
        t_end = time.perf_counter()
        stop.set()
        th.join()
    n = int(summary.n_frames)
    t_loop0 = t_end - float(summary.loop_time_s)
    t_1000 = t_loop0 + float(summary.loop_time_s) * min(1.0, 1000 / max(n, 1))
    before = [r for t, r in samples if t <= t_1000]
    after = [r for t, r in samples if t > t_1000]
    rss_1000 = before[-1] if before else (samples[0][1] if samples else 0)
    return MemoryResult("farnav.track.track_sequence (PNG decode ahead + pipeline + writer)",
                        n, rss_1000, max(after, default=rss_1000), _rss_kib()[1],
                        t_end - t_start)


def long_sequence(src: Path, dst: Path, n_frames: int) -> Path:
    """A sequence of ``n_frames`` telemetry rows that reuses the frames of ``src`` in ping-pong
    order, one cadence apart: a long sequence without rendering and storing every frame.
    """
    from .sequence import Sequence
    from .spec import format_float, format_utc, write_camera_toml

    seq = Sequence.open(src)
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    write_camera_toml(dst / "camera.toml", seq.camera, seq.q_cam_from_body)
    if len(seq.hotspots):
        with atomic_write(dst / "hotspots.csv") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(("x", "y"))
            w.writerows((format_float(x), format_float(y)) for x, y in seq.hotspots)
    m = len(seq)
    order = list(range(m)) + list(range(m - 2, 0, -1)) if m > 2 else list(range(m))
    t0 = seq.frames[0].t_j2000_s
    cadence = float(np.median(np.diff([f.t_j2000_s for f in seq.frames]))) if m > 1 else 1.0
    with atomic_write(dst / "telemetry.csv") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(TELEMETRY_COLUMNS)
        for k in range(n_frames):
            fr = seq.frames[order[k % len(order)]]
            v = fr.v_j2000_mps
            w.writerow([os.path.relpath(fr.path, dst), format_utc(t0 + k * cadence)]
                       + [format_float(float(c), 12) for c in fr.q_body_from_j2000]
                       + ([format_float(float(c)) for c in v] if v is not None else ["", "", ""]))
    return dst


def measure_memory(seq_dir: Path, n_frames: int, n_distinct: int, work: Path,
                   with_track: bool = True) -> list[MemoryResult]:
    """:func:`memory_run` (and :func:`memory_track_run` on a long sequence) in fresh processes."""
    import json

    jobs = [("memory_run", f"Path({str(seq_dir)!r}), {int(n_frames)}, {int(n_distinct)}, "
             f"Path({str(work / 'memory-results.csv')!r})")]
    if with_track:
        long_dir = long_sequence(seq_dir, work / f"seq-long-{n_frames}", n_frames)
        jobs.append(("memory_track_run", f"Path({str(long_dir)!r}), "
                     f"Path({str(work / 'memory-track-results.csv')!r})"))
    out = []
    for fn, args in jobs:
        code = ("import json, dataclasses; from pathlib import Path; "
                f"from farnav.bench import {fn}; r = {fn}({args}); "
                "print(json.dumps(dataclasses.asdict(r)))")
        proc = subprocess.run([sys.executable, "-c", code], check=True, env=_child_env(),
                              capture_output=True, text=True)
        out.append(MemoryResult(**json.loads(proc.stdout.strip().splitlines()[-1])))
    return out


# --------------------------------------------------------------------------------------------
# Report


@dataclass
class TargetRow:
    """One figure to reach: measured value against its limit."""

    key: str
    text: str
    measured: float
    limit: float
    op: str
    note: str = ""

    @property
    def passed(self) -> bool | None:
        if not math.isfinite(self.measured):
            return None
        return self.measured <= self.limit if self.op == "<=" else self.measured >= self.limit

    @property
    def verdict(self) -> str:
        p = self.passed
        return "n/a" if p is None else ("pass" if p else "MISS")


@dataclass
class BenchReport:
    """Everything one run measured."""

    machine: dict[str, str]
    date_utc: str
    quick: bool
    sizes: list[SizeResult]
    track: TrackResult | None
    memory: list[MemoryResult]
    targets: list[TargetRow]
    notes: list[str]
    seconds: float = 0.0

    def format_markdown(self, plot: str | None = None) -> str:
        """The results table (markdown), as printed and as written to results.md; ``plot``: the
        file name of the plot written next to it, linked under the header."""
        out = ["# farnav benchmark results", ""]
        out.append(f"Run {self.date_utc}{' (--quick)' if self.quick else ''}, "
                   f"{self.seconds:.0f} s in all. Machine: " + ", ".join(
                       f"{k} {v}" for k, v in self.machine.items()) + ".")
        out.append("")
        if plot:
            out += [f"![Per-frame medians with their quartiles, and each figure against its goal]"
                    f"({plot})", ""]
        out.append("Per-frame medians (IQR) in ms, one core, ns/px in brackets. Two groups, each "
                   "interleaved on the same frames in a random order every round: the pipeline "
                   "group (L, Lf, D, Da, E, E6, E9) and the peer group (L*, D*, Da*, P1, P2, P3); "
                   "E/L is taken in the first, the P ratios in the second.")
        out.append("")
        head = "| row | what | " + " | ".join(s.label for s in self.sizes) + " |"
        out += [head, "|" + "---|" * (2 + len(self.sizes))]
        what = {
            "L": "floor: np.count_nonzero(frame > t), t of the frame's dtype (one compare a pixel)",
            "Lf": "L with t a Python float (NumPy converts each pixel to float64 first; "
                  "the L of runs before 2026-12-14 22:00 UTC)",
            "D": "farnav _core.detect, fixed thresholds (same job as peers)",
            "Da": "farnav _core.detect, default config (auto, local background)",
            "E": "farnav FrameProcessor.process_frame (whole pipeline)",
            "E6": "E with a Hp <= 6 catalog",
            "E9": "E with a Hp <= 9 catalog",
            "P1": "scipy.ndimage.label + label-max hysteresis + bincount",
            "P2": "OpenCV connectedComponentsWithStats + same",
            "P3": "sep.extract (no filter, no deblend, no clean)",
        }
        what.update({"L*": "L timed in the peer group", "D*": "D timed in the peer group",
                     "Da*": "Da timed in the peer group"})
        for key, text in what.items():
            cells = []
            for s in self.sizes:
                group = s.peer_stats if key.endswith("*") else s.stats
                st = (group or {}).get(key.rstrip("*"))
                cells.append("-" if st is None else
                             f"{st.median_ns / 1e6:.3f} ({st.iqr_ns / 1e6:.3f}) "
                             f"[{st.median_ns / s.n_px:.2f}]")
            if any(c != "-" for c in cells):
                out.append(f"| {key} | {text} | " + " | ".join(cells) + " |")
        out.append("| | clusters per frame (median) | "
                   + " | ".join(f"{s.clusters_median:.0f}" for s in self.sizes) + " |")
        out.append("| | stars identified per frame (median) | "
                   + " | ".join(f"{s.stars_median:.0f}" for s in self.sizes) + " |")
        out.append("| | frames x repetitions | "
                   + " | ".join(f"{s.n_frames} x {s.reps}" for s in self.sizes) + " |")
        out.append("")
        out.append("Ratios of medians:")
        out.append("")
        out += ["| ratio | " + " | ".join(s.label for s in self.sizes) + " |",
                "|" + "---|" * (1 + len(self.sizes))]
        for num, den in (("E", "L"), ("E", "Lf"), ("D", "L"), ("Lf", "L"), ("P1", "D"),
                         ("P2", "D"), ("P3", "D"),
                         ("P1", "Da"), ("P2", "Da"), ("P3", "Da"), ("E9", "E6")):
            cells = [_fmt_ratio(s.ratio_stats(num), num, den) for s in self.sizes]
            if any(c != "-" for c in cells):
                out.append(f"| {num}/{den} | " + " | ".join(cells) + " |")
        if self.track is not None:
            t = self.track
            out += ["", f"T: {t.n_frames}-frame 752x580 16-bit PNG sequence, median of {t.runs} "
                    "run(s) of the CLI and the threaded decode, wall seconds:", "",
                    "| farnav track (CLI, end to end) | track_sequence in process (1 run) | "
                    f"of which in the core | decode only, 1 thread (1 run) | decode only, "
                    f"{t.workers} threads | T ratio |",
                    "|---|---|---|---|---|---|",
                    f"| {t.track_cli_s:.2f} | {t.track_lib_s:.2f} | {t.core_s:.2f} | "
                    f"{t.decode_serial_s:.2f} | {t.decode_parallel_s:.2f} | {t.ratio:.2f} |"]
        if self.memory:
            out += ["", "Memory, each run in a fresh process:", "",
                    "| run | frames | RSS at frame 1000 | max RSS after | VmHWM at end | ratio "
                    "| s |",
                    "|---|---|---|---|---|---|---|"]
            for m in self.memory:
                out.append(f"| {m.what} | {m.n_frames} | {m.rss_at_1000_kib / 1024:.1f} MiB | "
                           f"{m.rss_max_after_kib / 1024:.1f} MiB | {m.hwm_end_kib / 1024:.1f} MiB "
                           f"| {m.ratio:.3f} | {m.seconds:.1f} |")
        out += ["", "Figures to reach:", "", "| target | measured | figure | result | note |",
                "|---|---|---|---|---|"]
        for t in self.targets:
            meas = "-" if not math.isfinite(t.measured) else f"{t.measured:.3g}"
            out.append(f"| {t.text} | {meas} | {t.op} {t.limit:g} | {t.verdict} | {t.note} |")
        if self.notes:
            out += ["", "Notes:", ""] + [f"- {n}" for n in self.notes]
        return "\n".join(out) + "\n"


# Cases in the plot's left panel, in order, with the group their median is taken from.
_PLOT_CASES = (("L", "L"), ("D", "D"), ("Da", "Da"), ("E", "E"), ("P1", "P1"), ("P2", "P2"),
               ("P3", "P3"))


def plot_report(report: BenchReport):
    """Two panels: per-frame medians (ms, log scale, quartiles as whiskers) of the main cases at
    every frame size, and every figure to reach as the share of its allowance it uses (measured /
    limit for an upper limit, limit / measured for a lower one: a pass is at most 1)."""
    from .plots import new_figure

    fig = new_figure(11.0, 4.6)
    ax, bx = fig.subplots(1, 2, width_ratios=(1.35, 1.0))
    sizes = report.sizes
    width = 0.8 / max(len(sizes), 1)
    for j, size in enumerate(sizes):
        med, lo, hi, xs = [], [], [], []
        for i, (key, _) in enumerate(_PLOT_CASES):
            st = (size.peer_stats if key.startswith("P") and size.peer_stats else size.stats).get(key)
            if st is None:
                continue
            xs.append(i + (j - (len(sizes) - 1) / 2) * width)
            med.append(st.median_ns / 1e6)
            lo.append((st.median_ns - st.q1_ns) / 1e6)
            hi.append((st.q3_ns - st.median_ns) / 1e6)
        ax.bar(xs, med, width=width, yerr=[lo, hi], capsize=2, label=size.label)
    ax.set_yscale("log")
    ax.set_xticks(range(len(_PLOT_CASES)), [k for k, _ in _PLOT_CASES])
    ax.set_ylabel("per frame, ms (median, quartiles)")
    ax.set_title("farnav (L floor, D, Da, E) and peers (P1 scipy, P2 OpenCV, P3 SEP)")
    ax.legend(title="frame", fontsize=8)
    ax.grid(axis="y", which="both", alpha=0.3)
    rows = [t for t in report.targets if math.isfinite(t.measured) and t.measured > 0]
    share = [t.measured / t.limit if t.op == "<=" else t.limit / t.measured for t in rows]
    colors = ["#2a9d4b" if t.passed else "#d03030" for t in rows]
    y = np.arange(len(rows))[::-1]
    bx.barh(y, share, color=colors)
    bx.axvline(1.0, color="k", lw=1)
    for yy, sh in zip(y, share):
        bx.text(sh, yy, f" {sh:.2f}", va="center", fontsize=7)
    bx.set_yticks(y, [f"{t.text}  ({t.measured:.3g})" for t in rows], fontsize=7)
    bx.set_xlim(0.0, 1.15 * max([1.2, *share]))
    bx.set_xlabel("share of the allowance used (pass <= 1)")
    bx.set_title(f"figures to reach ({report.date_utc})")
    return fig


def write_plot(report: BenchReport, path: Path) -> None:
    """:func:`plot_report` as SVG at ``path``, written atomically."""
    import matplotlib

    buf = io.StringIO()
    # Text as text: searchable, and a fraction of the size of glyph paths.
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        plot_report(report).savefig(buf, format="svg")
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())


def _fmt_ratio(stats: dict[str, Stat], num: str, den: str) -> str:
    if num not in stats or den not in stats:
        return "-"
    return f"{stats[num].median_ns / stats[den].median_ns:.2f}"


def _ratio(stats: dict[str, Stat], num: str, den: str) -> float:
    if num not in stats or den not in stats:
        return float("nan")
    return stats[num].median_ns / stats[den].median_ns


def evaluate_targets(sizes: list[SizeResult], track: TrackResult | None,
                     memory: Sequence[MemoryResult] = ()) -> list[TargetRow]:
    """Measured value of each figure to reach."""
    rows: list[TargetRow] = []
    base = sizes[0]
    st = base.stats

    def add(key: str, measured: float, note: str = "") -> None:
        text, op, limit = TARGETS[key]
        rows.append(TargetRow(key, text, measured, limit, op, note))

    ms = lambda stats, k: stats[k].median_ns / 1e6 if k in stats else float("nan")  # noqa: E731
    add("E/L", _ratio(st, "E", "L"),
        f"detection alone (default config) is Da/L = {_ratio(st, 'Da', 'L'):.2f}; "
        f"E - Da = {ms(st, 'E') - ms(st, 'Da'):.2f} ms a frame is spent after detection "
        f"({base.clusters_median:.0f} clusters); against Lf (a float threshold, the L of "
        f"earlier runs) E/Lf = {_ratio(st, 'E', 'Lf'):.2f}")
    for p in ("P1", "P2", "P3"):
        sp = base.ratio_stats(p)
        note = f"against Da (auto, local background): {_ratio(sp, p, 'Da'):.1f}"
        if p in sp and _ratio(sp, p, "D") < TARGETS[f"{p}/D"][2]:
            need = ms(sp, p) / TARGETS[f"{p}/D"][2]
            note += (f"; needs D <= {need:.3f} ms = {need / ms(sp, 'L'):.2f} x L "
                     f"(D is {ms(sp, 'D'):.3f} ms)")
        add(f"{p}/D", _ratio(sp, p, "D"), note)
    if track is not None:
        note = (f"{track.n_frames} frames, {track.workers} decoder threads; over 1-thread decode "
                f"{track.track_cli_s / track.decode_serial_s:.2f}")
        speedup = track.decode_serial_s / track.decode_parallel_s
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        if "E" in st and track.workers >= (cores or 1):
            # When decoding alone keeps every core busy, the pipeline's CPU time cannot hide.
            bound = 1.0 + ms(st, "E") * 1e-3 * track.n_frames / track.decode_serial_s
            note += (f"; decode-only gained {speedup:.2f}x from {track.workers} threads; with "
                     f"every core decoding, T >= 1 + core CPU / decode CPU = {bound:.2f} at "
                     f"E = {ms(st, 'E'):.2f} ms")
            if speedup < 0.8 * track.workers:
                note += (" (decoding did not scale in this run: other load held a core, so the "
                         "bound does not apply)")
        add("T", track.ratio, note)
    big = [s for s in sizes if s.n_px > base.n_px]
    if big:
        s = big[-1]
        pe = (s.stats["E"].median_ns / s.n_px) / (st["E"].median_ns / base.n_px)
        pd = (s.stats["D"].median_ns / s.n_px) / (st["D"].median_ns / base.n_px)
        pl = (s.stats["L"].median_ns / s.n_px) / (st["L"].median_ns / base.n_px)
        per_cl = [(ms(x.stats, "E") - ms(x.stats, "Da")) * 1e3 / max(x.clusters_median, 1)
                  for x in (base, s)]
        grows = per_cl[0] > 0 and per_cl[1] > 1.3 * per_cl[0]
        add("scale", pe, f"at {s.label}; per px: D {pd:.2f}, L {pl:.2f}; after detection "
            f"{per_cl[0]:.1f} -> {per_cl[1]:.1f} us per cluster ({base.clusters_median:.0f} -> "
            f"{s.clusters_median:.0f} clusters)"
            + (": the stages after detection are superlinear in the clusters" if grows else ""))
        if s.label != "4096x4096":
            rows[-1].text = f"E per px {s.label} <= 1.3 x 752x580 (4096 skipped)"
    add("E9/E6", _ratio(st, "E9", "E6"))
    for m in memory:
        add("rss", m.ratio, f"{m.what}, {m.n_frames} frames, RSS at 1000 "
            f"{m.rss_at_1000_kib / 1024:.0f} MiB")
    worst = max(base.centroid_max_px.values()) if base.centroid_max_px else float("nan")
    add("centroid", worst, f"{base.centroid_n} isolated clusters of frame 0 at {base.label}: "
        + ", ".join(f"{k} {v:.2g} px" for k, v in base.centroid_max_px.items()))
    return rows


# --------------------------------------------------------------------------------------------
# Driver


@dataclass(frozen=True)
class Options:
    """What one run measures.

    Attributes:
        quick: few repetitions, a short T sequence, no 4096 x 4096 frames.
        reps: repetitions per case at 752 x 580 (bigger sizes scale down by area).
        frames: distinct frames per size at 752 x 580.
        track_frames: frames of the T sequence (0 skips T).
        memory_frames: frames of the memory run (0 skips it).
        sizes: frame sizes (width, height), the VBS size first.
        seed: simulator seed.
        workdir: where sequences are rendered (kept and reused); None is a temporary directory.
        build: how farnav._core was built, for the header (e.g. "release build of abc123").
    """

    quick: bool = False
    reps: int = 400
    frames: int = 40
    track_frames: int = 2000
    memory_frames: int = 10_000
    sizes: tuple[tuple[int, int], ...] = (VBS_SIZE,) + BIG_SIZES
    seed: int = 7
    workdir: Path | None = None
    build: str | None = None

    @classmethod
    def quick_defaults(cls, **kw) -> Options:
        base = dict(quick=True, reps=30, frames=8, track_frames=200, memory_frames=2000,
                    sizes=(VBS_SIZE, BIG_SIZES[0]))
        base.update(kw)
        return cls(**base)


def _log(msg: str, verbose: bool) -> None:
    if verbose:
        print(f"[bench] {msg}", file=sys.stderr, flush=True)


def run_bench(opts: Options, verbose: bool = True) -> BenchReport:
    """Render the frames, time every case, and evaluate the figures to reach."""
    t_start = time.perf_counter()
    machine = machine_info(opts.build)  # before the run: the commit the run started from
    tmp = None
    if opts.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="farnav-bench-")
        work = Path(tmp.name)
    else:
        work = Path(opts.workdir)
        work.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    try:
        sizes: list[SizeResult] = []
        base_px = VBS_SIZE[0] * VBS_SIZE[1]
        for k, size in enumerate(opts.sizes):
            f = size[0] * size[1] / base_px
            n_frames = opts.frames if k == 0 else max(3, int(round(opts.frames / math.sqrt(f))))
            reps = opts.reps if k == 0 else max(5, int(round(opts.reps / f * 3)))
            _log(f"rendering {n_frames} frames at {size[0]}x{size[1]}", verbose)
            seq, dt = render(work / f"seq-{size[0]}x{size[1]}", size, n_frames, opts.seed)
            fs = load_frame_set(seq, n_frames, dt)
            if k > 0:
                fs.capacities = capacities_for(fs.n_px, count_clusters(fs.frames[0],
                                                                       fs.camera.saturation))
            catalogs = {"E": load_catalog(None, float(fs.t_j2000_s[0]))}
            if k == 0:
                catalogs["E6"] = load_catalog(6.0, float(fs.t_j2000_s[0]))
                catalogs["E9"] = load_catalog(9.0, float(fs.t_j2000_s[0]))
            _log(f"timing {fs.label}: {len(fs.frames)} frames x {reps} repetitions", verbose)
            res = measure_size(fs, reps, max(3, reps // 10), catalogs, progress=verbose)
            notes += res.notes
            sizes.append(res)
            del fs
        track = None
        seq_t = None
        if opts.track_frames > 0:
            _log(f"rendering the {opts.track_frames}-frame T sequence", verbose)
            seq_t, dt = render(work / f"seq-track-{opts.track_frames}", VBS_SIZE,
                               opts.track_frames, opts.seed + 1)
            notes.append(f"the {opts.track_frames}-frame T sequence took {dt:.0f} s to simulate"
                         if dt else "the T sequence was reused from the work directory")
            _log("timing T (farnav track against decode only)", verbose)
            track = measure_track(seq_t, 1 if opts.quick else 3, work)
        memory: list[MemoryResult] = []
        if opts.memory_frames > 0:
            src = seq_t or _seq_dir(work / f"seq-{VBS_SIZE[0]}x{VBS_SIZE[1]}")
            _log(f"memory run over {opts.memory_frames} frames", verbose)
            memory = measure_memory(src, opts.memory_frames, 200, work,
                                    with_track=seq_t is not None)
        targets = evaluate_targets(sizes, track, memory)
        d_over_l = _ratio(sizes[0].stats, "D", "L") if sizes else float("nan")
        if d_over_l > 5.0:
            notes.insert(0, f"D is {d_over_l:.0f} x L: farnav._core looks like a debug build "
                         "(maturin develop without --release); build it with pip install -e . "
                         "or maturin develop --release before quoting these figures.")
        if os.environ.get("OPENBLAS_CORETYPE"):
            notes.append("OPENBLAS_CORETYPE is set in this environment; no case here uses BLAS.")
        notes.append("Peers are given the background and thresholds, computed outside the timed "
                     "region; SEP gets a background-subtracted float32 copy prepared untimed. "
                     "farnav's D estimates its own background inside the timed call.")
        notes.append("Threads: OMP/OpenBLAS/MKL = 1 and cv2.setNumThreads(1); every per-frame "
                     "case runs on one core. T is multi-threaded by design (parallel decode ahead "
                     "of the sequential tracker).")
        if os.environ.get("FARNAV_BENCH_SINGLE_THREADED") != "1":
            notes.append("Run with --no-reexec: numpy was imported before the thread variables "
                         "were set, so BLAS pools may have several threads (no timed kernel "
                         "uses BLAS).")
        return BenchReport(machine, _dt.datetime.now(_dt.timezone.utc).strftime(
            "%Y-%m-%d %H:%M UTC"), opts.quick, sizes, track, memory, targets, notes,
            time.perf_counter() - t_start)
    finally:
        if tmp is not None:
            tmp.cleanup()


def default_results_path() -> Path:
    """``benchmarks/results.md`` of the source tree when run from it, else ./results.md."""
    root = Path(__file__).resolve().parents[2]
    if (root / "benchmarks").is_dir() and (root / "Cargo.toml").is_file():
        return root / "benchmarks" / "results.md"
    return Path.cwd() / "results.md"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="farnav bench", description=(
        "Time farnav's core against the memory-pass floor and peer detectors (scipy, OpenCV, "
        "SEP) on the same simulated frames, in one process, and write the table."))
    p.add_argument("--quick", action="store_true",
                   help="few repetitions, a 200-frame T sequence, no 4096 x 4096 frames")
    p.add_argument("--reps", type=int, default=None, help="repetitions per case at 752 x 580")
    p.add_argument("--frames", type=int, default=None, help="distinct frames at 752 x 580")
    p.add_argument("--track-frames", type=int, default=None, help="frames of T (0 skips T)")
    p.add_argument("--memory-frames", type=int, default=None,
                   help="frames of the memory run (0 skips it)")
    p.add_argument("--no-4096", action="store_true", help="skip the 4096 x 4096 frames")
    p.add_argument("--seed", type=int, default=7, help="simulator seed")
    p.add_argument("--workdir", type=Path, default=None,
                   help="render sequences here and reuse them on later runs")
    p.add_argument("--build", default=None,
                   help="how farnav._core was built, printed in the header")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="results markdown (default benchmarks/results.md)")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    p.add_argument("--no-reexec", action="store_true",
                   help="do not restart the interpreter with one BLAS/OpenMP thread (when "
                        "calling main() from Python)")
    return p


def options_from_args(a: argparse.Namespace) -> Options:
    """Options of a parsed command line."""
    kw = {"seed": a.seed, "workdir": a.workdir, "build": a.build}
    for name in ("reps", "frames", "track_frames", "memory_frames"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    opts = Options.quick_defaults(**kw) if a.quick else Options(**kw)
    if a.no_4096:
        opts = dataclasses.replace(opts, sizes=tuple(s for s in opts.sizes if s != (4096, 4096)))
    return opts


def _reexec_single_threaded(argv: Sequence[str]) -> None:
    """Restart as ``python -m farnav.bench ARGV`` with every thread pool set to one thread,
    unless this process already started that way."""
    if os.environ.get("FARNAV_BENCH_SINGLE_THREADED") == "1":
        return
    env = _child_env()
    env.update({v: "1" for v in _THREAD_VARS})
    env["FARNAV_BENCH_SINGLE_THREADED"] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, "-m", "farnav.bench", *argv], env)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``farnav bench`` / ``python -m farnav.bench``; returns the exit status."""
    argv = list(argv) if argv is not None else sys.argv[1:]
    if argv[:1] == ["--"]:  # ``farnav bench -- --quick``: argparse keeps the separator
        argv = argv[1:]
    a = build_parser().parse_args(argv)
    if not a.no_reexec:
        _reexec_single_threaded(argv)
    report = run_bench(options_from_args(a), verbose=not a.quiet)
    if a.no_write:
        print(report.format_markdown())
        return 0
    path = Path(a.output or default_results_path())
    plot = path.with_suffix(".svg")
    text = report.format_markdown(plot=plot.name)
    print(text)
    write_plot(report, plot)
    with atomic_write(path) as fh:
        fh.write(text)
    print(f"written: {path}, {plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
