"""The frames of the benchmark and the pipeline runs over them.

Simulated ``far-16km`` sequences at each frame size (rendered once and reused from the work
directory), decoded into a :class:`FrameSet`; the catalogs and capacities a size needs; a
``farnav._core.FrameProcessor`` built as ``farnav track`` builds it, fed by
:class:`SequenceRunner` in an endless ping-pong order; and a long sequence reusing a short one's
frames for the memory runs.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import FarnavError
from ..spec import TELEMETRY_COLUMNS, atomic_write, julian_epoch_year

PRESET = "far-16km"
VBS_SIZE = (752, 580)
BIG_SIZES = ((2048, 2048), (4096, 4096))


def _import_core():
    try:
        from .. import _core
    except ImportError as exc:
        raise FarnavError("the Rust extension farnav._core is not built "
                          "(pip install -e . builds it)") from exc
    return _core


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
    from .. import simulate

    sc = simulate.preset_scenario(PRESET)
    sc = simulate.override(sc, seed=seed, n_frames=n_frames)
    if tuple(size) != VBS_SIZE:
        sc = simulate.replace(sc, camera={"width": int(size[0]), "height": int(size[1]),
                                          "scale_mode": "pixel_scale"})
    return sc


def render(out_dir: Path, size: tuple[int, int], n_frames: int, seed: int) -> tuple[Path, float]:
    """Render (or reuse) a ``far-16km`` sequence of ``n_frames`` at ``size``; (dir, seconds)."""
    from .. import simulate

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
    from ..sequence import Sequence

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
    from ..config import PipelineConfig
    from ..pipeline import load_star_catalog

    if mag_limit is None:
        return load_star_catalog(PipelineConfig.robust(), t_j2000_s)
    from ..catalog import load_hipparcos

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
    from ..config import PipelineConfig
    from ..pipeline import core_camera, core_catalog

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
# A long sequence from a short one


def long_sequence(src: Path, dst: Path, n_frames: int) -> Path:
    """A sequence of ``n_frames`` telemetry rows that reuses the frames of ``src`` in ping-pong
    order, one cadence apart: a long sequence without rendering and storing every frame.
    """
    from ..sequence import Sequence
    from ..spec import format_float, format_utc, write_camera_toml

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
