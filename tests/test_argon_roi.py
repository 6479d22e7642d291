"""The ARGON campaign's flight effects: target blooming past full well (also on the fast
renderer's canvas), per-object ROI windows opened at the brightest pixel or at an object's top,
outliers of the attitude telemetry, and the onset of the y (Dec) bias with decreasing range."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from farnav import _core
from farnav.config import PipelineConfig
from farnav.errors import ConfigError
from farnav.simulate import SequenceSimulator, World, override, preset_scenario, replace
from farnav.simulate.render import Sensor, draw_target, roi_extract
from farnav.simulate.scenario import (RoiConfig, Scenario, SensorConfig, TargetConfig,
                                     scenario_from_dict, scenario_to_dict)

QUIET = SensorConfig(read_noise_dn=0.0, sky_dn_per_s=0.0, dark_dn_per_s=0.0, bias_dn=10.0,
                     n_hot_pixels=0, cosmic_rays_per_frame=0.0)


def _sensor(fast: bool = False) -> Sensor:
    return Sensor(QUIET, 64, 64, 4095.0, np.random.default_rng(0), fast=fast)


def _target(total_dn: float, cfg: TargetConfig, fast: bool = False) -> tuple[np.ndarray, float]:
    """The target's expected signal, drawn on the sensor's canvas (a SimCanvas when fast)."""
    sensor = _sensor(fast)
    signal = sensor.canvas()
    p = np.array([31.3, 30.6])
    spill = draw_target(sensor, signal, p, p, total_dn, 0.9, cfg)
    return (signal if isinstance(signal, np.ndarray) else signal.signal()), spill


@pytest.mark.parametrize("fast", [False, True])
def test_no_spill_below_full_well(fast):
    plain, _ = _target(5000.0, TargetConfig())
    img, spill = _target(5000.0, TargetConfig(overflow_frac=1.0), fast)
    assert spill == 0.0
    np.testing.assert_allclose(img, plain, atol=1e-6)


@pytest.mark.parametrize("fast", [False, True])
def test_spill_keeps_the_charge_and_caps_the_core(fast):
    well = 4095.0 - QUIET.bias_dn
    total = 2.0e5
    core, _ = _target(total, TargetConfig(overflow_frac=0.0), fast)
    assert core.max() > 5 * well
    excess = np.clip(core - well, 0.0, None).sum()
    img, spill = _target(total, TargetConfig(overflow_frac=1.0, overflow_sigma_px=3.0), fast)
    assert spill == pytest.approx(excess, rel=1e-6)
    assert img.sum() == pytest.approx(total, rel=1e-3)          # nothing lost with frac 1
    half, s_half = _target(total, TargetConfig(overflow_frac=0.5, overflow_sigma_px=3.0), fast)
    assert s_half == pytest.approx(0.5 * excess, rel=1e-6)       # the rest is drained
    assert half.sum() == pytest.approx(total - 0.5 * excess, rel=1e-3)
    # The spill is centred on the target: the brightness centre does not move.
    yy, xx = np.mgrid[0:64, 0:64]
    assert (img * xx).sum() / img.sum() == pytest.approx(31.3, abs=0.02)
    assert (img * yy).sum() / img.sum() == pytest.approx(30.6, abs=0.02)
    # ...and widens the image above a threshold: the target looks larger when over-exposed.
    assert (img > 50).sum() > 2 * (np.minimum(core, well) > 50).sum()


@pytest.mark.parametrize("where", [(31.3, 30.6), (1.2, 62.4), (-3.0, 20.0), (70.0, 70.0)])
def test_a_blooming_target_on_the_canvas_is_the_reference_signal_and_frame(where):
    """draw_target on the fast renderer's SimCanvas (the clipped core added as a patch, the
    spill as a stamp) against the numpy reference: the same signal to the stamps' 1e-9, also
    across the borders; read out, the canvas gives the frame of the fast readout of the same
    signal as an array (same seed), and the reference's frames in distribution."""
    cfg = TargetConfig(overflow_frac=0.8, overflow_sigma_px=2.5)
    total = 3.0e5
    a = np.array(where)
    b = a + np.array([1.5, -0.7])
    ref_s, fast_s = _sensor(False), _sensor(True)
    ref = ref_s.canvas()
    spill_r = draw_target(ref_s, ref, a, b, total, 0.9, cfg)
    canvas = fast_s.canvas()
    spill_f = draw_target(fast_s, canvas, a, b, total, 0.9, cfg)
    assert spill_f == pytest.approx(spill_r, rel=1e-9)
    got = canvas.signal()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9 * total)
    if where == (31.3, 30.6):
        assert ref.max() > 1000 and spill_r > 0.5 * total
    frame = fast_s.read_out(canvas, 0.5, np.random.default_rng(5))
    np.testing.assert_array_equal(frame, fast_s.read_out(got, 0.5, np.random.default_rng(5)))
    assert not canvas.signal().any()
    if where != (31.3, 30.6):
        return
    n = 120
    fr = np.stack([ref_s.read_out(ref, 0.5, np.random.default_rng([1, k])) for k in range(n)])
    ff = np.stack([fast_s.read_out(_target_on(fast_s, a, b, total, cfg), 0.5,
                                   np.random.default_rng([2, k])) for k in range(n)])
    yy, xx = np.mgrid[14:50, 14:50]
    stats = []
    for frames in (fr, ff):
        w = frames[:, 14:50, 14:50].astype(float) - QUIET.bias_dn
        flux = w.sum(axis=(1, 2))
        stats.append(np.stack([flux, (w * xx).sum(axis=(1, 2)) / flux,
                               (w * yy).sum(axis=(1, 2)) / flux]))
    (r, f) = stats
    se = np.sqrt(r.var(axis=1) / n + f.var(axis=1) / n)
    assert np.all(np.abs(r.mean(axis=1) - f.mean(axis=1)) < 5 * se + np.array([1.0, 1e-3, 1e-3]))
    # The brightness centre is the target's, both ways (the spill is centred on it).
    mid = 0.5 * (a + b)
    assert abs(f[1].mean() - mid[0]) < 0.05 and abs(f[2].mean() - mid[1]) < 0.05
    # Pixel by pixel: means within 5.5 standard errors.
    m_r, m_f = fr.mean(axis=0), ff.mean(axis=0)
    se = np.sqrt((fr.var(axis=0) + ff.var(axis=0)) / n) + 1e-9
    assert np.all(np.abs(m_r - m_f) < 5.5 * se + 0.51)


