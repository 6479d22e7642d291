"""Small simulator scenarios, one per failure case of the paper's method.

The issue these pin: run literally on realistic sequences, the paper's rule fails in known ways.
Each builder returns a :class:`farnav.simulate.Scenario` of a few dozen frames. The scenario
contains the mechanism of one failure case, and as little as possible that could make the paper's
method fail for another reason. ``tests/test_robust_cases.py`` renders each scenario once, tracks
it in paper and in robust mode, and scores both against the truth.

Image motion at the cadences used here (VBS camera, about 88 arcsec per pixel): orbit-fixed or
target-pointing attitude turns the camera at the orbital rate, 0.06 deg/s, so the stars move
about 2.5 px/s. That is 5 px a frame at 2 s, within the paper's link gate Delta p_max = 8 px, and
74 px a frame at 30 s, which only attitude-propagated stars bridge (eq. 5-6).
"""

from __future__ import annotations

from farnav.simulate import Scenario, override, preset_scenario, replace
from farnav.simulate.scenario import Intruder

NO_COSMIC_RAYS = {"cosmic_rays_per_frame": 0.0}
"""Single-frame events are not part of any case here; leaving them out keeps the counts clean."""


def _base(preset: str, n_frames: int, seed: int, **tables: dict) -> Scenario:
    sc = override(preset_scenario(preset), n_frames=n_frames, seed=seed)
    # Uncompressed TIFF: the cases are about the method, and PNG compression doubles the cost.
    tables["sequence"] = {"frame_format": "tiff", **tables.get("sequence", {})}
    return replace(sc, **tables)


def hot_pixels_scenario() -> Scenario:
    """Orbit-fixed at 16 km, 2 s cadence, eight bright hot pixels from the first frame.

    The stars move about 5 px a frame and link; the target moves about 0.1 px a frame. A hot
    pixel's zero displacement lies farther from the average displacement (eq. 12) than the
    target's, so eq. 13 picks it until the hot pixel has N > N_min frames of history. The
    simulator writes ``hotspots.csv`` so the test knows where the hot pixels are; the test
    hides the file from the pipeline.
    """
    return _base("far-16km", 24, 161,
                 sequence={"cadence_s": 2.0, "name": "hot-pixels", "write_hotspots": True},
                 sensor={**NO_COSMIC_RAYS, "n_hot_pixels": 8, "hot_min_dn": 1500.0,
                         "hot_max_dn": 3000.0})


def target_pointing_scenario() -> Scenario:
    """Target pointing at 16 km, 30 s cadence: the target stays still at the image centre.

    There are no hot pixels, so anything the velocity rule flags after N_min frames is the
    target itself.
    """
    return _base("target-pointing", 30, 117, sensor={**NO_COSMIC_RAYS, "n_hot_pixels": 0})


ECLIPSE_FRAMES = (16, 35)
"""First and last frame (inclusive) of the forced eclipse of :func:`eclipse_scenario`."""


def eclipse_scenario() -> Scenario:
    """Orbit-fixed at 16 km, 2 s cadence, the target eclipsed for frames 16-35 of 50.

    Stars fainter than the star identification's magnitude limit (7.5) are rendered down to
    mag 8.5. They move about 5 px a frame and link, but are never marked as stars. So during the
    eclipse there are always linked, uncatalogued, non-hot clusters that eq. 13 can pick.
    """
    a, b = ECLIPSE_FRAMES
    cadence = 2.0
    return _base("far-16km", 50, 162,
                 sequence={"cadence_s": cadence, "name": "eclipse"},
                 sensor=NO_COSMIC_RAYS,
                 special={"eclipse_windows_s": (((a - 0.5) * cadence, (b + 0.5) * cadence),)})


INTRUDER_START, INTRUDER_FRAMES = 12, 32
"""First frame and number of frames of the intruder of :func:`intruder_scenario`."""


