"""Lost-in-space identification: the camera attitude from the star pattern of a frame alone.

The solver is the ``tetra3rs`` package (the Python build of the ``tetra3`` crate, a maintained
Rust implementation of ESA's tetra3 pattern-hash plate solver). Its pattern database is built on
the ground from the same Hipparcos table the core identifies against (``farnav.catalog``), for one
camera's field of view, then cached; it is loaded once at configuration. A database carries a
fingerprint of the camera geometry and the catalog it was built for, and :meth:`StarDatabase.load`
refuses one built for another camera or catalog.

The solver works in a distortion-free pinhole frame: farnav's camera model undistorts the cluster
centres (``Camera.unproject``), which are then projected with the camera's focal length about the
principal point, y scaled to square pixels. The solution is ``q_cam_from_j2000`` of the apparent
sky (the annual and orbital aberration are for the core to remove); the core refines it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Camera
from .errors import ConfigError

DATABASE_FORMAT = 1
"""Version of the cached database layout (the solver's file plus farnav's fingerprint)."""

CATALOG_NAME = "hipparcos-new-reduction"
"""The catalog every database is built from (``farnav.catalog.load_hipparcos``)."""

DEFAULT_MAG_LIMIT = 7.5
"""Faintest Hipparcos Hp magnitude given to the database builder; the builder keeps the brightest
stars per field it needs, magnitudes."""

FOV_MARGIN_DEG = 0.0
"""Extra field of view of the database beyond the camera's, degrees."""

MATCH_RADIUS = 0.01
"""Star match distance of the solver, as a fraction of the field of view (about 7.5 VBS px)."""

MATCH_THRESHOLD = 1e-5
"""False-positive probability budget for accepting a solution (the solver's default)."""

SOLVE_TIMEOUT_MS = 2000
"""Wall-clock bound of one solve, ms; the work bound below normally stops it first."""

MAX_PATTERNS_CHECKED = 20000
"""Image 4-star patterns tested before a solve gives up: bounds the time by work, not by clock,
so the outcome is the same on every machine."""

# The solver's camera frame is +x right, +y down, +z boresight, as farnav's; checked by
# tests/test_lost_in_space.py against simulated frames of known attitude.


def cache_dir() -> Path:
    """Where databases are cached: ``$FARNAV_CACHE/lost_in_space``, else
    ``$XDG_CACHE_HOME/farnav/lost_in_space``, else ``~/.cache/farnav/lost_in_space``."""
    root = os.environ.get("FARNAV_CACHE")
    if root:
        return Path(root) / "lost_in_space"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "farnav" / "lost_in_space"


@dataclass(frozen=True)
class Fingerprint:
    """What a database was built for: the pinhole geometry, the catalog and its epoch.

    Attributes:
        format: :data:`DATABASE_FORMAT`.
        catalog: catalog name (:data:`CATALOG_NAME`).
        catalog_sha1: SHA-1 of the catalog file the stars came from.
        mag_limit: faintest magnitude given to the builder.
        epoch_jyear: proper-motion epoch of the star positions, Julian years, 0.1 resolution.
        width, height: image size, pixels.
        fx_px: focal length along x, pixels (y is scaled to it).
        fov_deg: horizontal field of view of the database, degrees.
    """

    format: int
    catalog: str
    catalog_sha1: str
    mag_limit: float
    epoch_jyear: float
    width: int
    height: int
    fx_px: float
    fov_deg: float

    @classmethod
    def of(cls, camera: Camera, epoch_jyear: float, mag_limit: float) -> Fingerprint:
        """The fingerprint of a database for ``camera`` at ``epoch_jyear``."""
        return cls(format=DATABASE_FORMAT, catalog=CATALOG_NAME, catalog_sha1=_catalog_sha1(),
                   mag_limit=round(float(mag_limit), 3),
                   epoch_jyear=round(float(epoch_jyear), 1), width=int(camera.width),
                   height=int(camera.height), fx_px=round(float(camera.fx), 6),
                   fov_deg=round(horizontal_fov_deg(camera) + FOV_MARGIN_DEG, 6))

    def key(self) -> str:
        """A short stable name for the cache file."""
        text = json.dumps(asdict(self), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:16]

    def mismatch(self, other: Fingerprint) -> list[str]:
        """The fields in which ``other`` differs, as ``name: this != other`` texts."""
        out = []
        for k, v in asdict(self).items():
            w = getattr(other, k)
            same = (math.isclose(v, w, rel_tol=1e-6, abs_tol=1e-9)
                    if isinstance(v, float) else v == w)
            if not same:
                out.append(f"{k}: {w!r} in the database, {v!r} wanted")
        return out


