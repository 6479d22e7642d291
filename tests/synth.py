"""A small test-only renderer of spec sequences: Hipparcos stars, a moving target, hot pixels.

Independent of ``farnav.simulate`` on purpose, so that the tracker's tests do not share the
simulator's assumptions. Stars are drawn at their *apparent* directions (stellar aberration of
the observer velocity, Earth about the barycentre from ``erfa.epv00`` plus the orbital velocity,
applied with ``erfa.ab``); the target is a point source whose true pixel track is given, so the
truth is exact: its geometric line of sight is the true camera attitude applied to the
unprojected true pixel. The PSF is a Gaussian integrated over each pixel (``scipy.special.erf``),
noise is Poisson (gain 1 ADU per electron) plus Gaussian read noise.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import erfa
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import erf

from farnav.camera import Camera
from farnav.catalog import load_hipparcos
from farnav.frames import write_frame
from farnav.spec import (TELEMETRY_COLUMNS, TRUTH_COLUMNS, format_utc, julian_epoch_year,
                         parse_utc, write_camera_toml)

C_MPS = 299_792_458.0
AU_M = 149_597_870_700.0

FORMATS = {"png16": ".png", "png8": ".png", "tiff": ".tif", "fits": ".fits"}


@dataclass(frozen=True, kw_only=True)
class SynthSpec:
    """Everything that defines a synthetic sequence; the sequence is a pure function of it.

    Attributes:
        n_frames: frames.
        dt_s: time between frames, seconds.
        t0_utc: time of the first frame.
        camera: camera model written to camera.toml (its saturation is the full-scale value).
        boresight_radec_deg: initial boresight, degrees.
        roll_deg: rotation of the camera about its boresight, degrees.
        rate_cam_deg_s: camera angular rate about its own x, y, z axes, degrees per second
            (a rate about y moves stars along +x in the image).
        mount_error_deg: true mount as a rotation vector, degrees; camera.toml claims identity.
        attitude_noise_arcsec: 1-sigma noise of the telemetry attitude per axis, arcsec.
        v_orbital_mps: chaser velocity in J2000, m/s, written to telemetry; None leaves it empty
            (then only annual aberration is applied, as the spec says).
        target_start_px: true target pixel at frame 0.
        target_rate_px_s: true target pixel velocity, pixels per second.
        target_mag: target brightness on the star magnitude scale.
        star_mag_limit: faintest catalog star rendered.
        zero_point_adu: total ADU of a magnitude-0 point source.
        psf_sigma_px: Gaussian PSF sigma, pixels.
        background_adu: mean sky plus dark level, ADU.
        read_noise_adu: read noise, ADU.
        hot_pixels: (x, y, excess ADU) of hot pixels.
        listed_hot_pixels: indices of hot_pixels written to hotspots.csv.
        fmt: frame format, one of FORMATS (fits is written as float32).
        seed: random seed.
    """

    n_frames: int = 40
    dt_s: float = 2.0
    t0_utc: str = "2012-04-25T12:18:54.000Z"
    camera: Camera = field(default_factory=Camera.vbs)
    boresight_radec_deg: tuple[float, float] = (60.0, 20.0)
    roll_deg: float = 15.0
    rate_cam_deg_s: tuple[float, float, float] = (0.004, 0.010, 0.0)
    mount_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude_noise_arcsec: float = 2.0
    v_orbital_mps: tuple[float, float, float] | None = (-4200.0, 5100.0, 3300.0)
    target_start_px: tuple[float, float] = (300.0, 260.0)
    target_rate_px_s: tuple[float, float] = (1.3, 0.6)
    target_mag: float = 5.0
    star_mag_limit: float = 8.0
    zero_point_adu: float = 1.2e6
    psf_sigma_px: float = 0.9
    background_adu: float = 100.0
    read_noise_adu: float = 5.0
    hot_pixels: tuple[tuple[float, float, float], ...] = (
        (120.0, 80.0, 1500.0), (600.0, 400.0, 900.0), (450.0, 150.0, 2500.0))
    listed_hot_pixels: tuple[int, ...] = (0,)
    fmt: str = "png16"
    seed: int = 1


def _boresight_attitude(ra_deg: float, dec_deg: float, roll_deg: float) -> Rotation:
    """R_cam_from_j2000 with +z on (ra, dec) and x, y rolled by ``roll_deg``."""
    ra, dec = math.radians(ra_deg), math.radians(dec_deg)
    z = np.array([math.cos(dec) * math.cos(ra), math.cos(dec) * math.sin(ra), math.sin(dec)])
    east = np.array([-math.sin(ra), math.cos(ra), 0.0])
    north = np.cross(z, east)
    dcm_j2000_from_cam = np.column_stack([east, north, z])
    r = Rotation.from_matrix(dcm_j2000_from_cam).inv()
    return Rotation.from_rotvec([0.0, 0.0, math.radians(roll_deg)]) * r


def _earth_velocity_mps(t_j2000_s: float) -> tuple[np.ndarray, float]:
    """Barycentric Earth velocity (m/s, J2000) and Sun distance (AU) at TT seconds since J2000."""
    pvh, pvb = erfa.epv00(2451545.0, t_j2000_s / 86400.0)
    v = np.asarray(pvb[1] if pvb.dtype.names is None else pvb["v"], dtype=float).reshape(3)
    p_sun = np.asarray(pvh[0] if pvh.dtype.names is None else pvh["p"], dtype=float).reshape(3)
    return v * AU_M / 86400.0, float(np.linalg.norm(p_sun))


def apparent_directions(u_j2000: np.ndarray, v_obs_mps: np.ndarray, sun_au: float) -> np.ndarray:
    """Stellar aberration of unit directions (n, 3) for an observer moving at ``v_obs_mps``."""
    v = np.asarray(v_obs_mps, dtype=float) / C_MPS
    bm1 = math.sqrt(1.0 - float(v @ v))
    return erfa.ab(u_j2000, v, sun_au, bm1)


def _axis_fraction(lo: np.ndarray, centre: float, sigma: float) -> np.ndarray:
    s = math.sqrt(2.0) * sigma
    return 0.5 * (erf((lo + 1.0 - centre) / s) - erf((lo - centre) / s))


def add_point_source(img: np.ndarray, x: float, y: float, flux: float, sigma: float) -> None:
    """Add a pixel-integrated Gaussian of total ``flux`` centred at pixel (x, y), in place."""
    peak = flux / (2.0 * math.pi * sigma * sigma)
    half = int(math.ceil(sigma * math.sqrt(2.0 * math.log(max(peak / 0.05, 1.5))))) + 1
    half = min(half, 25)
    x0, x1 = max(int(round(x)) - half, 0), min(int(round(x)) + half + 1, img.shape[1])
    y0, y1 = max(int(round(y)) - half, 0), min(int(round(y)) + half + 1, img.shape[0])
    if x0 >= x1 or y0 >= y1:
        return
    # Pixel j covers [j - 0.5, j + 0.5] (pixel centres at integers).
    fx = _axis_fraction(np.arange(x0, x1) - 0.5, x, sigma)
    fy = _axis_fraction(np.arange(y0, y1) - 0.5, y, sigma)
    img[y0:y1, x0:x1] += flux * np.outer(fy, fx)


def _write_csv(path: Path, header: tuple[str, ...] | list[str], rows: list[list]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def _g(v: float) -> str:
    return f"{v:.15g}"


@dataclass(frozen=True)
class SynthTruth:
    """What was rendered, for test assertions.

    Attributes:
        target_px: true target pixels (n, 2).
        los_j2000: true geometric target LOS (n, 3).
        q_cam_from_j2000: true camera attitudes (n, 4).
        n_stars: rendered stars inside the image per frame.
    """

    target_px: np.ndarray
    los_j2000: np.ndarray
    q_cam_from_j2000: np.ndarray
    n_stars: np.ndarray


def render_sequence(out: Path, spec: SynthSpec = SynthSpec()) -> SynthTruth:
    """Write a spec sequence directory ``out`` (camera.toml, telemetry.csv, frames/, truth.csv,
    hotspots.csv when any hot pixel is listed) and return the truth."""
    out = Path(out)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    cam = spec.camera
    rng = np.random.default_rng(spec.seed)
    t0 = parse_utc(spec.t0_utc)
    stars = load_hipparcos(mag_limit=spec.star_mag_limit, epoch_jyear=julian_epoch_year(t0))
    u_stars = stars.los_j2000()
    flux = spec.zero_point_adu * 10.0 ** (-0.4 * stars.mag)
    target_flux = spec.zero_point_adu * 10.0 ** (-0.4 * spec.target_mag)
    r0 = _boresight_attitude(*spec.boresight_radec_deg, spec.roll_deg)
    rate = np.radians(spec.rate_cam_deg_s)
    mount = Rotation.from_rotvec(np.radians(spec.mount_error_deg))   # true cam_from_body
    write_camera_toml(out / "camera.toml", cam, [0.0, 0.0, 0.0, 1.0])
    if spec.listed_hot_pixels:
        _write_csv(out / "hotspots.csv", ("x", "y"),
                   [[_g(spec.hot_pixels[i][0]), _g(spec.hot_pixels[i][1])]
                    for i in spec.listed_hot_pixels])
    suffix = FORMATS[spec.fmt]
    tel_rows, truth_rows = [], []
    tpx, tlos, tq, nst = [], [], [], []
    for k in range(spec.n_frames):
        dt = k * spec.dt_s
        t = t0 + dt
        r_cam = Rotation.from_rotvec(rate * dt) * r0             # true cam_from_j2000
        r_body = mount.inv() * r_cam                              # true body_from_j2000
        noise = rng.normal(0.0, math.radians(spec.attitude_noise_arcsec / 3600.0), 3)
        q_body_tel = (Rotation.from_rotvec(noise) * r_body).as_quat()
        v_earth, sun_au = _earth_velocity_mps(t)
        v_obs = v_earth + (np.zeros(3) if spec.v_orbital_mps is None
                           else np.asarray(spec.v_orbital_mps))
        d_cam = r_cam.apply(apparent_directions(u_stars, v_obs, sun_au))
        front = d_cam[:, 2] > 0.5
        px = cam.project(d_cam[front])
        inside = cam.in_image(px, margin_px=-6.0)
        img = np.full((cam.height, cam.width), spec.background_adu, dtype=np.float64)
        for (x, y), f in zip(px[inside], flux[front][inside]):
            add_point_source(img, float(x), float(y), float(f), spec.psf_sigma_px)
        target = np.asarray(spec.target_start_px) + np.asarray(spec.target_rate_px_s) * dt
        visible = bool(cam.in_image(target))
        add_point_source(img, float(target[0]), float(target[1]), target_flux,
                         spec.psf_sigma_px)
        for hx, hy, excess in spec.hot_pixels:
            img[int(hy), int(hx)] += excess
        img = rng.poisson(img).astype(np.float64) + rng.normal(0.0, spec.read_noise_adu,
                                                                 img.shape)
        img = np.clip(np.rint(img), 0, cam.saturation)
        if spec.fmt == "png8":
            frame = img.astype(np.uint8)
        elif spec.fmt == "fits":
            frame = img.astype(np.float32)
        else:
            frame = img.astype(np.uint16)
        name = f"frames/{k:06d}{suffix}"
        write_frame(out / name, frame)
        los = r_cam.inv().apply(cam.unproject(target))
        q_cam = r_cam.as_quat()
        time_utc = format_utc(t)
        v_txt = ([""] * 3 if spec.v_orbital_mps is None
                 else [_g(v) for v in spec.v_orbital_mps])
        tel_rows.append([name, time_utc, *map(_g, q_body_tel), *v_txt])
        truth_rows.append([name, time_utc, int(visible), _g(target[0]), _g(target[1]),
                           *map(_g, los), *map(_g, q_cam), _g(16000.0 - 5.0 * dt),
                           *map(_g, mount.as_quat())])
        tpx.append(target)
        tlos.append(los)
        tq.append(q_cam)
        nst.append(int(cam.in_image(px).sum()))
    _write_csv(out / "telemetry.csv", TELEMETRY_COLUMNS, tel_rows)
    _write_csv(out / "truth.csv", TRUTH_COLUMNS + ("q_cam_from_body_x", "q_cam_from_body_y",
                                                   "q_cam_from_body_z", "q_cam_from_body_w"),
               truth_rows)
    return SynthTruth(target_px=np.array(tpx), los_j2000=np.array(tlos),
                      q_cam_from_j2000=np.array(tq), n_stars=np.array(nst))


def small_camera(width: int = 320, height: int = 240, saturation: float = 4095.0) -> Camera:
    """A VBS-like camera cut to ``width x height`` pixels around its centre (same pixel scale)."""
    return Camera(width=width, height=height, principal_point=(width / 2 - 0.5, height / 2 - 0.5),
                  focal_length_mm=20.187, pixel_size_um=(8.6, 8.3), radial=(0.0, 0.0, 0.0),
                  tangential=(0.0, 0.0), saturation=saturation)


def small_spec(**changes) -> SynthSpec:
    """A fast 8-frame sequence on a 320 x 240 camera; ``changes`` override fields."""
    base = SynthSpec(n_frames=8, camera=small_camera(), target_start_px=(100.0, 100.0),
                     hot_pixels=((40.0, 30.0, 1500.0), (250.0, 200.0, 1200.0)),
                     listed_hot_pixels=(0,))
    return replace(base, **changes)


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and rows of a CSV file."""
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def edit_csv(path: Path, row: int, column: str, value: str) -> None:
    """Set ``column`` of 1-based data ``row`` of a CSV file to ``value``."""
    header, rows = read_rows(path)
    rows[row - 1][column] = value
    _write_csv(path, header, [[r[c] for c in header] for r in rows])
