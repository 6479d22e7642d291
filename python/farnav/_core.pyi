"""Rust core of farnav (PyO3 extension). Users import ``farnav``; the front wraps these.

Conventions: quaternions are ``(x, y, z, w)``, scalar last, named ``q_B_from_A`` with scipy's
meaning (``Rotation.from_quat(q_B_from_A).apply(r_A) == r_B``). Pixels are ``(x, y)`` = (column,
row), zero-based, pixel centres at integers. The camera frame has +z on the boresight, +x along
columns, +y along rows. Time ``t_j2000_s`` is TT seconds since J2000.0.

Images are borrowed, never copied: a 2-D ``uint8``/``uint16``/``float32`` array in native byte
order, C-contiguous or a row window of a C-contiguous array (unit stride along rows). The GIL is
released while the core processes an image. Every error is a ``farnav.FarnavError``:
``ConfigError`` for config, camera and catalog values, ``FrameError`` for images, ``InputError``
for other arguments and per-frame inputs, ``CoreError`` (``CapacityError``) from the core.
"""

from typing import Literal

import numpy as np
import numpy.typing as npt

__version__: str

_ArrayLike = npt.ArrayLike
_FloatArray = npt.NDArray[np.float64]
_Image = npt.NDArray[np.uint8] | npt.NDArray[np.uint16] | npt.NDArray[np.float32]

