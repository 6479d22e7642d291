"""The paper's equations (2.1-2.5) through ``farnav._core``, against numpy, scipy and ERFA.

Each expected value is computed here from the paper's formula with independent tools: eq. 3 and
its inverse in numpy, rotations with ``scipy.spatial.transform.Rotation``, the camera model h with
the numpy ``farnav.camera.Camera``, the q-method's optimum with ``Rotation.align_vectors``, time
scales with ERFA. The pipeline runs in the paper's composition (``default_config("paper")``) on a
rendered two-frame scene whose truth is known exactly: catalog stars placed through a known
mount and body attitude, a body rotation between the frames that moves the stars ~20 px (more
than the 8 px gate), a slow target, a catalog star too faint to be predicted, and an object in
front of the camera whose catalog direction is behind it. ``docs/equations.md`` maps every
equation to its tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.special import erf

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
erfa = pytest.importorskip("erfa", reason="pyerfa is the time-scale reference")
_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

from farnav.camera import Camera  # noqa: E402
from farnav.spec import parse_utc  # noqa: E402

C_MPS = 299_792_458.0
CAM = Camera.vbs()
T0 = parse_utc("2012-04-25T12:18:54.000Z")
DT_S = 10.0
V_ORBITAL = np.array([-4200.0, 5100.0, 3300.0])
GATE_PX = 8.0  # paper default dp_max_px
N_STARS = 14


# ---- formulas written out ----------------------------------------------------------------------

def _eq3(ra, dec):
    """Eq. 3 in the standard convention, (n,) radians -> (n, 3)."""
    return np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])


def _eq3_as_printed(ra, dec):
    """Eq. 3 as printed in the paper, sin and cos of RA swapped."""
    return np.column_stack([np.sin(ra) * np.cos(dec), np.cos(ra) * np.cos(dec), np.sin(dec)])


def _radec(r):
    r = np.atleast_2d(r)
    return np.arctan2(r[:, 1], r[:, 0]) % (2.0 * np.pi), np.arcsin(np.clip(r[:, 2], -1.0, 1.0))


def _eq19(t):
    """Annual velocity of eq. 19, m/s, J2000."""
    phi0 = 1.75337 + 1.99106e-7 * t
    beta = 23.439096 * math.pi / 180.0
    return 29_782.0 * np.array([-math.sin(phi0), math.cos(phi0) * math.cos(beta),
                                math.cos(phi0) * math.sin(beta)])


def _eq20_to_24(rot_cam_from_j2000: Rotation, v):
    """Aberration quaternion (x, y, z, w) of eq. 20-24, step by step."""
    r_bore_cam = np.array([0.0, 0.0, 1.0])                      # eq. 20
    r_bore_j2000 = rot_cam_from_j2000.inv().apply(r_bore_cam)   # eq. 21
    r_cor_j2000 = np.cross(v, r_bore_j2000)                     # eq. 22
    r_cor_cam = rot_cam_from_j2000.apply(r_cor_j2000)           # eq. 23
    q = r_cor_cam / (2.0 * C_MPS)                               # eq. 24
    return np.append(q, math.sqrt(1.0 - q @ q))


def _nlerp(q_prev, q_new, lam):
    """Eq. 16a-16b on (x, y, z, w) arrays, the measurement moved to the previous hemisphere."""
    q_prev, q_new = np.asarray(q_prev, float), np.asarray(q_new, float)
    if q_prev @ q_new < 0.0:
        q_new = -q_new
    q0 = lam * q_prev + (1.0 - lam) * q_new
    return q0 / np.linalg.norm(q0)


def _angle(q1, q2):
    return (Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude()


# ---- the rendered scene ----------------------------------------------------------------------

def _render(pixels, fluxes, rng, sigma_px=1.0, background=100.0, read_noise=3.0):
    """Pixel-integrated Gaussians on a pedestal with read noise, uint16 (12-bit)."""
    img = np.full((CAM.height, CAM.width), background)
    s = math.sqrt(2.0) * sigma_px
    for (x0, y0), f in zip(pixels, fluxes):
        xs = np.arange(max(int(x0) - 7, 0), min(int(x0) + 8, CAM.width))
        ys = np.arange(max(int(y0) - 7, 0), min(int(y0) + 8, CAM.height))
        gx = 0.5 * (erf((xs + 0.5 - x0) / s) - erf((xs - 0.5 - x0) / s))
        gy = 0.5 * (erf((ys + 0.5 - y0) / s) - erf((ys - 0.5 - y0) / s))
        img[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] += f * np.outer(gy, gx)
    img += rng.normal(0.0, read_noise, img.shape)
    return np.clip(np.round(img), 0, 4095).astype(np.uint16)


@dataclass
class Scene:
    mount_true: Rotation
    mount_prior: Rotation
    q_body: list[Rotation]
    ra: np.ndarray
    dec: np.ndarray
    mag: np.ndarray
    hip: np.ndarray
    star_px: list[np.ndarray]      # (N_STARS, 2) per frame
    faint_px: list[np.ndarray]     # catalog star fainter than the limit, per frame
    behind_px: list[np.ndarray]    # object whose catalog direction is behind the camera
    target_px: list[np.ndarray]
    images: list[np.ndarray]

    def catalog(self):
        return _core.StarCatalog(self.ra, self.dec, self.mag, self.hip)


def _make_scene(seed=2024) -> Scene:
    rng = np.random.default_rng(seed)
    mount_true = Rotation.from_rotvec([0.12, -0.25, 0.07])
    # The prior mount is 0.005 deg (0.2 px) off: within the paper's 3 px nearest-neighbour reach.
    mount_prior = Rotation.from_rotvec(np.radians(0.005) * np.array([0.6, 0.8, 0.0])) * mount_true
    q_body0 = Rotation.from_rotvec([0.9, -1.4, 2.2])
    # Between the frames the body turns about the camera's y (and a little x) axis: ~20 px.
    turn_cam = np.array([0.25 / CAM.fy, 20.0 / CAM.fx, 0.0])
    q_body1 = Rotation.from_rotvec(mount_true.inv().apply(turn_cam)) * q_body0
    q_cam = [mount_true * q_body0, mount_true * q_body1]

    # Frame-0 pixels of every object, well apart and far enough from the edges for frame 1.
    pts: list[np.ndarray] = []
    while len(pts) < N_STARS + 3:
        p = rng.uniform([45.0, 30.0], [CAM.width - 45.0, CAM.height - 30.0])
        if all(np.hypot(*(p - q)) > 35.0 for q in pts):
            pts.append(p)
    pts = np.array(pts)
    star0, faint0, behind0, target0 = pts[:N_STARS], *pts[N_STARS:]
    r_j2000 = q_cam[0].inv().apply(CAM.unproject(pts[:N_STARS + 2]))
    # The catalog: the stars, the faint one, the antipode of the "behind" object, and stars
    # elsewhere on the sky (none of them in the field in either frame).
    other = rng.normal(size=(400, 3))
    other /= np.linalg.norm(other, axis=1, keepdims=True)
    boresights = [q.inv().apply([0.0, 0.0, 1.0]) for q in q_cam]
    far = np.stack([other @ b for b in boresights]) < math.cos(math.radians(20.0))
    other = other[np.all(far, axis=0)]
    dirs = np.vstack([r_j2000[:N_STARS], r_j2000[N_STARS], -r_j2000[N_STARS + 1], other])
    ra, dec = _radec(dirs)
    mag = np.concatenate([rng.uniform(4.0, 7.0, N_STARS), [7.9, 3.0],
                          rng.uniform(2.0, 7.5, len(other))])
    hip = np.arange(1001, 1001 + len(dirs), dtype=np.int64)

    def at(frame, r):
        return CAM.project(q_cam[frame].apply(r))

    star_px = [star0, at(1, r_j2000[:N_STARS])]
    faint_px = [faint0, at(1, r_j2000[N_STARS])]
    behind_px = [behind0, at(1, r_j2000[N_STARS + 1])]
    target_px = [target0, target0 + np.array([0.8, 0.6])]  # target pointing: 1 px a frame
    images = []
    for k in range(2):
        pix = np.vstack([star_px[k], faint_px[k], behind_px[k], target_px[k]])
        flux = np.concatenate([rng.uniform(4000.0, 9000.0, N_STARS), [5000.0, 5000.0, 6000.0]])
        images.append(_render(pix, flux, rng))
    return Scene(mount_true, mount_prior, [q_body0, q_body1], ra, dec, mag, hip, star_px,
                 faint_px, behind_px, target_px, images)


def _paper_config(**attitude):
    cfg = _core.default_config("paper")
    cfg["aberration"]["enabled"] = False
    cfg["attitude"].update(attitude)
    return cfg


def _run(scene: Scene, config, frames=2):
    fp = _core.FrameProcessor(config, _core.CameraModel.vbs(), scene.catalog(),
                              scene.mount_prior.as_quat())
    return [fp.process_frame(scene.images[k], T0 + DT_S * k, scene.q_body[k].as_quat())
            for k in range(frames)]


def _cluster_at(result, px, tol=0.5):
    """Index of the reported cluster within ``tol`` px of ``px``, or None."""
    c = result.clusters
    d = np.hypot(c["x"] - px[0], c["y"] - px[1])
    j = int(np.argmin(d))
    return j if d[j] < tol else None


@pytest.fixture(scope="module")
def scene():
    return _make_scene()


@pytest.fixture(scope="module")
def paper_run(scene):
    return _run(scene, _paper_config())


# ---- 2.1: eq. 3, eq. 4, h and the prediction rule --------------------------------------------

def test_eq3_eq4_h_catalog_stars_are_marked_at_independently_predicted_pixels(scene, paper_run):
    r0 = paper_run[0]
    c = r0.clusters
    for i in range(N_STARS):
        j = _cluster_at(r0, scene.star_px[0][i])
        assert j is not None, f"star {i} not detected"
        assert c["class"][j] == 1 and c["hip"][j] == scene.hip[i], f"star {i}: {c['class'][j]}"
    # 2.1: a catalog star fainter than the limit, and a catalog direction behind the camera
    # whose x/z, y/z fall on a detected object, are not predicted, so their clusters stay unknown.
    for name, px in (("faint", scene.faint_px[0]), ("behind", scene.behind_px[0])):
        j = _cluster_at(r0, px)
        assert j is not None and c["class"][j] == 0 and c["hip"][j] == 0, name
    assert r0.n_stars == N_STARS
    # The test discriminates eq. 3's convention: the printed formula puts these stars elsewhere.
    q_cam0 = scene.mount_true * scene.q_body[0]
    printed = CAM.project(q_cam0.apply(_eq3_as_printed(scene.ra[:N_STARS], scene.dec[:N_STARS])))
    miss = np.hypot(*(printed - scene.star_px[0]).T)
    assert np.all(~(miss < 3.0)), f"printed eq. 3 within 3 px for some star: {miss}"


# ---- 2.2: eq. 5-7 through the mount and a body rotation ---------------------------------------

def test_eq5_eq6_star_tracks_survive_a_body_rotation_larger_than_the_gate(scene, paper_run):
    r0, r1 = paper_run
    for i in range(N_STARS):
        j0, j1 = _cluster_at(r0, scene.star_px[0][i]), _cluster_at(r1, scene.star_px[1][i])
        assert j1 is not None and r1.clusters["hip"][j1] == scene.hip[i]
        moved = np.hypot(*(scene.star_px[1][i] - scene.star_px[0][i]))
        assert moved > GATE_PX, f"star {i} moved {moved:.1f} px only"
        assert r1.clusters["track_id"][j1] == r0.clusters["track_id"][j0], f"star {i} relinked"
    # eq. 7, clusters not marked as stars are compared at their previous centre: the objects
    # moving with the stars break their track, the slow target keeps it.
    for px in (scene.faint_px, scene.behind_px):
        j0, j1 = _cluster_at(r0, px[0]), _cluster_at(r1, px[1])
        assert r1.clusters["track_id"][j1] != r0.clusters["track_id"][j0]
    j0, j1 = _cluster_at(r0, scene.target_px[0]), _cluster_at(r1, scene.target_px[1])
    assert r1.clusters["track_id"][j1] == r0.clusters["track_id"][j0]


def test_eq11_to_eq13_target_is_reported_once_linked(scene, paper_run):
    r0, r1 = paper_run
    assert r0.status == "no_target" and not r0.target_found, "nothing is linked on the first frame"
    assert r1.status == "target"
    tx, ty = scene.target_px[1]
    assert math.hypot(r1.target_x - tx, r1.target_y - ty) < 0.1
    assert r1.clusters["class"][r1.target_cluster] == 2


# ---- 2.4: eq. 14-17 and the n >= n_min rule ------------------------------------------------

def _expected_mount(scene, result, frame, q_prev, lam):
    """Eq. 14 by scipy on the frame's usable stars, eq. 15, then eq. 16 from ``q_prev``."""
    c = result.clusters
    use = (c["class"] == 1) & (c["flags"] == 0)
    r_cam = CAM.unproject(np.column_stack([c["x"][use], c["y"][use]]))
    k = np.searchsorted(scene.hip, c["hip"][use])
    r_j2000 = _eq3(scene.ra[k], scene.dec[k])
    fit, _ = Rotation.align_vectors(r_cam, r_j2000)            # eq. 14: q_cam_from_j2000
    new = fit * scene.q_body[frame].inv()                      # eq. 15
    return _nlerp(q_prev, new.as_quat(), lam), new, int(use.sum())


