"""The pipeline of the core, built from Python objects: a thin wrapper of
``farnav._core.FrameProcessor``.

:class:`Pipeline` turns a :class:`~farnav.camera.Camera`, a Hipparcos star table and a
:class:`~farnav.config.PipelineConfig` into the core's objects once, then processes frames one at
a time, carrying the tracker state. It holds no logic of the method itself.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC
from typing import TYPE_CHECKING, Any

import numpy as np

from .camera import Camera
from .config import PipelineConfig
from .spec import julian_epoch_year

if TYPE_CHECKING:
    from .sequence import Sequence

CATALOG_MAG_MARGIN = 0.5
"""Stars this much fainter than ``starid.mag_limit`` are also given to the core, magnitudes, so
that its own magnitude cut, not the loader's, decides."""


def _floats(value: Any, name: str) -> np.ndarray:
    """``value`` as a C-contiguous float64 array, or an InputError naming the argument."""
    from .errors import InputError

    try:
        return np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"not an array of numbers ({exc})", field=name) from None


def _float(value: Any, name: str) -> float:
    from .errors import InputError

    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"not a number ({exc})", field=name) from None


def core_camera(camera: Camera) -> Any:
    """The core's ``CameraModel`` of a :class:`~farnav.camera.Camera`."""
    from . import _core

    c = camera
    return _core.CameraModel(c.width, c.height, list(c.principal_point), c.focal_length_mm,
                             list(c.pixel_size_um), list(c.radial), list(c.tangential),
                             c.saturation)


def load_star_catalog(config: PipelineConfig, t_j2000_s: float) -> Any:
    """The Hipparcos stars down to ``config.starid.mag_limit`` (plus a margin), with proper
    motion to the epoch of ``t_j2000_s`` (TT seconds since J2000.0), as a ``farnav.catalog``
    star table (hip, ra_rad, dec_rad, mag)."""
    from .catalog import load_hipparcos

    return load_hipparcos(mag_limit=config.starid.mag_limit + CATALOG_MAG_MARGIN,
                          epoch_jyear=julian_epoch_year(t_j2000_s))


def core_catalog(stars: Any) -> Any:
    """The core's ``StarCatalog`` of a star table with ``ra_rad``, ``dec_rad``, ``mag``, ``hip``."""
    from . import _core

    return _core.StarCatalog(np.ascontiguousarray(stars.ra_rad, dtype=np.float64),
                             np.ascontiguousarray(stars.dec_rad, dtype=np.float64),
                             np.ascontiguousarray(stars.mag, dtype=np.float64),
                             np.ascontiguousarray(stars.hip, dtype=np.uint32))


# The core's default capacities suit the VBS frame (752 x 580, a few hundred clusters).
_VBS_PIXELS = 752 * 580
_DEFAULT_MAX_CLUSTERS = 1024
# The tracker keeps a max_clusters^2 scratch matrix for crowded assignment components: 4096
# clusters is 128 MiB.
_MAX_CLUSTERS_CAP = 4096


def capacities_for(camera: Camera) -> dict[str, int]:
    """Core capacities for a camera: the VBS defaults scaled with the pixel count (capped)."""
    scale = max(1.0, camera.width * camera.height / _VBS_PIXELS)
    n = min(_MAX_CLUSTERS_CAP, int(np.ceil(_DEFAULT_MAX_CLUSTERS * scale)))
    return {"max_clusters": n, "max_runs": max(65536, 64 * n), "max_stars": n}


class Pipeline:
    """The far range pipeline over one sequence of frames.

    Args:
        config: pipeline parameters.
        camera: the camera model.
        stars: star table (``hip``, ``ra_rad``, ``dec_rad``, ``mag``), J2000, at the epoch of the
            frames.
        q_cam_from_body_prior: a-priori mount (x, y, z, w).
        capacities: core buffer capacities (``max_clusters``, ``max_runs``, ``max_stars``,
            ``max_hot``), None for the core's defaults.

    Raises:
        ConfigError: the core rejects a config or camera value.
    """

    def __init__(self, config: PipelineConfig, camera: Camera, stars: Any,
                 q_cam_from_body_prior: SequenceABC[float],
                 capacities: dict[str, int] | None = None):
        from . import _core

        self.config = config
        self.camera = camera
        self.n_catalog_stars = len(stars.hip)
        if capacities is None:
            capacities = capacities_for(camera)
        self.capacities = {**_core.default_capacities(), **capacities}
        """The core's buffer capacities in use (``max_clusters``, ``max_runs``, ...)."""
        self._fp = _core.FrameProcessor(
            config.to_core_dict(), core_camera(camera), core_catalog(stars),
            _floats(q_cam_from_body_prior, "q_cam_from_body_prior"), capacities)

    @classmethod
    def from_sequence(cls, seq: Sequence, config: PipelineConfig, *, stars: Any = None,
                      capacities: dict[str, int] | None = None) -> Pipeline:
        """The pipeline of an opened sequence: its camera, mount prior and hot pixels; the
        Hipparcos catalog at the epoch of the first frame unless ``stars`` is given."""
        if stars is None:
            stars = load_star_catalog(config, seq.frames[0].t_j2000_s)
        p = cls(config, seq.camera, stars, seq.q_cam_from_body, capacities)
        max_hot = int(p.capacities["max_hot"])
        if len(seq.hotspots) > max_hot:
            from .errors import SequenceError

            raise SequenceError(f"{len(seq.hotspots)} hot pixels, more than the hot-pixel map "
                                f"holds (capacity max_hot = {max_hot}); list at most {max_hot}",
                                path=seq.root / "hotspots.csv")
        if len(seq.hotspots):
            p.set_hotspots(seq.hotspots)
        return p

    def set_hotspots(self, xy_px: np.ndarray) -> None:
        """Seed the hot-pixel map with known hot pixels, (n, 2) as (x, y) pixels."""
        xy = _floats(xy_px, "xy_px")
        if xy.size % 2:
            from .errors import InputError

            raise InputError(f"shape {xy.shape} is not (n, 2) pixels", field="xy_px")
        self._fp.set_hotspots(xy.reshape(-1, 2))

    def process(self, image: np.ndarray, t_j2000_s: float, q_body_from_j2000: np.ndarray,
                v_j2000_mps: np.ndarray | None = None) -> Any:
        """Process one frame; returns the core's ``FrameResult``.

        Args:
            image: 2-D C-contiguous uint8/uint16/float32 image, rows = y.
            t_j2000_s: exposure mid-time, TT seconds since J2000.0, increasing.
            q_body_from_j2000: spacecraft attitude (x, y, z, w).
            v_j2000_mps: spacecraft orbital velocity in J2000, m/s, or None.
        """
        v = None if v_j2000_mps is None else _floats(v_j2000_mps, "v_j2000_mps")
        return self._fp.process_frame(image, _float(t_j2000_s, "t_j2000_s"),
                                      _floats(q_body_from_j2000, "q_body_from_j2000"), v)

    def reset(self) -> None:
        """Forget tracks, target and mount estimate; keep the hot-pixel map."""
        self._fp.reset()

    @property
    def q_cam_from_body(self) -> np.ndarray:
        """Current mount estimate (x, y, z, w)."""
        return np.asarray(self._fp.q_cam_from_body)