class CameraModel:
    """Camera model h of the sequence format: pinhole with pixel-unit distortion.

    Args:
        width: image columns, pixels (> 0).
        height: image rows, pixels (> 0).
        principal_point: (cx, cy), pixels.
        focal_length_mm: effective focal length, mm.
        pixel_size_um: pixel pitch (x, y), micrometres; fx = focal_length_mm / (pitch_x * 1e-3).
        radial: (k1, k2, k3) on r^2, r^4, r^6, with r the ideal offset in pixels; None for 0.
        tangential: (p1, p2), offsets in pixels; None for 0.
        saturation: pixel value of full scale; intensity is value / saturation clipped to [0, 1].

    Raises:
        ConfigError: a parameter is not finite or out of range (``field`` names it).
    """

    def __init__(self, width: int, height: int, principal_point: _ArrayLike,
                 focal_length_mm: float, pixel_size_um: _ArrayLike,
                 radial: _ArrayLike | None = None, tangential: _ArrayLike | None = None,
                 saturation: float = 4095.0) -> None: ...
    @staticmethod
    def vbs() -> CameraModel:
        """The VBS far range camera of the paper's Tab. 1 (752 x 580, 20.187 mm, 12-bit)."""
    @property
    def width(self) -> int:
        """Image columns, pixels."""
    @property
    def height(self) -> int:
        """Image rows, pixels."""
    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy), pixels."""
    @property
    def fx(self) -> float:
        """Focal length along x, pixels."""
    @property
    def fy(self) -> float:
        """Focal length along y, pixels."""
    @property
    def radial(self) -> tuple[float, float, float]:
        """(k1, k2, k3), pixel units."""
    @property
    def tangential(self) -> tuple[float, float]:
        """(p1, p2), pixel units."""
    @property
    def saturation(self) -> float:
        """Pixel value of full scale."""
    def project(self, dirs_cam: _ArrayLike) -> _FloatArray:
        """Distorted pixels of camera-frame directions.

        Args:
            dirs_cam: (n, 3) or (3,) directions in the camera frame (need not be unit).

        Returns:
            (n, 2) or (2,) pixels (x, y); NaN rows where z <= 0.
        """
    def unproject(self, pixels: _ArrayLike) -> _FloatArray:
        """Unit camera-frame directions of distorted pixels (iterative inverse, < 1e-3 px).

        Args:
            pixels: (n, 2) or (2,) pixels (x, y).

        Returns:
            (n, 3) or (3,) unit directions in the camera frame.
        """
    def in_image(self, pixels: _ArrayLike, margin_px: float = 0.0) -> npt.NDArray[np.bool_] | bool:
        """True where a pixel lies on the image at least ``margin_px`` inside its outer edges
        (edges at -0.5 and size - 0.5)."""
    def half_diagonal_fov_rad(self) -> float:
        """Half-angle of a cone around the boresight that contains the whole image, radians."""

class StarCatalog:
    """Star catalog of unit J2000 directions (eq. 3) with a sky index.

    Args:
        ra_rad: (n,) right ascension at the sequence epoch, radians.
        dec_rad: (n,) declination, radians.
        mag: (n,) magnitudes (Hp).
        hip: (n,) catalog ids (HIP numbers), integers in [0, 2**32).

    Raises:
        ConfigError: lengths differ, a value is not finite or out of range, or no stars.
    """

    def __init__(self, ra_rad: _ArrayLike, dec_rad: _ArrayLike, mag: _ArrayLike,
                 hip: _ArrayLike) -> None: ...
    def __len__(self) -> int: ...

class FrameResult:
    """Everything the pipeline reports about one frame (read-only)."""

    @property
    def status(self) -> Literal["target", "no_target", "empty"]:
        """Frame status: a target was reported, none was, or there were no clusters at all."""
    @property
    def target_found(self) -> bool:
        """A target was reported."""
    @property
    def target_x(self) -> float:
        """Target centre x, distorted pixels (NaN without a target)."""
    @property
    def target_y(self) -> float:
        """Target centre y, distorted pixels (NaN without a target)."""
    @property
    def los_j2000(self) -> _FloatArray | None:
        """(3,) unit line of sight of the target in J2000 (eq. 17), or None."""
    @property
    def target_confidence(self) -> float:
        """Target confidence in [0, 1] (NaN without a target)."""
    @property
    def target_flags(self) -> int:
        """Target flag bits: 1 truncated, 2 saturated, 4 image border, 8 merged with a star,
        16 coasted (0 without a target)."""
    @property
    def target_cluster(self) -> int | None:
        """Index of the target in ``clusters``, or None (no target, or coasted)."""
    @property
    def q_cam_from_j2000(self) -> _FloatArray:
        """(4,) camera attitude used for this frame, aberration corrected."""
    @property
    def q_cam_from_body(self) -> _FloatArray:
        """(4,) camera mount estimate used for this frame."""
    @property
    def q_aberration(self) -> _FloatArray:
        """(4,) aberration correction quaternion of eq. 24 (identity when off)."""
    @property
    def attitude_updated(self) -> bool:
        """The q-method ran and the mount filter was updated on this frame."""
    @property
    def n_clusters(self) -> int:
        """Clusters detected."""
    @property
    def n_stars(self) -> int:
        """Clusters identified as catalog stars."""
    @property
    def n_hotspots(self) -> int:
        """Clusters marked as hot spots."""
    @property
    def background(self) -> float:
        """Background level B, intensity [0, 1]."""
    @property
    def noise(self) -> float:
        """Background noise sigma, intensity."""
    @property
    def i1(self) -> float:
        """Low hysteresis threshold used, intensity."""
    @property
    def i2(self) -> float:
        """High hysteresis threshold used, intensity."""
    @property
    def cluster_overflow(self) -> bool:
        """More clusters than capacity were found; the faintest were dropped."""
    @property
    def clusters(self) -> dict[str, npt.NDArray]:
        """Per-cluster table, a fresh copy: 1-D arrays ``x``, ``y`` (pixels), ``weighted_size``
        (eq. 2), ``n_pixels``, ``peak`` (intensity), ``flags`` (1 image border, 2 zero border,
        4 saturated, 8 partial), ``class`` (uint8: 0 unknown, 1 star, 2 target, 3 hotspot),
        ``hip`` (0 when not a star), ``track_id`` (0 when not linked)."""
    @property
    def stats(self) -> dict[str, dict]:
        """Stage statistics: ``detect`` (as returned by :func:`detect`), ``starid``
        (n_predicted, n_matched, consensus_used, offset_px, overflow), ``track`` (n_linked,
        n_hot, overflow, hot_overflow)."""

class FrameProcessor:
    """The far range pipeline of the paper's Fig. 1, one frame at a time, with its state.

    Buffers are sized here; ``process_frame`` does not allocate in the core. One processor
    serves one sequence: a call made while another thread's call on the same processor is
    running raises ``RuntimeError`` (already borrowed) instead of waiting.

    Args:
        config: nested dict like :func:`default_config` (or None for the robust defaults);
            missing keys take the defaults of ``config["mode"]`` (default "robust").
        camera: the camera model.
        catalog: the star catalog (copied into the processor).
        q_cam_from_body_prior: (4,) a-priori camera mount.
        capacities: dict with any of ``max_clusters``, ``max_runs``, ``max_stars``,
            ``max_hot`` (see :func:`default_capacities`), or None.

    Raises:
        ConfigError: an unknown key, a value of the wrong type or out of range (named by its
            full key path, e.g. ``track.dp_max_px``).
        InputError: the prior quaternion is not finite or its norm is outside (0.5, 1.5).
    """

    def __init__(self, config: dict | None, camera: CameraModel, catalog: StarCatalog,
                 q_cam_from_body_prior: _ArrayLike, capacities: dict | None = None) -> None: ...
    def set_hotspots(self, xy_px: _ArrayLike) -> None:
        """Seed the hot-pixel map with known hot pixels, (n, 2) pixels (x, y)."""
    def process_frame(self, image: _Image, t_j2000_s: float, q_body_from_j2000: _ArrayLike,
                      v_j2000_mps: _ArrayLike | None = None) -> FrameResult:
        """Process one frame (GIL released).

        Args:
            image: 2-D frame of the camera's size, borrowed without copy.
            t_j2000_s: exposure mid-time, TT seconds since J2000.0, strictly increasing.
            q_body_from_j2000: (4,) spacecraft attitude.
            v_j2000_mps: (3,) spacecraft orbital velocity in J2000, m/s, if known.

        Raises:
            FrameError: wrong dtype, shape, layout or size (the message says how to fix it).
            InputError: a non-finite or non-increasing time, or a bad quaternion or velocity.
        """
    def reset(self) -> None:
        """Forget the history (tracks, target, mount back to the prior); keeps hot pixels."""
    @property
    def q_cam_from_body(self) -> _FloatArray:
        """(4,) current mount estimate."""
    @property
    def config(self) -> dict:
        """The complete configuration in use, as a nested dict."""

class SparseMountFilter:
    """The cold start's sparse-star mount filter (``farnav_core::sparse_mount``): the mount from
    one to three identified stars a frame (information form, drift, gate), the core's own mount
    step when its fit had ``core_trust_stars`` stars, dark-frame votes for a mount shift, and the
    reported camera attitude ``M * q_tel``, line of sight and mount sigma. Allocation-free per
    frame; :class:`farnav.lost_in_space.ReferenceMountFilter` is its plain reference.

    Args:
        config: dict of any of the ``[cold_start]`` keys the filter uses
            (``farnav.config.ColdStartConfig.filter_dict``), or None for the defaults.
        camera: the camera model.
        hip: (n,) Hipparcos numbers of the catalog stars.
        los_j2000: (n, 3) their unit J2000 directions.
        mag: (n,) their magnitudes.
        q_cam_from_body_prior: (4,) the a-priori mount.
        max_clusters: clusters a frame the filter sees (the core's capacity).

    Raises:
        ConfigError: an unknown key or a value out of range (``cold_start.KEY``), or catalog
            arrays of different lengths or not finite.
        InputError: the prior quaternion is not finite or its norm is outside (0.5, 1.5).
    """

    def __init__(self, config: dict | None, camera: CameraModel, hip: _ArrayLike,
                 los_j2000: _ArrayLike, mag: _ArrayLike, q_cam_from_body_prior: _ArrayLike,
                 max_clusters: int = 1024) -> None: ...
    @property
    def q_cam_from_body(self) -> _FloatArray:
        """(4,) the mount M."""
    @property
    def information(self) -> _FloatArray:
        """(3, 3) information matrix of the mount rotation, 1/rad^2."""
    @property
    def verified(self) -> bool:
        """The mount is confirmed since the last check became due (settable: lost-in-space
        confirmed it, or a check is wanted)."""
    @property
    def dark_frames(self) -> int:
        """Frames in a row with clusters but no identified star."""
    @property
    def config(self) -> dict:
        """The filter's parameters."""
    def set_mount(self, q_cam_from_body: _ArrayLike, sigma_rad: float) -> None:
        """Replace the mount (a lost-in-space solution) with 1-sigma ``sigma_rad`` per axis;
        forgets the votes. Raises InputError for a bad quaternion or sigma."""
    def core_attitude(self, q_core_mount: _ArrayLike, q_body_from_j2000: _ArrayLike) -> _FloatArray:
        """(4,) ``q_core_mount^-1 * M * q_body_from_j2000``, the attitude to give the core."""
    def mount_sigma_arcsec(self) -> float:
        """1-sigma uncertainty of the mount along its worst axis, arcsec."""
    def step(self, q_body_from_j2000: _ArrayLike, result: FrameResult,
             q_core_mount_before: _ArrayLike, q_core_mount_after: _ArrayLike) -> dict:
        """Learn from the core's ``result`` on a frame with telemetry attitude; returns
        ``q_cam_from_j2000``, ``los_j2000`` (None without a target), ``q_cam_from_body``,
        ``mount_sigma_arcsec`` and ``cluster_overflow``."""
    def step_clusters(self, q_body_from_j2000: _ArrayLike, q_aberration: _ArrayLike,
                      q_core_mount_before: _ArrayLike, q_core_mount_after: _ArrayLike,
                      attitude_updated: bool, n_stars: int, x: _ArrayLike, y: _ArrayLike,
                      hip: _ArrayLike, cls: _ArrayLike,
                      target_xy: tuple[float, float] | None = None) -> dict:
        """:meth:`step` from cluster arrays: centres ``x``, ``y`` (pixels), ``hip`` (0: not a
        star), ``cls`` (0 unexplained, 1 star, 2 target, 3 hot spot), the target centre."""

def default_config(mode: Literal["robust", "paper"] = "robust") -> dict:
    """The defaults of a mode as a nested dict with the Rust field names.

    Top-level ``mode`` and tables ``detect``, ``starid``, ``track``, ``target``, ``attitude``,
    ``aberration``; enum values are lowercase strings.
    """

def resolve_config(config: dict | None = None) -> dict:
    """The complete, validated config a partial nested dict stands for.

    Raises:
        ConfigError: unknown key, wrong type or invalid value, naming the key path.
    """

def default_capacities() -> dict[str, int]:
    """The default buffer capacities: max_clusters, max_runs, max_stars, max_hot."""

def q_method(r_cam: _ArrayLike, r_j2000: _ArrayLike, weights: _ArrayLike | None = None) -> _FloatArray:
    """Davenport q-method (eq. 14).

    Args:
        r_cam: (n, 3) unit directions measured in the camera frame.
        r_j2000: (n, 3) the same directions in J2000.
        weights: (n,) weights, or None for all 1.

    Returns:
        (4,) q_cam_from_j2000 minimising sum w |r_cam - A r_j2000|^2.

    Raises:
        CoreError: fewer than two non-parallel pairs, or no convergence.
        InputError: shapes do not match.
    """

def solve_assignment(cost: _ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Minimum-cost rectangular assignment, like ``scipy.optimize.linear_sum_assignment``.

    ``inf`` marks a forbidden pair, never assigned; as many allowed pairs as possible are
    assigned, at minimum total cost among those (scipy instead refuses a matrix without a full
    matching on its finite entries).

    Args:
        cost: (rows, cols) costs.

    Returns:
        (row_ind, col_ind) of the assigned pairs, sorted by row.

    Raises:
        CoreError: a NaN or -inf cost.
    """

def annual_velocity_j2000(t_j2000_s: float) -> _FloatArray:
    """(3,) Earth's velocity about the Sun in J2000 from eq. 19, m/s (circular, 29.782 km/s)."""

def aberration_correction(q_cam_from_j2000: _ArrayLike, v_j2000_mps: _ArrayLike) -> _FloatArray:
    """(4,) aberration correction quaternion of eq. 20-24.

    ``q_cam_from_j2000_true = q_aberration * q_cam_from_j2000_apparent``, where the apparent
    attitude is the one fitted to the observed (aberrated) stars.

    Args:
        q_cam_from_j2000: (4,) camera attitude (apparent or true: they differ by ~1e-4 rad).
        v_j2000_mps: (3,) observer velocity in J2000 (eq. 18), m/s.
    """

def detect(image: _Image, saturation: float, detect_config: dict | None = None,
           capacities: dict | None = None) -> tuple[dict[str, npt.NDArray], dict[str, float | bool | int]]:
    """Hysteresis cluster detection of one image (eq. 1-2), GIL released.

    Args:
        image: 2-D frame, borrowed without copy.
        saturation: pixel value of full scale (intensity = value / saturation).
        detect_config: keys of the ``detect`` table of :func:`default_config` to override.
        capacities: dict with ``max_clusters`` and/or ``max_runs``, or None.

    Returns:
        ``(clusters, stats)``: clusters as 1-D arrays ``x``, ``y`` (brightness centre, pixels),
        ``weighted_size``, ``n_pixels``, ``peak``, ``mxx``, ``myy``, ``mxy`` (pixels^2),
        ``background``, ``flags`` and ``bbox`` (n, 4) inclusive (x_min, y_min, x_max, y_max);
        stats ``background``, ``noise``, ``i1``, ``i2`` (intensity), ``zero_fraction``,
        ``cluster_overflow``, ``run_overflow``, ``n_found``.

    Raises:
        FrameError: wrong dtype, shape or layout.
        ConfigError: unknown or invalid detection key.
    """

# ---------------------------------------------------------------------------------------------
# Relative navigation (crate farnav-nav)

def default_nav_config() -> dict:
    """The navigation filter's defaults as a dict of the Rust ``NavConfig`` field names."""

class NavFilter:
    """Angles-only relative navigation filter: ROE state (m), J2 secular dynamics, maneuvers by
    the Gauss equations, gated iterated EKF, batch start-up and re-anchoring."""

    def __init__(self, config: dict | None = None) -> None:
        """A filter with every buffer allocated.

        Raises:
            ConfigError: unknown key or a value out of range (``field`` names it).
        """

    def config(self) -> dict:
        """The configuration in use, as a dict."""

    def set_prior(self, t_j2000_s: float, r_j2000: list[float], v_j2000: list[float],
                  r_rtn: list[float], v_rtn: list[float], sigma_r: list[float],
                  sigma_v: list[float]) -> None:
        """Start from an a-priori relative state (RTN, m and m/s, 1-sigma per axis) at
        ``t_j2000_s`` (TT s since J2000), the chaser then at ``r_j2000`` (m), ``v_j2000`` (m/s).

        Raises:
            InputError: non-finite values, sigmas not positive, a bad chaser state.
        """

    def run(self, t_j2000_s: npt.NDArray, r_j2000: npt.NDArray, v_j2000: npt.NDArray,
            los_j2000: npt.NDArray, man_t_j2000_s: npt.NDArray, man_r_j2000: npt.NDArray,
            man_v_j2000: npt.NDArray, man_dv_rtn: npt.NDArray) -> dict:
        """Run the filter over rows, GIL released.

        Args:
            t_j2000_s: (n,) row times, non-decreasing.
            r_j2000, v_j2000: (n, 3) chaser states at the rows, m and m/s.
            los_j2000: (n, 3) unit lines of sight, NaN rows where there is none.
            man_t_j2000_s: (m,) maneuver times; man_r_j2000, man_v_j2000 (m, 3) the chaser
                then; man_dv_rtn (m, 3) the commanded impulses, m/s, RTN.

        Returns:
            dict of per-row arrays: ``status`` (list of str), ``measurement_used``,
            ``has_estimate`` (bool), ``r_rtn``, ``v_rtn``, ``sigma_r_rtn`` (n, 3), ``roe``,
            ``sigma_roe`` (n, 6), ``range_m``, ``sigma_range_m``, ``nis`` (n,).

        Raises:
            InputError: wrong shapes, times going backwards, a bad state or line of sight.
        """

def roe_to_rtn(roe_m: list[float], r_j2000: list[float], v_j2000: list[float],
               a_m: float) -> tuple[list[float], list[float]]:
    """ROE (m) to the Cartesian RTN relative state (m, rotating-frame m/s): the filter's map."""

def rtn_to_roe(r_rtn: list[float], v_rtn: list[float], r_j2000: list[float],
               v_j2000: list[float], a_m: float) -> list[float]:
    """Inverse of :func:`roe_to_rtn`."""

def roe_stm_j2(a_m: float, inclination_rad: float, dt_s: float) -> list[list[float]]:
    """The J2 secular state transition matrix of the ROE (6 x 6 rows)."""

def roe_impulse_matrix(u_rad: float, n_rad_s: float) -> list[list[float]]:
    """Gauss matrix (6 x 3): ROE change (m) per chaser impulse (m/s, RTN) at latitude ``u_rad``."""

def roe_stm_numerical(r0_j2000: list[float], v0_j2000: list[float], r1_j2000: list[float],
                      v1_j2000: list[float], a_m: float, dt_s: float) -> list[list[float]]:
    """The filter's ROE state transition (6 x 6 rows) from the chaser state r0, v0 to r1, v1
    ``dt_s`` later: the linearised relative dynamics in the J2 field."""

def sim_draw_stamps(image: npt.NDArray[np.float64], x_start: _ArrayLike, y_start: _ArrayLike,
                    x_end: _ArrayLike, y_end: _ArrayLike, total_dn: _ArrayLike, sigma_px: float,
                    offsets: _ArrayLike, defocus_radius_px: float = 0.0,
                    max_blur_steps: int = 64) -> _FloatArray:
    """The simulator's fast renderer: add pixel-integrated Gaussian stamps of point sources moving
    from (x_start, y_start) to (x_end, y_end) pixels during the exposure into ``image``.

    Args:
        image: (rows, cols) float64 C-contiguous expected signal, DN, changed in place.
        x_start, y_start, x_end, y_end: (n,) source positions at exposure start and end, pixels.
        total_dn: (n,) total signal of each source, DN.
        sigma_px: Gaussian PSF sigma, pixels.
        offsets: (m, 2) defocus sample offsets, pixels.
        defocus_radius_px: defocus disc radius, pixels (0: none).
        max_blur_steps: most sub-steps along a moving source's track.

    Returns:
        (n,) the peak pixel value of each stamp, DN.

    Raises:
        InputError: arrays of different lengths, wrong shapes or layouts.
    """

def sim_read_out(signal_dn: npt.NDArray[np.float64], gain_dn_per_e: float, read_noise_dn: float,
                 bias_dn: float, sky_dn: float, dark_dn: float, saturation: float,
                 cosmic_rays_per_frame: float, cosmic_ray_dn: float,
                 cosmic_ray_max_len_px: float, hot_x: _ArrayLike, hot_y: _ArrayLike,
                 hot_dn: _ArrayLike, seed: int, vignetting: _ArrayLike | None = None,
                 static_bg: _ArrayLike | None = None) -> npt.NDArray[np.uint16]:
    """The simulator's fast detector read-out: shot noise, read noise, bias, sky and dark, hot
    pixels and cosmic rays on an expected signal image, clipped at ``saturation``.

    Args:
        signal_dn: (rows, cols) float64 C-contiguous expected signal, DN.
        gain_dn_per_e: DN per electron.
        read_noise_dn, bias_dn, sky_dn, dark_dn: read noise sigma and levels, DN.
        saturation: full-scale pixel value.
        cosmic_rays_per_frame, cosmic_ray_dn, cosmic_ray_max_len_px: cosmic ray rate, signal
            and longest track.
        hot_x, hot_y, hot_dn: hot pixels (column, row) and their added signal, DN.
        seed: random seed of this frame.
        vignetting, static_bg: optional (rows, cols) gain map and static background, DN.

    Returns:
        (rows, cols) uint16 frame.

    Raises:
        InputError: arrays of different lengths, wrong shapes or layouts.
    """

class SimCanvas:
    """A frame's expected signal kept from frame to frame: stamps are drawn onto it and
    :meth:`read_out` turns it into the 16-bit frame and clears it. Gives the frames of
    :func:`sim_draw_stamps` into a zeroed image followed by :func:`sim_read_out`, with the same
    seeds, while zeroing and reading only the blocks of pixels a stamp reached.

    Args:
        width, height: frame size, pixels.

    Raises:
        InputError: a size of zero or beyond 2**28 pixels.
    """

    def __init__(self, width: int, height: int) -> None: ...
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
    def signal(self) -> npt.NDArray[np.float64]:
        """A copy of the expected signal drawn so far, (rows, cols), DN (the frame's readout
        then reads the whole image instead of a band at a time: the same frame, slower)."""
    def clear(self) -> None:
        """Zero what was drawn."""
    def draw_stamps(self, x_start: _ArrayLike, y_start: _ArrayLike, x_end: _ArrayLike,
                    y_end: _ArrayLike, total_dn: _ArrayLike, sigma_px: float,
                    offsets: _ArrayLike, defocus_radius_px: float = 0.0,
                    max_blur_steps: int = 64) -> _FloatArray:
        """:func:`sim_draw_stamps` onto the canvas; (n,) each stamp's peak, DN."""
    def add_patch(self, patch: _ArrayLike, x0: int, y0: int) -> None:
        """Add ``patch`` (float64, (rows, cols), C-contiguous, DN) with its top-left pixel at
        column ``x0``, row ``y0``, clipped at the frame's borders; the blocks of pixels it
        reached are read out like those of a stamp.

        Raises:
            InputError: a patch that is not C-contiguous float64 or holds a value that is not
                finite (the canvas is then unchanged).
        """
    def read_out(self, gain_dn_per_e: float, read_noise_dn: float, bias_dn: float,
                 sky_dn: float, dark_dn: float, saturation: float,
                 cosmic_rays_per_frame: float, cosmic_ray_dn: float,
                 cosmic_ray_max_len_px: float, hot_x: _ArrayLike, hot_y: _ArrayLike,
                 hot_dn: _ArrayLike, seed: int, vignetting: _ArrayLike | None = None,
                 static_bg: _ArrayLike | None = None) -> npt.NDArray[np.uint16]:
        """:func:`sim_read_out` of the canvas, which is then clear."""
