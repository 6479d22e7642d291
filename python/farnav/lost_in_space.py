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
from .config import ColdStartConfig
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

ARCSEC_RAD = math.pi / (180.0 * 3600.0)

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
        try:
            res = self._db.solve_from_centroids(
                np.ascontiguousarray(cents), fov_estimate_deg=fov, image_width=w, image_height=h,
                match_radius=MATCH_RADIUS * self.fingerprint.fov_deg / fov,
                match_threshold=match_threshold, solve_timeout_ms=SOLVE_TIMEOUT_MS,
                max_patterns_checked=MAX_PATTERNS_CHECKED)
        except (ValueError, RuntimeError):
            # A frame the solver rejects is a frame it cannot solve, not an error of the run.
            return None
        dt_ms = 1e3 * (time.perf_counter() - t0)
        if not res:
            return None
        matched = np.asarray(res.matched_centroids, dtype=int)
        hip = np.asarray(res.matched_catalog_ids, dtype=np.int64)
        rot = Rotation.from_matrix(np.asarray(res.rotation_matrix_icrs_to_camera, dtype=float))
        rmse = float(res.rmse_arcsec)
        if matched.size >= 2:
            # The solver also fits the plate scale; with the camera's focal length known, the
            # rotation alone is fitted to the matches (q-method, as eq. 14).
            fx = self.camera.fx
            d = np.column_stack([cents[matched, 0] / fx, cents[matched, 1] / fx,
                                 np.ones(matched.size)])
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            stars = [self._db.get_star_by_id(int(h)) for h in hip]
            ra = np.radians([st.ra_deg for st in stars])
            dec = np.radians([st.dec_deg for st in stars])
            r = np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
            rot, _ = Rotation.align_vectors(d, r)
            cosang = np.clip(np.sum(rot.apply(r) * d, axis=1), -1.0, 1.0)
            rmse = float(np.sqrt(np.mean(np.arccos(cosang) ** 2))) / ARCSEC_RAD
        return Solution(q_cam_from_j2000=rot.as_quat(), n_matches=int(res.num_matches),
                        matched_hip=hip, matched_index=idx[matched] if matched.size else matched,
                        rmse_arcsec=rmse, probability=float(res.probability),
                        solve_time_ms=dt_ms)


def _meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")


# --- Cold start: the attitude prior the core is given when the telemetry has none or is wrong ---


def _rot(q) -> Rotation:
    return Rotation.from_quat(np.asarray(q, dtype=float))


@dataclass
class FrameAid:
    """What the cold start did for one frame.

    Attributes:
        q_body_for_core: the attitude given to the core (x, y, z, w), or None: no attitude
            by any means (the frame is a ``no_attitude`` result).
        source: ``"telemetry"``, ``"lost_in_space"``, ``"stacked"``, ``"propagated"`` or
            ``"none"``.
        n_matches: stars matched by lost-in-space, 0 when it did not run or failed.
    """

    q_body_for_core: np.ndarray | None
    source: str
    n_matches: int = 0


class AidedResult:
    """The core's ``FrameResult`` with the cold start's values (:meth:`ColdStart.after`) in place
    of the core's where they are given: ``q_cam_from_j2000``, ``los_j2000``,
    ``q_cam_from_body``; every other attribute is the core's."""

    _AIDED = ("q_cam_from_j2000", "los_j2000", "q_cam_from_body")

    def __init__(self, result, aid: dict):
        self._result = result
        self._aid = aid

    def __getattr__(self, name: str):
        if name in AidedResult._AIDED and self._aid.get(name) is not None:
            return self._aid[name]
        return getattr(self._result, name)


class PassThrough:
    """The stand-in of :class:`ColdStart` that aids nothing: the telemetry attitude goes to the
    core as it is and the core's results are reported unchanged."""

    def before(self, image, t_j2000_s, q_body_from_j2000, q_core_mount) -> FrameAid:
        if q_body_from_j2000 is None:
            return FrameAid(None, "none")
        return FrameAid(np.asarray(q_body_from_j2000, dtype=float), "telemetry")

    def after(self, t_j2000_s, q_body_from_j2000, aid, result, q_core_mount_before,
              q_core_mount_after) -> dict:
        return {}