def _target_on(sensor: Sensor, a, b, total, cfg):
    canvas = sensor.canvas()
    draw_target(sensor, canvas, a, b, total, 0.9, cfg)
    return canvas


def test_overflow_and_roi_options_are_validated_and_round_trip():
    for table, key, value in (("target", "overflow_frac", 1.5), ("target", "overflow_frac", -0.1),
                              ("target", "overflow_sigma_px", 0.0), ("roi", "anchor", "middle"),
                              ("roi", "top_margin_px", 10), ("roi", "top_margin_px", -1),
                              ("attitude", "telemetry_outlier_frac", 1.2),
                              ("attitude", "telemetry_outlier_arcsec", -1.0)):
        doc = scenario_to_dict(Scenario())
        doc[table][key] = value
        doc["roi"]["max_rows"] = 10
        with pytest.raises(ConfigError) as exc:
            scenario_from_dict(doc)
        assert f"{table}.{key}" in str(exc.value)
    sc = replace(Scenario(), target={"overflow_frac": 0.5},
                 attitude={"telemetry_outlier_frac": 0.1},
                 roi={"per_object": True, "anchor": "top", "max_rows": 10})
    assert scenario_from_dict(scenario_to_dict(sc)) == sc


def test_telemetry_outliers_hit_their_share_of_frames_and_leave_the_default_draws():
    """Without outliers the reported attitude is drawn as before (its own stream); with them,
    about telemetry_outlier_frac of the frames carry the larger error and the rest are the
    frames without outliers, unchanged."""
    base = override(preset_scenario("far-16km"), n_frames=4000)
    w0 = World(replace(base, attitude={"telemetry_noise_arcsec": 20.0}))
    w1 = World(replace(base, attitude={"telemetry_noise_arcsec": 20.0,
                                       "telemetry_outlier_frac": 0.1,
                                       "telemetry_outlier_arcsec": 400.0}))
    s0, s1 = SequenceSimulator(w0, 0), SequenceSimulator(w1, 0)
    e0 = np.degrees(s0.rot_telemetry_noise.magnitude()) * 3600
    e1 = np.degrees(s1.rot_telemetry_noise.magnitude()) * 3600
    same = e0 == e1
    assert 0.08 < 1 - same.mean() < 0.12
    assert np.median(e1[~same]) > 10 * np.median(e0)
    # Per-axis sigma of the outliers and of the rest (3-D Gaussian: rms magnitude sqrt(3) sigma).
    assert np.sqrt(np.mean(e1[~same] ** 2) / 3) == pytest.approx(400.0, rel=0.1)
    assert np.sqrt(np.mean(e0 ** 2) / 3) == pytest.approx(20.0, rel=0.05)


def _blob(img, x, y, half_h, half_w, level):
    img[y - half_h:y + half_h + 1, x - half_w:x + half_w + 1] = level


def test_per_object_gives_one_window_to_a_large_object():
    img = np.full((80, 80), 10, np.uint16)
    _blob(img, 40, 40, 12, 3, 500)
    img[30, 40] = 900                    # two separated maxima on the same object
    img[50, 40] = 800
    tiled, w_tiled = roi_extract(img, RoiConfig(size_px=16, max_rows=16), 10.0, 1.0)
    one, w_one = roi_extract(img, RoiConfig(size_px=16, max_rows=16, per_object=True), 10.0, 1.0)
    assert len(w_tiled) >= 2 and len(w_one) == 1
    assert (tiled > 0).sum() > (one > 0).sum()


