"""``farnav track``: run the pipeline over a sequence directory and write ``results.csv``.

Frames are decoded by a small thread pool ahead of the sequential tracker (the PNG, TIFF and FITS
decoders release the GIL, and so does the core), with a bounded number of frames in flight, so
the tracker rarely waits and memory stays at a few frames. Outputs are written atomically: a run
that fails leaves no partial file and any earlier results untouched.
"""

from __future__ import annotations

import contextlib
import csv
import os
import statistics
import sys
import time
import warnings
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .config import PipelineConfig, load_config
from .errors import ConfigError, FrameError, InputError, SequenceError
from .outputs import check_outputs
from .sequence import Sequence
from .spec import RESULTS_COLUMNS, atomic_write, format_float, julian_epoch_year

RESULTS_EXTRA_COLUMNS = (
    "q_cam_from_body_x", "q_cam_from_body_y", "q_cam_from_body_z", "q_cam_from_body_w",
    "q_aberration_x", "q_aberration_y", "q_aberration_z", "q_aberration_w",
    "attitude_updated", "target_confidence", "target_flags", "status", "mount_sigma_arcsec",
    "overflow",
)
"""Columns farnav writes after the spec's required ones (docs/design.md)."""

RESULTS_ALL_COLUMNS = RESULTS_COLUMNS + RESULTS_EXTRA_COLUMNS

CLUSTER_COLUMNS = ("frame", "x", "y", "weighted_size", "n_pixels", "peak", "class", "hip",
                   "track_id", "flags")
"""Columns of the optional clusters.csv (docs/design.md)."""

CLUSTER_CLASSES = ("unknown", "star", "target", "hotspot")

BAD_FRAME_STATUS = "bad_frame"
"""``status`` of a frame that could not be read or was rejected, with ``--skip-bad-frames``."""

OVERFLOWS = {
    "clusters": ("detect", "cluster_overflow",
                 "more clusters than max_clusters: the faintest were dropped"),
    "runs": ("detect", "run_overflow",
             "more pixel runs than max_runs: labelling stopped, later clusters are missing"),
    "stars": ("starid", "overflow",
              "more predicted stars than max_stars: the faintest were not matched"),
    "assignment": ("track", "overflow",
                   "more links than the assignment capacity: tracking was cut"),
    "hot_map": ("track", "hot_overflow",
                "the hot-pixel map (max_hot) is full: new hot pixels are not stored"),
}
"""Capacity overflows of the core: name in the ``overflow`` column -> (stats group, key,
meaning). A frame's ``overflow`` cell lists the names that happened, joined by ``|``."""
"""Names of the core's cluster class codes 0..3."""

_UNIT_DIGITS = 12  # unit vectors and quaternions: 1e-12 is far below an arcsec

LOST_IN_SPACE_DATABASE = "lost_in_space.bin"
"""A lost-in-space database next to a sequence's camera.toml (with its ``.json`` fingerprint),
used instead of the cache's (:class:`farnav.lost_in_space.StarDatabase`)."""

NO_ATTITUDE_STATUS = "no_attitude"
"""Status of a frame whose camera attitude nothing gives: no telemetry attitude (empty fields,
outside attitude.aem), lost-in-space finds no pattern and no earlier frame to propagate from. It
is not given to the core, no line of sight is reported and the tracker state is kept."""


