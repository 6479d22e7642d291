"""Timing: interleaved medians of the per-frame cases, ``farnav track`` end to end against
decoding alone, and the RSS of long runs.

Every figure is a ratio of medians taken in one process, on the same frames, in one run, so that
the machine and its load cancel out.
"""

from __future__ import annotations

import csv
import gc
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

# Single-threaded kernels. These only take effect before numpy, scipy or OpenCV start their
# pools, which ``import farnav`` already does: :func:`farnav.bench.cli.main` re-executes itself
# with them set. Set here, on the first import of the package, for every process it starts.
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
for _var in _THREAD_VARS:
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from .cases import (FrameSet, SequenceRunner, _import_core, load_catalog,  # noqa: E402
                    load_frame_set, long_sequence, make_processor)
from .peers import (_single_thread_peers, centroid_agreement, count_above,  # noqa: E402
                    detect_farnav, detect_opencv, detect_scipy, detect_sep, native_threshold,
                    sep_input, thresholds_for)


# --------------------------------------------------------------------------------------------
# Interleaved timing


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
    src = str(Path(os.path.abspath(__file__)).parents[2])
    env["PYTHONPATH"] = os.pathsep.join([src] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH")
                                                else []))
    return env


def measure_track(seq_dir: Path, runs: int, work: Path) -> TrackResult:
    """Wall times of ``farnav track`` (CLI) and of decoding alone with the same threads, median
    over ``runs`` interleaved repetitions; the in-process call and the 1-thread decode once.

    One untimed decode pass first warms the page cache, so every case reads from memory.
    """
    from ..sequence import Sequence
    from ..track import track_sequence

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
        from ..track import _results_row as row_of  # the writer path of farnav track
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

    from ..track import track_sequence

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
