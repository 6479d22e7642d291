"""Tests of ``farnav track``: outputs, formats, and clear errors with exit status 2."""

from __future__ import annotations

import importlib.util
import shutil
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from synth import edit_csv, read_rows, render_sequence, small_camera, small_spec  # noqa: E402

from farnav.cli import main  # noqa: E402
from farnav.errors import ConfigError  # noqa: E402
from farnav.frames import write_frame  # noqa: E402
from farnav.spec import RESULTS_COLUMNS  # noqa: E402
from farnav.track import (CLUSTER_COLUMNS, RESULTS_EXTRA_COLUMNS, TrackSummary,  # noqa: E402
                          track_sequence)

HAS_CORE = importlib.util.find_spec("farnav._core") is not None
requires_core = pytest.mark.skipif(not HAS_CORE, reason="farnav._core (Rust extension) not built")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> dict[str, Path]:
    """The same 8-frame scene in 16-bit PNG, TIFF and float32 FITS, and an 8-bit PNG scene."""
    root = tmp_path_factory.mktemp("track")
    out = {}
    for fmt in ("png16", "tiff", "fits"):
        out[fmt] = root / fmt
        render_sequence(out[fmt], small_spec(fmt=fmt))
    out["png8"] = root / "png8"
    render_sequence(out["png8"], small_spec(
        fmt="png8", camera=small_camera(saturation=255.0), zero_point_adu=1.2e6 * 255 / 4095,
        background_adu=20.0, read_noise_adu=2.0,
        hot_pixels=((40.0, 30.0, 120.0), (250.0, 200.0, 90.0))))
    return out


@pytest.fixture
def seq(rendered, tmp_path) -> Path:
    """A private copy of the 16-bit PNG sequence, free to break."""
    dst = tmp_path / "seq"
    shutil.copytree(rendered["png16"], dst)
    return dst