@dataclass(frozen=True)
class TrackSummary:
    """What a tracking run did.

    Attributes:
        sequence: the sequence directory.
        results_path: the results CSV written.
        clusters_path: the clusters CSV written, or None.
        mode: the pipeline mode that ran.
        n_frames: frames processed (rows of the results, bad frames included).
        n_target_found: frames with a target reported.
        mean_stars: mean clusters identified as stars per frame (bad frames excluded).
        median_stars: median of the same.
        n_attitude_updates: frames on which the q-method updated the mount estimate.
        n_hotspots_last: clusters marked as hot spots in the last frame.
        n_hotspots_max: most clusters marked as hot spots in one frame.
        n_catalog_stars: catalog stars given to the core.
        wall_time_s: the whole run (catalog, decoding, tracking, writing), seconds.
        loop_time_s: decoding and tracking the frames, seconds.
        core_time_s: time spent in the core's process_frame, seconds.
        decode_wait_s: time the tracker waited for a decoded frame, seconds.
        workers: decoding threads.
        n_bad_frames: frames skipped as unreadable or rejected (``--skip-bad-frames``).
        overflows: frames with each capacity overflow (:data:`OVERFLOWS` names), only those
            that happened.
        telemetry_events: what the telemetry did that a tracker must survive, by kind
            (:func:`telemetry_events`), only those that happened.
    """

    sequence: Path
    results_path: Path
    clusters_path: Path | None
    mode: str
    n_frames: int
    n_target_found: int
    mean_stars: float
    median_stars: float
    n_attitude_updates: int
    n_hotspots_last: int
    n_hotspots_max: int
    n_catalog_stars: int
    wall_time_s: float
    loop_time_s: float
    core_time_s: float
    decode_wait_s: float
    workers: int
    n_bad_frames: int = 0
    overflows: Mapping[str, int] = field(default_factory=dict)
    telemetry_events: Mapping[str, int] = field(default_factory=dict)

    @property
    def frames_per_second(self) -> float:
        """Frames decoded and tracked per second of the frame loop."""
        return self.n_frames / self.loop_time_s if self.loop_time_s > 0 else float("inf")

    def format(self) -> str:
        """A short human summary."""
        pct = 100.0 * self.n_target_found / self.n_frames if self.n_frames else 0.0
        lines = [
            f"tracked {self.n_frames} frames of {self.sequence} ({self.mode} mode)",
            f"  target found     {self.n_target_found} frames ({pct:.1f} %)",
            f"  stars per frame  mean {self.mean_stars:.1f}, median {self.median_stars:g} "
            f"({self.n_catalog_stars} catalog stars)",
            f"  attitude updates {self.n_attitude_updates}",
            f"  hot spots        {self.n_hotspots_last} in the last frame "
            f"(at most {self.n_hotspots_max})",
            f"  time             {self.wall_time_s:.2f} s, {self.frames_per_second:.1f} frames/s "
            f"(core {self.core_time_s:.2f} s, waiting for decoding {self.decode_wait_s:.2f} s, "
            f"{self.workers} decoder threads)",
            f"  results          {self.results_path}",
        ]
        if self.n_bad_frames:
            lines.append(f"  bad frames       {self.n_bad_frames} skipped (status "
                         f"'{BAD_FRAME_STATUS}' in the results)")
        if self.overflows:
            lines.append("  overflows        " + ", ".join(
                f"{k} in {n} frames" for k, n in self.overflows.items())
                + " (column 'overflow' of the results)")
        if self.telemetry_events:
            lines.append("  telemetry        " + ", ".join(
                f"{n} {k.replace('_', ' ')}" for k, n in self.telemetry_events.items()))
        if self.clusters_path is not None:
            lines.append(f"  clusters         {self.clusters_path}")
        return "\n".join(lines)


class _DecodeAhead:
    """The frames in order, decoded by ``workers`` threads at most ``2 * workers`` ahead.

    Decoding starts at construction, so that it overlaps whatever the caller does before the first
    frame (building the pipeline and its catalog). ``wait_s``: seconds spent blocked on a frame.
    ``close`` drops the frames not yet started and waits for the running ones.
    """

    def __init__(self, seq: Sequence, workers: int, keep_errors: bool = False):
        self._seq = seq
        self._keep_errors = keep_errors
        self._n = len(seq)
        self._depth = 2 * workers
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="farnav-decode")
        self._pending: deque[Future] = deque()
        self._next = 0
        self.wait_s = 0.0
        self._submit()

    def _submit(self) -> None:
        while self._next < self._n and len(self._pending) < self._depth:
            self._pending.append(self._pool.submit(self._read, self._next))
            self._next += 1

    def _read(self, index: int) -> np.ndarray | FrameError:
        try:
            return self._seq.read_frame(index)
        except FrameError as exc:
            if self._keep_errors:
                return exc
            raise

    def __iter__(self) -> Iterator[np.ndarray | FrameError]:
        return self

    def __next__(self) -> np.ndarray | FrameError:
        if not self._pending:
            raise StopIteration
        t0 = time.perf_counter()
        image = self._pending.popleft().result()
        self.wait_s += time.perf_counter() - t0
        self._submit()
        return image

    def close(self) -> None:
        for fut in self._pending:
            fut.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)