@pytest.mark.parametrize("lam", [0.9, 0.3])
def test_eq14_eq15_eq16_mount_is_the_blend_of_the_q_method_mount(scene, lam):
    r0, r1 = _run(scene, _paper_config(**{"lambda": lam}))
    assert r0.attitude_updated and r1.attitude_updated
    want0, new0, n0 = _expected_mount(scene, r0, 0, scene.mount_prior.as_quat(), lam)
    assert n0 == N_STARS
    assert _angle(r0.q_cam_from_body, want0) < 1e-9, f"{_angle(r0.q_cam_from_body, want0)} rad"
    want1, new1, _ = _expected_mount(scene, r1, 1, r0.q_cam_from_body, lam)
    assert _angle(r1.q_cam_from_body, want1) < 1e-9
    # The measured mounts are near the truth (centroid noise), the prior 18 arcsec off; lambda
    # weights the previous estimate, so a large lambda moves less.
    arcsec = np.degrees(1.0) * 3600.0
    assert (new0.inv() * scene.mount_true).magnitude() * arcsec < 5.0
    prior_err = (scene.mount_prior.inv() * scene.mount_true).magnitude() * arcsec
    assert prior_err == pytest.approx(18.0, rel=1e-6)
    moved = _angle(scene.mount_prior.as_quat(), r0.q_cam_from_body) * arcsec
    assert moved == pytest.approx((1.0 - lam) * 18.0, abs=2.0)


