"""The work of one campaign task, on a worker: simulate one run in memory, track it in each mode,
score it, and return the per-frame table. Nothing is written to disk (the worker may not share a
filesystem with the client).

Each frame is rendered once and handed to one :class:`~farnav.pipeline.Pipeline` per mode, so
frames never pile up in memory and the simulation is shared by the modes.
"""

from __future__ import annotations

import functools
import math
import os
import time
import traceback
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import spec as fmt
from ..config import PipelineConfig
from ..evaluate import Results, Run, Truth, compute_frame_errors, metrics_for
from .navigation import navigate_run, navigation_inputs

FRAME_COLUMNS = (
    "run_id", "preset", "day", "seed", "mode", "frame", "time_utc", "t_j2000_s",
    "target_visible", "target_found", "hit", "false_target", "dist_px", "x_err_px", "y_err_px",
    "x_err_arcsec", "y_err_arcsec", "attitude_err_arcsec", "settled", "mount_err_arcsec",
    "mount_filter_err_arcsec", "range_m", "exposure_s", "eclipse", "target_mag",
    "phase_angle_deg", "n_stars_visible", "n_clusters", "n_stars", "n_hotspots",
    "attitude_updated", "status",
)
"""Columns of ``frames.parquet`` before the dispersed parameters (one column each)."""

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0


@dataclass(frozen=True)
class SimulatedFrame:
    """One frame of a simulated sequence, in memory.

    Attributes:
        index: frame number.
        image: the 16-bit image (rows = y).
        t_j2000_s: exposure mid-time, TT seconds since J2000.0.
        q_body_from_j2000: measured attitude telemetry (x, y, z, w).
        v_j2000_mps: chaser velocity, J2000, m/s.
        info: the simulator's per-frame truth values (``n_stars_visible`` ...).
    """

    index: int
    image: np.ndarray
    t_j2000_s: float
    q_body_from_j2000: np.ndarray
    v_j2000_mps: np.ndarray
    info: dict


def simulated_frames(sim: Any) -> Iterator[SimulatedFrame]:
    """The frames of a :class:`~farnav.simulate.SequenceSimulator` with their telemetry, rendered
    one at a time in memory (what ``write_sequence`` would write, without the files)."""
    from ..simulate.engine import iter_frames

    q_meas = sim.rot_body_measured.as_quat()
    for k, image, info in iter_frames(sim):
        yield SimulatedFrame(k, image, float(sim.t_j2000_s[k]), q_meas[k], sim.geom.v_c[k], info)


@functools.lru_cache(maxsize=8)
def _stars(mag_limit: float, epoch_jyear: float) -> Any:
    from ..catalog import load_hipparcos
    from ..pipeline import CATALOG_MAG_MARGIN

    return load_hipparcos(mag_limit=mag_limit + CATALOG_MAG_MARGIN, epoch_jyear=epoch_jyear)


def _pipeline(config: PipelineConfig, sim: Any) -> Any:
    """The pipeline ``farnav track`` would build for the sequence ``sim`` writes."""
    from ..pipeline import Pipeline

    stars = _stars(config.starid.mag_limit, fmt.julian_epoch_year(float(sim.t_j2000_s[0])))
    p = Pipeline(config, sim.w.camera, stars, sim.w.rot_mount_apriori.as_quat())
    if sim.sc.sequence.write_hotspots:
        s = sim.w.sensor
        p.set_hotspots(np.stack([s.hot_x, s.hot_y], axis=1).astype(float))
    return p


