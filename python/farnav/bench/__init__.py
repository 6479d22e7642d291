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

The package: :mod:`~farnav.bench.cases` (the rendered frame sets, catalogs, capacities and the
pipeline runner), :mod:`~farnav.bench.peers` (the floor and the scipy, OpenCV and SEP detectors
with their thresholds and the centroid agreement), :mod:`~farnav.bench.timing` (interleaved
timing, the per-size, T and memory measurements), :mod:`~farnav.bench.report` (the figures to
reach, the markdown table and the plot) and :mod:`~farnav.bench.cli` (options, the run, the
command line). Everything is re-exported here: ``farnav.bench.X`` is the public path.
"""

from __future__ import annotations

# timing first: it sets the single-thread variables for this process and every one it starts.
from .timing import (Case, MemoryResult, SizeResult, Stat, TrackResult,  # isort: skip
                     measure_memory, measure_size, measure_track, memory_run, memory_track_run,
                     time_interleaved)
from ..camera import Camera
from .cases import (BIG_SIZES, PRESET, VBS_SIZE, FrameSet, SequenceRunner, capacities_for,
                    count_clusters, load_catalog, load_frame_set, long_sequence, make_processor,
                    render)
from .cli import Options, build_parser, default_results_path, main, options_from_args, run_bench
from .peers import (K_HIGH, K_LOW, Thresholds, centroid_agreement, count_above, detect_farnav,
                    detect_opencv, detect_scipy, detect_sep, isolated, native_threshold,
                    sep_input, thresholds_for)
from .peers import _above  # noqa: F401  (the tests compare it with numpy's float compare)
from .report import (TARGETS, BenchReport, TargetRow, evaluate_targets, machine_info,
                     plot_report, write_plot)

__all__ = [
    "BIG_SIZES", "K_HIGH", "K_LOW", "PRESET", "TARGETS", "VBS_SIZE", "BenchReport", "Camera",
    "Case", "FrameSet", "MemoryResult", "Options", "SequenceRunner", "SizeResult", "Stat",
    "TargetRow", "Thresholds", "TrackResult", "build_parser", "capacities_for",
    "centroid_agreement", "count_above", "count_clusters", "default_results_path",
    "detect_farnav", "detect_opencv", "detect_scipy", "detect_sep", "evaluate_targets",
    "isolated", "load_catalog", "load_frame_set", "long_sequence", "machine_info", "main",
    "make_processor", "measure_memory", "measure_size", "measure_track", "memory_run",
    "memory_track_run", "native_threshold", "options_from_args", "plot_report", "render",
    "run_bench", "sep_input", "thresholds_for", "time_interleaved", "write_plot",
]