def test_eq17_line_of_sight_from_reported_attitude_and_unprojected_target(scene, paper_run):
    r1 = paper_run[1]
    # The frame's attitude is the filtered mount composed with the body attitude.
    q_cam = Rotation.from_quat(r1.q_cam_from_body) * scene.q_body[1]
    assert _angle(r1.q_cam_from_j2000, q_cam.as_quat()) < 1e-12
    # eq. 17: R_SC^J2000 R_cam^SC r_cam, with r_cam the unit direction such that h(r_cam) = c.
    r_cam = CAM.unproject(np.array([r1.target_x, r1.target_y]))
    want = (scene.q_body[1].inv() * Rotation.from_quat(r1.q_cam_from_body).inv()).apply(r_cam)
    np.testing.assert_allclose(r1.los_j2000, want, atol=1e-10)
    # Against the truth: the mount is still ~15 arcsec off after two updates at lambda 0.9.
    truth = (scene.mount_true * scene.q_body[1]).inv().apply(CAM.unproject(scene.target_px[1]))
    err = math.degrees(math.acos(min(1.0, float(r1.los_j2000 @ truth)))) * 3600.0
    assert err < 25.0, f"{err:.1f} arcsec"


def test_attitude_update_needs_at_least_n_min_stars(scene):
    for n_min, updated in ((N_STARS, True), (N_STARS + 1, False)):
        (r0,) = _run(scene, _paper_config(n_min=n_min), frames=1)
        assert r0.n_stars == N_STARS
        assert r0.attitude_updated is updated, f"n_min {n_min}"
        moved = _angle(scene.mount_prior.as_quat(), r0.q_cam_from_body)
        assert bool(moved > 1e-6) is updated, f"n_min {n_min}: mount moved {moved} rad"