def _fmt_vec(v: Any, n: int) -> list[str]:
    if v is None:
        return [""] * n
    return [format_float(float(x), _UNIT_DIGITS) for x in np.asarray(v, dtype=float)]


def _results_row(frame: str, time_utc: str, r: Any, aid: dict | None = None,
                 overflow: Iterable[str] = ()) -> list[str]:
    """A results row of the core's result ``r``; ``aid``: the cold start's values
    (:meth:`farnav.lost_in_space.ColdStart.after`), which replace the core's where not None;
    ``overflow``: the frame's capacity overflows (:func:`frame_overflows`)."""
    aid = aid or {}
    found = bool(r.target_found)
    row = [frame, time_utc, "1" if found else "0"]
    if found:
        row += [format_float(float(r.target_x)), format_float(float(r.target_y))]
        los = aid.get("los_j2000")
        row += _fmt_vec(r.los_j2000 if los is None else los, 3)
    else:
        row += [""] * 5
    q_cam = aid.get("q_cam_from_j2000")
    row += _fmt_vec(r.q_cam_from_j2000 if q_cam is None else q_cam, 4)
    row += [str(int(r.n_clusters)), str(int(r.n_stars)), str(int(r.n_hotspots))]
    q_mount = aid.get("q_cam_from_body")
    row += _fmt_vec(r.q_cam_from_body if q_mount is None else q_mount, 4)
    row += _fmt_vec(r.q_aberration, 4)
    row.append("1" if r.attitude_updated else "0")
    if found:
        row += [format_float(float(r.target_confidence), 6), str(int(r.target_flags))]
    else:
        row += ["", ""]
    row.append(str(r.status))
    sigma = aid.get("mount_sigma_arcsec")
    row.append("" if sigma is None else format_float(float(sigma), 6))
    row.append("|".join(overflow))
    return row