def test_top_anchor_keeps_small_objects_whole_and_cuts_tall_ones_from_the_bottom():
    cfg = RoiConfig(size_px=16, max_rows=10, per_object=True, anchor="top", top_margin_px=2)
    img = np.full((80, 80), 10, np.uint16)
    _blob(img, 20, 20, 3, 2, 600)        # 7 rows: fits (10 - 2 = 8)
    _blob(img, 60, 40, 8, 2, 700)        # 17 rows: cut
    out, windows = roi_extract(img, cfg, 10.0, 1.0)
    assert len(windows) == 2
    small = out[10:32, 15:26]
    assert (small == 600).sum() == 7 * 5                       # whole
    _, y0, _, y1 = next(w for w in windows if w[0] > 40)
    assert y0 == 40 - 8 - 2 and y1 - y0 == 10                  # opened 2 rows above its top
    tall = out[:, 58:63]
    rows = np.flatnonzero((tall == 700).any(axis=1))
    assert rows.min() == 32 and rows.max() == 39               # top kept, bottom 9 rows lost
    # The peak anchor keeps rows around the maximum instead.
    # The peak anchor opens the window size_px // 2 rows above the (first) maximum, row 32.
    out_p, _ = roi_extract(img, dataclasses.replace(cfg, anchor="peak"), 10.0, 1.0)
    rows_p = np.flatnonzero((out_p[:, 58:63] == 700).any(axis=1))
    assert rows_p.min() == 32 and rows_p.max() == 32 - 8 + 10 - 1


def test_the_argon_preset_round_trips_with_its_flight_effects_on():
    sc = preset_scenario("argon-campaign")
    assert scenario_from_dict(scenario_to_dict(sc)) == sc
    assert (sc.roi.enabled, sc.roi.per_object, sc.roi.max_rows) == (True, True, 10)
    assert sc.target.overflow_frac > 0 and sc.exposure.min_s > Scenario().exposure.min_s
    assert sc.attitude.telemetry_outlier_frac > 0


def _y_bias(sim: SequenceSimulator, ks) -> list[float]:
    dc = PipelineConfig.paper().to_core_dict()["detect"]
    out = []
    for k in ks:
        if not sim.target_visible[k]:
            continue
        img, _ = sim.render(int(k))
        cl, _ = _core.detect(np.ascontiguousarray(img), 4095.0, dc)
        tx, ty = sim.target_px[k]
        j = int(np.argmin(np.hypot(cl["x"] - tx, cl["y"] - ty)))
        out.append((float(cl["x"][j] - tx), float(cl["y"][j] - ty)))
    return out


@pytest.mark.slow
def test_argon_truncation_sets_in_with_decreasing_range():
    """Days 1-2 nearly unbiased; the y centroid of the ROI product moves up (negative) from
    day 3 on, more on day 5 than on day 4, while x moves much less: the paper's Fig. 5."""
    w = World(preset_scenario("argon-campaign"), fast_render=True)
    res = {}
    for day in (0, 1, 2, 3, 4):
        sim = SequenceSimulator(w, day)
        res[day] = np.array(_y_bias(sim, np.linspace(0, sim.n_frames - 1, 8).astype(int)))
    assert np.all(np.abs(res[0][:, 1]) < 0.3)
    assert np.mean(res[1][:, 1]) > -0.3                       # the spill starts to be cut
    assert np.mean(res[2][:, 1]) < np.mean(res[1][:, 1]) - 0.2
    assert np.mean(res[3][:, 1]) < -0.5
    assert np.mean(res[4][:, 1]) < np.mean(res[3][:, 1]) - 0.3
    assert np.mean(res[4][:, 1]) > -3.0                       # still within the hit radius
    for day in (0, 1):
        assert np.all(np.abs(res[day][:, 0]) < 0.3)
    for day in (2, 3, 4):
        # The window opens at a saturated plateau's first pixel, the left end of its top row,
        # and cuts a little of its right side too: x moves less than half as much as y.
        assert abs(np.mean(res[day][:, 0])) < 0.5 * abs(np.mean(res[day][:, 1]))


def test_argon_target_over_exposes_more_as_the_range_shrinks():
    """At the shutter's floor the target's expected peak grows from about twice full well on
    day 1 to tens of times on day 5: its spill, and with it its image, grows with the day."""
    from farnav.simulate.render import centred_peak_fraction

    sc = override(preset_scenario("argon-campaign"), n_frames=200)
    w = World(sc)
    well = w.camera.saturation - sc.sensor.bias_dn
    med = []
    for day in range(5):
        sim = SequenceSimulator(w, day)
        v = sim.target_visible
        peak = (sim.target_rate_dn_s * centred_peak_fraction(sim.target_sigma_px)
                * sim.exposure_s)[v] / well
        assert np.all(sim.exposure_s[v] == pytest.approx(sc.exposure.min_s))
        med.append(np.median(peak))
    assert med[0] < 3.0 and med[4] > 20.0
    assert np.all(np.diff(med) > 0)
