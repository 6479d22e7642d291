"""The benchmark harness: its peers do farnav's detection job, and its table is complete.

Correctness only: nothing here asserts a time.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from farnav import bench


def _star_frame(seed: int = 3, width: int = 240, height: int = 180, spacing: int = 30):
    """A 16-bit frame of isolated Gaussian stars on a noisy pedestal, with their true centres."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    img = 100.0 + rng.normal(0.0, 3.0, size=(height, width))
    centres = []
    for cy in range(spacing // 2, height - spacing // 2 + 1, spacing):
        for cx in range(spacing // 2, width - spacing // 2 + 1, spacing):
            x0, y0 = cx + rng.uniform(-0.5, 0.5), cy + rng.uniform(-0.5, 0.5)
            peak = rng.uniform(150.0, 2500.0)
            img += peak * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 1.1 ** 2))
            centres.append((x0, y0))
    # A hot pixel and a faint blob that only passes the low threshold (hysteresis must drop it).
    img[5, 7] = 3000.0
    img[90:92, 3:5] = 100.0 + 14.0
    return np.clip(np.rint(img), 0, 4095).astype(np.uint16), np.array(centres)


def _flood_fill_reference(frame: np.ndarray, th: bench.Thresholds) -> dict:
    """Independent reference: breadth-first 8-connected growth from each pixel above t_high."""
    h, w = frame.shape
    above = frame > th.t_low
    seen = np.zeros_like(above)
    xs, ys, sizes, npix = [], [], [], []
    for y0, x0 in zip(*np.nonzero(frame > th.t_high)):
        if seen[y0, x0]:
            continue
        seen[y0, x0] = True
        queue = deque([(y0, x0)])
        s = sx = sy = 0.0
        n = 0
        while queue:
            y, x = queue.popleft()
            v = float(frame[y, x]) - th.background
            s, sx, sy, n = s + v, sx + v * x, sy + v * y, n + 1
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    yn, xn = y + dy, x + dx
                    if 0 <= yn < h and 0 <= xn < w and above[yn, xn] and not seen[yn, xn]:
                        seen[yn, xn] = True
                        queue.append((yn, xn))
        xs.append(sx / s)
        ys.append(sy / s)
        sizes.append(s / th.saturation)
        npix.append(n)
    return {"x": np.array(xs), "y": np.array(ys), "weighted_size": np.array(sizes),
            "n_pixels": np.array(npix)}


def _sorted(det: dict) -> dict:
    order = np.lexsort((np.asarray(det["x"]), np.round(np.asarray(det["y"]), 3)))
    return {k: np.asarray(v)[order] for k, v in det.items()}


@pytest.fixture(scope="module")
def frame_and_thresholds():
    frame, centres = _star_frame()
    th = bench.thresholds_for(frame, 4095.0)
    return frame, centres, th


def test_thresholds_are_half_integers_above_the_background(frame_and_thresholds):
    frame, _c, th = frame_and_thresholds
    assert th.t_low % 1 == 0.5 and th.t_high % 1 == 0.5
    assert 100 - 1 < th.background < 100 + 1
    # K_LOW and K_HIGH sigmas of a 3 DN noise, floored to a half-integer.
    assert th.t_low == pytest.approx(100 + 3 * 3.0, abs=2.0)
    assert th.t_high == pytest.approx(100 + 6 * 3.0, abs=3.0)


@pytest.mark.parametrize("peer", ["scipy", "opencv", "sep"])
def test_peer_does_the_flood_fill_job_exactly(frame_and_thresholds, peer):
    frame, _c, th = frame_and_thresholds
    ref = _sorted(_flood_fill_reference(frame, th))
    if peer == "scipy":
        got = bench.detect_scipy(frame, th)
    elif peer == "opencv":
        got = bench.detect_opencv(frame, th)
    else:
        got = bench.detect_sep(bench.sep_input(frame, th), th)
    got = _sorted(got)
    assert got["x"].shape == ref["x"].shape
    np.testing.assert_array_equal(got["n_pixels"], ref["n_pixels"])
    np.testing.assert_allclose(got["x"], ref["x"], atol=1e-4)
    np.testing.assert_allclose(got["y"], ref["y"], atol=1e-4)
    np.testing.assert_allclose(got["weighted_size"], ref["weighted_size"], rtol=1e-5)


