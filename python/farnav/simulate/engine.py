"""The simulator: geometry and attitude for all frames at once, then one frame at a time.

Frames of one sequence:

1. times, chaser state (J2 orbit), target relative state (ROE), Sun, Earth velocity, shadow;
2. attitude (nominal mode, jitter, telemetry noise), true and a-priori mount, camera attitude;
3. target photometry and the shutter control's exposure;
4. per frame: stars at their apparent directions (``erfa.ab``), target, intruders, the detector,
   optionally the on-board ROI product; then the truth and telemetry rows.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import erfa
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .. import spec
from ..camera import Camera
from ..catalog import StarTable, load_hipparcos
from ..errors import ConfigError
from ..frames import write_frame
from .orbit import (ChaserOrbit, RelativeMotion, aberration_velocity, argument_of_latitude,
                    in_earth_shadow, rtn_axes, sun_earth_state)
from .messages import write_messages
from .render import Sensor, centred_peak_fraction, draw_target, roi_extract
from .formation import Formation, uses_formation, write_navigation_inputs
from .scenario import CameraConfig, Scenario, save_scenario

ARCSEC = math.pi / (180.0 * 3600.0)
SUN_MAG = -26.74
"""Apparent V magnitude of the Sun at 1 AU."""

# Camera axes in body axes: boresight (camera +z) along body +x, camera +x along body +y and
# camera +y (image rows) along body +z (nadir in orbit-fixed mode: the Earth is "down").
DCM_CAM_FROM_BODY_APRIORI = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

_FRAME_SUFFIX = {"png": ".png", "tiff": ".tif", "fits": ".fits"}

TRUTH_EXTRA_COLUMNS = (
    "q_cam_from_body_x", "q_cam_from_body_y", "q_cam_from_body_z", "q_cam_from_body_w",
    "r_chaser_j2000_x", "r_chaser_j2000_y", "r_chaser_j2000_z",
    "v_chaser_j2000_x", "v_chaser_j2000_y", "v_chaser_j2000_z",
    "r_target_rtn_x", "r_target_rtn_y", "r_target_rtn_z",
    "v_target_rtn_x", "v_target_rtn_y", "v_target_rtn_z",
    "exposure_s", "n_stars_visible", "eclipse", "target_radius_px",
    "q_aberration_true_x", "q_aberration_true_y", "q_aberration_true_z", "q_aberration_true_w",
    "target_mag", "phase_angle_deg", "star_near_target_hip", "intruder_x", "intruder_y",
)
MANEUVER_COLUMNS = ("time_utc", "dv_rtn_x", "dv_rtn_y", "dv_rtn_z")


def build_camera(cfg: CameraConfig) -> Camera:
    """The VBS camera (Tab. 1) at the configured size (see ``CameraConfig.scale_mode``)."""
    base = Camera.vbs()
    w, h = cfg.width, cfg.height
    if (w, h) == (base.width, base.height):
        return dataclasses.replace(base, saturation=float(cfg.saturation))
    sx, sy = w / base.width, h / base.height
    pp = (base.principal_point[0] * sx, base.principal_point[1] * sy)

    def corner_r2(cam_w: float, cam_h: float, p: tuple[float, float]) -> float:
        return max((x - p[0]) ** 2 + (y - p[1]) ** 2
                   for x in (-0.5, cam_w - 0.5) for y in (-0.5, cam_h - 0.5))

    r2_ref = corner_r2(base.width, base.height, base.principal_point)
    if cfg.scale_mode == "fov":
        focal = base.focal_length_mm * sx
        k_scale = 1.0 / (sx * sx)
    else:
        focal = base.focal_length_mm
        k_scale = r2_ref / corner_r2(w, h, pp)
    k1, k2, k3 = base.radial
    return Camera(width=w, height=h, principal_point=pp, focal_length_mm=focal,
                  pixel_size_um=base.pixel_size_um,
                  radial=(k1 * k_scale, k2 * k_scale**2, k3 * k_scale**3),
                  tangential=base.tangential, saturation=float(cfg.saturation))


def lambert_phase(alpha_rad: np.ndarray) -> np.ndarray:
    """Lambert-sphere phase function, 1 at full phase, 0 at new phase."""
    a = np.asarray(alpha_rad, float)
    return (np.sin(a) + (math.pi - a) * np.cos(a)) / math.pi


def apparent_directions(p_geom: np.ndarray, v_obs_c: np.ndarray, sun_dist_au: float) -> np.ndarray:
    """Apparent directions of stars (n, 3) for an observer moving at ``v_obs_c`` (units of c).

    Exact special-relativistic stellar aberration with ``erfa.ab`` (no gravitational deflection).
    """
    v = np.asarray(v_obs_c, float)
    bm1 = math.sqrt(1.0 - float(v @ v))
    return erfa.ab(np.asarray(p_geom, float), v, float(sun_dist_au), bm1)


@dataclass
class Geometry:
    """Vectorised geometry at a set of times (s after the epoch)."""

    t_s: np.ndarray
    r_c: np.ndarray
    v_c: np.ndarray
    dcm_rtn: np.ndarray
    u: np.ndarray
    rel_rtn: np.ndarray
    vel_rtn: np.ndarray
    rel_j2000: np.ndarray
    range_m: np.ndarray
    los: np.ndarray
    sun_dir: np.ndarray
    sun_dist_au: np.ndarray
    v_earth: np.ndarray
    shadow: np.ndarray


class World:
    """What all sequences of a scenario share: orbit, relative motion, camera, mount, sensor, stars.

    Args:
        scenario: the scenario.
        stars: a star table to use instead of loading Hipparcos (tests).
        fast_render: draw sources and read out the detector in Rust (``farnav._core``):
            statistically the same images as the Python reference, several times faster.
    """

    def __init__(self, scenario: Scenario, stars: StarTable | None = None, *,
                 fast_render: bool = False):
        self.sc = sc = scenario
        seq = sc.sequence
        self.seed = seq.seed
        self.epoch_j2000_s = spec.parse_utc(seq.epoch_utc)
        self.days = ([(d.name, d.start_offset_s, d.n_frames, d.cadence_s) for d in sc.campaign.days]
                     if sc.campaign.days else [(None, seq.start_offset_s, seq.n_frames,
                                                seq.cadence_s)])
        margin = sc.exposure.max_s + 10.0
        t_end = max(s + (n - 1) * c for _, s, n, c in self.days) + margin
        if sc.special.star_on_target:
            t_end = max(t_end, sc.special.search_window_s + seq.n_frames * seq.cadence_s + margin)
        # The whole planned trajectory, so that a shorter sequence sees the same relative orbit.
        events = [m.time_s for m in sc.relative.maneuvers] + [w.time_s for w in
                                                               sc.relative.waypoints]
        if events:
            t_end = max(t_end, max(events) + 2.0 * 86400.0 / 14.0)
        self.orbit = ChaserOrbit(sc.orbit, self.epoch_j2000_s, t_end)
        self.relative = RelativeMotion(sc.relative, self.orbit)
        # Both spacecraft propagated with J2; the chaser then flies its maneuvers.
        self.formation = None
        if uses_formation(sc.relative, sc.navigation):
            self.formation = Formation(self.orbit, self.relative, sc.navigation, self.seed)
            self.orbit = self.formation.chaser
        self.camera = build_camera(sc.camera)
        self.rot_mount_apriori = Rotation.from_matrix(DCM_CAM_FROM_BODY_APRIORI)
        axis = np.asarray(sc.camera.mount_error_axis, float)
        if np.linalg.norm(axis) == 0:
            axis = np.random.default_rng([self.seed, 7]).standard_normal(3)
        axis = axis / np.linalg.norm(axis)
        self.rot_mount_error = Rotation.from_rotvec(math.radians(sc.camera.mount_error_deg) * axis)
        self.rot_mount_true = self.rot_mount_error * self.rot_mount_apriori
        self.sensor = Sensor(sc.sensor, self.camera.width, self.camera.height,
                             self.camera.saturation, np.random.default_rng([self.seed, 101]),
                             fast=fast_render)
        if stars is None and sc.stars.enabled:
            mid = self.epoch_j2000_s + 0.5 * t_end
            stars = load_hipparcos(sc.stars.mag_limit, spec.julian_epoch_year(mid))
        self.stars = stars
        self.star_los = stars.los_j2000() if stars is not None else np.zeros((0, 3))
        self.conjunction: dict | None = None
        if sc.special.star_on_target:
            if sc.campaign.days:
                raise ConfigError("star_on_target works on single sequences, not campaigns",
                                  field="special.star_on_target")
            self.conjunction = self._find_conjunction()
            k_c = seq.n_frames // 2
            start = self.conjunction["t_s"] - k_c * seq.cadence_s
            self.days = [(None, start, seq.n_frames, seq.cadence_s)]
        # FOV half diagonal, for selecting stars near the boresight.
        corners = np.array([[-0.5, -0.5], [self.camera.width - 0.5, -0.5],
                            [-0.5, self.camera.height - 0.5],
                            [self.camera.width - 0.5, self.camera.height - 0.5]])
        dirs = self.camera.unproject(corners)
        fov = float(np.max(np.arccos(np.clip(dirs[:, 2], -1, 1)))) + math.radians(0.5)
        self.cos_fov = math.cos(fov)
        # The catalog rows within a wider cone, kept until the boresight leaves its centre by
        # _CONE_MARGIN (every star in the field is then still among them): a frame tests a few
        # hundred rows instead of the whole catalog.
        self._cos_cone_wide = math.cos(min(math.pi, fov + 2.0 * self._CONE_MARGIN))
        self._cone: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    _CONE_MARGIN = math.radians(5.0)

    def stars_near(self, bore_j2000: np.ndarray) -> np.ndarray:
        """Catalog rows within the field's half diagonal (+0.5 deg) of ``bore_j2000`` (unit,
        J2000), in catalog order."""
        c = self._cone
        if c is None or float(c[0] @ bore_j2000) < math.cos(self._CONE_MARGIN):
            wide = np.flatnonzero(self.star_los @ bore_j2000 > self._cos_cone_wide)
            c = self._cone = (np.array(bore_j2000, float), wide, self.star_los[wide])
        return c[1][c[2] @ bore_j2000 > self.cos_fov]

    def aberration_grid_cam(self) -> np.ndarray:
        """Directions (9, 3), camera frame, of a 3 x 3 grid of pixels spanning the image: where
        the aberration rotation of the truth is fitted (the same every frame, so kept)."""
        if getattr(self, "_aberration_grid", None) is None:
            cam = self.camera
            xs = np.linspace(0, cam.width - 1, 3)
            ys = np.linspace(0, cam.height - 1, 3)
            self._aberration_grid = cam.unproject(np.array([[x, y] for x in xs for y in ys]))
        return self._aberration_grid

    # ---------------------------------------------------------------------------------------
    def geometry(self, t_s: np.ndarray) -> Geometry:
        """Chaser, target, Sun and shadow at times ``t_s`` (s after the epoch)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        r_c, v_c = self.orbit.state(t)
        dcm = rtn_axes(r_c, v_c)
        u = argument_of_latitude(r_c, v_c)
        rel, vel = self._relative_rtn(t, u, r_c)
        rel_j = np.einsum("nji,nj->ni", dcm, rel)   # dcm rows are RTN axes in J2000
        rng = np.linalg.norm(rel_j, axis=1)
        se = sun_earth_state(self.epoch_j2000_s + t)
        shadow = in_earth_shadow(r_c + rel_j, se["sun_dir"])
        return Geometry(t, r_c, v_c, dcm, u, rel, vel, rel_j, rng, rel_j / rng[:, None],
                        se["sun_dir"], se["sun_dist_au"], se["v_earth_m_s"], shadow)

    def _relative_rtn(self, t: np.ndarray, u: np.ndarray,
                      r_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.formation is not None:
            return self.formation.rtn_state(t)
        return self.relative.rtn_state(t, u, np.linalg.norm(r_c, axis=1))

    def along_track_sign(self, t0: float) -> float:
        s = self.sc.attitude.along_track_sign
        if s != 0:
            return float(s)
        return 1.0 if self.geometry(np.array([t0])).rel_rtn[0, 1] >= 0 else -1.0

    def nominal_attitude(self, g: Geometry, sign: float, t_ref: float | None) -> Rotation:
        """Nominal ``body_from_j2000`` rotations at the geometry's times (no jitter).

        Inertial mode returns one rotation (the orbit-fixed attitude at ``t_ref``).
        """
        mode = self.sc.attitude.mode
        if mode == "inertial":
            g = self.geometry(np.array([t_ref]))
        if mode == "target_pointing":
            x = g.los
        else:
            x = sign * g.dcm_rtn[:, 1, :]
        nadir = -g.dcm_rtn[:, 0, :]
        z = nadir - np.sum(nadir * x, axis=1)[:, None] * x
        z /= np.linalg.norm(z, axis=1)[:, None]
        y = np.cross(z, x)
        rot = Rotation.from_matrix(np.stack([x, y, z], axis=1))
        off = np.radians(np.asarray(self.sc.attitude.offset_deg, float))
        if np.any(off):
            rot = Rotation.from_rotvec(off) * rot
        return rot

    # ---------------------------------------------------------------------------------------
    def _find_conjunction(self) -> dict:
        """Time when a catalog star lies on the target as seen from the chaser (apparent)."""
        sp = self.sc.special
        if self.stars is None:
            raise ConfigError("star_on_target needs stars", field="special.star_on_target")
        bright = np.flatnonzero(self.stars.mag <= sp.star_on_target_mag)
        tree = cKDTree(self.star_los[bright])
        step = 2.0
        t = np.arange(0.0, sp.search_window_s, step)
        g = self.geometry(t)
        dist, idx = tree.query(g.los, distance_upper_bound=math.radians(0.1))
        pix = math.atan(1.0 / max(self.camera.fx, self.camera.fy))
        best: dict | None = None
        cand = np.flatnonzero(np.isfinite(dist))
        for star in np.unique(idx[cand]):
            ks = cand[idx[cand] == star]
            k = int(ks[np.argmin(dist[ks])])
            s = int(bright[star])
            # The observer velocity hardly changes within a few seconds: aberrate once.
            p = self.apparent(self.star_los[s:s + 1], g, k)[0]
            lo, hi = max(0.0, t[k] - 2 * step), t[k] + 2 * step
            for _ in range(3):  # grid refinement: 4 s -> 20 ms -> 0.1 ms -> 0.5 us
                tt = np.linspace(lo, hi, 401)
                los = self._los(tt)
                sep = np.arctan2(np.linalg.norm(np.cross(los, p), axis=1), los @ p)
                j = int(np.argmin(sep))
                d = tt[1] - tt[0]
                lo, hi = max(0.0, tt[j] - d), tt[j] + d
            tc, sep_c = float(tt[j]), float(sep[j])
            gc = self.geometry(np.array([tc]))
            if sep_c > 0.25 * pix or gc.shadow[0]:
                continue
            if best is None or self.stars.mag[s] < best["mag"]:
                best = {"t_s": tc, "hip": int(self.stars.hip[s]), "mag": float(self.stars.mag[s]),
                        "sep_rad": sep_c, "row": s}
        if best is None:
            raise ConfigError("no catalog star passes through the target within "
                              f"{sp.search_window_s:.0f} s; raise special.star_on_target_mag or "
                              "special.search_window_s", field="special.star_on_target")
        return best

    def _los(self, t_s: np.ndarray) -> np.ndarray:
        """Geometric unit line of sight to the target, J2000 (no Sun: cheap)."""
        r_c, v_c = self.orbit.state(t_s)
        dcm = rtn_axes(r_c, v_c)
        u = argument_of_latitude(r_c, v_c)
        rel, _ = self._relative_rtn(t_s, u, r_c)
        rel_j = np.einsum("nji,nj->ni", dcm, rel)
        return rel_j / np.linalg.norm(rel_j, axis=1)[:, None]

    def apparent(self, p: np.ndarray, g: Geometry, k: int) -> np.ndarray:
        """Apparent directions of catalog directions ``p`` at geometry index ``k``."""
        st = self.sc.stars
        if not st.aberration:
            return p
        v = aberration_velocity(g.v_earth[k], g.v_c[k] if st.orbital_aberration else None)
        return apparent_directions(p, v, g.sun_dist_au[k])


class SequenceSimulator:
    """One sequence (one day of a campaign): plans every frame, then renders them one by one.

    Args:
        world: the shared world.
        day: index into ``world.days``.
    """

    def __init__(self, world: World, day: int = 0):
        self.w = world
        sc = world.sc
        self.sc = sc
        self.day = day
        self.name, start, n, cadence = world.days[day]
        self.n_frames = n
        self.t_s = start + cadence * np.arange(n)
        if self.t_s[0] < 0:
            raise ConfigError("the first frame lies before the epoch",
                              field="sequence.start_offset_s")
        self.t_j2000_s = world.epoch_j2000_s + self.t_s
        cam = world.camera
        g = world.geometry(self.t_s)
        self.geom = g
        att = sc.attitude
        t_ref = None
        if att.mode == "inertial":
            if world.conjunction is not None:
                t_ref = world.conjunction["t_s"]
            elif att.inertial_reference_s >= 0:
                t_ref = start + att.inertial_reference_s
            else:
                t_ref = start + 0.5 * cadence * (n - 1)
        self.t_ref = t_ref
        self.sign = world.along_track_sign(t_ref if t_ref is not None else float(self.t_s[0]))
        # Attitude: nominal, jitter (Gauss-Markov), telemetry noise.
        rng_j = np.random.default_rng([world.seed, day, 1])
        phi = math.exp(-cadence / att.jitter_tau_s) if att.jitter_tau_s > 0 else 0.0
        jit = np.empty((n, 3))
        jit[0] = rng_j.standard_normal(3)
        steps = rng_j.standard_normal((n, 3))
        for k in range(1, n):
            jit[k] = phi * jit[k - 1] + math.sqrt(1.0 - phi * phi) * steps[k]
        self.rot_jitter = Rotation.from_rotvec(jit * att.jitter_arcsec * ARCSEC)
        self.rot_body_nominal = self._nominal(g)
        self.rot_body_true = self.rot_jitter * self.rot_body_nominal
        rng_t = np.random.default_rng([world.seed, day, 2])
        tel = rng_t.standard_normal((n, 3)) * att.telemetry_noise_arcsec * ARCSEC
        if att.telemetry_outlier_frac > 0:
            # Its own stream, so that scenarios without outliers keep their draws.
            rng_o = np.random.default_rng([world.seed, day, 5])
            out = rng_o.random(n) < att.telemetry_outlier_frac
            tel[out] = rng_o.standard_normal((int(out.sum()), 3)) * (
                att.telemetry_outlier_arcsec * ARCSEC)
        self.rot_telemetry_noise = Rotation.from_rotvec(tel)
        self.rot_body_measured = self.rot_telemetry_noise * self.rot_body_true
        self.rot_cam = world.rot_mount_true * self.rot_body_true
        # Target geometry in the image.
        los_cam = self.rot_cam.apply(g.los)
        self.target_px = cam.project(los_cam)
        f_mean = 0.5 * (cam.fx + cam.fy)
        self.target_radius_px = sc.target.radius_m / g.range_m * f_mean
        sun_from_target = g.sun_dir * (g.sun_dist_au[:, None] * erfa.DAU) - (g.r_c + g.rel_j2000)
        sun_from_target /= np.linalg.norm(sun_from_target, axis=1)[:, None]
        cos_a = np.sum(sun_from_target * (-g.los), axis=1)
        self.phase_rad = np.arccos(np.clip(cos_a, -1.0, 1.0))
        phase_fn = lambert_phase(self.phase_rad)
        forced = np.zeros(n, bool)
        for a, b in sc.special.eclipse_windows_s:
            forced |= (self.t_s >= a) & (self.t_s <= b)
        self.eclipse = forced | (g.shadow & sc.special.earth_shadow)
        ratio = (sc.target.albedo * sc.target.radius_m**2 * phase_fn / g.range_m**2
                 / g.sun_dist_au**2)
        with np.errstate(divide="ignore"):
            self.target_mag = np.where(
                ratio > 0, SUN_MAG - 2.5 * np.log10(np.maximum(ratio, 1e-300)), np.inf)
        lit = sc.target.enabled & ~self.eclipse & (ratio > 0)
        in_field = (los_cam[:, 2] > 0) & cam.in_image(
            np.nan_to_num(self.target_px, nan=-1e9), sc.target.visible_margin_px)
        self.target_visible = lit & in_field
        self.target_lit = lit & (los_cam[:, 2] > 0)
        # A uniform disc of radius R has a second moment of R^2 / 4 per axis.
        self.target_sigma_px = np.sqrt(sc.sensor.psf_sigma_px**2
                                       + (0.5 * self.target_radius_px) ** 2)
        self.target_rate_dn_s = sc.stars.flux_mag0_dn_per_s * 10.0 ** (-0.4 * self.target_mag)
        self.exposure_s = self._exposures()
        self.sun_cam = self.rot_cam.apply(g.sun_dir)
        # Attitude at the exposure's start and end, for motion blur.
        if sc.sensor.motion_blur:
            half = 0.5 * self.exposure_s
            g0 = world.geometry(self.t_s - half)
            g1 = world.geometry(self.t_s + half)
            self.rot_cam0 = world.rot_mount_true * self.rot_jitter * self._nominal(g0)
            self.rot_cam1 = world.rot_mount_true * self.rot_jitter * self._nominal(g1)
            self.target_px0 = cam.project(self.rot_cam0.apply(g0.los))
            self.target_px1 = cam.project(self.rot_cam1.apply(g1.los))
        else:
            self.rot_cam0 = self.rot_cam1 = self.rot_cam
            self.target_px0 = self.target_px1 = self.target_px
        self.cam_quat = self.rot_cam.as_quat()
        self.cam_quat0 = self.rot_cam0.as_quat()
        self.cam_quat1 = self.rot_cam1.as_quat()
        # dcm_cam_from_j2000 per frame (mid, start and end of the exposure): a frame's geometry
        # is then matrix products, not a Rotation built and applied per frame.
        self._dcm = self.rot_cam.as_matrix()
        self._dcm0 = self.rot_cam0.as_matrix()
        self._dcm1 = self.rot_cam1.as_matrix()
        self._q_aberration: np.ndarray | None = None

    def _nominal(self, g: Geometry) -> Rotation:
        rot = self.w.nominal_attitude(g, self.sign, self.t_ref)
        if len(rot) == 1 and len(g.t_s) > 1:
            rot = Rotation.from_quat(np.repeat(rot.as_quat().reshape(1, 4), len(g.t_s), axis=0))
        return rot

    def _exposures(self) -> np.ndarray:
        ex = self.sc.exposure
        n = self.n_frames
        if not ex.auto:
            return np.full(n, ex.fixed_s)
        peak_rate = self.target_rate_dn_s * centred_peak_fraction(self.target_sigma_px)
        room = ex.target_peak_frac * (self.w.camera.saturation - self.sc.sensor.bias_dn)
        with np.errstate(divide="ignore"):
            auto = np.where(peak_rate > 0, room / np.maximum(peak_rate, 1e-300), ex.max_s)
        e = np.where(self.target_visible, auto, ex.max_s)
        return np.clip(e, ex.min_s, ex.max_s)

    # ---------------------------------------------------------------------------------------
    def frame_time_utc(self, k: int) -> str:
        return spec.format_utc(float(self.t_j2000_s[k]))

    def render(self, k: int) -> tuple[np.ndarray, dict]:
        """Frame ``k``: the 16-bit image and the per-frame truth values."""
        w, sc, cam, g = self.w, self.sc, self.w.camera, self.geom
        e = float(self.exposure_s[k])
        sensor = w.sensor
        signal = sensor.canvas()
        sig = sc.sensor.psf_sigma_px
        info: dict = {"n_stars_visible": 0, "star_near_target_hip": 0,
                      "intruder_x": float("nan"), "intruder_y": float("nan")}
        m0, m1, mc = self._dcm0[k], self._dcm1[k], self._dcm[k]
        noise = sensor.noise_sigma(e)
        # Stars.
        star_px = np.zeros((0, 2))
        star_rows = np.zeros(0, int)
        if w.stars is not None and len(w.stars):
            bore = mc[2]  # the camera's z axis in J2000
            near = w.stars_near(bore)
            p_app = w.apparent(w.star_los[near], g, k)
            # Start, end and middle of the exposure in one projection (one call, not three).
            pa, pb, pm = cam.project(np.matmul(p_app, np.stack([m0, m1, mc]).transpose(0, 2, 1)))
            ok = np.isfinite(pa).all(1) & np.isfinite(pb).all(1)
            ok &= cam.in_image(pm, -8.0)
            near, pa, pb, pm = near[ok], pa[ok], pb[ok], pm[ok]
            flux = (sc.stars.flux_mag0_dn_per_s * 10.0 ** (-0.4 * w.stars.mag[near]) * e
                    * sensor.vignetting_at(pm[:, 0], pm[:, 1]))
            peaks = sensor.draw(signal, pa[:, 0], pa[:, 1], pb[:, 0], pb[:, 1], flux, sig)
            inside = cam.in_image(pm)
            info["n_stars_visible"] = int(np.sum(inside & (peaks > 5.0 * noise)))
            star_px, star_rows = pm[inside], near[inside]
        # Target.
        if self.target_lit[k] and not np.isnan(self.target_px[k]).any():
            off = np.zeros(2)
            sp = self.sun_cam[k]
            lc = mc @ g.los[k]
            perp = sp - (sp @ lc) * lc
            if np.hypot(perp[0], perp[1]) > 1e-12 and sc.target.cob_offset_frac > 0:
                d = perp[:2] / np.hypot(perp[0], perp[1])
                off = (sc.target.cob_offset_frac * self.target_radius_px[k]
                       * math.sin(0.5 * self.phase_rad[k])) * d
            a = self.target_px0[k] + off
            b = self.target_px1[k] + off
            mid = self.target_px[k] + off
            flux = (self.target_rate_dn_s[k] * e
                    * float(sensor.vignetting_at(mid[0], mid[1])))
            if np.isfinite(a).all() and np.isfinite(b).all() and flux > 0:
                draw_target(sensor, signal, a, b, flux, float(self.target_sigma_px[k]), sc.target)
            if star_px.shape[0]:
                dd = np.hypot(*(star_px - self.target_px[k]).T)
                j = int(np.argmin(dd))
                if dd[j] < 3.0:
                    info["star_near_target_hip"] = int(w.stars.hip[star_rows[j]])
        # Intruders: uncatalogued point sources with their own image motion.
        for intr in sc.special.intruders:
            if not intr.start_frame <= k < intr.start_frame + intr.n_frames:
                continue
            dt = float(self.t_s[k] - self.t_s[min(intr.start_frame, self.n_frames - 1)])
            if intr.start_frame >= self.n_frames:
                continue
            x = intr.x0_px + intr.vx_px_per_s * dt
            y = intr.y0_px + intr.vy_px_per_s * dt
            hx, hy = 0.5 * e * intr.vx_px_per_s, 0.5 * e * intr.vy_px_per_s
            flux = sc.stars.flux_mag0_dn_per_s * 10.0 ** (-0.4 * intr.mag) * e
            sensor.draw(signal, np.array([x - hx]), np.array([y - hy]), np.array([x + hx]),
                        np.array([y + hy]), np.array([flux]), sig)
            if math.isnan(info["intruder_x"]) and cam.in_image(np.array([x, y])):
                info["intruder_x"], info["intruder_y"] = x, y
        rng = np.random.default_rng([w.seed, self.day, 3, k])
        img = sensor.read_out(signal, e, rng)
        if sc.roi.enabled:
            floor = sc.sensor.bias_dn + sensor.background_rate() * e
            img, _ = roi_extract(img, sc.roi, floor, noise)
        info["q_aberration_true"] = self._aberration_rotation(k)
        return img, info

    def _aberration_rotation(self, k: int) -> np.ndarray:
        """Best rotation (camera frame) from geometric to apparent directions over the field,
        (x, y, z, w); fitted for every frame at once on the first call."""
        if not self.sc.stars.aberration:
            return np.array([0.0, 0.0, 0.0, 1.0])
        if self._q_aberration is None:
            self._q_aberration = self._aberration_rotations()
        return self._q_aberration[k]

    def _aberration_rotations(self) -> np.ndarray:
        """``_aberration_rotation`` of every frame (n, 4): the same least-squares rotation as
        ``Rotation.align_vectors(apparent, geometric)`` per frame, solved for all frames with
        one batched SVD (Kabsch)."""
        g, st = self.geom, self.sc.stars
        d_cam = self.w.aberration_grid_cam()  # (m, 3)
        p = np.einsum("mi,nij->nmj", d_cam, self._dcm)  # J2000 directions of the grid
        v = aberration_velocity(g.v_earth, g.v_c if st.orbital_aberration else None)  # (n, 3)
        bm1 = np.sqrt(1.0 - np.sum(v * v, axis=1))
        app_j = erfa.ab(p, v[:, None, :], g.sun_dist_au[:, None], bm1[:, None])
        app = np.einsum("nij,nmj->nmi", self._dcm, app_j)
        # R minimising sum |app - R d|^2: B = sum app d^T = U S V^T, R = U diag(1, 1, det) V^T.
        b = np.einsum("nmi,mj->nij", app, d_cam)
        u, _, vt = np.linalg.svd(b)
        det = np.sign(np.linalg.det(u @ vt))
        u[:, :, 2] *= det[:, None]
        return Rotation.from_matrix(u @ vt).as_quat()

    # ---------------------------------------------------------------------------------------
    def telemetry_row(self, k: int, frame_rel: str) -> list[str]:
        q = self.rot_body_measured[k].as_quat()
        v = self.geom.v_c[k]
        f = spec.format_float
        return [frame_rel, self.frame_time_utc(k), *(f(float(x), 12) for x in q),
                *(f(float(x), 12) for x in v)]

    def truth_row(self, k: int, frame_rel: str, info: dict) -> list[str]:
        f = spec.format_float
        g = self.geom
        px = self.target_px[k]
        qm = self.w.rot_mount_true.as_quat()
        row = [frame_rel, self.frame_time_utc(k), "1" if self.target_visible[k] else "0",
               f(float(px[0])), f(float(px[1])), *(f(float(x), 12) for x in g.los[k]),
               *(f(float(x), 12) for x in self.cam_quat[k]), f(float(g.range_m[k]), 10)]
        row += [*(f(float(x), 12) for x in qm), *(f(float(x), 12) for x in g.r_c[k]),
                *(f(float(x), 12) for x in g.v_c[k]), *(f(float(x)) for x in g.rel_rtn[k]),
                *(f(float(x)) for x in g.vel_rtn[k]), f(float(self.exposure_s[k])),
                str(info["n_stars_visible"]), "1" if self.eclipse[k] else "0",
                f(float(self.target_radius_px[k])),
                *(f(float(x), 12) for x in info["q_aberration_true"]),
                f(float(self.target_mag[k])) if np.isfinite(self.target_mag[k]) else "",
                f(math.degrees(float(self.phase_rad[k]))), str(info["star_near_target_hip"]),
                f(info["intruder_x"]), f(info["intruder_y"])]
        return row

    def maneuver_rows(self) -> list[list[str]]:
        t0 = float(self.t_s[0])
        cadence = float(self.t_s[1] - self.t_s[0]) if self.n_frames > 1 else 1.0
        t1 = float(self.t_s[-1]) + cadence
        rows = []
        for imp in self.w.relative.impulses:
            if t0 <= imp.time_s < t1:
                rows.append([spec.format_utc(self.w.epoch_j2000_s + imp.time_s),
                             *(spec.format_float(x) for x in imp.dv_rtn_m_s)])
        return rows


def _write_csv(path: Path, header: tuple[str, ...], rows: list[list[str]]) -> None:
    import csv

    with spec.atomic_write(path) as fh:
        wr = csv.writer(fh, lineterminator="\n")
        wr.writerow(header)
        wr.writerows(rows)


def iter_frames(sim: SequenceSimulator) -> Iterator[tuple[int, np.ndarray, dict]]:
    """The frames of ``sim`` rendered one at a time in memory: ``(index, image, truth info)``.

    What :func:`write_sequence` writes, without files (campaigns track these directly); the
    telemetry and truth of frame ``k`` are ``sim.telemetry_row(k, ...)``, ``sim.truth_row``.
    """
    for k in range(sim.n_frames):
        img, info = sim.render(k)
        yield k, img, info


_FRAME_WRITERS = 2
"""Threads encoding a sequence's frames while the next ones render."""


def write_sequence(sim: SequenceSimulator, out_dir: Path, progress: bool = True) -> Path:
    """Render every frame of ``sim`` into the sequence directory ``out_dir``."""
    from tqdm import tqdm

    from ..outputs import remove_stale_outputs

    sc = sim.sc
    out_dir = Path(out_dir)
    remove_stale_outputs(out_dir)
    (out_dir / "frames").mkdir(parents=True, exist_ok=True)
    spec.write_camera_toml(out_dir / "camera.toml", sim.w.camera,
                           sim.w.rot_mount_apriori.as_quat())
    suffix = _FRAME_SUFFIX[sc.sequence.frame_format]
    tel_rows: list[list[str]] = []
    truth_rows: list[list[str]] = []
    label = sim.name or sc.sequence.name
    # Frames are encoded by threads while the next ones render (the encoders and the Rust
    # renderer release the GIL); at most a few wait, so memory stays bounded.
    with ThreadPoolExecutor(max_workers=_FRAME_WRITERS) as pool:
        waiting: deque = deque()
        for k in tqdm(range(sim.n_frames), desc=f"simulate {label}", unit="frame",
                      disable=not progress, leave=False):
            rel = f"frames/{k:06d}{suffix}"
            img, info = sim.render(k)
            waiting.append(pool.submit(write_frame, out_dir / rel, img))
            while len(waiting) > 2 * _FRAME_WRITERS:
                waiting.popleft().result()
            tel_rows.append(sim.telemetry_row(k, rel))
            truth_rows.append(sim.truth_row(k, rel, info))
        for f in waiting:
            f.result()
    _write_csv(out_dir / "telemetry.csv", spec.TELEMETRY_COLUMNS, tel_rows)
    _write_csv(out_dir / "truth.csv", spec.TRUTH_COLUMNS + TRUTH_EXTRA_COLUMNS, truth_rows)
    _write_csv(out_dir / "maneuvers.csv", MANEUVER_COLUMNS, sim.maneuver_rows())
    write_messages(sim, out_dir)  # attitude.aem, orbit.oem (simulate/messages.py)
    write_navigation_inputs(sim, out_dir, _write_csv)
    if sc.sequence.write_hotspots:
        s = sim.w.sensor
        rows = [[str(int(x)), str(int(y))] for x, y in zip(s.hot_x, s.hot_y, strict=True)]
        _write_csv(out_dir / "hotspots.csv", spec.HOTSPOT_COLUMNS, rows)
    save_scenario(sc, out_dir / "scenario.toml")
    return out_dir


def simulate(scenario: Scenario, out_dir: str | Path, progress: bool = True,
             fast_render: bool = False) -> list[Path]:
    """Render a scenario into sequence directories.

    A single-sequence scenario is written into ``out_dir`` itself; a campaign writes one
    sequence per day into ``out_dir/<day name>``. ``fast_render``: draw and read out the frames
    in Rust (``farnav._core``, what campaigns use: the same truth, statistically equal images)
    instead of the numpy reference.

    Returns:
        The sequence directories written, in order.
    """
    from ..outputs import check_writable_dir

    out = Path(out_dir)
    check_writable_dir(out, option="output directory")
    world = World(scenario, fast_render=fast_render)
    written = []
    for day, (name, _, _, _) in enumerate(world.days):
        sim = SequenceSimulator(world, day)
        target = out / name if name else out
        written.append(write_sequence(sim, target, progress=progress))
    return written