# ---- 2.5: eq. 18-24 and the switch ---------------------------------------------------------

@pytest.mark.parametrize("enabled,annual,orbital,with_v", [
    (False, True, True, True), (True, True, True, True), (True, True, True, False),
    (True, False, True, True), (True, True, False, True)])
def test_eq18_to_eq24_frame_q_aberration_per_switch(scene, enabled, annual, orbital, with_v):
    cfg = _core.default_config("paper")
    cfg["aberration"] = {"enabled": enabled, "annual": annual, "orbital": orbital}
    fp = _core.FrameProcessor(cfg, _core.CameraModel.vbs(), scene.catalog(),
                              scene.mount_prior.as_quat())
    flat = np.full((CAM.height, CAM.width), 100, dtype=np.uint16)
    r = fp.process_frame(flat, T0, scene.q_body[0].as_quat(), V_ORBITAL if with_v else None)
    assert r.status == "empty"
    # eq. 18: the observer velocity of the terms switched on.
    v = np.zeros(3)
    if enabled and annual:
        v = v + _eq19(T0)
    if enabled and orbital and with_v:
        v = v + V_ORBITAL
    want = np.array([0, 0, 0, 1.0])
    if enabled:
        want = _eq20_to_24(scene.mount_prior * scene.q_body[0], v)
    np.testing.assert_allclose(r.q_aberration, want, rtol=0, atol=1e-15)