def _run(capsys, *args) -> tuple[int, str, str]:
    rc = main(["-q", "track", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _fails(capsys, *args) -> str:
    rc, out, err = _run(capsys, *args)
    assert rc == 2, (out, err)
    assert err.startswith("farnav: error: ")
    return err


# ---- bad input: a clear message naming file / row / field, exit status 2 ----

def test_missing_frame_exits_2_naming_row_and_field(seq, capsys):
    (seq / "frames" / "000003.png").unlink()
    err = _fails(capsys, seq)
    assert "telemetry.csv" in err and "row 4" in err and "field 'frame'" in err
    assert "000003.png" in err


def test_malformed_quaternion_exits_2(seq, capsys):
    edit_csv(seq / "telemetry.csv", 2, "q_body_from_j2000_z", "0.9x")
    err = _fails(capsys, seq)
    assert "telemetry.csv" in err and "row 2" in err and "field 'q_body_from_j2000_z'" in err


def test_non_monotonic_time_exits_2(seq, capsys):
    _, rows = read_rows(seq / "telemetry.csv")
    edit_csv(seq / "telemetry.csv", 5, "time_utc", rows[2]["time_utc"])
    err = _fails(capsys, seq)
    assert "row 5" in err and "field 'time_utc'" in err and rows[2]["time_utc"] in err


def test_unreadable_toml_config_exits_2(seq, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[track]\ndp_max_px = 3\n[track\n")
    err = _fails(capsys, seq, "--config", cfg)
    assert str(cfg) in err and "line 3" in err


def test_unknown_config_key_exits_2(seq, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[track]\ndp_max = 3\n")
    err = _fails(capsys, seq, "--config", cfg)
    assert str(cfg) in err and "'track.dp_max'" in err


def test_empty_sequence_exits_2(seq, capsys):
    tel = seq / "telemetry.csv"
    tel.write_text(tel.read_text().splitlines()[0] + "\n")
    err = _fails(capsys, seq)
    assert "telemetry.csv" in err and "no frames" in err


@requires_core
def test_wrong_image_size_exits_2_naming_the_frame(seq, capsys):
    bad = seq / "frames" / "000005.png"
    write_frame(bad, np.full((120, 160), 100, dtype=np.uint16))
    err = _fails(capsys, seq)
    assert str(bad) in err and "160x120" in err and "320x240" in err


@requires_core
def test_failed_run_leaves_earlier_results_untouched(seq, capsys):
    results = seq / "results.csv"
    results.write_text("earlier results\n")
    clusters = seq / "clusters.csv"
    clusters.write_text("earlier clusters\n")
    write_frame(seq / "frames" / "000007.png", np.zeros((10, 10), dtype=np.uint16))
    _fails(capsys, seq, "--clusters", clusters)
    assert results.read_text() == "earlier results\n"
    assert clusters.read_text() == "earlier clusters\n"
    assert sorted(p.name for p in seq.iterdir() if p.name.startswith(".")) == []


def _decode_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("farnav-decode")]


@requires_core
def test_decoding_threads_end_with_a_failed_run(seq, capsys):
    write_frame(seq / "frames" / "000003.png", np.zeros((10, 10), dtype=np.uint16))
    _fails(capsys, seq)
    assert _decode_threads() == []


def test_decoding_threads_end_when_the_pipeline_cannot_be_built(seq, monkeypatch):
    # Decoding starts before the pipeline is built; a failure there must stop it.
    from farnav import pipeline

    def refuse(*args, **kwargs):
        raise ConfigError("rejected", field="track.dp_max_px")

    monkeypatch.setattr(pipeline.Pipeline, "from_sequence", staticmethod(refuse))
    with pytest.raises(ConfigError, match="rejected"):
        track_sequence(seq, progress=False, workers=2)
    assert _decode_threads() == []
    assert not (seq / "results.csv").exists()


# ---- outputs ----

def _results(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    return read_rows(path)


@requires_core
def test_results_columns_and_rows_follow_the_spec(seq, capsys):
    rc, out, _ = _run(capsys, seq)
    assert rc == 0 and "tracked 8 frames" in out
    header, rows = _results(seq / "results.csv")
    assert tuple(header) == RESULTS_COLUMNS + RESULTS_EXTRA_COLUMNS
    _, tel = read_rows(seq / "telemetry.csv")
    assert [r["frame"] for r in rows] == [t["frame"] for t in tel]
    assert [r["time_utc"] for r in rows] == [t["time_utc"] for t in tel]
    target_cols = ("target_x", "target_y", "los_j2000_x", "los_j2000_y", "los_j2000_z",
                   "target_confidence", "target_flags")
    for r in rows:
        q = np.array([float(r[f"q_cam_from_j2000_{c}"]) for c in "xyzw"])
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-9)
        for prefix in ("q_cam_from_body", "q_aberration"):
            assert np.linalg.norm([float(r[f"{prefix}_{c}"]) for c in "xyzw"]) == \
                pytest.approx(1.0, abs=1e-9)
        assert r["target_found"] in ("0", "1") and r["attitude_updated"] in ("0", "1")
        assert r["status"] in ("target", "no_target", "empty")
        for c in ("n_clusters", "n_stars", "n_hotspots"):
            assert int(r[c]) >= 0
        if r["target_found"] == "1":
            assert all(r[c] != "" for c in target_cols)
            los = np.array([float(r[f"los_j2000_{c}"]) for c in "xyz"])
            assert np.linalg.norm(los) == pytest.approx(1.0, abs=1e-9)
            assert 0.0 <= float(r["target_confidence"]) <= 1.0
            assert r["status"] == "target"
        else:
            assert all(r[c] == "" for c in target_cols)


@requires_core
def test_clusters_csv_matches_the_results(seq, tmp_path, capsys):
    clusters = tmp_path / "out" / "clusters.csv"
    results = tmp_path / "out" / "r.csv"
    rc, out, _ = _run(capsys, seq, "-o", results, "--clusters", clusters)
    assert rc == 0 and str(clusters) in out
    assert not (seq / "results.csv").exists()
    header, crow = read_rows(clusters)
    assert tuple(header) == CLUSTER_COLUMNS
    _, rrow = _results(results)
    by_frame: dict[str, list[dict[str, str]]] = {}
    for c in crow:
        by_frame.setdefault(c["frame"], []).append(c)
        assert c["class"] in ("star", "target", "hotspot", "unknown")
        assert (int(c["hip"]) > 0) == (c["class"] == "star")
        assert int(c["n_pixels"]) >= 1 and int(c["track_id"]) >= 0 and int(c["flags"]) >= 0
    for r in rrow:
        cs = by_frame.get(r["frame"], [])
        assert len(cs) == int(r["n_clusters"])
        assert sum(c["class"] == "star" for c in cs) == int(r["n_stars"])
        assert sum(c["class"] == "hotspot" for c in cs) == int(r["n_hotspots"])
        targets = [c for c in cs if c["class"] == "target"]
        assert len(targets) <= 1
        if targets:
            assert r["target_found"] == "1"
            assert float(targets[0]["x"]) == pytest.approx(float(r["target_x"]), abs=1e-6)
            assert float(targets[0]["y"]) == pytest.approx(float(r["target_y"]), abs=1e-6)


@requires_core
def test_16bit_png_tiff_and_float_fits_give_identical_results(rendered, tmp_path):
    out = {}
    for fmt in ("png16", "tiff", "fits"):
        res = tmp_path / f"{fmt}.csv"
        track_sequence(rendered[fmt], results_path=res, progress=False)
        _, rows = _results(res)
        out[fmt] = [{k: v for k, v in r.items() if k != "frame"} for r in rows]
        assert len(rows) == 8
    assert out["png16"] == out["tiff"] == out["fits"]
    assert any(int(r["n_stars"]) > 0 for r in out["png16"])


@requires_core
def test_8bit_png_frames_are_tracked(rendered, tmp_path):
    res = tmp_path / "png8.csv"
    summary = track_sequence(rendered["png8"], results_path=res, progress=False)
    assert summary.n_frames == 8 and summary.mean_stars > 0
    _, rows = _results(res)
    assert len(rows) == 8 and all(int(r["n_clusters"]) > 0 for r in rows)


@requires_core
def test_parallel_decoding_does_not_change_results(rendered, tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    track_sequence(rendered["png16"], results_path=a, progress=False, workers=1)
    track_sequence(rendered["png16"], results_path=b, progress=False, workers=3)
    assert a.read_text() == b.read_text()


@requires_core
def test_mode_and_config_select_the_composition(rendered, tmp_path, monkeypatch):
    import farnav.pipeline as pipeline
    from farnav import _core

    built = []
    real_init = pipeline.Pipeline.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        built.append(self._fp.config)  # what the core itself runs with

    monkeypatch.setattr(pipeline.Pipeline, "__init__", init)
    paper, robust = _core.default_config("paper"), _core.default_config("robust")
    composition = [("starid", "method"), ("target", "method"), ("track", "hotspot_method"),
                   ("detect", "background")]
    assert all(paper[t][k] != robust[t][k] for t, k in composition)
    cfg = tmp_path / "p.toml"
    cfg.write_text('mode = "paper"\n[track]\nn_min = 4\n')
    assert paper["track"]["n_min"] != 4 and robust["track"]["n_min"] != 4
    runs = [("r1", dict(config_path=cfg), "paper", 4),
            ("r2", dict(config_path=cfg, mode="robust"), "robust", 4),
            ("r3", dict(mode="paper"), "paper", paper["track"]["n_min"])]
    for name, kw, mode, n_min in runs:
        s = track_sequence(rendered["png16"], results_path=tmp_path / f"{name}.csv",
                           progress=False, **kw)
        core = built[-1]
        assert s.mode == mode and core["mode"] == mode
        want = paper if mode == "paper" else robust
        assert all(core[t][k] == want[t][k] for t, k in composition), (name, core)
        assert core["track"]["n_min"] == n_min, name
    # The compositions differ in what they report, not only in their names.
    assert (tmp_path / "r1.csv").read_text() != (tmp_path / "r2.csv").read_text()


@requires_core
def test_summary_counts_and_format(rendered, tmp_path):
    res = tmp_path / "r.csv"
    s = track_sequence(rendered["png16"], results_path=res, progress=False)
    assert isinstance(s, TrackSummary)
    _, rows = _results(res)
    assert s.n_frames == 8
    assert s.n_target_found == sum(r["target_found"] == "1" for r in rows)
    assert s.n_attitude_updates == sum(r["attitude_updated"] == "1" for r in rows)
    stars = [int(r["n_stars"]) for r in rows]
    assert s.mean_stars == pytest.approx(np.mean(stars))
    assert s.median_stars == pytest.approx(np.median(stars))
    assert s.n_hotspots_last == int(rows[-1]["n_hotspots"])
    assert s.frames_per_second > 0 and s.wall_time_s >= s.loop_time_s
    text = s.format()
    assert "8 frames" in text and str(res) in text and "robust" in text