class _ResultColumns:
    """Results of one mode collected frame by frame into the arrays of ``evaluate.Results``."""

    def __init__(self, n: int):
        self.found = np.zeros(n, bool)
        self.target_px = np.full((n, 2), math.nan)
        self.los = np.full((n, 3), math.nan)
        self.q = np.full((n, 4), math.nan)
        self.q_mount = np.full((n, 4), math.nan)
        self.q_abr = np.full((n, 4), math.nan)
        self.counts = np.zeros((n, 3))
        self.updated = np.zeros(n, bool)
        self.conf = np.full(n, math.nan)
        self.flags = np.full(n, math.nan)
        self.status: list[str] = [""] * n

    def add(self, k: int, r: Any) -> None:
        if r.target_found:
            self.found[k] = True
            self.target_px[k] = (r.target_x, r.target_y)
            self.los[k] = np.asarray(r.los_j2000, float)
            self.conf[k] = float(r.target_confidence)
            self.flags[k] = float(r.target_flags)
        self.q[k] = np.asarray(r.q_cam_from_j2000, float)
        self.q_mount[k] = np.asarray(r.q_cam_from_body, float)
        self.q_abr[k] = np.asarray(r.q_aberration, float)
        self.counts[k] = (r.n_clusters, r.n_stars, r.n_hotspots)
        self.updated[k] = bool(r.attitude_updated)
        self.status[k] = str(r.status)

    def results(self) -> Results:
        n = len(self.found)
        return Results(found=self.found, target_px=self.target_px, los_j2000=self.los,
                       q_cam_from_j2000=self.q, n_clusters=self.counts[:, 0],
                       n_stars=self.counts[:, 1], n_hotspots=self.counts[:, 2],
                       q_cam_from_body=self.q_mount, q_aberration=self.q_abr,
                       target_confidence=self.conf, target_flags=self.flags,
                       status=tuple(self.status), rows=np.arange(1, n + 1),
                       columns=("in-memory",))


def track_frames(frames: Iterable[SimulatedFrame], pipelines: dict[str, Any],
                 n_frames: int, aids: dict[str, Any] | None = None
                 ) -> dict[str, tuple[Results, np.ndarray]]:
    """Run each pipeline over in-memory frames, in order; per mode the results as
    :class:`farnav.evaluate.Results` (what ``farnav track`` would write, without the CSV) and
    the ``attitude_updated`` flags (n,).

    Args:
        frames: the frames (image + telemetry), in time order.
        pipelines: mode -> :class:`~farnav.pipeline.Pipeline`, each fed every frame.
        n_frames: number of frames.
        aids: mode -> cold-start aid (:func:`farnav.track.make_cold_start`); a mode without one
            gets the telemetry as it is.
    """
    from ..lost_in_space import AidedResult, PassThrough

    aids = aids or {}
    cols = {mode: _ResultColumns(n_frames) for mode in pipelines}
    for fr in frames:
        for mode, pipe in pipelines.items():
            # The cold start farnav track runs (farnav.lost_in_space), so that both score alike.
            aid = aids.get(mode) or PassThrough()
            before = aid.before(fr.image, fr.t_j2000_s, fr.q_body_from_j2000,
                                pipe.q_cam_from_body)
            if before.q_body_for_core is None:
                cols[mode].status[fr.index] = "no_attitude"  # no attitude by any means
                continue
            q_mount = pipe.q_cam_from_body
            r = pipe.process(fr.image, fr.t_j2000_s, before.q_body_for_core, fr.v_j2000_mps)
            extra = aid.after(fr.t_j2000_s, fr.q_body_from_j2000, before, r, q_mount,
                              pipe.q_cam_from_body)
            cols[mode].add(fr.index, AidedResult(r, extra))
    return {mode: (c.results(), c.updated) for mode, c in cols.items()}


def _truth(sim: Any) -> Truth:
    """The truth columns ``evaluate`` reads from truth.csv, straight from the simulator."""
    g = sim.geom
    n = sim.n_frames
    vis = np.asarray(sim.target_visible, bool)
    px = np.where(vis[:, None], sim.target_px, math.nan)
    los = np.where(vis[:, None], g.los, math.nan)
    q_mount = np.repeat(sim.w.rot_mount_true.as_quat().reshape(1, 4), n, axis=0)
    return Truth(visible=vis, target_px=px, los_j2000=los, q_cam_from_j2000=sim.cam_quat,
                 range_m=np.asarray(g.range_m, float), q_cam_from_body=q_mount,
                 n_stars_visible=np.zeros(n), q_aberration_true=None, columns=("in-memory",))


PROGRESS_EVERY = 100
"""A task reports its progress to the client every this many frames."""


def _progress_reporter(topic: str | None, run_id: str) -> Any:
    """A function ``report(n_frames)`` logging progress events to the client through the dask
    worker's event log, or doing nothing outside a worker."""
    if topic is None:
        return lambda n: None
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return lambda n: None

    def report(n: int) -> None:
        try:
            worker.log_event(topic, {"run_id": run_id, "frames": int(n)})
        except Exception:  # progress is cosmetic: never fail a run over it
            pass

    return report


