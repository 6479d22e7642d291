"""Scenario description: a frozen, keyword-only dataclass tree loaded from and saved to TOML.

A scenario is the complete input of the simulator: with its seed it determines every byte of the
sequence it renders. Every field has a unit and a default; a TOML file only lists what differs
from the defaults. Unknown keys are an error naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..spec import read_toml

# --------------------------------------------------------------------------------------------
# The tree


@dataclass(frozen=True, kw_only=True)
class SequenceConfig:
    """What is rendered, when, and how it is stored.

    Attributes:
        name: label of the scenario (also the default sequence name). Default "scenario".
        description: one line for ``farnav presets``. Default "".
        seed: seed of every random draw (noise, jitter, hot pixels, ...). Default 0.
        n_frames: number of frames (per day for a campaign). Default 300.
        cadence_s: time between frames, s. Default 30 (ARGON-like).
        epoch_utc: epoch of the orbit and relative-orbit elements, ISO UTC.
            Default "2012-04-23T00:00:00.000Z" (start of ARGON).
        start_offset_s: mid-exposure time of the first frame after the epoch, s. Default 0.
            Replaced by the conjunction search when ``special.star_on_target`` is set.
        frame_format: "png" (16-bit), "tiff" (16-bit) or "fits". Default "png".
        write_hotspots: the user knows the hot pixels: write ``hotspots.csv``. Default false.
    """

    name: str = "scenario"
    description: str = ""
    seed: int = 0
    n_frames: int = 300
    cadence_s: float = 30.0
    epoch_utc: str = "2012-04-23T00:00:00.000Z"
    start_offset_s: float = 0.0
    frame_format: str = "png"
    write_hotspots: bool = False


@dataclass(frozen=True, kw_only=True)
class OrbitConfig:
    """Chaser orbit: osculating elements at the epoch, J2000 (EME2000) axes.

    Attributes:
        altitude_km: semi-major axis minus the equatorial radius, km. Default 750 (PRISMA).
        eccentricity: Default 0.001 (near circular).
        sun_synchronous: derive the inclination from the J2 sun-synchronous condition
            (about 98.4 deg at 750 km). Default true.
        inclination_deg: inclination when ``sun_synchronous`` is false, deg. Default 98.28.
        ltan_h: local time of the ascending node at the epoch, hours; sets the RAAN from the
            Sun's right ascension. Default 18 (dawn-dusk, like PRISMA: no eclipses in April).
        arg_perigee_deg: argument of perigee, deg. Default 90.
        arg_latitude_deg: argument of latitude at the epoch, deg. Default 0.
        j2: include the J2 zonal term; off gives a two-body orbit. Default true.
    """

    altitude_km: float = 750.0
    eccentricity: float = 0.001
    sun_synchronous: bool = True
    inclination_deg: float = 98.28
    ltan_h: float = 18.0
    arg_perigee_deg: float = 90.0
    arg_latitude_deg: float = 0.0
    j2: bool = True


@dataclass(frozen=True, kw_only=True)
class Maneuver:
    """An impulsive maneuver of the chaser (the target is passive).

    It changes the relative orbit by minus the chaser's velocity change; the chaser's absolute
    orbit is propagated without it (cm/s burns move it by metres, far below what the images see).

    Attributes:
        time_s: time after the epoch, s.
        dv_rtn_m_s: velocity change of the chaser in its RTN frame (R, T, N), m/s.
    """

    time_s: float = 0.0
    dv_rtn_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    """A guidance waypoint: from ``time_s`` on, maneuvers reshape the relative orbit.

    At ``time_s`` a tangential pair and a normal burn set the relative e/i vector magnitudes to
    ``de_m``/``di_m`` (phases kept) and the drift that brings the mean along-track separation to
    the next waypoint's ``dlambda_m`` at its time (no drift after the last waypoint).

    Attributes:
        time_s: time after the epoch, s.
        dlambda_m: mean along-track separation aimed at for this time, m.
        de_m: relative eccentricity vector magnitude times a, m.
        di_m: relative inclination vector magnitude times a, m.
    """

    time_s: float = 0.0
    dlambda_m: float = 0.0
    de_m: float = 0.0
    di_m: float = 0.0


@dataclass(frozen=True, kw_only=True)
class RelativeConfig:
    """Target motion relative to the chaser (target minus chaser) as D'Amico's relative elements.

    All ROE are given times the chaser's semi-major axis a, in metres, at the epoch.

    Attributes:
        model: "roe" (the elements below) or "hcw" (initial RTN state, converted to ROE).
            Default "roe".
        da_m: relative semi-major axis; gives an along-track drift of -1.5 n da, m. Default 0.
        dlambda_m: mean along-track separation (relative mean longitude), m; > 0 puts the target
            ahead of the chaser. Default 16000.
        de_m: relative eccentricity vector magnitude, m (radial amplitude). Default 250.
        de_phase_deg: its phase, deg. Default 90.
        di_m: relative inclination vector magnitude, m (cross-track amplitude). Default 300.
        di_phase_deg: its phase, deg. Default 90 (parallel e/i vectors: passive safety).
        r0_rtn_m: initial relative position for "hcw", RTN, m. Default (0, 16000, 0).
        v0_rtn_m_s: initial relative velocity for "hcw", RTN (rotating frame), m/s. Default 0.
        curvilinear: the ROE map to curvilinear RTN coordinates (along the orbit arc), then to
            Cartesian RTN; false uses the linear map as Cartesian. Default true.
        maneuvers: explicit impulsive maneuvers ([[relative.maneuvers]]). Default none.
        waypoints: guidance waypoints ([[relative.waypoints]]) planned into maneuvers.
            Default none.
    """

    model: str = "roe"
    da_m: float = 0.0
    dlambda_m: float = 16000.0
    de_m: float = 250.0
    de_phase_deg: float = 90.0
    di_m: float = 300.0
    di_phase_deg: float = 90.0
    r0_rtn_m: tuple[float, float, float] = (0.0, 16000.0, 0.0)
    v0_rtn_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    curvilinear: bool = True
    maneuvers: tuple[Maneuver, ...] = ()
    waypoints: tuple[Waypoint, ...] = ()


@dataclass(frozen=True, kw_only=True)
class AttitudeConfig:
    """Chaser attitude and the attitude telemetry.

    The body frame: in orbit-fixed mode body +x is along-track toward the target side, +z nadir
    (-R), +y completes the triad (-N for a target ahead). The camera boresight is body +x.

    Attributes:
        mode: "orbit_fixed", "target_pointing" (boresight on the geometric target direction)
            or "inertial" (fixed in J2000: the orbit-fixed attitude at a reference time).
            Default "orbit_fixed".
        offset_deg: constant rotation vector added to the nominal attitude, body axes, deg.
            Default (0, 0, 0).
        along_track_sign: +1 looks along +T, -1 along -T, 0 picks the target's side. Default 0.
        inertial_reference_s: reference time of the inertial attitude, s after the first frame;
            negative means the middle of the sequence. Replaced by the conjunction time when
            ``special.star_on_target`` is set. Default -1.
        jitter_arcsec: 1-sigma per axis of the true attitude jitter (Gauss-Markov), arcsec.
            Default 2.
        jitter_tau_s: correlation time of the jitter, s. Default 300.
        telemetry_noise_arcsec: 1-sigma per axis white noise on the reported
            q_body_from_j2000, arcsec. Default 3.
        telemetry_outlier_frac: share of the frames whose reported attitude has a larger
            error instead (white, per frame: a star tracker hand-over or a blinded tracker
            bridged by the gyros, a slipped image time tag), in [0, 1]. Default 0.
        telemetry_outlier_arcsec: 1-sigma per axis of those frames' error, arcsec. Default 300.
    """

    mode: str = "orbit_fixed"
    offset_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    along_track_sign: int = 0
    inertial_reference_s: float = -1.0
    jitter_arcsec: float = 2.0
    jitter_tau_s: float = 300.0
    telemetry_noise_arcsec: float = 3.0
    telemetry_outlier_frac: float = 0.0
    telemetry_outlier_arcsec: float = 300.0


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """The camera: the VBS far range camera (Tab. 1) resized, and its true mount.

    Attributes:
        width: image columns, px. Default 752.
        height: image rows, px. Default 580.
        scale_mode: how a size other than 752 x 580 is obtained. "pixel_scale" keeps the VBS
            pixel angle (same stars per pixel: the field of view grows) and scales the radial
            distortion so that the corners keep the VBS's relative distortion; "fov" keeps the
            horizontal field of view (the focal length grows with the width). Default
            "pixel_scale".
        saturation: full-scale pixel value. Default 4095 (12 bit).
        mount_error_deg: angle between the true mount and the a-priori q_cam_from_body written
            to camera.toml, deg. Default 0.05.
        mount_error_axis: axis of that error in the camera frame; (0, 0, 0) draws a random axis
            from the seed. Default (0, 0, 0).
    """

    width: int = 752
    height: int = 580
    scale_mode: str = "pixel_scale"
    saturation: float = 4095.0
    mount_error_deg: float = 0.05
    mount_error_axis: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class StarsConfig:
    """Catalog stars.

    Attributes:
        enabled: render stars. Default true.
        mag_limit: faintest Hipparcos Hp magnitude rendered. Default 8.5.
        aberration: render at the apparent directions (``erfa.ab``, annual). Default true.
        orbital_aberration: add the chaser's orbital velocity to the observer velocity.
            Default true.
        flux_mag0_dn_per_s: total signal of a magnitude-0 source, DN/s. Default 2e5 (a mag 6
            star peaks at about 20 sigma at 1 s; mag 3-4 is the limit at 10 ms).
    """

    enabled: bool = True
    mag_limit: float = 8.5
    aberration: bool = True
    orbital_aberration: bool = True
    flux_mag0_dn_per_s: float = 2.0e5


@dataclass(frozen=True, kw_only=True)
class TargetConfig:
    """The target body: a Lambert sphere.

    Attributes:
        enabled: render the target. Default true.
        radius_m: radius, m (its image grows from a point to several px at a few hundred m:
            0.4 px radius at 3 km, 4 px at 300 m). Default 0.5 (TANGO-sized).
        albedo: effective geometric albedo (dark MLI and the lit fraction facing the camera
            folded in). Default 0.005 (about mag 4.2 at 30 km and -0.8 at 3 km, 90 deg phase).
        cob_offset_frac: centre of brightness offset toward the lit side, as a fraction of the
            apparent radius, scaled by sin(phase / 2). Default 0.3.
        visible_margin_px: the target counts as in the field when its centre of mass projects
            at least this far inside the image, px. Default 2.
        overflow_frac: share of the target's signal above full well (``camera.saturation`` -
            ``sensor.bias_dn``) that spills into the surrounding pixels instead of being
            clipped (CCD blooming; the rest is taken by the anti-blooming drain), in [0, 1].
            Nothing spills while the exposure keeps the target below full scale; once the
            shutter reaches ``exposure.min_s`` and the target over-exposes, the spill grows with
            its brightness, so its image grows as the range shrinks. Only the target is treated:
            the stars stay below full well. Default 0 (the excess is clipped).
        overflow_sigma_px: Gaussian sigma of the spilled charge around the target's image,
            added in quadrature to the target's own width, px. Default 3.
    """

    enabled: bool = True
    radius_m: float = 0.5
    albedo: float = 0.005
    cob_offset_frac: float = 0.3
    visible_margin_px: float = 2.0
    overflow_frac: float = 0.0
    overflow_sigma_px: float = 3.0


@dataclass(frozen=True, kw_only=True)
class ExposureConfig:
    """Shutter control.

    Attributes:
        auto: keep the target's peak at ``target_peak_frac`` of full scale when it is visible,
            else use ``max_s``; false uses ``fixed_s``. Default true.
        fixed_s: exposure when ``auto`` is false, s. Default 0.5.
        min_s: shortest exposure, s. Default 0.01.
        max_s: longest exposure, s. Default 1.0.
        target_peak_frac: aimed target peak, fraction of full scale above the background.
            Default 0.7.
    """

    auto: bool = True
    fixed_s: float = 0.5
    min_s: float = 0.01
    max_s: float = 1.0
    target_peak_frac: float = 0.7


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    """Detector and optics.

    Attributes:
        psf_sigma_px: Gaussian PSF sigma, integrated over each pixel, px. Default 0.9.
        defocus_radius_px: radius of a defocus pillbox convolved with the PSF, px. Default 0.
        motion_blur: smear sources along their image motion during the exposure. Default true.
        gain_dn_per_e: DN per photo-electron (sets the shot noise). Default 1.
        read_noise_dn: read noise, DN rms. Default 2.
        bias_dn: constant offset, DN. Default 10.
        sky_dn_per_s: diffuse background signal (shot noise, vignetted), DN/s. Default 20.
        dark_dn_per_s: dark signal (shot noise), DN/s. Default 5.
        gradient_dn: amplitude of an uneven background ramp across the image, DN (0 is off).
            Default 0.
        gradient_angle_deg: direction of the ramp in the image, deg from +x toward +y.
            Default 30.
        glow_dn: extra background at one corner falling off over half the image diagonal
            (stray light), DN. Default 0.
        vignetting: fractional signal loss at the image corners (quadratic in radius).
            Default 0.
        n_hot_pixels: fixed hot pixels. Default 6.
        hot_pair_fraction: fraction of hot pixels that are 2-px pairs. Default 0.3.
        hot_min_dn: lowest exposure-independent level of a hot pixel, DN. Default 400.
        hot_max_dn: highest exposure-independent level of a hot pixel, DN. Default 3000.
        hot_rate_dn_per_s: exposure-dependent part of the hot pixel signal, DN/s. Default 300.
        cosmic_rays_per_frame: mean number of cosmic-ray hits per frame. Default 1.
        cosmic_ray_dn: mean deposit per hit pixel, DN. Default 1500.
        cosmic_ray_max_len_px: longest streak, px. Default 6.
    """

    psf_sigma_px: float = 0.9
    defocus_radius_px: float = 0.0
    motion_blur: bool = True
    gain_dn_per_e: float = 1.0
    read_noise_dn: float = 2.0
    bias_dn: float = 10.0
    sky_dn_per_s: float = 20.0
    dark_dn_per_s: float = 5.0
    gradient_dn: float = 0.0
    gradient_angle_deg: float = 30.0
    glow_dn: float = 0.0
    vignetting: float = 0.0
    n_hot_pixels: int = 6
    hot_pair_fraction: float = 0.3
    hot_min_dn: float = 400.0
    hot_max_dn: float = 3000.0
    hot_rate_dn_per_s: float = 300.0
    cosmic_rays_per_frame: float = 1.0
    cosmic_ray_dn: float = 1500.0
    cosmic_ray_max_len_px: float = 6.0


@dataclass(frozen=True, kw_only=True)
class RoiConfig:
    """On-board region-of-interest extraction (VBS): everything outside the windows is 0.

    Attributes:
        enabled: produce ROI frames. Default false.
        n_windows: windows around the brightest local maxima. Default 20.
        size_px: window width and nominal height, px. Default 24.
        max_rows: rows kept per window from its top; fewer than ``size_px`` truncates the
            bottom of large objects, as the VBS did. Default 24.
        threshold_sigma: a local maximum must exceed the background by this many noise sigma.
            Default 5.
        per_object: one window per object: a local maximum connected to an already windowed
            one through pixels above the threshold gets no window of its own, so a large
            object is cut by its one fixed-size window instead of being tiled by windows on
            its noise peaks. Default false (every separated local maximum may get a window).
        anchor: where a window's rows start: "peak" puts its top ``size_px // 2`` rows above
            the local maximum; "top" puts it ``top_margin_px`` rows above the object's first
            row above the threshold, as a camera that opens the window when its row-by-row
            readout first meets the object: an object fits whole if it is at most
            ``min(size_px, max_rows) - top_margin_px`` rows tall, a taller one loses its bottom
            rows. Default "peak".
        top_margin_px: rows kept above the object's first row with ``anchor = "top"``, px.
            Default 2.
    """

    enabled: bool = False
    n_windows: int = 20
    size_px: int = 24
    max_rows: int = 24
    threshold_sigma: float = 5.0
    per_object: bool = False
    anchor: str = "peak"
    top_margin_px: int = 2


@dataclass(frozen=True, kw_only=True)
class Intruder:
    """An uncatalogued object crossing the field (debris, another satellite).

    Attributes:
        start_frame: first frame index where it exists. Default 0.
        n_frames: frames it exists for. Default 30.
        x0_px: image column at the start frame's time, px. Default 100.
        y0_px: image row at the start frame's time, px. Default 100.
        vx_px_per_s: motion in the image, px/s. Default 0.3.
        vy_px_per_s: motion in the image, px/s. Default 0.2.
        mag: magnitude. Default 4.
    """

    start_frame: int = 0
    n_frames: int = 30
    x0_px: float = 100.0
    y0_px: float = 100.0
    vx_px_per_s: float = 0.3
    vy_px_per_s: float = 0.2
    mag: float = 4.0


@dataclass(frozen=True, kw_only=True)
class SpecialConfig:
    """Special conditions.

    Attributes:
        earth_shadow: the target is dark in the Earth's (cylindrical) shadow. Default true.
        eclipse_windows_s: extra forced eclipse windows [start, end], s after the epoch.
            Default none.
        star_on_target: search the target's path on the sky for a catalog star and start the
            sequence so that the star passes through the target at the middle frame.
            Default false.
        star_on_target_mag: faintest star accepted for that, mag. Default 5.5.
        search_window_s: time after the epoch searched for that conjunction, s. Default 86400.
        intruders: uncatalogued objects ([[special.intruders]]). Default none.
    """

    earth_shadow: bool = True
    eclipse_windows_s: tuple[tuple[float, float], ...] = ()
    star_on_target: bool = False
    star_on_target_mag: float = 5.5
    search_window_s: float = 86400.0
    intruders: tuple[Intruder, ...] = ()


@dataclass(frozen=True, kw_only=True)
class Day:
    """One day (one sequence directory) of a campaign.

    Attributes:
        name: sub-directory name. Default "day".
        start_offset_s: first frame time after the epoch, s. Default 0.
        n_frames: frames in this day. Default 300.
        cadence_s: time between frames, s. Default 30.
    """

    name: str = "day"
    start_offset_s: float = 0.0
    n_frames: int = 300
    cadence_s: float = 30.0


@dataclass(frozen=True, kw_only=True)
class CampaignConfig:
    """Several sequences over one continuous relative trajectory.

    Attributes:
        days: the sequences ([[campaign.days]]); none renders the single sequence of
            ``[sequence]`` into OUT itself. Default none.
    """

    days: tuple[Day, ...] = ()


@dataclass(frozen=True, kw_only=True)
class NavigationConfig:
    """Physics of the relative motion and the navigation inputs the simulator writes.

    Attributes:
        propagation: "numerical" propagates chaser and target each with J2 (``solve_ivp``,
            DOP853), the target started on the chaser's own orbit ``dlambda`` ahead plus the
            other ROE, the chaser's maneuvers executed with errors; "linear" keeps the
            piecewise-linear ROE model of ``[relative]`` (no maneuver errors). Default
            "numerical".
        gnss_cadence_s: time between two ``orbit.csv`` states, s. Default 10.
        gnss_sigma_r_m: 1-sigma per axis of the GNSS position noise, m. Default 3.
        gnss_sigma_v_mps: 1-sigma per axis of the GNSS velocity noise, m/s. Default 0.03.
        maneuver_error_frac: 1-sigma execution error of a maneuver's magnitude, fraction.
            Default 0.03.
        maneuver_error_deg: 1-sigma pointing error of a maneuver per axis, deg. Default 1.
        prior_range_error_frac: ``target_prior.toml`` is the true relative state at the first
            frame scaled by 1 +- this (sign from the seed); 0 writes no prior. Default 0.2.
    """

    propagation: str = "numerical"
    gnss_cadence_s: float = 10.0
    gnss_sigma_r_m: float = 3.0
    gnss_sigma_v_mps: float = 0.03
    maneuver_error_frac: float = 0.03
    maneuver_error_deg: float = 1.0
    prior_range_error_frac: float = 0.2


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A complete simulator input. See each table's class for its fields."""

    sequence: SequenceConfig = field(default_factory=SequenceConfig)
    orbit: OrbitConfig = field(default_factory=OrbitConfig)
    relative: RelativeConfig = field(default_factory=RelativeConfig)
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    stars: StarsConfig = field(default_factory=StarsConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    exposure: ExposureConfig = field(default_factory=ExposureConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    roi: RoiConfig = field(default_factory=RoiConfig)
    special: SpecialConfig = field(default_factory=SpecialConfig)
    campaign: CampaignConfig = field(default_factory=CampaignConfig)
    navigation: NavigationConfig = field(default_factory=NavigationConfig)


# --------------------------------------------------------------------------------------------
# TOML <-> dataclasses

_CHOICES = {
    ("sequence", "frame_format"): ("png", "tiff", "fits"),
    ("relative", "model"): ("roe", "hcw"),
    ("attitude", "mode"): ("orbit_fixed", "target_pointing", "inertial"),
    ("camera", "scale_mode"): ("pixel_scale", "fov"),
    ("roi", "anchor"): ("peak", "top"),
    ("navigation", "propagation"): ("numerical", "linear"),
}


def _convert(value: Any, tp: Any, path: Path | None, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError("expected a table", path=path, field=key)
        return _from_dict(tp, value, path, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError("expected an array", path=path, field=key)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], path, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"expected an array of {len(args)} values, got {len(value)}",
                              path=path, field=key)
        return tuple(_convert(v, a, path, f"{key}[{i}]") for i, (v, a) in
                     enumerate(zip(value, args, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", path=path, field=key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", path=path, field=key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", path=path, field=key)
        if not math.isfinite(value):
            raise ConfigError(f"expected a finite number, got {value!r}", path=path, field=key)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", path=path, field=key)
        return value
    raise TypeError(f"unsupported scenario field type {tp!r}")  # pragma: no cover


def _from_dict(cls: type, d: dict, path: Path | None, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in d.items():
        full = f"{prefix}.{key}" if prefix else key
        if key not in names:
            raise ConfigError(f"unknown key '{full}'", path=path, field=full)
        kwargs[key] = _convert(value, hints[key], path, full)
    return cls(**kwargs)


def _to_toml_value(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _to_toml_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_to_toml_value(v) for v in value]
    return value


def scenario_to_dict(scenario: Scenario) -> dict:
    """The scenario as a TOML-ready dict (every field written, defaults included)."""
    return _to_toml_value(scenario)


def scenario_from_dict(doc: dict, path: str | Path | None = None) -> Scenario:
    """Build and validate a scenario from a parsed TOML document."""
    p = None if path is None else Path(path)
    scenario = _from_dict(Scenario, doc, p)
    validate(scenario, p)
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario TOML file.

    Raises:
        ConfigError: the file is missing, is not TOML, has an unknown key, a value of the wrong
            type, or an invalid value; the message names the file and the key.
    """
    path = Path(path)
    doc = read_toml(path, "scenario file")
    return scenario_from_dict(doc, path)


def dumps_scenario(scenario: Scenario) -> str:
    """The scenario as TOML text."""
    import tomli_w

    return tomli_w.dumps(scenario_to_dict(scenario))


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    """Write the scenario as TOML, atomically."""
    from ..spec import atomic_write

    with atomic_write(path) as fh:
        fh.write(dumps_scenario(scenario))


def validate(sc: Scenario, path: Path | None = None) -> None:
    """Check values that the types alone do not catch.

    Raises:
        ConfigError: naming the file and the key.
    """
    def bad(key: str, msg: str) -> ConfigError:
        return ConfigError(msg, path=path, field=key)

    for (table, key), choices in _CHOICES.items():
        v = getattr(getattr(sc, table), key)
        if v not in choices:
            raise bad(f"{table}.{key}", f"'{v}' is not one of {', '.join(choices)}")
    s = sc.sequence
    if s.n_frames < 1:
        raise bad("sequence.n_frames", "must be at least 1")
    if s.cadence_s <= 0:
        raise bad("sequence.cadence_s", "must be positive")
    try:
        from ..spec import parse_utc

        parse_utc(s.epoch_utc)
    except ValueError as exc:
        raise bad("sequence.epoch_utc", str(exc)) from None
    if sc.orbit.altitude_km <= 100 or not 0 <= sc.orbit.eccentricity < 0.1:
        raise bad("orbit.altitude_km", "need altitude > 100 km and 0 <= eccentricity < 0.1")
    if sc.attitude.along_track_sign not in (-1, 0, 1):
        raise bad("attitude.along_track_sign", "must be -1, 0 or 1")
    c = sc.camera
    if c.width < 16 or c.height < 16:
        raise bad("camera.width", "the image must be at least 16 x 16")
    if c.saturation <= 0 or c.saturation > 65535:
        raise bad("camera.saturation", "must be in (0, 65535]")
    if not 0 <= c.mount_error_deg <= 10:
        raise bad("camera.mount_error_deg", "must be in [0, 10] deg")
    e = sc.exposure
    if not 0 < e.min_s <= e.max_s:
        raise bad("exposure.min_s", "need 0 < min_s <= max_s")
    if e.fixed_s <= 0:
        raise bad("exposure.fixed_s", "must be positive")
    if not 0 < e.target_peak_frac <= 1:
        raise bad("exposure.target_peak_frac", "must be in (0, 1]")
    se = sc.sensor
    if se.psf_sigma_px <= 0.05:
        raise bad("sensor.psf_sigma_px", "must be above 0.05 px")
    if se.gain_dn_per_e <= 0:
        raise bad("sensor.gain_dn_per_e", "must be positive")
    for key in ("read_noise_dn", "bias_dn", "sky_dn_per_s", "dark_dn_per_s", "defocus_radius_px",
                "cosmic_rays_per_frame", "cosmic_ray_dn", "hot_rate_dn_per_s", "glow_dn"):
        if getattr(se, key) < 0:
            raise bad(f"sensor.{key}", "must not be negative")
    if not 0 <= se.vignetting < 1:
        raise bad("sensor.vignetting", "must be in [0, 1)")
    if se.n_hot_pixels < 0 or not 0 <= se.hot_pair_fraction <= 1:
        raise bad("sensor.n_hot_pixels", "need n_hot_pixels >= 0, hot_pair_fraction in [0, 1]")
    if se.hot_max_dn < se.hot_min_dn:
        raise bad("sensor.hot_max_dn", "must not be below hot_min_dn")
    r = sc.roi
    if r.size_px < 3 or not 1 <= r.max_rows or r.n_windows < 1:
        raise bad("roi.size_px", "need size_px >= 3, max_rows >= 1, n_windows >= 1")
    if not 0 <= r.top_margin_px < min(r.size_px, r.max_rows):
        raise bad("roi.top_margin_px", "need 0 <= top_margin_px < min(size_px, max_rows)")
    if sc.target.radius_m <= 0 or sc.target.albedo < 0:
        raise bad("target.radius_m", "need radius_m > 0 and albedo >= 0")
    a = sc.attitude
    if not 0 <= a.telemetry_outlier_frac <= 1:
        raise bad("attitude.telemetry_outlier_frac", "must be in [0, 1]")
    if not 0 <= a.telemetry_outlier_arcsec <= 36000:
        raise bad("attitude.telemetry_outlier_arcsec", "must be in [0, 36000] arcsec")
    if not 0 <= sc.target.overflow_frac <= 1:
        raise bad("target.overflow_frac", "must be in [0, 1]")
    if not 0 < sc.target.overflow_sigma_px <= 50:
        raise bad("target.overflow_sigma_px", "must be in (0, 50] px")
    for i, (a, b) in enumerate(sc.special.eclipse_windows_s):
        if b < a:
            raise bad(f"special.eclipse_windows_s[{i}]", "end before start")
    times = [w.time_s for w in sc.relative.waypoints]
    if times != sorted(times):
        raise bad("relative.waypoints", "waypoints must be in time order")
    for i, d in enumerate(sc.campaign.days):
        if d.n_frames < 1 or d.cadence_s <= 0:
            raise bad(f"campaign.days[{i}]", "need n_frames >= 1 and cadence_s > 0")
    names = [d.name for d in sc.campaign.days]
    if len(set(names)) != len(names):
        raise bad("campaign.days", "day names must be unique")


def override(scenario: Scenario, seed: int | None = None, n_frames: int | None = None) -> Scenario:
    """A copy with another seed and/or frame count (per day for a campaign)."""
    seq = scenario.sequence
    camp = scenario.campaign
    if seed is not None:
        seq = dataclasses.replace(seq, seed=int(seed))
    if n_frames is not None:
        if int(n_frames) < 1:
            raise ConfigError("the number of frames must be at least 1", field="n_frames")
        seq = dataclasses.replace(seq, n_frames=int(n_frames))
        camp = dataclasses.replace(camp, days=tuple(dataclasses.replace(d, n_frames=int(n_frames))
                                                    for d in camp.days))
    return dataclasses.replace(scenario, sequence=seq, campaign=camp)


def replace(scenario: Scenario, **tables: dict) -> Scenario:
    """A copy with fields of some tables replaced: ``replace(sc, sensor={"read_noise_dn": 0})``."""
    out = {}
    for name, changes in tables.items():
        out[name] = dataclasses.replace(getattr(scenario, name), **changes)
    new = dataclasses.replace(scenario, **out)
    validate(new)
    return new


# --------------------------------------------------------------------------------------------
# Presets

PRESET_NAMES = (
    "far-30km", "far-16km", "far-8km", "far-3km", "target-pointing", "inertial",
    "eclipse-intruder", "roi-truncation", "mount-1deg", "demo", "argon-campaign",
)


def _preset_text(name: str) -> str:
    return resources.files("farnav.simulate").joinpath("presets", f"{name}.toml").read_text(
        encoding="utf-8")


ARGON_CLEAN_OPTICS = {
    "roi.enabled": RoiConfig().enabled,
    "target.overflow_frac": TargetConfig().overflow_frac,
    "target.albedo": TargetConfig().albedo,
    "exposure.min_s": ExposureConfig().min_s,
    "attitude.telemetry_noise_arcsec": AttitudeConfig().telemetry_noise_arcsec,
    "attitude.telemetry_outlier_frac": AttitudeConfig().telemetry_outlier_frac,
}
"""Campaign dispersions (fixed values) that set the argon-campaign preset's flight image effects
back to the simulator's defaults: no ROI product, no blooming target at a shutter floor, the
default attitude telemetry noise and no outliers. Its lines of sight are then unbiased, with
noise, as the navigation goals assume."""


def preset_scenario(name: str) -> Scenario:
    """The named preset (see :data:`PRESET_NAMES`).

    Raises:
        ConfigError: unknown preset name.
    """
    if name not in PRESET_NAMES:
        raise ConfigError(f"unknown preset '{name}' (known: {', '.join(PRESET_NAMES)})",
                          field="preset")
    doc = tomllib.loads(_preset_text(name))
    return scenario_from_dict(doc, Path(f"presets/{name}.toml"))


def describe_presets() -> dict[str, str]:
    """One line per preset: range, frames, cadence, special conditions."""
    return {name: preset_scenario(name).sequence.description for name in PRESET_NAMES}