def test_eq18_to_eq24_correction_angle_matches_erfa_aberration_of_the_boresight(scene):
    """|q_aberration| is the boresight's displacement by stellar aberration (erfa.ab) for the
    barycentric Earth velocity plus the orbital one, within eq. 19's circular-orbit error."""
    fp = _core.FrameProcessor(_core.default_config("paper"), _core.CameraModel.vbs(),
                              scene.catalog(), scene.mount_prior.as_quat())
    flat = np.full((CAM.height, CAM.width), 100, dtype=np.uint16)
    r = fp.process_frame(flat, T0, scene.q_body[0].as_quat(), V_ORBITAL)
    q_cam = scene.mount_prior * scene.q_body[0]
    bore = q_cam.inv().apply([0.0, 0.0, 1.0])
    pvh, pvb = erfa.epv00(2451545.0, T0 / 86400.0)
    v_obs = np.asarray(pvb["v"]) * 149_597_870_700.0 / 86400.0 + V_ORBITAL
    beta = v_obs / C_MPS
    apparent = erfa.ab(bore, beta, float(np.linalg.norm(pvh["p"])), math.sqrt(1.0 - beta @ beta))
    shift = math.acos(min(1.0, float(bore @ apparent)))
    assert Rotation.from_quat(r.q_aberration).magnitude() == pytest.approx(shift, rel=0.03)


def test_eq20_to_eq23_each_step_of_the_stage_function():
    rng = np.random.default_rng(11)
    for _ in range(50):
        rot = Rotation.random(random_state=rng.integers(1 << 31))
        v = rng.normal(size=3) * 30_000.0
        q = _core.aberration_correction(rot.as_quat(), v)
        want = _eq20_to_24(rot, v)
        np.testing.assert_allclose(q, want, rtol=0, atol=1e-17)
        # The same in closed form: (R v) x z = (v_cam.y, -v_cam.x, 0).
        v_cam = rot.apply(v)
        closed = np.array([v_cam[1], -v_cam[0], 0.0]) / (2 * C_MPS)
        np.testing.assert_allclose(q[:3], closed, atol=1e-17)
        # Discriminating alternatives: J2000 components (no eq. 23) and bore x v (eq. 22 reversed).
        r_cor_j2000 = np.cross(v, rot.inv().apply([0.0, 0.0, 1.0]))
        assert np.abs(q[:3] - r_cor_j2000 / (2 * C_MPS)).max() > 1e-7
        np.testing.assert_allclose(_eq20_to_24(rot, -v)[:3], -q[:3], atol=1e-17)
    # eq. 20-21: a velocity along the boresight leaves nothing to correct.
    bore = rot.inv().apply([0.0, 0.0, 1.0])
    q = _core.aberration_correction(rot.as_quat(), 3e4 * bore)
    np.testing.assert_allclose(q, [0, 0, 0, 1], atol=1e-16)


def test_eq19_closed_form_and_the_time_origin():
    for t in np.linspace(-3e8, 9e8, 41):
        np.testing.assert_allclose(_core.annual_velocity_j2000(t), _eq19(t), rtol=0, atol=1e-8)
    # The paper's t_E is "GPS time minus 630763213 s": zero at 2000-01-01T12:00:00 UTC. farnav's
    # t_j2000_s is TT seconds since J2000.0 (12:00:00 TT): t_E = t_j2000_s - 64.184 s.
    gps_epoch_tai = erfa.utctai(*erfa.dtf2d("UTC", 1980, 1, 6, 0, 0, 0.0))  # GPS = TAI - 19 s
    tai1, tai2 = gps_epoch_tai[0], gps_epoch_tai[1] + 630763213.0 / 86400.0
    tt1, tt2 = erfa.taitt(tai1, tai2)
    t_at_paper_zero = ((tt1 - 2451545.0) + tt2) * 86400.0
    assert t_at_paper_zero == pytest.approx(64.184, abs=1e-4)
    assert t_at_paper_zero == pytest.approx(parse_utc("2000-01-01T12:00:00.000Z"), abs=1e-4)
    # The offset moves the annual velocity by 0.4 m/s, 1.3e-9 rad of aberration: negligible.
    dv = np.linalg.norm(_core.annual_velocity_j2000(T0) - _core.annual_velocity_j2000(T0 - 64.184))
    assert 0.3 < dv < 0.5
