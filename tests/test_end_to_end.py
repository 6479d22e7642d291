"""End to end: render a 40-frame sequence, run ``farnav track`` through the CLI, compare with truth.

The scene: the VBS camera slowly rotating (stars drift about 0.9 px a frame), a target moving
about 2.9 px a frame across the stars, three hot pixels (one listed in hotspots.csv), stars drawn
at their aberrated apparent directions, and a true camera mount about 1 px (0.025 deg) off the
identity that camera.toml claims, so the line of sight is only right to a pixel once the mount
has been estimated from the stars.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from synth import SynthSpec, read_rows, render_sequence  # noqa: E402

from farnav.cli import main  # noqa: E402

HAS_CORE = importlib.util.find_spec("farnav._core") is not None
pytestmark = pytest.mark.skipif(not HAS_CORE, reason="farnav._core (Rust extension) not built")

SPEC = SynthSpec(n_frames=40, mount_error_deg=(0.02, -0.015, 0.01), seed=7)
SETTLE_FRAMES = 5


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e") / "seq"
    truth = render_sequence(out, SPEC)
    return out, truth


def _score(results: Path, truth) -> dict[str, float]:
    _, rows = read_rows(results)
    assert len(rows) == SPEC.n_frames
    px_rad = math.atan(1.0 / SPEC.camera.fx)
    found = np.array([r["target_found"] == "1" for r in rows])
    los_err_px = np.full(len(rows), np.nan)
    pos_err_px = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        if found[i]:
            los = np.array([float(r[f"los_j2000_{c}"]) for c in "xyz"])
            cosang = np.clip(los @ truth.los_j2000[i] / np.linalg.norm(los), -1.0, 1.0)
            los_err_px[i] = math.acos(cosang) / px_rad
            pos_err_px[i] = math.hypot(float(r["target_x"]) - truth.target_px[i, 0],
                                       float(r["target_y"]) - truth.target_px[i, 1])
    late = slice(SETTLE_FRAMES, None)
    ok = found[late] & (los_err_px[late] < 1.0)
    return {
        "found_rate": float(found[late].mean()),
        "los_ok_rate": float(ok.mean()),
        "los_err_px": los_err_px[late][found[late]],
        "pos_err_px": pos_err_px[late][found[late]],
        "n_stars": np.array([int(r["n_stars"]) for r in rows]),
        "n_attitude_updates": int(sum(r["attitude_updated"] == "1" for r in rows)),
    }


def _describe(mode: str, s: dict) -> str:
    e = s["los_err_px"]
    stats = (f"LOS error median {np.median(e):.3f} px, max {np.max(e):.3f} px"
             if e.size else "no target reported")
    return (f"{mode}: target found in {100 * s['found_rate']:.1f} % of frames "
            f"{SETTLE_FRAMES}..{SPEC.n_frames - 1}; {stats}; "
            f"{s['n_attitude_updates']} attitude updates; median stars {np.median(s['n_stars'])}")


def test_robust_mode_finds_the_target_within_a_pixel(scene, tmp_path, capsys):
    seq, truth = scene
    results = tmp_path / "robust.csv"
    rc = main(["-q", "track", str(seq), "-o", str(results), "--mode", "robust"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = _score(results, truth)
    print(_describe("robust", s))
    assert s["found_rate"] >= 0.9, _describe("robust", s)
    assert np.all(s["los_err_px"] < 1.0), _describe("robust", s)


def test_paper_mode_runs_end_to_end(scene, tmp_path, capsys):
    seq, truth = scene
    results = tmp_path / "paper.csv"
    rc = main(["-q", "track", str(seq), "-o", str(results), "--mode", "paper"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "paper mode" in out
    s = _score(results, truth)
    print(_describe("paper", s))
    # The paper's composition on a clean scene: the target in (nearly) every settled frame, at
    # the true position, and its line of sight within a pixel once the mount is estimated
    # (nearest-neighbour marking reaches the 1 px prior error of this scene).
    assert s["found_rate"] >= 0.9, _describe("paper", s)
    assert np.all(s["pos_err_px"] < 1.0), _describe("paper", s)
    assert np.all(s["los_err_px"] < 1.0), _describe("paper", s)
    assert s["n_attitude_updates"] >= SPEC.n_frames // 2, _describe("paper", s)