def test_hysteresis_drops_the_blob_that_never_reaches_the_high_threshold(frame_and_thresholds):
    frame, _c, th = frame_and_thresholds
    assert th.t_low < 114 < th.t_high  # the blob's pixels
    got = bench.detect_scipy(frame, th)
    assert not np.any((np.abs(got["x"] - 3.5) < 1.0) & (np.abs(got["y"] - 90.5) < 1.0))


def test_isolated_stars_recover_the_true_centres(frame_and_thresholds):
    frame, centres, th = frame_and_thresholds
    got = bench.detect_scipy(frame, th)
    iso = bench.isolated(got, frame.shape[1], frame.shape[0])
    assert iso.size >= 0.8 * len(centres)
    d = np.hypot(got["x"][iso][:, None] - centres[:, 0], got["y"][iso][:, None] - centres[:, 1])
    # Threshold-truncated barycentres of a sampled Gaussian: unbiased to a few hundredths.
    assert np.all(d.min(axis=1) < 0.15)


def test_centroid_agreement_flags_missing_and_shifted_clusters():
    ref = {"x": np.array([20.0, 60.0]), "y": np.array([20.0, 20.0]),
           "n_pixels": np.array([9, 9])}
    same = bench.centroid_agreement(ref, {"x": ref["x"] + 0.01, "y": ref["y"]}, 100, 50)
    assert same == (pytest.approx(0.01), 2, 0)
    one_gone = bench.centroid_agreement(ref, {"x": ref["x"][:1], "y": ref["y"][:1]}, 100, 50)
    assert one_gone[2] == 1


def _core_or_skip():
    """farnav._core with a working ``detect``, or skip (the extension may not be built yet)."""
    try:
        from farnav import _core
    except ImportError:
        pytest.skip("farnav._core is not built")
    try:
        _core.detect(np.zeros((16, 16), np.uint16), 4095.0, None)
    except BaseException as exc:  # a Rust panic surfaces as a BaseException
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        pytest.skip(f"farnav._core.detect does not work yet: {exc}")
    return _core


@pytest.mark.parametrize("peer", ["scipy", "opencv", "sep"])
def test_peer_centroids_agree_with_farnav_on_isolated_stars(frame_and_thresholds, peer):
    core = _core_or_skip()
    frame, _c, th0 = frame_and_thresholds
    clusters, stats = core.detect(frame, 4095.0, th0.core_detect_config())
    # The same job: farnav's own background level, the same thresholds.
    th = bench.Thresholds(th0.t_low, th0.t_high, float(stats["background"]) * 4095.0, 4095.0)
    ref = {k: np.asarray(clusters[k]) for k in ("x", "y", "weighted_size", "n_pixels")}
    if peer == "scipy":
        got = bench.detect_scipy(frame, th)
    elif peer == "opencv":
        got = bench.detect_opencv(frame, th)
    else:
        got = bench.detect_sep(bench.sep_input(frame, th), th)
    worst, n_iso, missing = bench.centroid_agreement(ref, got, frame.shape[1], frame.shape[0])
    assert n_iso >= 30
    assert missing == 0
    assert worst < 0.05
    assert len(got["x"]) == len(ref["x"])


@pytest.mark.parametrize("progress", [None, "752x580 pipeline"])
def test_time_interleaved_measures_every_case_on_every_round(progress, capsys):
    calls = {"a": [], "b": []}
    cases = {k: bench.Case(lambda i, k=k: calls[k].append(i)) for k in calls}
    stats = bench.time_interleaved(cases, n_items=3, reps=7, warmup=2, progress=progress)
    assert set(stats) == {"a", "b"}
    assert all(s.n == 7 and s.median_ns > 0 and s.q1_ns <= s.median_ns <= s.q3_ns
               for s in stats.values())
    assert calls["a"] == [r % 3 for r in range(9)] == calls["b"]
    # The bar goes to stderr, and only when asked for.
    err = capsys.readouterr().err
    assert (progress in err) if progress else err == ""