class _StarLookup:
    """The catalog's J2000 directions by Hipparcos number, and the core's inverse camera."""

    def __init__(self, stars, core_camera):
        self.hip = np.asarray(stars.hip)
        self.order = np.argsort(self.hip, kind="stable")
        self.sorted = self.hip[self.order]
        self.los = stars.los_j2000()
        self.mag = np.asarray(stars.mag, dtype=float)
        self.core_camera = core_camera

    def dirs(self, cl: dict, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measured camera directions and J2000 star directions of identified clusters."""
        xy = np.column_stack([np.asarray(cl["x"])[rows], np.asarray(cl["y"])[rows]])
        hip = np.asarray(cl["hip"])[rows]
        at = np.clip(np.searchsorted(self.sorted, hip), 0, len(self.sorted) - 1)
        keep = self.sorted[at] == hip
        r = self.los[self.order[at[keep]]].reshape(-1, 3)
        # The core's inverse camera model: the same iteration as Camera.unproject, in Rust.
        return np.asarray(self.core_camera.unproject(xy[keep])).reshape(-1, 3), r


class ReferenceMountFilter:
    """The plain reference of farnav-core's ``sparse_mount`` filter (``_core.SparseMountFilter``),
    in numpy and scipy, with the same interface; ``tests/test_sparse_mount.py`` holds the two
    equal. :class:`ColdStart` uses it with ``mount_filter="reference"``.

    Args:
        camera: the camera model.
        lookup: the catalog's directions by Hipparcos number.
        q_cam_from_body_prior: the a-priori mount (x, y, z, w).
        config: the cold-start parameters.
    """

    def __init__(self, camera: Camera, lookup: _StarLookup, q_cam_from_body_prior,
                 config: ColdStartConfig):
        self.camera = camera
        self.config = config
        self._stars = lookup
        self.mount = _rot(q_cam_from_body_prior)
        self._sigma_rad = config.centroid_sigma_px / camera.fx
        self.information = np.eye(3) / math.radians(config.mount_sigma0_deg) ** 2
        self.verified = False
        self.dark_frames = 0
        self._votes: list[np.ndarray] = []

    @property
    def q_cam_from_body(self) -> np.ndarray:
        return self.mount.as_quat()

    def set_mount(self, q_cam_from_body, sigma_rad: float) -> None:
        self.mount = _rot(q_cam_from_body)
        self.information = np.eye(3) / sigma_rad ** 2
        self._votes.clear()

    def core_attitude(self, q_core_mount, q_body_from_j2000) -> np.ndarray:
        return (_rot(q_core_mount).inv() * self.mount * _rot(q_body_from_j2000)).as_quat()

    def mount_sigma_arcsec(self) -> float:
        """1-sigma uncertainty of the mount along its worst axis, arcsec."""
        cov = np.linalg.inv(self.information)
        return float(math.sqrt(max(np.linalg.eigvalsh(cov)))) / ARCSEC_RAD

    def step(self, q_body_from_j2000, result, q_core_mount_before, q_core_mount_after) -> dict:
        d_core = _rot(q_core_mount_after) * _rot(q_core_mount_before).inv()
        cl = result.clusters
        stars = np.flatnonzero(np.asarray(cl["hip"]) > 0)
        q_ab = _rot(result.q_aberration)
        q_tel = _rot(q_body_from_j2000)
        # The core's own mount step is taken when its fit had stars enough; with fewer its
        # start-up schedule would jump to a few-star measurement, which the filter below
        # weighs against what earlier frames taught instead.
        if result.attitude_updated and int(result.n_stars) >= self.config.core_trust_stars:
            self.mount = d_core * self.mount
        if stars.size:
            self.dark_frames = 0
            self.verified = True
            self._filter(cl, stars, q_ab, q_tel)
        else:
            self._dark_frame(cl, q_ab, q_tel)
        q_cam = self.mount * q_tel
        out = {"q_cam_from_j2000": q_cam.as_quat(), "los_j2000": None}
        if result.target_found:
            r_cam = self.camera.unproject(np.array([[result.target_x, result.target_y]]))
            out["los_j2000"] = q_cam.inv().apply(r_cam[0])
        out["q_cam_from_body"] = self.mount.as_quat()
        out["mount_sigma_arcsec"] = self.mount_sigma_arcsec()
        return out

    def _filter(self, cl: dict, rows: np.ndarray, q_ab: Rotation, q_tel: Rotation) -> None:
        """One step of the mount filter: each identified star gives two constraints on the
        small rotation ``theta`` (camera frame) of ``M <- exp(theta) M``."""
        u, r = self._stars.dirs(cl, rows)
        if not len(u):
            return
        drift = (self.config.mount_drift_arcsec * ARCSEC_RAD) ** 2
        self.information = np.linalg.inv(np.linalg.inv(self.information) + drift * np.eye(3))
        p = (q_ab.inv() * self.mount * q_tel).apply(r)
        # Gate: a star the mount's uncertainty cannot explain is a wrong identification.
        res = np.linalg.norm(u - p, axis=1)
        gate = max(self.config.gate_px / self.camera.fx,
                   3.0 * self.mount_sigma_arcsec() * ARCSEC_RAD)
        ok = res <= gate
        if not ok.any():
            return
        u, p = u[ok], p[ok]
        # u - p = theta x p = A theta with A = -[p]x; for unit p, A^T A = 1 - p p^T and
        # A^T (u - p) = p x u.
        w = 1.0 / self._sigma_rad ** 2
        h = w * (len(p) * np.eye(3) - p.T @ p)
        g = w * np.cross(p, u).sum(axis=0)
        theta = np.linalg.solve(self.information + h, g)
        self.information = self.information + h
        self.mount = Rotation.from_rotvec(theta) * self.mount

    def _dark_frame(self, cl: dict, q_ab: Rotation, q_tel: Rotation) -> None:
        """A frame with telemetry but no star identified: count it, and let the offsets from
        its brightest predicted stars to its unexplained clusters vote for a mount shift."""
        cls = np.asarray(cl["class"])
        free = cls == 0  # neither star, nor target, nor hot spot
        x = np.asarray(cl["x"], dtype=float)[free]
        y = np.asarray(cl["y"], dtype=float)[free]
        if x.size == 0:
            return
        self.dark_frames += 1
        if self.dark_frames >= self.config.check_frames:
            self.verified = False
        q_app = q_ab.inv() * self.mount * q_tel
        cam = self.camera
        d = q_app.apply(self._stars.los)
        vis = np.flatnonzero(d[:, 2] > 0.5)
        px = cam.project(d[vis])
        on = np.flatnonzero(cam.in_image(px, -self.config.vote_radius_px))
        if not on.size:
            return
        # Only the brightest predicted stars: as many as a short exposure can show.
        on = on[np.argsort(self._stars.mag[vis[on]], kind="stable")][:self.config.vote_stars]
        pred = px[on]
        off = (np.column_stack([x, y])[:, None, :] - pred[None, :, :]).reshape(-1, 2)
        off = off[np.hypot(off[:, 0], off[:, 1]) <= self.config.vote_radius_px]
        self._votes.append(off)
        del self._votes[:-self.config.vote_frames]
        self._try_votes()

    def _try_votes(self) -> None:
        if len(self._votes) < 3:
            return
        bin_px = 2.0
        r = self.config.vote_radius_px
        edges = np.arange(-r, r + bin_px, bin_px)
        hist = np.zeros((len(edges) - 1, len(edges) - 1))
        frames = np.zeros_like(hist)
        for off in self._votes:
            h, _, _ = np.histogram2d(off[:, 0], off[:, 1], bins=[edges, edges])
            # Smooth over neighbour bins: an offset near a bin edge still counts.
            hs = h.copy()
            hs[1:] += h[:-1]
            hs[:-1] += h[1:]
            hs2 = hs.copy()
            hs2[:, 1:] += hs[:, :-1]
            hs2[:, :-1] += hs[:, 1:]
            hist += hs2
            frames += hs2 > 0
        i, j = np.unravel_index(int(np.argmax(hist)), hist.shape)
        if hist[i, j] < self.config.vote_min or frames[i, j] < self.config.vote_min_frames:
            return
        # The peak must stand out: no other cell away from it with half its votes.
        far = np.ones_like(hist, dtype=bool)
        far[max(0, i - 3):i + 4, max(0, j - 3):j + 4] = False
        if far.any() and hist[far].max() > 0.5 * hist[i, j]:
            return
        dx = 0.5 * (edges[i] + edges[i + 1])
        dy = 0.5 * (edges[j] + edges[j + 1])
        # Refine with the offsets in the winning cell.
        allv = np.concatenate(self._votes)
        near = np.hypot(allv[:, 0] - dx, allv[:, 1] - dy) <= 1.5 * bin_px
        if np.count_nonzero(near) >= self.config.vote_min:
            dx, dy = np.median(allv[near], axis=0)
        if math.hypot(dx, dy) < 1.0:
            return
        cam = self.camera
        c = np.array([[cam.principal_point[0], cam.principal_point[1]]])
        a = cam.unproject(c)[0]
        b = cam.unproject(c + np.array([[dx, dy]]))[0]
        rot, _ = Rotation.align_vectors(b[None, :], a[None, :])
        self.mount = rot * self.mount
        self.information = np.eye(3) / (2.0 * bin_px / cam.fx) ** 2
        self._votes.clear()
        self.dark_frames = 0


MOUNT_FILTERS = ("core", "reference")
"""The implementations of the sparse-star mount filter :class:`ColdStart` can run: farnav-core's
``sparse_mount`` or :class:`ReferenceMountFilter`."""

DEFAULT_MOUNT_FILTER = "core"
"""The one :class:`ColdStart` runs when not told (the tests set ``"reference"`` to compare)."""


class ColdStart:
    """The ground segment's aid to the core: attitude for frames without telemetry attitude,
    the mount when the a-priori one is degrees off, and a mount filter that learns from one or
    two identified stars a frame.

    The core is given ``q_body = M_core^-1 * q_cam_guess`` (``M_core`` its own mount estimate),
    so that its prior camera attitude is the guess whatever its mount filter holds; the core's
    own refinement on the frame (its mount moving from ``M_core`` to ``M_core'``) is applied to
    the effective mount ``M`` on frames with telemetry attitude: the reported mount is ``M``.

    A frame with telemetry attitude, once the mount is verified, runs in the core's
    ``SparseMountFilter`` alone (the mount step, the star update or the dark-frame votes, the
    reported attitude and line of sight); lost-in-space, the stack and the frames without
    telemetry attitude stay here.

    Args:
        camera: the camera model.
        database: the lost-in-space database of this camera (None: no lost-in-space).
        stars: the star table the core identifies against (for the mount filter and votes).
        q_cam_from_body_prior: the a-priori mount of camera.toml (x, y, z, w).
        config: the cold-start parameters (the pipeline TOML's ``[cold_start]`` table).
        detect: ``image -> clusters`` (dict with ``x``, ``y``, ``peak``, ``n_pixels``), the
            core's detector, run before the core only on frames that need lost-in-space.
        mount_filter: ``"core"`` (farnav-core's) or ``"reference"``
            (:class:`ReferenceMountFilter`); default :data:`DEFAULT_MOUNT_FILTER`.
        max_clusters: clusters a frame the core's filter holds (default: the core capacity of
            this camera, :func:`farnav.pipeline.capacities_for`).
    """

    def __init__(self, camera: Camera, database: StarDatabase | None, stars,
                 q_cam_from_body_prior, config: ColdStartConfig | None = None, detect=None,
                 *, mount_filter: str | None = None, max_clusters: int | None = None):
        from . import _core
        from .pipeline import capacities_for, core_camera

        mount_filter = mount_filter or DEFAULT_MOUNT_FILTER
        if mount_filter not in MOUNT_FILTERS:
            raise ConfigError(f"mount_filter {mount_filter!r} is not one of "
                              f"{', '.join(MOUNT_FILTERS)}", field="mount_filter")
        self.camera = camera
        self._core_camera = core_camera(camera)
        self.db = database
        self.config = config or ColdStartConfig()
        self._detect = detect
        self._stars = _StarLookup(stars, self._core_camera)
        if mount_filter == "core":
            n = max_clusters if max_clusters is not None else capacities_for(camera)["max_clusters"]
            self._mf = _core.SparseMountFilter(
                self.config.filter_dict(), self._core_camera, self._stars.hip.astype(float),
                self._stars.los, self._stars.mag, np.asarray(q_cam_from_body_prior, dtype=float),
                int(n))
        else:
            self._mf = ReferenceMountFilter(camera, self._stars, q_cam_from_body_prior,
                                            self.config)
        self._stack: list[tuple[np.ndarray, np.ndarray, Rotation]] = []
        self._last: list[tuple[float, np.ndarray]] = []

    @property
    def mount(self) -> Rotation:
        """The mount ``M`` (q_cam_from_body)."""
        return _rot(self._mf.q_cam_from_body)

    @property
    def verified(self) -> bool:
        """The mount is confirmed since the last check became due."""
        return bool(self._mf.verified)

    def mount_sigma_arcsec(self) -> float:
        """1-sigma uncertainty of the mount along its worst axis, arcsec."""
        return float(self._mf.mount_sigma_arcsec())

    # -- before the core --

    def before(self, image: np.ndarray, t_j2000_s: float, q_body_from_j2000,
               q_core_mount) -> FrameAid:
        """The attitude to give the core for this frame."""
        if q_body_from_j2000 is None:
            return self._without_attitude(image, t_j2000_s, _rot(q_core_mount))
        aid_source, n = "telemetry", 0
        if self.config.enabled and self.db is not None and not self._mf.verified:
            q_tel = _rot(q_body_from_j2000)
            cl = self._clusters(image)
            sol, how = self._solve(cl, q_tel)
            if sol is not None:
                n = sol.n_matches
                m_lis = _rot(sol.q_cam_from_j2000) * q_tel.inv()
                if (m_lis * self.mount.inv()).magnitude() * self.camera.fx > (
                        self.config.mount_check_px):
                    self._mf.set_mount(m_lis.as_quat(), self.config.lis_sigma_arcsec * ARCSEC_RAD)
                    aid_source = how
                self._mf.verified = True
        q_feed = self._mf.core_attitude(q_core_mount, q_body_from_j2000)
        return FrameAid(np.asarray(q_feed), aid_source, n)

    def _clusters(self, image: np.ndarray) -> dict:
        if self._detect is None:
            return {"x": np.empty(0), "y": np.empty(0), "peak": np.empty(0),
                    "n_pixels": np.empty(0)}
        return self._detect(image)

    def _solve(self, cl: dict, q_tel: Rotation | None) -> tuple[Solution | None, str]:
        xy = np.column_stack([cl["x"], cl["y"]])
        b = np.asarray(cl["peak"], dtype=float) * np.asarray(cl["n_pixels"], dtype=float)
        sol = self.db.solve(xy, b) if len(xy) >= 4 else None
        if sol is not None and sol.n_matches >= self.config.min_matches:
            return sol, "lost_in_space"
        if q_tel is None:
            return None, "none"
        # Stack this frame with the previous ones, joined by the telemetry's relative rotation.
        self._stack.append((xy, b, q_tel))
        del self._stack[:-self.config.stack_frames]
        if len(self._stack) < 2:
            return None, "none"
        sol = self._solve_stack()
        if sol is not None and sol.n_matches >= self.config.min_matches:
            return sol, "stacked"
        return None, "none"

    def _solve_stack(self) -> Solution | None:
        """Lost-in-space on the union of the stacked frames in the last frame's pinhole frame."""
        q_ref = self._stack[-1][2]
        cam = self.camera
        mount = self.mount
        pts, bright, count = [], [], []
        for xy, b, q_tel in self._stack:
            d = cam.unproject(xy)
            # Camera k to the last camera through the body: M q_ref q_k^-1 M^-1.
            rel = mount * q_ref * q_tel.inv() * mount.inv()
            d0 = rel.apply(d)
            ok = d0[:, 2] > 0
            uv = np.column_stack([cam.fx * d0[ok, 0] / d0[ok, 2], cam.fx * d0[ok, 1] / d0[ok, 2]])
            for p, bb in zip(uv, b[ok]):
                if pts:
                    dist = np.hypot(*(np.asarray(pts) - p).T)
                    i = int(np.argmin(dist))
                    if dist[i] < self.config.stack_merge_px:
                        count[i] += 1
                        bright[i] = max(bright[i], bb)
                        continue
                pts.append(p)
                bright.append(bb)
                count.append(1)
        if len(pts) < 4:
            return None
        uv = np.asarray(pts)
        rank = np.asarray(count) * 1e6 + np.asarray(bright) / max(max(bright), 1e-12)
        order = np.argsort(-rank, kind="stable")
        half_w = max(cam.width / 2.0, float(np.max(np.abs(uv[:, 0]))) + 2.0)
        half_h = max(cam.height / 2.0, float(np.max(np.abs(uv[:, 1]))) + 2.0)
        return self.db.solve_pinhole(np.column_stack([uv[order], rank[order]]),
                                     width=int(2 * half_w) + 1, height=int(2 * half_h) + 1)

    def _without_attitude(self, image, t: float, m_core: Rotation) -> FrameAid:
        if self.config.enabled and self.db is not None:
            sol, how = self._solve(self._clusters(image), None)
            if sol is not None:
                q = _rot(sol.q_cam_from_j2000)
                return FrameAid((m_core.inv() * q).as_quat(), how, sol.n_matches)
        q = self._propagate(t)
        if q is None:
            return FrameAid(None, "none")
        return FrameAid((m_core.inv() * q).as_quat(), "propagated")

    def _propagate(self, t: float) -> Rotation | None:
        """The camera attitude at ``t`` at the rate of the last two frames (constant rate)."""
        if not self._last:
            return None
        t1, q1 = self._last[-1][0], _rot(self._last[-1][1])
        if len(self._last) < 2:
            return q1
        t0, q0 = self._last[-2][0], _rot(self._last[-2][1])
        if not t1 > t0:
            return q1
        rate = (q1 * q0.inv()).as_rotvec() / (t1 - t0)
        return Rotation.from_rotvec(rate * (t - t1)) * q1

    # -- after the core --

    def after(self, t_j2000_s: float, q_body_from_j2000, aid: FrameAid, result,
              q_core_mount_before, q_core_mount_after) -> dict:
        """Learn from the core's result; returns the values to report: ``q_cam_from_j2000``,
        ``los_j2000`` (or None to keep the core's), ``q_cam_from_body`` and
        ``mount_sigma_arcsec``."""
        if q_body_from_j2000 is not None:
            out = self._mf.step(q_body_from_j2000, result, q_core_mount_before,
                                q_core_mount_after)
            q_cam = out["q_cam_from_j2000"]
        else:
            out = self._after_without_attitude(result)
            q_cam = (out["q_cam_from_j2000"] if out["q_cam_from_j2000"] is not None
                     else np.asarray(result.q_cam_from_j2000))
            out["mount_sigma_arcsec"] = self.mount_sigma_arcsec()
        self._last.append((t_j2000_s, q_cam))
        del self._last[:-2]
        return out

    def _after_without_attitude(self, result) -> dict:
        """No telemetry: the attitude is the fit to this frame's identified stars."""
        out = {"q_cam_from_j2000": None, "los_j2000": None}
        cl = result.clusters
        stars = np.flatnonzero(np.asarray(cl["hip"]) > 0)
        if stars.size >= 2:
            u, r = self._stars.dirs(cl, stars)
            rot, _ = Rotation.align_vectors(u, r)
            q_cam = _rot(result.q_aberration) * rot
            out["q_cam_from_j2000"] = q_cam.as_quat()
            if result.target_found:
                r_cam = self.camera.unproject(np.array([[result.target_x, result.target_y]]))
                out["los_j2000"] = q_cam.inv().apply(r_cam[0])
        out["q_cam_from_body"] = self.mount.as_quat()
        return out