def frame_overflows(stats: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Names (:data:`OVERFLOWS`) of the capacity overflows in a frame's ``stats``."""
    return [name for name, (group, key, _) in OVERFLOWS.items()
            if stats.get(group, {}).get(key, False)]


def _bad_frame_row(frame: str, time_utc: str, q_body_from_j2000: np.ndarray,
                   q_cam_from_body: np.ndarray) -> list[str]:
    """The results row of a frame that was not processed: no target, no clusters, the camera
    attitude of the telemetry and the current mount estimate (the spec requires it filled)."""
    from scipy.spatial.transform import Rotation

    q_cam = None  # a frame without attitude has none to report
    if q_body_from_j2000 is not None:
        q_cam = (Rotation.from_quat(q_cam_from_body)
                 * Rotation.from_quat(q_body_from_j2000)).as_quat()
    row = [frame, time_utc, "0"] + [""] * 5 + _fmt_vec(q_cam, 4) + ["0", "0", "0"]
    row += _fmt_vec(q_cam_from_body, 4) + [""] * 4 + ["0", "", "", BAD_FRAME_STATUS]
    return row + [""] * (len(RESULTS_ALL_COLUMNS) - len(row))


RESET_STEP_FACTOR = 10.0
"""A time step more than this many times the median step, or less than its inverse, is a time
discontinuity (a clock jump, a long outage, a repeated time): the tracker's motion models do not
extend across it, so the pipeline is reset before that frame and acquires afresh."""


def time_discontinuities(seq: Sequence, factor: float = RESET_STEP_FACTOR) -> set[int]:
    """Indices of the frames after a time discontinuity (see :data:`RESET_STEP_FACTOR`)."""
    if len(seq) < 3:
        return set()
    dt = np.diff([fr.t_j2000_s for fr in seq.frames])
    med = float(np.median(dt))
    return {i + 1 for i in np.flatnonzero((dt > factor * med) | (dt < med / factor)).tolist()}


def telemetry_events(seq: Sequence, *, gap_factor: float = 3.0, short_factor: float = 0.1,
                     jump_deg: float = 1.0) -> dict[str, int]:
    """Counts of telemetry events a tracker must ride through: ``time_gaps`` (a step more than
    ``gap_factor`` times the median step: dropped frames, a time jump), ``short_steps`` (less
    than ``short_factor`` times the median: near-repeated times) and ``attitude_jumps`` (the
    attitude moving more than ``jump_deg`` degrees in one step). Only non-zero counts."""
    if len(seq) < 3:
        return {}
    t = np.array([fr.t_j2000_s for fr in seq.frames])
    dt = np.diff(t)
    med = float(np.median(dt))
    # Frames without attitude (NaN) are no jump.
    q = np.array([np.full(4, np.nan) if fr.q_body_from_j2000 is None else fr.q_body_from_j2000
                  for fr in seq.frames])
    cos_half = np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0.0, 1.0)
    angle_deg = np.nan_to_num(np.degrees(2.0 * np.arccos(cos_half)), nan=0.0)
    out = {"time_gaps": int(np.sum(dt > gap_factor * med)),
           "short_steps": int(np.sum(dt < short_factor * med)),
           "attitude_jumps": int(np.sum(angle_deg > jump_deg))}
    return {k: v for k, v in out.items() if v}


def _no_attitude_row(frame: str, time_utc: str, q_cam_last: Any) -> list[str]:
    """The row of a frame without attitude: no target, the last camera attitude (or none)."""
    row = [frame, time_utc, "0"] + [""] * 5 + _fmt_vec(q_cam_last, 4) + ["0", "0", "0"]
    row += [""] * (len(RESULTS_ALL_COLUMNS) - len(row))
    row[RESULTS_ALL_COLUMNS.index("attitude_updated")] = "0"
    row[RESULTS_ALL_COLUMNS.index("status")] = NO_ATTITUDE_STATUS
    return row


def _write_clusters(writer: Any, frame: str, clusters: dict[str, np.ndarray]) -> None:
    cols = [np.asarray(clusters[k]) for k in ("x", "y", "weighted_size", "n_pixels", "peak",
                                               "class", "hip", "track_id", "flags")]
    x, y, ws, npx, peak, cls, hip, tid, flags = cols
    for i in range(len(x)):
        c = int(cls[i])
        name = CLUSTER_CLASSES[c] if 0 <= c < len(CLUSTER_CLASSES) else "unknown"
        writer.writerow([frame, format_float(float(x[i])), format_float(float(y[i])),
                         format_float(float(ws[i])), int(npx[i]), format_float(float(peak[i])),
                         name, int(hip[i]), int(tid[i]), int(flags[i])])


def _resolve_config(config_path: str | Path | None, mode: str | None) -> PipelineConfig:
    if config_path is not None:
        return load_config(config_path, mode=mode)
    return PipelineConfig.for_mode(mode or "robust")


def _build_pipeline(seq: Sequence, config: PipelineConfig, config_path: str | Path | None,
                    cold_start: bool, decoded: Any) -> tuple[Any, Any]:
    """The pipeline of ``seq`` and its cold-start aid; closes ``decoded`` when they fail."""
    from .pipeline import Pipeline

    try:
        pipe = Pipeline.from_sequence(seq, config)
        # The paper's method as published has no cold start: paper mode runs without it.
        cold = _cold_start(pipe, seq, config, enabled=cold_start and config.mode == "robust")
    except ConfigError as exc:
        decoded.close()
        # The core names the key; say which file it came from.
        raise _with_source(exc, config_path, seq.root / "camera.toml") from exc
    except BaseException:
        decoded.close()
        raise
    return pipe, cold