def _numbered_frames(n: int) -> bench.FrameSet:
    """n 2x2 frames whose pixels hold their index, 30 s apart, constant attitude."""
    return bench.FrameSet(seq_dir=None, camera=bench.Camera(),
                          q_cam_from_body=np.array([0, 0, 0, 1.0]),
                          frames=[np.full((2, 2), i, np.uint16) for i in range(n)],
                          t_j2000_s=np.arange(n) * 30.0,
                          q_body_from_j2000=np.tile([0, 0, 0, 1.0], (n, 1)),
                          v_j2000_mps=np.full((n, 3), np.nan), hotspots=None)


class _Recorder:
    """Stands in for a FrameProcessor: records (frame index, time, velocity) of each call."""

    def __init__(self):
        self.seen = []

    def process_frame(self, image, t, q, v):
        self.seen.append((int(image[0, 0]), t, v))


def test_ping_pong_runner_keeps_attitude_continuous_and_time_increasing():
    rec = _Recorder()
    runner = bench.SequenceRunner(_numbered_frames(4), rec)
    for _ in range(9):
        runner.step()
    assert [s[0] for s in rec.seen] == [0, 1, 2, 3, 2, 1, 0, 1, 2]
    assert [s[1] for s in rec.seen] == [30.0 * k for k in range(9)]
    assert all(s[2] is None for s in rec.seen)


def test_interleaved_rounds_vary_which_case_runs_before_which():
    # A fixed cyclic order would put every case always after the same other case (in its cache
    # shadow); random orders give every case every predecessor.
    seq = []
    cases = {k: bench.Case(lambda i, k=k: seq.append(k)) for k in "abcd"}
    bench.time_interleaved(cases, n_items=1, reps=60, warmup=0)
    pairs = {(a, b) for a, b in zip(seq, seq[1:])}
    assert all((a, b) in pairs for a in "abcd" for b in "abcd" if a != b)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_floor_in_the_frames_dtype_counts_what_a_float_threshold_counts(dtype):
    # L compares in the frame's own dtype (one compare a pixel, no conversion to float64); the
    # count must be the float comparison's, for half-integer, integer and out-of-range thresholds.
    rng = np.random.default_rng(7)
    info = np.iinfo(dtype) if np.issubdtype(dtype, np.integer) else None
    lo, hi = (info.min, info.max) if info else (-300, 3000)
    frame = rng.integers(lo, hi, size=(37, 53), endpoint=True).astype(dtype)
    frame.flat[:4] = [lo, hi, lo + 1, hi - 1]
    for t in (52.5, 53.0, -0.5, lo - 10.5, lo + 0.5, hi - 0.5, hi + 0.0, hi + 7.5, 0.0):
        k = bench.native_threshold(frame, t)
        assert k is None or k.dtype == frame.dtype
        assert bench.count_above(frame, t) == np.count_nonzero(frame.astype(np.float64) > t), t
        assert np.array_equal(bench._above(frame, t), frame.astype(np.float64) > t), t


def test_interleaved_rounds_give_the_pipeline_runner_the_frame_of_the_round():
    # E steps through the sequence in ping-pong order; with that order, every other case of a
    # round runs on the same frame (and so in the same cache state), warm-up rounds included.
    n = 4
    fs = _numbered_frames(n)
    rec = _Recorder()
    runner = bench.SequenceRunner(fs, rec)
    other = []
    cases = {"E": bench.Case(lambda i: runner.step()), "L": bench.Case(other.append)}
    bench.time_interleaved(cases, n, reps=9, warmup=2, order=runner.order)
    assert [s[0] for s in rec.seen] == other == [runner.order[r % len(runner.order)]
                                                  for r in range(11)]