def run_task(run: Any, modes: tuple[str, ...], renderer: str,
             fault: dict | None = None, progress_topic: str | None = None,
             navigation: bool = False, keep_los: bool = False,
             save_sequence: bool = False) -> dict:
    """Simulate one run in memory, track it in each mode, score it (and navigate it).

    Args:
        run: a :class:`~farnav.campaign.spec.RunSpec`.
        modes: pipeline modes.
        renderer: "fast" or "reference".
        fault: test hook: ``{"kill_once": path}`` kills the worker process the first time (when
            ``path`` does not exist yet, creating it), ``{"raise": run_id}`` raises in that run.
        progress_topic: dask event topic to report frames done on (every
            :data:`PROGRESS_EVERY`), or None.
        navigation: also navigate each mode's lines of sight
            (:mod:`farnav.campaign.navigation`): ``nav_*`` frame columns and metrics.
        keep_los: also return each mode's lines of sight, ``"los_j2000": {mode: (n, 3)}``
            (J2000, NaN where none was reported), to navigate them again (benchmarks).
        save_sequence: also return the run as the sequence directory ``farnav simulate``
            writes, packed as an uncompressed tar (``"sequence_tar"``, bytes): the client, which
            may not share a filesystem with the worker, unpacks it.

    Returns:
        ``{"run_id", "frames": {column: array}, "metrics": {mode: evaluate metrics},
        "n_frames", "seconds", "cpu_seconds", "worker_pid"}`` (wall and CPU time of the task).
    """
    if fault:
        _inject(fault, run.run_id)
    t0 = time.perf_counter()
    c0 = time.process_time()
    from ..simulate.engine import SequenceSimulator, World

    world = World(run.scenario, fast_render=(renderer == "fast"))
    sim = SequenceSimulator(world, run.day or 0)
    n = sim.n_frames
    pipelines = {m: _pipeline(PipelineConfig.for_mode(m), sim) for m in modes}
    n_stars_visible = np.zeros(n)

    report = _progress_reporter(progress_topic, run.run_id)

    def frames() -> Iterator[SimulatedFrame]:
        for fr in simulated_frames(sim):
            n_stars_visible[fr.index] = fr.info["n_stars_visible"]
            if fr.index and fr.index % PROGRESS_EVERY == 0:
                report(PROGRESS_EVERY)
            yield fr

    from ..track import make_cold_start

    aids = {m: make_cold_start(sim.w.camera, sim.w.rot_mount_apriori.as_quat(),
                               float(sim.t_j2000_s[0]), PipelineConfig.for_mode(m),
                               enabled=(m == "robust")) for m in modes}
    tracked = track_frames(frames(), pipelines, n, aids)
    truth = _truth(sim)
    truth = Truth(**{**truth.__dict__, "n_stars_visible": n_stars_visible})
    frame_names = tuple(f"frames/{k:06d}.png" for k in range(n))
    q_meas = sim.rot_body_measured.as_quat()
    times = [sim.frame_time_utc(k) for k in range(n)]
    cols: dict[str, list] = {c: [] for c in FRAME_COLUMNS}
    extra: dict[str, list] = {}
    metrics = {}
    nav_inputs = None
    for mode in modes:
        r = Run(name=run.run_id, seq_dir=Path(run.run_id), results_path=Path(f"{mode}.csv"),
                camera=sim.w.camera, q_cam_from_body_apriori=sim.w.rot_mount_apriori.as_quat(),
                frames=frame_names, t_j2000_s=np.asarray(sim.t_j2000_s, float),
                q_body_from_j2000=q_meas, results=tracked[mode][0], truth=truth)
        fe = compute_frame_errors(r)
        metrics[mode] = metrics_for(r, fe)
        res, updated = tracked[mode]
        block = {
            "run_id": [run.run_id] * n, "preset": [run.preset] * n, "day": [run.day_name] * n,
            "seed": np.full(n, run.seed), "mode": [mode] * n, "frame": np.arange(n),
            "time_utc": times, "t_j2000_s": r.t_j2000_s,
            "target_visible": fe.visible, "target_found": fe.found, "hit": fe.hit,
            "false_target": fe.false_target, "dist_px": fe.dist_px,
            "x_err_px": fe.err_x_px, "y_err_px": fe.err_y_px,
            "x_err_arcsec": fe.err_x_rad * ARCSEC_PER_RAD,
            "y_err_arcsec": fe.err_y_rad * ARCSEC_PER_RAD,
            "attitude_err_arcsec": fe.attitude_err_arcsec, "settled": fe.settled,
            "mount_err_arcsec": fe.mount_err_arcsec,
            "mount_filter_err_arcsec": fe.mount_filter_err_arcsec,
            "range_m": truth.range_m, "exposure_s": np.asarray(sim.exposure_s, float),
            "eclipse": np.asarray(sim.eclipse, bool),
            "target_mag": np.asarray(sim.target_mag, float),
            "phase_angle_deg": np.degrees(np.asarray(sim.phase_rad, float)),
            "n_stars_visible": n_stars_visible.astype(np.int32),
            "n_clusters": res.n_clusters.astype(np.int32), "n_stars": res.n_stars.astype(np.int32),
            "n_hotspots": res.n_hotspots.astype(np.int32),
            "attitude_updated": updated,
            "status": list(res.status),
        }
        for c in FRAME_COLUMNS:
            cols[c].append(block[c])
        if navigation:
            if nav_inputs is None:
                nav_inputs = navigation_inputs(sim)
            nav_cols, nav_metrics = navigate_run(r.t_j2000_s, res.los_j2000, sim, nav_inputs)
            metrics[mode].update(nav_metrics)
            for c, v in nav_cols.items():
                extra.setdefault(c, []).append(v)
    out = {c: _concat(v) for c, v in cols.items()}
    out.update({c: _concat(v) for c, v in extra.items()})
    done = {"run_id": run.run_id, "frames": out, "metrics": metrics, "n_frames": n,
            "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
            "worker_pid": os.getpid()}
    if keep_los:
        done["los_j2000"] = {m: np.asarray(tracked[m][0].los_j2000, float) for m in modes}
    if save_sequence:
        done["sequence_tar"] = sequence_tar(sim)
    return done


