"""Simulator physics against independent references: orbit, J2, aberration (ERFA, astropy),
photometry and exposure control, attitude modes and telemetry noise, relative motion."""

from __future__ import annotations

import math

import erfa
import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from farnav.simulate import Scenario, SequenceSimulator, World, override, replace
from farnav.simulate.engine import SUN_MAG, apparent_directions, lambert_phase
from farnav.simulate.orbit import (MU_EARTH, R_EARTH, ChaserOrbit, RelativeMotion,
                                   osculating_elements, roe_to_state, state_to_roe,
                                   sun_earth_state)
from farnav.simulate.scenario import Maneuver, OrbitConfig, RelativeConfig

ARCSEC = math.pi / (180.0 * 3600.0)
EPOCH = 388411266.184  # 2012-04-23T00:00:00Z in TT seconds since J2000.0


def _sim(n_frames=3, **tables) -> SequenceSimulator:
    sc = override(Scenario(), n_frames=n_frames)
    if tables:
        sc = replace(sc, **tables)
    return SequenceSimulator(World(sc), 0)


QUIET = {"read_noise_dn": 0.0, "sky_dn_per_s": 0.0, "dark_dn_per_s": 0.0, "bias_dn": 0.0,
         "n_hot_pixels": 0, "cosmic_rays_per_frame": 0.0}


def _centroid(img: np.ndarray, x: float, y: float, half: int = 4) -> tuple[float, float]:
    x0, y0 = int(round(x)), int(round(y))
    cut = img[y0 - half:y0 + half + 1, x0 - half:x0 + half + 1].astype(float)
    border = np.concatenate([cut[0], cut[-1], cut[:, 0], cut[:, -1]])
    cut = np.clip(cut - np.median(border), 0, None)
    from photutils.centroids import centroid_com

    cx, cy = centroid_com(cut)
    return x0 - half + float(cx), y0 - half + float(cy)


# -------------------------------------------------------------------------------------------
# Orbit

def test_orbit_altitude_inclination_period():
    from farnav import spec

    epoch = spec.parse_utc("2012-04-23T00:00:00.000Z")
    assert epoch == pytest.approx(EPOCH, abs=1e-3)
    two_body = ChaserOrbit(OrbitConfig(j2=False), epoch, 7000.0)
    a = R_EARTH + 750e3
    period = 2 * math.pi * math.sqrt(a**3 / MU_EARTH)
    assert 5980 < period < 6000
    r, v = two_body.state(np.array([0.0, period]))
    assert np.linalg.norm(r[1] - r[0]) < 0.5  # back where it started after one period
    orbit = ChaserOrbit(OrbitConfig(), epoch, 6000.0)
    r, v = orbit.state(np.linspace(0, 6000, 200))
    alt = (np.linalg.norm(r, axis=1) - R_EARTH) / 1e3
    assert 730 < alt.min() and alt.max() < 775 and abs(alt.mean() - 750) < 5
    el = osculating_elements(r, v)
    # Published sun-synchronous inclinations: 98.19 deg at 700 km, 98.60 deg at 800 km.
    assert 98.33 < math.degrees(np.mean(el["i"])) < 98.45
    assert 7450 < np.linalg.norm(v, axis=1).mean() < 7500


@pytest.mark.parametrize("j2,rate", [(True, 360.0 / 365.2422), (False, 0.0)])
def test_j2_gives_the_sun_synchronous_nodal_drift(j2, rate):
    orbit = ChaserOrbit(OrbitConfig(j2=j2), EPOCH, 2 * 86400.0)
    t = np.linspace(0, 2 * 86400.0, 2000)
    el = osculating_elements(*orbit.state(t))
    raan = np.degrees(np.unwrap(el["raan"]))
    slope = np.polyfit(t / 86400.0, raan, 1)[0]
    assert slope == pytest.approx(rate, abs=0.01)


def test_sun_direction_matches_astropy():
    from astropy.coordinates import GCRS, get_body
    from astropy.time import Time

    t = EPOCH + 3600.0
    ours = sun_earth_state(np.array([t]))["sun_dir"][0]
    sun = get_body("sun", Time(2451545.0, t / 86400.0, format="jd", scale="tt"))
    ref = sun.transform_to(GCRS(obstime=sun.obstime)).cartesian.xyz.value
    ref = ref / np.linalg.norm(ref)
    assert math.degrees(math.acos(min(1.0, float(ours @ ref)))) < 0.01


