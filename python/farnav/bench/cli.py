"""``farnav bench`` / ``python -m farnav.bench``: options, the run of every measurement in order,
and the command line (which restarts the interpreter with one thread per kernel).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..spec import atomic_write
from .cases import (BIG_SIZES, VBS_SIZE, _seq_dir, capacities_for, count_clusters, load_catalog,
                    load_frame_set, render)
from .report import BenchReport, _ratio, evaluate_targets, machine_info, write_plot
from .timing import (_THREAD_VARS, MemoryResult, SizeResult, _child_env, measure_memory,
                     measure_size, measure_track)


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
    """``benchmarks/results.md`` of the source tree when run from inside it (an editable
    install run elsewhere does not write into the tree), else ./results.md."""
    root = Path(__file__).resolve().parents[3]
    cwd = Path.cwd().resolve()
    inside = cwd == root or root in cwd.parents
    if inside and (root / "benchmarks").is_dir() and (root / "Cargo.toml").is_file():
        return root / "benchmarks" / "results.md"
    return cwd / "results.md"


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