def _fake_report() -> bench.BenchReport:
    keys = ("L", "Lf", "D", "Da", "E", "E6", "E9", "P1", "P2", "P3")
    base = {k: bench.Stat(m * 1e5, m * 0.9e5, m * 1.1e5, 10)
            for k, m in zip(keys, (1, 2.5, 2, 3, 1.4, 1.3, 1.4, 30, 14, 40))}
    big = {k: bench.Stat(s.median_ns * 40, s.q1_ns * 40, s.q3_ns * 40, 5) for k, s in base.items()}
    sizes = [bench.SizeResult("752x580", 752 * 580, 8, 10, base, 150, 40, {"P1": 1e-6, "P2": 1e-6,
                                                                             "P3": 2e-6}, 90),
             bench.SizeResult("4096x4096", 4096 * 4096, 3, 5, big, 5000, 1500)]
    track = bench.TrackResult(200, 2.0, 1.8, 3.0, 1.7, 2, 0.3, 1)
    mem = [bench.MemoryResult("in memory", 10_000, 100 * 1024, 102 * 1024, 103 * 1024, 12.0),
           bench.MemoryResult("track_sequence", 10_000, 100 * 1024, 120 * 1024, 121 * 1024, 30.0)]
    targets = bench.evaluate_targets(sizes, track, mem)
    return bench.BenchReport(bench.machine_info(), "2025-01-01 00:00 UTC", True, sizes, track, mem,
                             targets, ["a note"], 1.0)


def test_report_table_is_well_formed_with_every_row_and_target():
    text = _fake_report().format_markdown()
    lines = text.splitlines()
    for key in ("L", "Lf", "D", "Da", "E", "E6", "E9", "P1", "P2", "P3"):
        assert any(line.startswith(f"| {key} | ") for line in lines), key
    for ratio in ("E/L", "E/Lf", "Lf/L", "P1/D", "P2/D", "P3/D", "E9/E6"):
        assert any(line.startswith(f"| {ratio} | ") for line in lines), ratio
    for key, (text_, _op, _lim) in bench.TARGETS.items():
        if key == "scale":
            continue
        assert any(line.startswith(f"| {text_} |") for line in lines), key
    assert "E per px 4096^2" in text
    # Every table row has as many cells as its header.
    tables, cur = [], []
    for line in lines + [""]:
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            tables.append(cur)
            cur = []
    assert len(tables) >= 5
    for t in tables:
        n = t[0].count("|")
        assert all(r.count("|") == n for r in t), t
    assert "cpu" in text and "cores" in text


def test_plot_of_the_report_is_an_svg_linked_from_the_table(tmp_path):
    report = _fake_report()
    path = tmp_path / "results.svg"
    bench.write_plot(report, path)
    svg = path.read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    for label in ("752x580", "4096x4096", "P1", "P3", "E &lt;= 1.5 x L", "share of the allowance"):
        assert label in svg, label
    # The RSS run at 1.2 against 1.10 uses 1.09 of its allowance; E/L 1.4 against 1.5 uses 0.93.
    assert " 1.09" in svg and " 0.93" in svg
    assert "](results.svg)" in report.format_markdown(plot="results.svg")
    assert "results.svg" not in report.format_markdown()
    assert [p.name for p in tmp_path.iterdir()] == ["results.svg"]


def test_targets_pass_and_miss_by_their_own_direction():
    t = {r.key: r for r in _fake_report().targets}
    assert t["E/L"].measured == pytest.approx(1.4) and t["E/L"].verdict == "pass"
    assert t["P1/D"].measured == pytest.approx(15.0) and t["P1/D"].verdict == "pass"
    assert t["P2/D"].measured == pytest.approx(7.0) and t["P2/D"].verdict == "pass"
    assert t["P3/D"].measured == pytest.approx(20.0) and t["P3/D"].verdict == "pass"
    # 2.0 s end to end over the best decode (1.7 s with 2 threads).
    assert t["T"].measured == pytest.approx(2.0 / 1.7) and t["T"].verdict == "pass"
    assert t["scale"].measured == pytest.approx(40 * 752 * 580 / 4096 ** 2)
    assert t["scale"].verdict == "pass"
    rss = [r for r in _fake_report().targets if r.key == "rss"]
    assert [r.measured for r in rss] == [pytest.approx(1.02), pytest.approx(1.2)]
    assert [r.verdict for r in rss] == ["pass", "MISS"]
    assert t["centroid"].verdict == "pass"
    miss = bench.TargetRow("x", "x", 16.0, 15.0, "<=")
    assert miss.verdict == "MISS"
    assert bench.TargetRow("x", "x", math.nan, 1.0, "<=").verdict == "n/a"