def test_sun_earth_state_of_a_long_series_matches_epv00_at_every_time():
    # A day of frames every 0.7 s (unsorted, with repeats): interpolated between nodes a minute
    # apart, against erfa.epv00 evaluated at each time.
    rng = np.random.default_rng(4)
    t = EPOCH + np.concatenate([rng.uniform(0.0, 86400.0, 120_000), [0.0, 0.0, 86400.0]])
    se = sun_earth_state(t)
    pvh, pvb = erfa.epv00(2451545.0, t / 86400.0)
    sun = -pvh["p"]
    dist = np.linalg.norm(sun, axis=1)
    u = sun / dist[:, None]
    ang = np.arctan2(np.linalg.norm(np.cross(se["sun_dir"], u), axis=1),
                     np.sum(se["sun_dir"] * u, axis=1))
    assert ang.max() / ARCSEC < 1e-6
    np.testing.assert_allclose(se["sun_dist_au"], dist, rtol=1e-12)
    np.testing.assert_allclose(se["v_earth_m_s"], pvb["v"] * 149597870700.0 / 86400.0,
                               rtol=0, atol=1e-6)


# -------------------------------------------------------------------------------------------
# Aberration

def test_apparent_directions_match_astropy_gcrs():
    from astropy import units as u
    from astropy.coordinates import GCRS, CartesianRepresentation, SkyCoord
    from astropy.time import Time

    orbit = ChaserOrbit(OrbitConfig(), EPOCH, 100.0)
    r, v = orbit.state(np.array([50.0]))
    se = sun_earth_state(np.array([EPOCH + 50.0]))
    rng = np.random.default_rng(1)
    p = rng.standard_normal((20, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    vel = (se["v_earth_m_s"][0] + v[0]) / erfa.CMPS
    ours = apparent_directions(p, vel, se["sun_dist_au"][0])
    ra, dec = np.arctan2(p[:, 1], p[:, 0]), np.arcsin(p[:, 2])
    obstime = Time(2451545.0, (EPOCH + 50.0) / 86400.0, format="jd", scale="tt")
    frame = GCRS(obstime=obstime, obsgeoloc=CartesianRepresentation(r[0] * u.m),
                 obsgeovel=CartesianRepresentation(v[0] * u.m / u.s))
    g = SkyCoord(ra=ra * u.rad, dec=dec * u.rad, frame="icrs").transform_to(frame)
    ref = np.stack([np.cos(g.dec.rad) * np.cos(g.ra.rad), np.cos(g.dec.rad) * np.sin(g.ra.rad),
                    np.sin(g.dec.rad)], axis=1)
    err = np.arctan2(np.linalg.norm(np.cross(ours, ref), axis=1), np.sum(ours * ref, axis=1))
    far_from_sun = p @ se["sun_dir"][0] < math.cos(math.radians(30))
    # astropy also applies the Sun's light deflection: a few mas this far from the Sun.
    assert far_from_sun.sum() > 10
    assert err[far_from_sun].max() / ARCSEC < 0.02
    shift = np.arctan2(np.linalg.norm(np.cross(ours, p), axis=1), np.sum(ours * p, axis=1))
    assert shift.max() / ARCSEC > 10


def test_aberration_size_is_20_arcsec_annual_plus_5_orbital():
    orbit = ChaserOrbit(OrbitConfig(), EPOCH, 100.0)
    _, v = orbit.state(np.array([0.0]))
    se = sun_earth_state(np.array([EPOCH]))
    ve = se["v_earth_m_s"][0]
    s = se["sun_dist_au"][0]
    # A direction perpendicular to each velocity feels its full aberration v/c.
    perp_e = np.cross(ve, [0, 0, 1.0])
    perp_e /= np.linalg.norm(perp_e)
    shift = math.acos(float(apparent_directions(perp_e[None], ve / erfa.CMPS, s)[0] @ perp_e))
    assert shift / ARCSEC == pytest.approx(20.5, abs=0.6)
    perp_o = np.cross(v[0], [0, 0, 1.0])
    perp_o /= np.linalg.norm(perp_o)
    shift = math.acos(float(apparent_directions(perp_o[None], v[0] / erfa.CMPS, s)[0] @ perp_o))
    assert shift / ARCSEC == pytest.approx(5.1, abs=0.2)


def test_rendered_stars_sit_at_erfa_apparent_positions():
    # A tiny gain makes the photon noise negligible: the test is about positions.
    sim = _sim(1, attitude={"mode": "inertial", "jitter_arcsec": 0.0},
               sensor={**QUIET, "motion_blur": False, "gain_dn_per_e": 0.01},
               target={"enabled": False}, exposure={"auto": False, "fixed_s": 0.2})
    img, _ = sim.render(0)
    w, cam = sim.w, sim.w.camera
    rot = Rotation.from_quat(sim.cam_quat[0])
    bore = rot.inv().apply([0, 0, 1.0])
    near = np.flatnonzero(w.star_los @ bore > math.cos(math.radians(10)))
    geo_px = cam.project(rot.apply(w.star_los[near]))
    # Independent apparent directions: ERFA with Earth + spacecraft velocity.
    pvh, pvb = erfa.epv00(2451545.0, sim.t_j2000_s[0] / 86400.0)
    vel = (pvb["v"] * erfa.DAU / 86400.0 + sim.geom.v_c[0]) / erfa.CMPS
    app = erfa.ab(w.star_los[near], vel, float(np.linalg.norm(pvh["p"])),
                  math.sqrt(1 - vel @ vel))
    app_px = cam.project(rot.apply(app))
    ok = cam.in_image(app_px, 8.0)
    d = np.hypot(*(app_px[ok][:, None, :] - app_px[ok][None, :, :]).T)
    np.fill_diagonal(d, 1e9)
    isolated = d.min(axis=0) > 10
    mags = w.stars.mag[near][ok]
    checked = 0
    for j in np.flatnonzero(isolated)[np.argsort(mags[isolated])]:
        x, y = app_px[ok][j]
        if img[int(round(y)), int(round(x))] > 4000:
            continue  # saturated
        cx, cy = _centroid(img, x, y)
        assert math.hypot(cx - x, cy - y) < 0.02
        gx, gy = geo_px[ok][j]
        assert math.hypot(gx - x, gy - y) > 0.1  # ~20 arcsec = ~0.24 px: the shift is seen
        checked += 1
        if checked == 6:
            break
    assert checked == 6


# -------------------------------------------------------------------------------------------
# Photometry and exposure

def test_exposure_control_reduces_star_count_with_range():
    counts, exposures, image_counts = [], [], []
    for dl in (30000.0, 8000.0, 3000.0):
        sim = _sim(1, relative={"dlambda_m": dl})
        img, info = sim.render(0)
        counts.append(info["n_stars_visible"])
        exposures.append(sim.exposure_s[0])
        noise = sim.w.sensor.noise_sigma(sim.exposure_s[0])
        floor = sim.sc.sensor.bias_dn + sim.w.sensor.background_rate() * sim.exposure_s[0]
        _, n = ndimage.label(ndimage.median_filter(img, 3) > floor + 5 * noise)
        image_counts.append(n)
        assert img[int(round(sim.target_px[0, 1])), int(round(sim.target_px[0, 0]))] < 4095
    assert exposures[0] > exposures[1] > exposures[2]
    assert counts[0] > counts[1] > counts[2]
    assert image_counts[0] > image_counts[1] > image_counts[2]
    assert counts[0] > 50 and counts[2] < 30


def test_target_peak_is_kept_near_70_percent():
    sim = _sim(1, relative={"dlambda_m": 8000.0}, sensor={"motion_blur": False})
    img, _ = sim.render(0)
    x, y = sim.target_px[0]
    peak = img[int(y) - 3:int(y) + 4, int(x) - 3:int(x) + 4].max()
    assert 0.45 * 4095 < peak < 0.85 * 4095


def test_target_brightness_follows_range_and_phase():
    sim = _sim(40, relative={"dlambda_m": 5000.0, "de_m": 800.0})
    tg = sim.sc.target
    expect = SUN_MAG - 2.5 * np.log10(tg.albedo * tg.radius_m**2 * lambert_phase(sim.phase_rad)
                                      / sim.geom.range_m**2 / sim.geom.sun_dist_au**2)
    np.testing.assert_allclose(sim.target_mag, expect, atol=1e-9)
    assert lambert_phase(0.0) == pytest.approx(1.0)
    assert lambert_phase(math.pi / 2) == pytest.approx(1 / math.pi)
    assert lambert_phase(math.pi) == pytest.approx(0.0, abs=1e-12)


def test_target_grows_to_several_pixels_at_close_range():
    sim = _sim(1, relative={"dlambda_m": 300.0, "de_m": 5.0, "di_m": 5.0},
               sensor={**QUIET, "motion_blur": False}, target={"cob_offset_frac": 0.0},
               stars={"enabled": False}, exposure={"min_s": 1e-4})
    assert 3.5 < sim.target_radius_px[0] < 4.5
    img, _ = sim.render(0)
    x, y = sim.target_px[0]
    half = 14
    cut = img[int(y) - half:int(y) + half + 1, int(x) - half:int(x) + half + 1].astype(float)
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    m = cut.sum()
    mx = (cut * xx).sum() / m
    sx = math.sqrt((cut * (xx - mx) ** 2).sum() / m)
    expected = math.sqrt(0.9**2 + (0.5 * sim.target_radius_px[0]) ** 2 + 1 / 12)
    assert sx == pytest.approx(expected, rel=0.1)
    assert (cut > 0.1 * cut.max()).sum() > 20  # spans several pixels


def test_truth_position_agrees_with_rendered_target_centroid():
    sim = _sim(6, target={"cob_offset_frac": 0.0})
    for k in range(sim.n_frames):
        img, info = sim.render(k)
        assert sim.target_visible[k] and sim.target_radius_px[k] < 0.5
        if info["star_near_target_hip"]:
            continue
        cx, cy = _centroid(img, *sim.target_px[k], half=3)
        assert math.hypot(cx - sim.target_px[k, 0], cy - sim.target_px[k, 1]) < 0.3


def test_centre_of_brightness_moves_toward_the_sun():
    sim = _sim(1, relative={"dlambda_m": 400.0, "de_m": 5.0, "di_m": 5.0},
               sensor={**QUIET, "motion_blur": False}, stars={"enabled": False},
               exposure={"min_s": 1e-4}, target={"cob_offset_frac": 0.3})
    img, _ = sim.render(0)
    x, y = sim.target_px[0]
    cx, cy = _centroid(img, x, y, half=12)
    sun = sim.sun_cam[0]
    lc = Rotation.from_quat(sim.cam_quat[0]).apply(sim.geom.los[0])
    perp = (sun - (sun @ lc) * lc)[:2]
    shift = np.array([cx - x, cy - y])
    expected = 0.3 * sim.target_radius_px[0] * math.sin(0.5 * sim.phase_rad[0])
    assert np.linalg.norm(shift) == pytest.approx(expected, rel=0.1)
    assert shift @ perp / (np.linalg.norm(shift) * np.linalg.norm(perp)) > 0.99


# -------------------------------------------------------------------------------------------
# Attitude

def test_orbit_fixed_boresight_is_along_track_toward_the_target():
    sim = _sim(20, camera={"mount_error_deg": 0.0})
    bore = sim.rot_cam.inv().apply([0, 0, 1.0])
    t_hat = sim.geom.dcm_rtn[:, 1, :]
    ang = np.degrees(np.arccos(np.clip(np.sum(bore * t_hat, axis=1), -1, 1))) * 3600
    assert ang.max() < 15  # jitter only
    behind = _sim(2, relative={"dlambda_m": -16000.0})
    bore = behind.rot_cam.inv().apply([0, 0, 1.0])
    assert np.all(np.sum(bore * behind.geom.dcm_rtn[:, 1, :], axis=1) < -0.999)
    assert np.all(behind.target_visible)


def test_target_pointing_keeps_the_target_nearly_static():
    sim = _sim(60, attitude={"mode": "target_pointing"})
    spread = sim.target_px.max(axis=0) - sim.target_px.min(axis=0)
    assert spread.max() < 0.3
    fixed = _sim(60)
    assert (fixed.target_px.max(axis=0) - fixed.target_px.min(axis=0)).max() > 20


def test_inertial_attitude_keeps_stars_static_and_target_crosses():
    sc = dict(attitude={"mode": "inertial"}, target={"enabled": False},
              sensor={**QUIET, "gain_dn_per_e": 0.01}, exposure={"auto": False, "fixed_s": 1.0})
    sim = _sim(2, **sc)
    a, _ = sim.render(0)
    b, _ = sim.render(1)
    peaks = np.argwhere((a == ndimage.maximum_filter(a, 9)) & (a > 200) & (a < 4000))
    peaks = peaks[(peaks[:, 0] > 10) & (peaks[:, 0] < 570) & (peaks[:, 1] > 10)
                  & (peaks[:, 1] < 742)]
    assert len(peaks) >= 5
    for y, x in peaks[:10]:
        ca, cb = _centroid(a, x, y), _centroid(b, x, y)
        assert math.hypot(ca[0] - cb[0], ca[1] - cb[1]) < 0.15
    crossing = _sim(200, attitude={"mode": "inertial"})
    crossing = SequenceSimulator(World(replace(crossing.sc, sequence={"cadence_s": 5.0})), 0)
    vis = crossing.target_visible
    assert vis.any() and not vis.all()
    assert np.ptp(crossing.target_px[vis, 1]) > 300


def test_telemetry_noise_and_jitter_magnitudes():
    sim = _sim(600, attitude={"telemetry_noise_arcsec": 3.0, "jitter_arcsec": 2.0,
                              "jitter_tau_s": 60.0})
    noise = (sim.rot_body_measured * sim.rot_body_true.inv()).as_rotvec() / ARCSEC
    np.testing.assert_allclose(noise.std(axis=0), 3.0, rtol=0.12)
    assert abs(noise.mean()) < 0.3
    jit = (sim.rot_body_true * sim.rot_body_nominal.inv()).as_rotvec() / ARCSEC
    assert 1.5 < jit.std() < 2.5


# -------------------------------------------------------------------------------------------
# Relative motion

def test_roe_map_inverts_and_matches_hcw_amplitudes():
    rng = np.random.default_rng(3)
    roe = rng.standard_normal(6) * 1e-4
    for u in (0.0, 1.0, 4.0):
        x, xd = roe_to_state(roe[None], np.array([u]))
        np.testing.assert_allclose(state_to_roe(x[0], xd[0], u), roe, atol=1e-15)
    # Radial amplitude a de, along-track 2 a de, cross-track a di.
    roe = np.array([0, 0, 0, 1e-4, 0, 2e-4])
    u = np.linspace(0, 2 * np.pi, 721)
    x, _ = roe_to_state(np.repeat(roe[None], u.size, axis=0), u)
    np.testing.assert_allclose(np.ptp(x, axis=0) / 2, [1e-4, 2e-4, 2e-4], rtol=1e-4)


def test_maneuvers_keep_position_continuous_and_change_drift():
    orbit = ChaserOrbit(OrbitConfig(), EPOCH, 20000.0)
    cfg = RelativeConfig(curvilinear=False,
                         maneuvers=(Maneuver(time_s=5000.0, dv_rtn_m_s=(0.01, 0.02, 0.005)),))
    rel = RelativeMotion(cfg, orbit)
    t = np.array([5000.0 - 1e-6, 5000.0 + 1e-6])
    r, v = orbit.state(t)
    from farnav.simulate.orbit import argument_of_latitude

    pos, vel = rel.rtn_state(t, argument_of_latitude(r, v), np.linalg.norm(r, axis=1))
    assert np.linalg.norm(pos[1] - pos[0]) < 1e-3
    # The chaser's burn changes the target-minus-chaser velocity by -dv (to first order).
    np.testing.assert_allclose(vel[1] - vel[0], [-0.01, -0.02, -0.005], atol=2e-4)
    da = rel.roe(np.array([6000.0]))[0, 0] * orbit.a_m
    n_a = orbit.mean_motion * orbit.a_m
    assert da == pytest.approx(-2 * 0.02 / n_a * orbit.a_m, rel=1e-9)


def test_hcw_initial_state_is_reproduced():
    orbit = ChaserOrbit(OrbitConfig(), EPOCH, 100.0)
    cfg = RelativeConfig(model="hcw", r0_rtn_m=(100.0, 8000.0, -50.0),
                         v0_rtn_m_s=(0.1, -0.05, 0.2), curvilinear=False)
    rel = RelativeMotion(cfg, orbit)
    r, v = orbit.state(np.array([0.0]))
    from farnav.simulate.orbit import argument_of_latitude

    pos, vel = rel.rtn_state(np.array([0.0]), argument_of_latitude(r, v),
                             np.linalg.norm(r, axis=1))
    np.testing.assert_allclose(pos[0], cfg.r0_rtn_m, atol=1e-6)
    np.testing.assert_allclose(vel[0], cfg.v0_rtn_m_s, atol=1e-9)


def test_campaign_guidance_approaches_from_30_to_3_km():
    from farnav.simulate import preset_scenario

    world = World(override(preset_scenario("argon-campaign"), n_frames=2))
    first = SequenceSimulator(world, 0).geom.range_m[0]
    t = np.array([420000.0])
    last = world.geometry(t).range_m[0]
    assert 28000 < first < 31500
    # planned with the linear ROE model, flown with J2 on both spacecraft: ~3.9 km at the end
    assert 2500 < last < 4500
    assert len(world.relative.impulses) >= 10
    dvs = np.array([i.dv_rtn_m_s for i in world.relative.impulses])
    assert np.abs(dvs).max() < 0.2  # cm/s-class formation-flying burns