_SHA1_CACHE: dict[str, str] = {}


def _catalog_sha1() -> str:
    from .catalog import catalog_file

    path = str(catalog_file())
    if path not in _SHA1_CACHE:
        h = hashlib.sha1()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        _SHA1_CACHE[path] = h.hexdigest()
    return _SHA1_CACHE[path]


def horizontal_fov_deg(camera: Camera) -> float:
    """Full horizontal field of view of the pinhole frame, degrees."""
    return math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.fx)))


def pinhole_centroids(camera: Camera, xy_px: np.ndarray) -> np.ndarray:
    """Cluster centres (n, 2) as distortion-free pinhole offsets from the principal point with
    square pixels of the x focal length, (n, 2), the solver's input frame (+x right, +y down)."""
    d = camera.unproject(np.asarray(xy_px, dtype=float).reshape(-1, 2))
    return np.stack([camera.fx * d[:, 0] / d[:, 2], camera.fx * d[:, 1] / d[:, 2]], axis=-1)


def _write_star_list(path: Path, stars) -> None:
    """The star table in the solver's compact binary star-list layout (magic ``GDR3``, version 1,
    count; per star id i64, ra f64 deg, dec f64 deg, mag f32, pm f32 x 2), positions already at
    the epoch (no proper motion left)."""
    rec = np.zeros(len(stars), dtype=[("id", "<i8"), ("ra", "<f8"), ("dec", "<f8"),
                                      ("mag", "<f4"), ("pmra", "<f4"), ("pmdec", "<f4")])
    rec["id"] = stars.hip
    rec["ra"] = np.degrees(stars.ra_rad)
    rec["dec"] = np.degrees(stars.dec_rad)
    rec["mag"] = stars.mag
    with open(path, "wb") as fh:
        fh.write(b"GDR3" + struct.pack("<IQ", 1, len(stars)))
        fh.write(rec.tobytes())


@dataclass(frozen=True)
class Solution:
    """A lost-in-space solution.

    Attributes:
        q_cam_from_j2000: apparent camera attitude (x, y, z, w).
        n_matches: catalog stars matched to centroids.
        matched_hip: their Hipparcos numbers, (n_matches,).
        matched_index: the centroid each matched, (n_matches,), indices into the input.
        rmse_arcsec: RMS residual of the matches, arcsec.
        probability: the solver's false-match probability of the solution.
        solve_time_ms: solver time, ms.
    """

    q_cam_from_j2000: np.ndarray
    n_matches: int
    matched_hip: np.ndarray
    matched_index: np.ndarray
    rmse_arcsec: float
    probability: float
    solve_time_ms: float