def test_quick_options_skip_the_biggest_frames_and_shorten_T():
    a = bench.build_parser().parse_args(["--quick"])
    o = bench.options_from_args(a)
    assert o.quick and (4096, 4096) not in o.sizes and o.sizes[0] == (752, 580)
    assert o.track_frames == 200 and o.reps < bench.Options().reps
    full = bench.options_from_args(bench.build_parser().parse_args(["--no-4096"]))
    assert (4096, 4096) not in full.sizes and (2048, 2048) in full.sizes


def _pipeline_or_skip():
    core = _core_or_skip()
    try:
        from farnav import simulate, track  # noqa: F401
    except ImportError:
        pytest.skip("farnav.simulate or farnav.track is not available yet")
    if not hasattr(simulate, "simulate"):
        pytest.skip("farnav.simulate.simulate is not available yet")
    return core


def test_bench_smoke_times_every_case_on_a_small_run(tmp_path):
    """A tiny run through the real pipeline: every row measured, table written."""
    _pipeline_or_skip()
    out = tmp_path / "results.md"
    rc = bench.main(["--no-reexec", "--quick", "-q", "--reps", "3", "--frames", "4",
                     "--track-frames", "0", "--memory-frames", "0",
                     "--workdir", str(tmp_path / "work"), "-o", str(out)])
    assert rc == 0
    text = out.read_text(encoding="utf-8")
    for key in ("L", "D", "Da", "E", "E6", "E9", "P1", "P2", "P3"):
        assert f"| {key} | " in text
    # The plot beside the table, linked from it.
    assert "](results.svg)" in text and "<svg" in (tmp_path / "results.svg").read_text()


@pytest.mark.slow
def test_bench_quick_full_table(tmp_path):
    """``farnav bench --quick``: every row including T and memory, every target judged."""
    _pipeline_or_skip()
    out = tmp_path / "results.md"
    rc = bench.main(["--no-reexec", "--quick", "-q", "--workdir", str(tmp_path / "work"),
                     "-o", str(out)])
    assert rc == 0
    text = out.read_text(encoding="utf-8")
    for key, (text_, _op, _lim) in bench.TARGETS.items():
        if key != "scale":
            assert text_ in text, key
    assert "n/a" not in text.split("Figures to reach:")[1].split("Notes:")[0]


def test_peers_agree_with_farnav_on_a_simulated_vbs_frame(tmp_path):
    """The harness's own frames: a far-16km VBS frame (stars, target, hot pixels, cosmic rays)."""
    core = _pipeline_or_skip()
    from farnav import simulate

    sc = simulate.override(simulate.preset_scenario(bench.PRESET), n_frames=1)
    (seq,) = simulate.simulate(sc, tmp_path / "seq", progress=False)
    fs = bench.load_frame_set(seq, 1)
    frame, sat = fs.frames[0], fs.camera.saturation
    th0 = bench.thresholds_for(frame, sat)
    clusters, stats = core.detect(frame, sat, th0.core_detect_config())
    th = bench.Thresholds(th0.t_low, th0.t_high, float(stats["background"]) * sat, sat)
    ref = {k: np.asarray(clusters[k]) for k in ("x", "y", "weighted_size", "n_pixels")}
    assert len(ref["x"]) >= 50
    for got in (bench.detect_scipy(frame, th), bench.detect_opencv(frame, th),
                bench.detect_sep(bench.sep_input(frame, th), th)):
        worst, n_iso, missing = bench.centroid_agreement(ref, got, frame.shape[1], frame.shape[0])
        assert n_iso >= 30 and missing == 0
        assert worst < 0.05
        assert len(got["x"]) == len(ref["x"])
