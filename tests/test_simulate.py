"""Simulator scenarios and output files: TOML handling, presets, determinism, the spec's columns."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from farnav import spec
from farnav.errors import ConfigError
from farnav.frames import read_frame
from farnav.simulate import (PRESET_NAMES, Scenario, describe_presets, dumps_scenario,
                             load_scenario, override, preset_scenario, replace, save_scenario,
                             simulate)
from farnav.simulate.engine import MANEUVER_COLUMNS, TRUTH_EXTRA_COLUMNS


def _small(**tables) -> Scenario:
    sc = override(Scenario(), n_frames=3)
    return replace(sc, **tables) if tables else sc


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    sc = replace(_small(), sequence={"name": "small", "write_hotspots": True},
                 camera={"mount_error_deg": 0.7})
    out = tmp_path_factory.mktemp("sim") / "seq"
    (seq,) = simulate(sc, out, progress=False)
    return sc, seq


def test_unknown_key_names_file_and_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[sequence]\nn_frames = 3\n[orbit]\naltitude_kn = 700\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert exc.value.path == p
    assert exc.value.field == "orbit.altitude_kn"
    assert "bad.toml" in str(exc.value) and "orbit.altitude_kn" in str(exc.value)
    p.write_text("[nonsense]\nx = 1\n")
    with pytest.raises(ConfigError, match="unknown key 'nonsense'"):
        load_scenario(p)
    p.write_text("[[special.intruders]]\nmagnitude = 3\n")
    with pytest.raises(ConfigError, match=r"special\.intruders\[0\]\.magnitude"):
        load_scenario(p)


def test_bad_values_are_config_errors(tmp_path):
    p = tmp_path / "s.toml"
    for text, key in (("[sequence]\nn_frames = 'many'\n", "sequence.n_frames"),
                      ("[attitude]\nmode = 'tumbling'\n", "attitude.mode"),
                      ("[exposure]\nmin_s = 2.0\n", "exposure.min_s"),
                      ("[relative]\nr0_rtn_m = [1.0, 2.0]\n", "relative.r0_rtn_m"),
                      ("[sequence]\nepoch_utc = '2012-04-23 00:00'\n", "sequence.epoch_utc")):
        p.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_scenario(p)
        assert exc.value.field == key, text
    with pytest.raises(ConfigError):
        load_scenario(tmp_path / "missing.toml")


def test_scenario_round_trips_through_toml(tmp_path):
    sc = preset_scenario("argon-campaign")
    p = tmp_path / "c.toml"
    save_scenario(sc, p)
    assert load_scenario(p) == sc
    assert 'name = "day5"' in dumps_scenario(sc)


def test_every_preset_loads_and_is_described():
    desc = describe_presets()
    assert tuple(desc) == PRESET_NAMES
    for name in PRESET_NAMES:
        sc = preset_scenario(name)
        assert sc.sequence.name == name
        assert len(desc[name]) > 20
        frames = ([d.n_frames for d in sc.campaign.days] if sc.campaign.days
                  else [sc.sequence.n_frames])
        if name == "demo":
            assert 150 <= frames[0] <= 200
        elif name == "argon-campaign":
            assert frames == [1634, 2978, 3319, 5415, 2731]
        else:
            assert frames[0] >= 300
    assert preset_scenario("mount-1deg").camera.mount_error_deg == 1.0
    with pytest.raises(ConfigError):
        preset_scenario("no-such-preset")


def test_override_sets_seed_and_frames_per_day():
    sc = override(preset_scenario("argon-campaign"), seed=5, n_frames=4)
    assert sc.sequence.seed == 5
    assert [d.n_frames for d in sc.campaign.days] == [4] * 5
    assert override(sc).sequence == sc.sequence


def test_sequence_has_spec_files_and_columns(small_sequence):
    sc, seq = small_sequence
    camera, q_apriori = spec.read_camera_toml(seq / "camera.toml")
    assert (camera.width, camera.height, camera.saturation) == (752, 580, 4095)
    tel = spec.read_csv_rows(seq / "telemetry.csv", spec.TELEMETRY_COLUMNS)
    truth = spec.read_csv_rows(seq / "truth.csv", spec.TRUTH_COLUMNS + TRUTH_EXTRA_COLUMNS)
    man = spec.read_csv_rows(seq / "maneuvers.csv", MANEUVER_COLUMNS)
    hot = spec.read_csv_rows(seq / "hotspots.csv", spec.HOTSPOT_COLUMNS)
    assert len(tel) == len(truth) == 3 and man == []
    assert len(hot) >= sc.sensor.n_hot_pixels
    times = [spec.parse_utc(r["time_utc"]) for r in tel]
    np.testing.assert_allclose(np.diff(times), sc.sequence.cadence_s, atol=1e-3)
    assert tel[0]["time_utc"] == "2012-04-23T00:00:00.000Z"
    for i, (t, tr) in enumerate(zip(tel, truth, strict=True), start=1):
        assert t["frame"] == tr["frame"] and t["time_utc"] == tr["time_utc"]
        img = read_frame(seq / t["frame"])
        assert img.dtype == np.uint16 and img.shape == (580, 752)
        spec.normalise_quaternion([float(t[f"q_body_from_j2000_{c}"]) for c in "xyzw"],
                                  path=seq, row=i, field="q_body_from_j2000")
        v = np.array([float(t[f"v_j2000_{c}"]) for c in "xyz"])
        assert 7300 < np.linalg.norm(v) < 7700
        los = np.array([float(tr[f"los_{c}"]) for c in "xyz"])
        assert abs(np.linalg.norm(los) - 1) < 1e-9
        assert tr["target_visible"] in ("0", "1")
        assert 14000 < float(tr["range_m"]) < 17000
    assert load_scenario(seq / "scenario.toml") == sc


def test_mount_error_in_camera_toml_matches_truth(small_sequence):
    sc, seq = small_sequence
    _, q_apriori = spec.read_camera_toml(seq / "camera.toml")
    truth = spec.read_csv_rows(seq / "truth.csv", TRUTH_EXTRA_COLUMNS)
    q_true = [float(truth[0][f"q_cam_from_body_{c}"]) for c in "xyzw"]
    angle = (Rotation.from_quat(q_true) * Rotation.from_quat(q_apriori).inv()).magnitude()
    assert math.degrees(angle) == pytest.approx(sc.camera.mount_error_deg, abs=1e-7)
    # The a-priori mount puts the boresight along body +x.
    np.testing.assert_allclose(Rotation.from_quat(q_apriori).inv().apply([0, 0, 1]), [1, 0, 0],
                               atol=1e-12)


def test_truth_geometry_is_consistent(small_sequence):
    _, seq = small_sequence
    from farnav.simulate.orbit import rtn_axes

    for tr in spec.read_csv_rows(seq / "truth.csv", spec.TRUTH_COLUMNS + TRUTH_EXTRA_COLUMNS):
        r = np.array([float(tr[f"r_chaser_j2000_{c}"]) for c in "xyz"])
        v = np.array([float(tr[f"v_chaser_j2000_{c}"]) for c in "xyz"])
        rel = np.array([float(tr[f"r_target_rtn_{c}"]) for c in "xyz"])
        rel_j = rtn_axes(r, v).T @ rel
        los = np.array([float(tr[f"los_{c}"]) for c in "xyz"])
        assert np.linalg.norm(rel) == pytest.approx(float(tr["range_m"]), rel=1e-8)
        np.testing.assert_allclose(rel_j / np.linalg.norm(rel_j), los, atol=1e-9)
        # The truth pixel is the projection of the LOS with the true camera attitude.
        from farnav.camera import Camera

        q = [float(tr[f"q_cam_from_j2000_{c}"]) for c in "xyzw"]
        px = Camera.vbs().project(Rotation.from_quat(q).apply(los))
        assert px[0] == pytest.approx(float(tr["target_x"]), abs=1e-5)
        assert px[1] == pytest.approx(float(tr["target_y"]), abs=1e-5)


def test_simulation_is_deterministic(tmp_path):
    sc = override(preset_scenario("demo"), n_frames=2)
    a = simulate(sc, tmp_path / "a", progress=False)[0]
    b = simulate(sc, tmp_path / "b", progress=False)[0]
    for name in ("frames/000001.png", "telemetry.csv", "truth.csv", "camera.toml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    c = simulate(override(sc, seed=99), tmp_path / "c", progress=False)[0]
    assert (a / "frames/000001.png").read_bytes() != (c / "frames/000001.png").read_bytes()


def test_hotspots_file_only_when_the_user_knows_them(tmp_path):
    (seq,) = simulate(_small(sequence={"n_frames": 1}), tmp_path / "s", progress=False)
    assert not (seq / "hotspots.csv").exists()
    assert sorted(os.listdir(seq)) == ["attitude.aem", "camera.toml", "frames", "maneuvers.csv",
                                       "orbit.csv", "orbit.oem", "scenario.toml",
                                       "target_prior.toml", "telemetry.csv", "truth.csv"]


@pytest.mark.parametrize("fmt,suffix", [("tiff", ".tif"), ("fits", ".fits")])
def test_other_frame_formats(tmp_path, fmt, suffix):
    (seq,) = simulate(_small(sequence={"n_frames": 1, "frame_format": fmt}), tmp_path / fmt,
                      progress=False)
    tel = spec.read_csv_rows(seq / "telemetry.csv", spec.TELEMETRY_COLUMNS)
    assert tel[0]["frame"].endswith(suffix)
    img = read_frame(seq / tel[0]["frame"])
    assert img.shape == (580, 752) and img.max() > 100


@pytest.mark.slow
def test_campaign_days_render_a_few_frames_each(tmp_path):
    sc = override(preset_scenario("argon-campaign"), n_frames=3)
    written = simulate(sc, tmp_path / "camp", progress=False)
    assert [p.name for p in written] == ["day1", "day2", "day3", "day4", "day5"]
    ranges = []
    for seq in written:
        truth = spec.read_csv_rows(seq / "truth.csv", spec.TRUTH_COLUMNS)
        assert len(truth) == 3
        ranges.append(float(truth[0]["range_m"]))
        assert (seq / "frames" / "000002.png").is_file()
    assert ranges == sorted(ranges, reverse=True)
    # The guidance plans with the linear ROE model; flown with J2 on both spacecraft and
    # execution errors the approach ends a little farther out.
    assert 27000 < ranges[0] < 31000 and 3000 < ranges[-1] < 5000