class StarDatabase:
    """A pattern database for one camera, loaded once; :meth:`solve` per frame.

    Build with :meth:`build` (seconds), keep with :meth:`save`, reload with :meth:`load`, or let
    :meth:`cached` do all three.
    """

    def __init__(self, solver_db, fingerprint: Fingerprint, camera: Camera):
        self._db = solver_db
        self.fingerprint = fingerprint
        self.camera = camera

    @classmethod
    def build(cls, camera: Camera, epoch_jyear: float,
              mag_limit: float = DEFAULT_MAG_LIMIT) -> StarDatabase:
        """Build the database of ``camera`` from the Hipparcos stars at ``epoch_jyear``."""
        import tetra3rs

        from .catalog import load_hipparcos

        fp = Fingerprint.of(camera, epoch_jyear, mag_limit)
        stars = load_hipparcos(mag_limit=mag_limit, epoch_jyear=fp.epoch_jyear)
        with tempfile.TemporaryDirectory(prefix="farnav-lis-") as tmp:
            star_file = Path(tmp) / "stars.bin"
            _write_star_list(star_file, stars)
            # The positions are at the epoch already (zero proper motion in the file).
            db = tetra3rs.SolverDatabase.generate_from_gaia(
                catalog_path=str(star_file), max_fov_deg=fp.fov_deg, min_fov_deg=fp.fov_deg,
                epoch_proper_motion_year=2016.0)
        return cls(db, fp, camera)

    def save(self, path: str | Path) -> None:
        """Write the solver's file to ``path`` and the fingerprint to ``path`` + ``.json``,
        each atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            self._db.save_to_file(tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        from .spec import atomic_write

        with atomic_write(_meta_path(path)) as fh:
            json.dump(asdict(self.fingerprint), fh, indent=1, sort_keys=True)

    @classmethod
    def load(cls, path: str | Path, camera: Camera, epoch_jyear: float,
             mag_limit: float = DEFAULT_MAG_LIMIT) -> StarDatabase:
        """Load a saved database and check that it was built for this camera and catalog.

        Raises:
            ConfigError: the file or its fingerprint is missing or unreadable, or the database
                was built for another camera, catalog, magnitude limit or epoch (names what
                differs).
        """
        import tetra3rs

        path = Path(path)
        want = Fingerprint.of(camera, epoch_jyear, mag_limit)
        try:
            meta = json.loads(_meta_path(path).read_text())
            have = Fingerprint(**meta)
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"not a farnav lost-in-space database (no readable fingerprint "
                              f"{_meta_path(path).name}: {exc})", path=path) from None
        diff = want.mismatch(have)
        if diff:
            raise ConfigError("lost-in-space database built for another camera or catalog: "
                              + "; ".join(diff), path=path)
        try:
            db = tetra3rs.SolverDatabase.load_from_file(str(path))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot load the lost-in-space database: {exc}",
                              path=path) from None
        return cls(db, have, camera)

    @classmethod
    def cached(cls, camera: Camera, epoch_jyear: float, mag_limit: float = DEFAULT_MAG_LIMIT,
               directory: str | Path | None = None) -> StarDatabase:
        """The database of ``camera`` from the cache directory, built and saved on first use."""
        fp = Fingerprint.of(camera, epoch_jyear, mag_limit)
        directory = Path(directory) if directory is not None else cache_dir()
        path = directory / f"{fp.key()}.bin"
        if path.is_file() and _meta_path(path).is_file():
            return cls.load(path, camera, epoch_jyear, mag_limit)
        db = cls.build(camera, epoch_jyear, mag_limit)
        try:
            db.save(path)
        except OSError:
            pass  # a read-only cache only costs the rebuild next time
        return db

    def solve(self, xy_px: np.ndarray, brightness: np.ndarray | None = None, *,
              match_threshold: float = MATCH_THRESHOLD) -> Solution | None:
        """Solve one frame's cluster centres, (n, 2) distorted pixels; None when no pattern
        matches (too few stars, or none trusted).

        Args:
            xy_px: cluster centres, (n, 2) as (x, y) pixels.
            brightness: any brightness measure per cluster (the brightest form the patterns);
                None keeps the given order.
            match_threshold: the solver's false-match probability budget.
        """
        xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
        ok = np.all(np.isfinite(xy), axis=1)
        idx = np.flatnonzero(ok)
        if idx.size < 4:
            return None
        uv = pinhole_centroids(self.camera, xy[idx])
        if brightness is not None:
            b = np.asarray(brightness, dtype=float)[idx]
            order = np.argsort(-b, kind="stable")
            idx, uv, b = idx[order], uv[order], b[order]
            cents = np.column_stack([uv, b])
        else:
            cents = uv
        return self._solve_uv(cents, idx, match_threshold)

    def solve_pinhole(self, uv: np.ndarray, *, width: int | None = None,
                      height: int | None = None,
                      match_threshold: float = MATCH_THRESHOLD) -> Solution | None:
        """Solve pinhole offsets (n, 2) or (n, 3) with brightness, in a virtual image of
        ``width`` x ``height`` pixels of the camera's focal length (default: the camera's)."""
        uv = np.asarray(uv, dtype=float)
        return self._solve_uv(uv, np.arange(len(uv)), match_threshold, width, height)

    def _solve_uv(self, cents: np.ndarray, idx: np.ndarray, match_threshold: float,
                  width: int | None = None, height: int | None = None) -> Solution | None:
        w = int(width or self.camera.width)
        h = int(height or self.camera.height)
        fov = math.degrees(2.0 * math.atan(w / (2.0 * self.camera.fx)))
        t0 = time.perf_counter()
        res = self._db.solve_from_centroids(
            np.ascontiguousarray(cents), fov_estimate_deg=fov, image_width=w, image_height=h,
            match_radius=MATCH_RADIUS * self.fingerprint.fov_deg / fov,
            match_threshold=match_threshold, solve_timeout_ms=SOLVE_TIMEOUT_MS,
            max_patterns_checked=MAX_PATTERNS_CHECKED)
        dt_ms = 1e3 * (time.perf_counter() - t0)
        if not res:
            return None
        dcm = np.asarray(res.rotation_matrix_icrs_to_camera, dtype=float)
        q = Rotation.from_matrix(dcm).as_quat()
        matched = np.asarray(res.matched_centroids, dtype=int)
        return Solution(q_cam_from_j2000=q, n_matches=int(res.num_matches),
                        matched_hip=np.asarray(res.matched_catalog_ids, dtype=np.int64),
                        matched_index=idx[matched] if matched.size else matched,
                        rmse_arcsec=float(res.rmse_arcsec), probability=float(res.probability),
                        solve_time_ms=dt_ms)


def _meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")