def intruder_scenario() -> Scenario:
    """Inertial attitude at 16 km, 2 s cadence, with an uncatalogued object crossing the field.

    The stars are static. The target crosses at about 5 px a frame, and from frame 12 a mag 3
    object crosses faster, at about 6.3 px a frame, which is still within the link gate. Eq. 13
    takes the cluster whose displacement differs most from the average (the stars keep the
    average near zero), and that is the intruder.
    """
    return _base("far-16km", 44, 163,
                 sequence={"cadence_s": 2.0, "name": "intruder"},
                 attitude={"mode": "inertial"},
                 sensor=NO_COSMIC_RAYS,
                 special={"intruders": (Intruder(start_frame=INTRUDER_START,
                                                 n_frames=INTRUDER_FRAMES, x0_px=120.0,
                                                 y0_px=120.0, vx_px_per_s=2.6, vy_px_per_s=1.8,
                                                 mag=3.0),)})


def merge_scenario() -> Scenario:
    """The inertial preset's geometry with 30 frames: inertial attitude, 2 s cadence, and a
    catalog star passing through the target at the middle frame (15).

    The target moves about 5 px a frame against the stars, so its image merges with the star's
    in frames 14-16. The merged cluster lies within the match radius of the predicted star.
    """
    return _base("inertial", 30, 216, sequence={"name": "merge"}, sensor=NO_COSMIC_RAYS)


def roi_scenario() -> Scenario:
    """The ROI-truncation preset at about 2.5 km, 30 frames. The target is about 7 px tall, and
    its 16 px ROI window keeps the 10 rows starting 8 rows above its peak, so the target's
    bottom rows are cut.

    The true mount equals the a-priori one and the centre of brightness is not offset toward
    the Sun (``cob_offset_frac = 0``). The line-of-sight y error is then the centroid's
    truncation bias alone, since with 0-3 stars in these short exposures the attitude cannot be
    refined. The relative motion is the preset's linear model (``propagation = "linear"``),
    whose sub-pixel placement of the target in its window this case was laid out for: with
    both spacecraft propagated the target sits lower in its window in some frames and is cut
    less.
    """
    return _base("roi-truncation", 30, 700, sensor=NO_COSMIC_RAYS,
                 camera={"mount_error_deg": 0.0}, target={"cob_offset_frac": 0.0},
                 navigation={"propagation": "linear"})


def uneven_background_scenario() -> Scenario:
    """Orbit-fixed at 16 km, 30 s cadence, on a strongly uneven background.

    A bright sky (200 DN/s) is vignetted by 60 % at the corners, stray light of 600 DN glows
    from one corner, and a 150 DN ramp crosses the image. The mount is 0.05 deg (~2 px) off the
    a-priori one, as in the preset, so the lines of sight are only right once the stars have
    refined the attitude. There are no hot pixels.
    """
    return _base("far-16km", 30, 164,
                 sensor={**NO_COSMIC_RAYS, "n_hot_pixels": 0, "glow_dn": 600.0,
                         "gradient_dn": 150.0, "vignetting": 0.6, "sky_dn_per_s": 200.0})


FEW_STARS_MOUNT_ERROR_DEG = 0.5
"""Mount error of :func:`few_stars_scenario`, deg (about 20 px)."""


def few_stars_scenario() -> Scenario:
    """Orbit-fixed at about 1.5 km, 30 s cadence, 50 frames.

    The bright target (about mag -2) keeps the exposures at 12-16 ms, so only 1-7 stars are
    above 5 sigma: fewer than the paper's n_min = 10 in every frame. The true mount is 0.5 deg
    off the a-priori one. No hot pixels.
    """
    return _base("far-3km", 50, 165,
                 relative={"dlambda_m": 1500.0, "de_m": 80.0, "di_m": 100.0},
                 camera={"mount_error_deg": FEW_STARS_MOUNT_ERROR_DEG,
                         "mount_error_axis": (1.0, 1.0, 0.0)},
                 sensor={**NO_COSMIC_RAYS, "n_hot_pixels": 0})


def acquisition_scenario() -> Scenario:
    """The mount-1deg preset, 30 frames: orbit-fixed at 16 km, with the true mount 1 deg
    (~40 px) off the a-priori one."""
    return _base("mount-1deg", 30, 166, sensor=NO_COSMIC_RAYS)