def _note_overflows(overflows: dict[str, int], frame: str,
                    stats: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The frame's capacity overflows, counted in ``overflows`` and warned about once each."""
    over = frame_overflows(stats)
    for name in over:
        if name not in overflows:
            warnings.warn(f"{frame}: {OVERFLOWS[name][2]} (flagged '{name}' in the results' "
                          "overflow column; later frames are counted in the summary, not warned "
                          "about)", stacklevel=3)
        overflows[name] = overflows.get(name, 0) + 1
    return over


def _finish_tdm(tdm_path: str | Path, times_utc: list[str], los: list[np.ndarray]) -> None:
    """Write the TDM of the frames with a target; a TDM holds at least one observation."""
    if not times_utc:
        print(f"farnav: no target in any frame, {tdm_path} not written", file=sys.stderr)
        return
    from .ccsds import write_tdm

    write_tdm(tdm_path, times_utc, np.reshape(los, (-1, 3)))


def track_sequence(seq_dir: str | Path, results_path: str | Path | None = None,
                   config_path: str | Path | None = None,
                   clusters_path: str | Path | None = None, mode: str | None = None,
                   progress: bool = True, *, workers: int | None = None,
                   skip_bad_frames: bool = False,
                   tdm_path: str | Path | None = None,
                   cold_start: bool = True) -> TrackSummary:
    """Run the pipeline over every frame of a sequence, in telemetry order.

    Args:
        seq_dir: the sequence directory (camera.toml, telemetry.csv, frames, hotspots.csv).
        results_path: the results CSV; default ``SEQUENCE/results.csv``.
        config_path: a pipeline TOML (see :func:`farnav.config.example_toml`); default: the
            defaults of ``mode``.
        clusters_path: also write every cluster of every frame here (docs/design.md columns).
        mode: ``"paper"`` or ``"robust"``; overrides the config file's mode.
        progress: show a progress bar on stderr.
        workers: frame decoding threads; default ``min(4, cpu count)``.
        skip_bad_frames: a frame that cannot be decoded, has the wrong size or is rejected by
            the core becomes a results row with status ``bad_frame`` and tracking goes on;
            without it such a frame stops the run and nothing is written.
        tdm_path: also write the lines of sight as a CCSDS TDM here
            (:func:`farnav.ccsds.write_tdm`).
        cold_start: in robust mode, aid the core with lost-in-space identification and the
            sparse-star mount filter (:mod:`farnav.lost_in_space`); False, and paper mode, give
            the core the telemetry as it is (frames without attitude become ``no_attitude``
            rows).

    Returns:
        Counts and timings of the run.

    Raises:
        SequenceError: a bad sequence directory (names file, row, field).
        ConfigError: a bad config file or camera.toml (names file and key).
        FrameError: a frame that cannot be decoded or has the wrong size (names the frame).
        OutputError: an output that is an input of the run, two outputs on one path, or an
            output that cannot be written (checked before any frame is read).
    """
    t_start = time.perf_counter()
    config = _resolve_config(config_path, mode)
    seq = Sequence.open(seq_dir)
    results_path = Path(results_path) if results_path is not None else seq.root / "results.csv"
    clusters_path = Path(clusters_path) if clusters_path is not None else None
    workers = max(1, workers if workers is not None else min(4, os.cpu_count() or 1))
    check_outputs({"-o/--output": results_path, "--clusters": clusters_path,
                   "--tdm": tdm_path}, sequence=seq.root,
                  inputs=[config_path, *(fr.path for fr in seq.frames)])

    # Decoding starts before the pipeline is built, which takes a few tenths of a second.
    decoded = _DecodeAhead(seq, workers, keep_errors=skip_bad_frames)
    pipe, cold = _build_pipeline(seq, config, config_path, cold_start, decoded)

    n_stars: list[int] = []
    n_found = n_att = hot_last = hot_max = n_bad = 0
    overflows: dict[str, int] = {}
    resets = time_discontinuities(seq)
    q_cam_last = None
    tdm_times: list[str] = []
    tdm_los: list[np.ndarray] = []
    core_s = 0.0
    t_loop = time.perf_counter()
    clusters_cm = (atomic_write(clusters_path) if clusters_path is not None
                   else contextlib.nullcontext())
    with contextlib.closing(decoded), atomic_write(results_path) as rfh, clusters_cm as cfh:
        rw = csv.writer(rfh, lineterminator="\n")
        rw.writerow(RESULTS_ALL_COLUMNS)
        cw = None
        if cfh is not None:
            cw = csv.writer(cfh, lineterminator="\n")
            cw.writerow(CLUSTER_COLUMNS)
        bar = tqdm(total=len(seq), desc="track", unit="frame", disable=not progress)
        try:
            reset_due = False
            for fr, image in zip(seq.frames, decoded):
                reset_due |= fr.index in resets  # kept across frames without attitude
                t0 = time.perf_counter()
                bad = isinstance(image, FrameError)
                if reset_due and not bad:
                    # Before the cold start, which feeds the core relative to its mount.
                    pipe.reset()
                    reset_due = False
                aid = None if bad else cold.before(image, fr.t_j2000_s, fr.q_body_from_j2000,
                                                   pipe.q_cam_from_body)
                if aid is not None and aid.q_body_for_core is None:
                    rw.writerow(_no_attitude_row(fr.frame, fr.time_utc, q_cam_last))
                    n_stars.append(0)
                    bar.update(1)
                    continue
                q_mount_before = pipe.q_cam_from_body
                try:
                    if bad:
                        raise image
                    r = pipe.process(image, fr.t_j2000_s, aid.q_body_for_core, fr.v_j2000_mps)
                except FrameError as exc:
                    if not skip_bad_frames:
                        raise FrameError(f"rejected by the pipeline: {exc} (nothing was written; "
                                         "--skip-bad-frames tracks on without it)",
                                         path=fr.path) from exc
                    rw.writerow(_bad_frame_row(fr.frame, fr.time_utc, fr.q_body_from_j2000,
                                               pipe.q_cam_from_body))
                    n_bad += 1
                    bar.update(1)
                    continue
                except InputError as exc:
                    raise SequenceError(f"rejected by the pipeline: {exc}",
                                        path=seq.telemetry_path, row=fr.row) from exc
                core_s += time.perf_counter() - t0
                extra = cold.after(fr.t_j2000_s, fr.q_body_from_j2000, aid, r, q_mount_before,
                                   pipe.q_cam_from_body)
                over = _note_overflows(overflows, fr.frame, r.stats)
                rw.writerow(_results_row(fr.frame, fr.time_utc, r, extra, over))
                q_cam_last = (r.q_cam_from_j2000 if extra.get("q_cam_from_j2000") is None
                              else extra["q_cam_from_j2000"])
                if tdm_path is not None and r.target_found:
                    tdm_times.append(fr.time_utc)
                    los = extra.get("los_j2000")
                    tdm_los.append(np.asarray(r.los_j2000 if los is None else los, dtype=float))
                if cw is not None:
                    _write_clusters(cw, fr.frame, r.clusters)
                n_found += bool(r.target_found)
                n_att += bool(r.attitude_updated)
                n_stars.append(int(r.n_stars))
                hot_last = int(r.n_hotspots)
                hot_max = max(hot_max, hot_last)
                bar.update(1)
        finally:
            bar.close()
    if tdm_path is not None:
        _finish_tdm(tdm_path, tdm_times, tdm_los)
    t_end = time.perf_counter()
    return TrackSummary(
        sequence=seq.root, results_path=results_path, clusters_path=clusters_path,
        mode=config.mode, n_frames=len(n_stars) + n_bad, n_target_found=n_found,
        mean_stars=statistics.fmean(n_stars) if n_stars else float("nan"),
        median_stars=statistics.median(n_stars) if n_stars else float("nan"),
        n_attitude_updates=n_att, n_hotspots_last=hot_last, n_hotspots_max=hot_max,
        n_catalog_stars=pipe.n_catalog_stars, wall_time_s=t_end - t_start,
        loop_time_s=t_end - t_loop, core_time_s=core_s, decode_wait_s=decoded.wait_s,
        workers=workers, n_bad_frames=n_bad, overflows=overflows,
        telemetry_events={**telemetry_events(seq),
                          **({"tracker_resets": len(resets)} if resets else {})})



def _cold_start(pipe: Any, seq: Sequence, config: PipelineConfig, enabled: bool = True) -> Any:
    """The lost-in-space and sparse-star aid of a run over ``seq`` (see :func:`make_cold_start`);
    a database shipped next to camera.toml is used instead of the cache's."""
    own = seq.root / LOST_IN_SPACE_DATABASE
    return make_cold_start(seq.camera, seq.q_cam_from_body, seq.frames[0].t_j2000_s, config,
                           enabled=enabled, database_path=own if own.is_file() else None)


def make_cold_start(camera: Any, q_cam_from_body_prior: Any, t0_j2000_s: float,
                    config: PipelineConfig, *, enabled: bool = True,
                    database_path: Path | None = None) -> Any:
    """The cold-start aid of a run (:class:`farnav.lost_in_space.ColdStart`), its database
    loaded from ``database_path`` (refused when built for another camera or catalog) or from the
    cache (built on first use) for ``camera`` at the epoch of ``t0_j2000_s``; when not
    ``enabled``, a stand-in that passes the telemetry through.

    Raises:
        ConfigError: ``database_path`` holds a database of another camera or catalog.
    """
    from . import _core
    from .lost_in_space import ColdStart, PassThrough, StarDatabase
    from .pipeline import capacities_for, load_star_catalog

    if not enabled:
        return PassThrough()
    epoch = julian_epoch_year(t0_j2000_s)
    try:
        db = (StarDatabase.load(database_path, camera, epoch) if database_path is not None
              else StarDatabase.cached(camera, epoch))
    except ImportError:
        import warnings

        warnings.warn("tetra3rs is not installed: no lost-in-space identification (pip install "
                      "tetra3rs); frames without attitude are propagated or no_attitude",
                      RuntimeWarning, stacklevel=3)
        db = None
    detect_cfg = config.to_core_dict()["detect"]
    caps = capacities_for(camera)
    saturation = float(camera.saturation)

    def detect(image: np.ndarray) -> dict:
        clusters, _ = _core.detect(image, saturation, detect_cfg,
                                   {"max_clusters": caps["max_clusters"],
                                    "max_runs": caps["max_runs"]})
        return clusters

    return ColdStart(camera, db, load_star_catalog(config, t0_j2000_s), q_cam_from_body_prior,
                     config=config.cold_start, detect=detect, max_clusters=caps["max_clusters"])


_CAMERA_KEYS = ("width", "height", "principal_point", "focal_length_mm", "pixel_size_um",
                "radial", "tangential", "saturation")


def _with_source(exc: ConfigError, config_path: str | Path | None,
                 camera_toml: Path) -> ConfigError:
    """``exc`` (raised by the core, without a file) attributed to the file its key lives in."""
    if exc.path is not None:
        return exc
    key = exc.field or ""
    if key.split(".")[0] in PipelineConfig.robust().to_core_dict() and config_path is not None:
        out = ConfigError(str(exc), path=config_path)
    elif key.split(".")[-1] in _CAMERA_KEYS:
        out = ConfigError(str(exc), path=camera_toml)
    else:
        return exc
    out.field = exc.field
    return out