def sequence_tar(sim: Any) -> bytes:
    """The sequence directory that ``farnav simulate`` writes for ``sim``, as tar bytes.

    The frames are rendered again (the renderer is deterministic: the same frames as those
    tracked), into a temporary directory of the worker.
    """
    import io
    import tarfile
    import tempfile

    from ..simulate.engine import write_sequence

    buf = io.BytesIO()
    with tempfile.TemporaryDirectory(prefix="farnav-campaign-") as td:
        seq = write_sequence(sim, Path(td) / "seq", progress=False)
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for f in sorted(seq.rglob("*")):
                tar.add(f, arcname=f.relative_to(seq).as_posix(), recursive=False)
    return buf.getvalue()


def unpack_sequence(data: bytes, out_dir: Path) -> Path:
    """Unpack :func:`sequence_tar` bytes into ``out_dir`` (replaced as a whole: unpacked beside
    it first, then renamed, so that an interrupted unpack leaves no half-written sequence)."""
    import io
    import shutil
    import tarfile
    import tempfile

    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
            if hasattr(tarfile, "data_filter"):
                tar.extractall(tmp, filter="data")
            else:  # Python < 3.11.4: the names come from our own worker
                tar.extractall(tmp)  # noqa: S202
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _concat(parts: list) -> Any:
    if isinstance(parts[0], list):
        return [x for p in parts for x in p]
    return np.concatenate([np.asarray(p) for p in parts])


def _inject(fault: dict, run_id: str) -> None:
    marker = fault.get("kill_once")
    if marker and (fault.get("run_id") in (None, run_id)):
        p = Path(marker)
        if not p.exists():
            p.write_text("killed once\n")
            os._exit(17)  # the worker process dies, as a lost machine would
    if fault.get("raise") == run_id:
        raise RuntimeError(f"injected failure in {run_id}")


def format_exception(exc: BaseException) -> str:
    """One line: type and message of a task's error."""
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()
