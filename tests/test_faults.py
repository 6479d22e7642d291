"""Fault injection in a long run: time jumps, near-repeated timestamps, a one-row attitude spike,
dropped frames, a frame from another camera, a burst of cosmic rays. The run completes, the
tracker is back on the target within a few frames of each fault, and the summary says what
happened."""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from synth import render_sequence, small_spec  # noqa: E402

from farnav.frames import read_frame, write_frame  # noqa: E402
from farnav.spec import format_utc, parse_utc  # noqa: E402
from farnav.track import track_sequence  # noqa: E402

pytestmark = pytest.mark.skipif(importlib.util.find_spec("farnav._core") is None,
                                reason="farnav._core (Rust extension) not built")

N_FRAMES = 56
RECOVERY_FRAMES = 4
"""A fault at frame k must be over by frame k + RECOVERY_FRAMES: the target reported there and
on every later frame until the next fault, within HIT_PX of the truth."""
HIT_PX = 2.0

# Frame index (of the rendered sequence) -> fault. Spaced by more than the recovery window.
FAULTS = {
    6: "attitude_spike",
    12: "short_step",
    18: "cosmic_rays",
    24: "other_camera",
    30: "dropped_frames",
    38: "time_jump",
    46: "cosmic_rays_burst",
}


def _read(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def _write(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def _cosmic_rays(path: Path, rng: np.random.Generator, n: int) -> None:
    img = read_frame(path).astype(np.int64)
    h, w = img.shape
    for _ in range(n):
        # A hit or a short streak at a random angle, saturating.
        x, y = rng.uniform(5, w - 5), rng.uniform(5, h - 5)
        a, length = rng.uniform(0, math.pi), rng.integers(1, 6)
        for s in range(int(length)):
            img[int(y + s * math.sin(a)), int(x + s * math.cos(a))] = 4095
    write_frame(path, img.astype(np.uint16))


@pytest.fixture(scope="module")
def faulty(tmp_path_factory) -> tuple[Path, dict[str, tuple[float, float]], list[str]]:
    """The rendered sequence with the faults injected; truth target by frame; dropped frames."""
    seq = tmp_path_factory.mktemp("faults") / "seq"
    render_sequence(seq, small_spec(n_frames=N_FRAMES, target_rate_px_s=(1.5, 0.5),
                                    target_start_px=(80.0, 90.0), seed=3))
    rng = np.random.default_rng(11)
    header, rows = _read(seq / "telemetry.csv")
    col = {c: i for i, c in enumerate(header)}
    qcols = [col[f"q_body_from_j2000_{a}"] for a in "xyzw"]
    drop: list[int] = []
    shift_s = 0.0
    for k, row in enumerate(rows):
        fault = FAULTS.get(k)
        t = parse_utc(row[col["time_utc"]])
        if fault == "attitude_spike":
            # One telemetry row 4 deg off: the image does not move, the attitude says it did.
            q = Rotation.from_rotvec(np.radians([0.0, 4.0, 0.0])) * Rotation.from_quat(
                [float(row[i]) for i in qcols])
            for i, v in zip(qcols, q.as_quat()):
                row[i] = repr(float(v))
        elif fault == "short_step":
            # Within a millisecond of the previous frame's time (the format's resolution).
            t = parse_utc(rows[k - 1][col["time_utc"]]) + 0.001 - shift_s
        elif fault in ("cosmic_rays", "cosmic_rays_burst"):
            for j in range(k, k + (3 if fault == "cosmic_rays_burst" else 1)):
                _cosmic_rays(seq / rows[j][col["frame"]], rng, 150)
        elif fault == "other_camera":
            write_frame(seq / row[col["frame"]], np.full((120, 160), 100, dtype=np.uint16))
        elif fault == "dropped_frames":
            drop += [k, k + 1, k + 2]
        elif fault == "time_jump":
            shift_s = 600.0  # the clock jumps forward 10 minutes and stays there
        row[col["time_utc"]] = format_utc(t + shift_s)
    kept = [r for k, r in enumerate(rows) if k not in drop]
    _write(seq / "telemetry.csv", header, kept)
    th, trows = _read(seq / "truth.csv")
    tc = {c: i for i, c in enumerate(th)}
    truth = {r[tc["frame"]]: (float(r[tc["target_x"]]), float(r[tc["target_y"]])) for r in trows}
    return seq, truth, [rows[k][col["frame"]] for k in drop]


def test_a_long_run_rides_through_faults(faulty, tmp_path):
    seq, truth, dropped = faulty
    out = tmp_path / "results.csv"
    s = track_sequence(seq, results_path=out, progress=False, skip_bad_frames=True)
    header, rows = _read(out)
    col = {c: i for i, c in enumerate(header)}
    assert len(rows) == N_FRAMES - len(dropped)
    frame_index = {f"frames/{k:06d}.png": k for k in range(N_FRAMES)}
    hit = {}
    for r in rows:
        k = frame_index[r[col["frame"]]]
        found = r[col["target_found"]] == "1"
        if found:
            tx, ty = truth[r[col["frame"]]]
            err = math.hypot(float(r[col["target_x"]]) - tx, float(r[col["target_y"]]) - ty)
            hit[k] = err < HIT_PX
        else:
            hit[k] = False
        if k == 24:
            assert r[col["status"]] == "bad_frame"
    faults = sorted(FAULTS)
    for i, k in enumerate(faults):
        end = faults[i + 1] if i + 1 < len(faults) else N_FRAMES
        after = [j for j in range(k + RECOVERY_FRAMES, end) if j in hit]
        assert after and all(hit[j] for j in after), (
            FAULTS[k], {j: hit.get(j) for j in range(k, end)})
    # Before the first fault the tracker is on the target too (after confirmation).
    assert all(hit[j] for j in range(3, faults[0]))
    # The summary says what happened.
    assert s.n_bad_frames == 1
    assert s.telemetry_events.get("time_gaps", 0) >= 2  # dropped frames, the jump
    assert s.telemetry_events.get("short_steps", 0) >= 1
    assert s.telemetry_events.get("attitude_jumps", 0) >= 2  # into and out of the spike
    # The near-repeated time and the clock jump reset the tracker; the dropped frames do not.
    assert s.telemetry_events.get("tracker_resets") == 2
    text = s.format()
    assert "bad frames       1 skipped" in text and "time gaps" in text
    assert "attitude jumps" in text and "short steps" in text
