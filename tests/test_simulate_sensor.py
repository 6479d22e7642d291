"""Simulator detector and special conditions: PSF integration, hot pixels, cosmic rays, eclipses,
intruders, a star on the target, the on-board ROI product, uneven background, camera sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from farnav.camera import Camera
from farnav.simulate import (Scenario, SequenceSimulator, World, build_camera, override,
                             preset_scenario, replace)
from farnav.simulate.orbit import in_earth_shadow
from farnav.simulate.render import add_stamps, centred_peak_fraction, render_stamps, roi_extract
from farnav.simulate.scenario import CameraConfig, RoiConfig, replace

QUIET = {"read_noise_dn": 0.0, "sky_dn_per_s": 0.0, "dark_dn_per_s": 0.0, "bias_dn": 0.0,
         "n_hot_pixels": 0, "cosmic_rays_per_frame": 0.0}


def _sim(n_frames=3, base: Scenario | None = None, **tables) -> SequenceSimulator:
    sc = override(base or Scenario(), n_frames=n_frames)
    if tables:
        sc = replace(sc, **tables)
    return SequenceSimulator(World(sc), 0)


# -------------------------------------------------------------------------------------------
# PSF

def test_psf_is_integrated_over_each_pixel():
    sigma = 0.9
    st = render_stamps(np.array([10.3]), np.array([7.8]), np.array([10.3]), np.array([7.8]),
                       np.array([1000.0]), sigma)
    img = np.zeros((20, 24))
    add_stamps(img, st)
    assert img.sum() == pytest.approx(1000.0, rel=1e-6)

    def g(yy, xx):
        return np.exp(-((xx - 10.3) ** 2 + (yy - 7.8) ** 2) / (2 * sigma**2)) / (
            2 * np.pi * sigma**2)

    for (y, x) in ((8, 10), (7, 11), (9, 9)):
        ref, _ = integrate.dblquad(g, x - 0.5, x + 0.5, y - 0.5, y + 0.5)
        assert img[y, x] == pytest.approx(1000.0 * ref, rel=1e-6)
    # Point sampling would put more in the centre pixel than integration does.
    assert img[8, 10] < 1000.0 * g(8, 10)
    assert centred_peak_fraction(sigma) == pytest.approx(
        integrate.dblquad(lambda y, x: np.exp(-(x * x + y * y) / (2 * sigma**2))
                          / (2 * np.pi * sigma**2), -0.5, 0.5, -0.5, 0.5)[0], rel=1e-9)


def test_defocus_and_motion_blur_spread_the_light():
    def second_moment(st):
        img = np.zeros((40, 40))
        add_stamps(img, st)
        yy, xx = np.mgrid[0:40, 0:40]
        m = img.sum()
        mx, my = (img * xx).sum() / m, (img * yy).sum() / m
        return (img * (xx - mx) ** 2).sum() / m, (img * (yy - my) ** 2).sum() / m, mx, my, m

    one = np.array([20.0])
    sharp = second_moment(render_stamps(one, one, one, one, np.array([500.0]), 0.9))
    defoc = second_moment(render_stamps(one, one, one, one, np.array([500.0]), 0.9, 3.0))
    # A pillbox of radius r adds r^2 / 4 per axis.
    assert defoc[0] - sharp[0] == pytest.approx(9.0 / 4.0, rel=0.08)
    trail = second_moment(render_stamps(np.array([16.0]), one, np.array([24.0]), one,
                                        np.array([500.0]), 0.9))
    assert trail[0] - sharp[0] == pytest.approx(64.0 / 12.0, rel=0.05)  # uniform 8 px line
    assert trail[2] == pytest.approx(20.0, abs=1e-6) and trail[4] == pytest.approx(500.0)


# -------------------------------------------------------------------------------------------
# Detector defects

def test_hot_pixels_stay_fixed_while_stars_move():
    sim = _sim(3, sensor={"n_hot_pixels": 8, "hot_pair_fraction": 0.5,
                          "cosmic_rays_per_frame": 0.0}, target={"enabled": False})
    s = sim.w.sensor
    frames = [sim.render(k)[0] for k in range(3)]
    for img in frames:
        assert np.all(img[s.hot_y, s.hot_x] > 300)
    assert len(s.hot_x) > 8  # some are 2-px pairs
    pairs = [(x, y) for x, y in zip(s.hot_x, s.hot_y, strict=True) if (x - 1, y) in
             set(zip(s.hot_x.tolist(), s.hot_y.tolist(), strict=True))]
    assert pairs
    # The brightest stars of frame 0 are gone from their pixels 30 s later (orbit-fixed).
    a, b = frames[0].astype(float), frames[1].astype(float)
    a[s.hot_y, s.hot_x] = 0
    ys, xs = np.unravel_index(np.argsort(a.ravel())[-5:], a.shape)
    assert np.all(b[ys, xs] < 0.2 * a[ys, xs])
    # The same hot pixels in another sequence of the same scenario (same sensor).
    other = SequenceSimulator(sim.w, 0)
    assert other.w.sensor is s


def test_hot_pixel_level_is_partly_independent_of_exposure():
    sim = _sim(1, sensor={"n_hot_pixels": 4})
    s = sim.w.sensor
    short, long_ = s.hot_pixel_values(0.01), s.hot_pixel_values(1.0)
    assert np.all(short >= s.cfg.hot_min_dn * 0.6)
    np.testing.assert_allclose(long_ - short, s.cfg.hot_rate_dn_per_s * 0.99)


def test_cosmic_rays_are_new_each_frame():
    sim = _sim(2, sensor={**QUIET, "cosmic_rays_per_frame": 20.0}, stars={"enabled": False},
               target={"enabled": False})
    a, _ = sim.render(0)
    b, _ = sim.render(1)
    hit_a, hit_b = set(np.flatnonzero(a > 100)), set(np.flatnonzero(b > 100))
    assert len(hit_a) >= 10 and len(hit_b) >= 10
    assert len(hit_a & hit_b) <= 2


def test_saturation_and_quantisation():
    sim = _sim(1, exposure={"auto": False, "fixed_s": 1.0}, relative={"dlambda_m": 3000.0})
    img, _ = sim.render(0)
    assert img.dtype == np.uint16 and img.max() == 4095
    x, y = np.rint(sim.target_px[0]).astype(int)
    assert img[y, x] == 4095


def test_uneven_background_switch():
    flat = _sim(1, sensor={**QUIET, "sky_dn_per_s": 20.0}, stars={"enabled": False},
                target={"enabled": False})
    ramp = _sim(1, sensor={**QUIET, "sky_dn_per_s": 20.0, "gradient_dn": 300.0,
                           "gradient_angle_deg": 0.0, "vignetting": 0.3, "glow_dn": 100.0},
                stars={"enabled": False}, target={"enabled": False})
    a, _ = flat.render(0)
    b, _ = ramp.render(0)
    assert abs(a[:, :50].mean() - a[:, -50:].mean()) < 1.0
    assert b[:, -50:].mean() - b[:, :50].mean() > 200.0
    assert b[:20, :20].mean() > b[-20:, :20].mean() + 20  # the glow's corner
    assert ramp.w.sensor.vignetting_at(np.array([-0.5]), np.array([-0.5]))[0] < 0.72


# -------------------------------------------------------------------------------------------
# Special conditions

def test_eclipse_frames_have_no_target_and_no_target_photons():
    sim = _sim(5, special={"eclipse_windows_s": ((50.0, 100.0),)},
               sensor={**QUIET, "read_noise_dn": 2.0}, stars={"enabled": False},
               sequence={"cadence_s": 30.0})
    assert list(sim.eclipse) == [False, False, True, True, False]
    assert list(sim.target_visible) == [True, True, False, False, True]
    for k in range(5):
        img, _ = sim.render(k)
        x, y = np.rint(sim.target_px[k]).astype(int)
        box = img[y - 3:y + 4, x - 3:x + 4]
        if sim.eclipse[k]:
            assert box.max() < 12
            assert sim.exposure_s[k] == sim.sc.exposure.max_s
        else:
            assert box.max() > 1000


def test_earth_shadow_eclipses_in_the_eclipse_preset():
    sim = SequenceSimulator(World(preset_scenario("eclipse-intruder")), 0)
    assert 0.15 < sim.eclipse.mean() < 0.45
    assert not np.any(sim.target_visible & sim.eclipse)
    # Independent shadow check: astropy's Sun, cylindrical shadow.
    from astropy.coordinates import GCRS, get_body
    from astropy.time import Time

    ks = np.linspace(0, sim.n_frames - 1, 25).astype(int)
    t = Time(2451545.0, sim.t_j2000_s[ks] / 86400.0, format="jd", scale="tt")
    sun = get_body("sun", t).transform_to(GCRS(obstime=t)).cartesian.xyz.value.T
    sun /= np.linalg.norm(sun, axis=1)[:, None]
    target = sim.geom.r_c[ks] + sim.geom.rel_j2000[ks]
    assert np.array_equal(in_earth_shadow(target, sun), sim.eclipse[ks])
    # Dawn-dusk default: no eclipse at all.
    assert not _sim(200, sequence={"cadence_s": 30.0}).eclipse.any()


def test_intruder_crosses_the_field_with_its_own_motion():
    sc = preset_scenario("eclipse-intruder")
    intr = sc.special.intruders[0]
    sim = _sim(intr.start_frame + 3, base=sc)
    k = intr.start_frame + 2
    img, info = sim.render(k)
    x = intr.x0_px + intr.vx_px_per_s * 2 * sc.sequence.cadence_s
    y = intr.y0_px + intr.vy_px_per_s * 2 * sc.sequence.cadence_s
    assert (info["intruder_x"], info["intruder_y"]) == pytest.approx((x, y))
    assert img[int(round(y)), int(round(x))] > 300
    _, before = sim.render(intr.start_frame - 1)
    assert math.isnan(before["intruder_x"])


def test_a_catalog_star_passes_through_the_target():
    sc = preset_scenario("inertial")
    world = World(sc)
    sim = SequenceSimulator(world, 0)
    k = sc.sequence.n_frames // 2
    _, info = sim.render(k)
    conj = world.conjunction
    assert info["star_near_target_hip"] == conj["hip"]
    assert conj["mag"] <= sc.special.star_on_target_mag
    # the closest approach of the star to the target's centre, well inside the target's pixel
    assert conj["sep_rad"] < math.radians(5 / 3600)
    assert sim.target_visible[k]
    assert abs(sim.t_s[k] - conj["t_s"]) < 1e-6
    _, far = sim.render(k - 20)
    assert far["star_near_target_hip"] == 0


def test_roi_product_is_zero_outside_windows_and_truncated_in_y():
    # The window geometry is checked at the sub-pixel placement of the linear relative model.
    sc = replace(override(preset_scenario("roi-truncation"), n_frames=2),
                 navigation={"propagation": "linear"})
    sim = SequenceSimulator(World(sc), 0)
    roi = sim.sc.roi
    img, _ = sim.render(1)
    assert (img == 0).mean() > 0.9
    x, y = sim.target_px[1]
    assert sim.target_radius_px[1] > 2  # a resolved disk, ~7 px tall with the PSF
    cols = slice(int(x) - 3, int(x) + 4)
    # The target's window starts size/2 above its brightest pixel and keeps max_rows rows.
    rows_kept = np.flatnonzero(img[:, cols].max(axis=1) > 0)
    below = rows_kept[rows_kept > y]
    assert below.size and below.max() - y < roi.max_rows - roi.size_px // 2 + 4
    assert below.max() - y < 3 * sim.target_sigma_px[1]  # the target's bottom is cut away
    assert np.count_nonzero(img[int(y) + 6:int(y) + 12, cols]) == 0


def test_roi_extract_windows():
    img = np.full((100, 120), 10, np.uint16)
    img[30, 40] = 1000
    img[31, 40] = 900    # the same object: no second window
    img[70, 100] = 500
    img[10, 10] = 14     # below the threshold
    cfg = RoiConfig(enabled=True, n_windows=5, size_px=10, max_rows=6, threshold_sigma=5.0)
    out, windows = roi_extract(img, cfg, floor_dn=10.0, noise_sigma_dn=1.0)
    assert windows == [(35, 25, 45, 31), (95, 65, 105, 71)]
    mask = np.zeros(img.shape, bool)
    for x0, y0, x1, y1 in windows:
        mask[y0:y1, x0:x1] = True
    assert np.all(out[~mask] == 0) and np.array_equal(out[mask], img[mask])
    assert out[31, 40] == 0  # truncated: the window kept rows 25..30 only


# -------------------------------------------------------------------------------------------
# Camera sizes

@pytest.mark.parametrize("size", [2048, 4096])
def test_larger_frames_keep_the_pixel_scale(size):
    vbs = Camera.vbs()
    cam = build_camera(CameraConfig(width=size, height=size))
    assert (cam.width, cam.height) == (size, size)
    assert cam.fx == pytest.approx(vbs.fx) and cam.fy == pytest.approx(vbs.fy)

    def corner_distortion(c):
        r = np.array([[c.width - 0.5, c.height - 0.5]])
        ideal = c.principal_point + (c.unproject(r)[0, :2] / c.unproject(r)[0, 2]) * [c.fx, c.fy]
        return np.hypot(*(r[0] - ideal)) / np.hypot(*(ideal - c.principal_point))

    assert corner_distortion(cam) == pytest.approx(corner_distortion(vbs), rel=0.05)
    fov = build_camera(CameraConfig(width=size, height=size, scale_mode="fov"))
    half = lambda c: math.atan((c.width / 2) / c.fx)  # noqa: E731
    assert half(fov) == pytest.approx(half(vbs), rel=0.01)


def test_large_frame_star_density_matches_vbs():
    small = _sim(1, target={"enabled": False}, exposure={"auto": False, "fixed_s": 0.5})
    big = _sim(1, target={"enabled": False}, exposure={"auto": False, "fixed_s": 0.5},
               camera={"width": 2048, "height": 2048})
    _, a = small.render(0)
    img, b = big.render(0)
    assert img.shape == (2048, 2048)
    density_small = a["n_stars_visible"] / (752 * 580)
    density_big = b["n_stars_visible"] / (2048 * 2048)
    assert 0.4 < density_big / density_small < 2.5


def test_roi_local_maxima_are_those_of_scipys_maximum_filter():
    # Frames of every small size with plateaus (few levels) and thresholds across their range,
    # against image == maximum_filter(image, 3, mode="nearest") & image > thr.
    from scipy import ndimage

    from farnav.simulate.render import _local_maxima_above

    rng = np.random.default_rng(0)
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 30, 2))
        img = (rng.integers(0, 6, (h, w)) * rng.integers(1, 900)).astype(np.uint16)
        thr = float(rng.uniform(-1.0, 3000.0))
        mx = ndimage.maximum_filter(img, size=3, mode="nearest")
        want = np.flatnonzero(((img == mx) & (img > thr)).ravel())
        np.testing.assert_array_equal(_local_maxima_above(img, img > thr), want)
