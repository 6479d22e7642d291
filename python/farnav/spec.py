"""The sequence format contract (``shared/spec/sequence-format.md``, version 1) in one place.

Column names, time conversion, camera.toml reading and writing, and atomic file output are shared
by the tracker, the simulator and the evaluator, so that all of them read and write exactly the
same files as outside tools do.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import tempfile
import datetime
import tomllib
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import erfa
import numpy as np

from .camera import Camera
from .errors import ConfigError, OutputError, SequenceError

FORMAT_VERSION = 1

TELEMETRY_COLUMNS = (
    "frame", "time_utc",
    "q_body_from_j2000_x", "q_body_from_j2000_y", "q_body_from_j2000_z", "q_body_from_j2000_w",
    "v_j2000_x", "v_j2000_y", "v_j2000_z",
)
RESULTS_COLUMNS = (
    "frame", "time_utc", "target_found", "target_x", "target_y",
    "los_j2000_x", "los_j2000_y", "los_j2000_z",
    "q_cam_from_j2000_x", "q_cam_from_j2000_y", "q_cam_from_j2000_z", "q_cam_from_j2000_w",
    "n_clusters", "n_stars", "n_hotspots",
)
TRUTH_COLUMNS = (
    "frame", "time_utc", "target_visible", "target_x", "target_y",
    "los_x", "los_y", "los_z",
    "q_cam_from_j2000_x", "q_cam_from_j2000_y", "q_cam_from_j2000_z", "q_cam_from_j2000_w",
    "range_m",
)
HOTSPOT_COLUMNS = ("x", "y")
ORBIT_COLUMNS = ("time_utc", "r_j2000_x", "r_j2000_y", "r_j2000_z",
                 "v_j2000_x", "v_j2000_y", "v_j2000_z")
MANEUVER_COLUMNS = ("time_utc", "dv_rtn_x", "dv_rtn_y", "dv_rtn_z")
NAV_COLUMNS = (
    "time_utc", "r_rtn_x", "r_rtn_y", "r_rtn_z", "v_rtn_x", "v_rtn_y", "v_rtn_z",
    "sigma_r_rtn_x", "sigma_r_rtn_y", "sigma_r_rtn_z", "range_m", "sigma_range_m",
    "measurement_used", "status",
)
NAV_TRUTH_COLUMNS = (
    "r_target_rtn_x", "r_target_rtn_y", "r_target_rtn_z",
    "v_target_rtn_x", "v_target_rtn_y", "v_target_rtn_z",
    "r_chaser_j2000_x", "r_chaser_j2000_y", "r_chaser_j2000_z",
    "v_chaser_j2000_x", "v_chaser_j2000_y", "v_chaser_j2000_z",
)
"""Navigation truth columns of ``truth.csv`` (simulated sequences)."""

# The process's umask, read once at import (setting it is the only portable way to read it,
# and doing so later could race with threads creating files).
_UMASK = os.umask(0o022)
os.umask(_UMASK)

QUATERNION_NORM_RANGE = (0.5, 1.5)
"""Open interval of accepted norms of an input quaternion (telemetry, camera.toml, truth, the
core): inside it a quaternion is normalised, as the sequence format requires of readers; outside
it (a zero, a wrong column, a scale factor) it is an error. The core's ``quat_from_xyzw`` applies
the same interval."""


def quaternion_norm_ok(norm: float) -> bool:
    """Whether a quaternion of this norm is accepted (and normalised); see
    :data:`QUATERNION_NORM_RANGE`."""
    lo, hi = QUATERNION_NORM_RANGE
    return bool(lo < norm < hi)


def os_reason(exc: OSError) -> str:
    """The cause of an OS error in words, without the path (the message names it once)."""
    if isinstance(exc, IsADirectoryError):
        return "is a directory, not a file"
    if isinstance(exc, NotADirectoryError):
        return "a parent of the path is a file, not a directory"
    return (exc.strerror or exc.__class__.__name__).lower()


def os_error(exc: OSError, path: str | Path, what: str) -> SequenceError:
    """An OS error on ``path`` as a farnav error naming the path (``what``: "cannot read")."""
    return SequenceError(f"{what}: {os_reason(exc)}", path=path)


# J2000.0 = 2000-01-01T12:00:00 TT, as a two-part Julian date.
_J2000_JD = 2451545.0
_DAY_S = 86400.0


def _utc_fields(text: str) -> tuple[int, int, int, int, int, float]:
    """(year, month, day, hour, minute, second) of an ISO 8601 UTC time with a trailing ``Z``."""
    s = text.strip()
    if not s.endswith("Z") or "T" not in s:
        raise ValueError(f"'{text}' is not ISO 8601 UTC with a trailing Z")
    date, clock = s[:-1].split("T", 1)
    try:
        year, month, day = (int(v) for v in date.split("-"))
        hh, mm, ss = clock.split(":")
        hour, minute, sec = int(hh), int(mm), float(ss)
    except ValueError as exc:
        raise ValueError(f"'{text}' is not ISO 8601 UTC with a trailing Z") from exc
    if not (0 <= hour < 24 and 0 <= minute < 60 and 0.0 <= sec < 61.0):
        raise ValueError(f"'{text}' has an out-of-range clock")
    try:
        datetime.date(year, month, day)
    except ValueError as exc:
        raise ValueError(f"'{text}' is not a calendar date ({exc})") from None
    return year, month, day, hour, minute, sec


ERFA_RANGE_WARNING = (
    "a time lies outside ERFA's table of UTC leap seconds (before 1960 or years after its last "
    "entry): UTC is converted with the nearest known offset, which may be off by seconds")
"""The one warning that replaces ERFA's "dubious year" warnings of every conversion."""


@contextlib.contextmanager
def _erfa_dubious_years() -> Iterator[None]:
    """ERFA's "dubious year" warnings (several per conversion) as one :data:`ERFA_RANGE_WARNING`."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", erfa.ErfaWarning)
        yield
    dubious = False
    for w in caught:
        if issubclass(w.category, erfa.ErfaWarning):
            dubious = True
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if dubious:
        warnings.warn(ERFA_RANGE_WARNING, stacklevel=3)


def parse_utc(text: str) -> float:
    """Parse one ISO 8601 UTC time (``2012-04-25T12:18:54.000Z``) to TT seconds since J2000.0.

    Raises:
        ValueError: the text is not an ISO 8601 UTC time with a trailing ``Z``.
    """
    fields = _utc_fields(text)
    with _erfa_dubious_years():
        utc1, utc2 = erfa.dtf2d("UTC", *fields)
        tai1, tai2 = erfa.utctai(utc1, utc2)
        tt1, tt2 = erfa.taitt(tai1, tai2)
    return float(((tt1 - _J2000_JD) + tt2) * _DAY_S)


def parse_utc_many(texts: Sequence[str]) -> np.ndarray:
    """:func:`parse_utc` of every text, by one ERFA call per step (the same values).

    Raises:
        ValueError: some text is not a valid time (which one: see :func:`parse_utc`).
    """
    fields = np.array([_utc_fields(t) for t in texts], dtype=np.float64).reshape(-1, 6)
    iy, im, iday, ihr, imn = (fields[:, k].astype(np.int64) for k in range(5))
    with _erfa_dubious_years():
        try:
            utc1, utc2 = erfa.dtf2d("UTC", iy, im, iday, ihr, imn, fields[:, 5])
        except erfa.ErfaError as exc:
            raise ValueError(str(exc)) from None
        tai1, tai2 = erfa.utctai(utc1, utc2)
        tt1, tt2 = erfa.taitt(tai1, tai2)
    return ((np.asarray(tt1) - _J2000_JD) + np.asarray(tt2)) * _DAY_S


def format_utc(t_j2000_s: float) -> str:
    """Format TT seconds since J2000.0 as ISO 8601 UTC with millisecond precision and a ``Z``."""
    days = t_j2000_s / _DAY_S
    with _erfa_dubious_years():
        tai1, tai2 = erfa.tttai(_J2000_JD, days)
        utc1, utc2 = erfa.taiutc(tai1, tai2)
        year, month, day, hmsf = erfa.d2dtf("UTC", 3, utc1, utc2)
    h, m, s, f = (int(v) for v in hmsf)
    return f"{int(year):04d}-{int(month):02d}-{int(day):02d}T{h:02d}:{m:02d}:{s:02d}.{f:03d}Z"


def julian_epoch_year(t_j2000_s: float) -> float:
    """Julian epoch (e.g. 2012.31) of TT seconds since J2000.0, for proper-motion propagation."""
    return 2000.0 + t_j2000_s / (365.25 * _DAY_S)


def normalise_quaternion(q: Sequence[float], *, path: Path, row: int, field: str) -> np.ndarray:
    """Return ``q`` (x, y, z, w) as a unit float64 array, or raise naming the row and field."""
    arr = np.asarray(q, dtype=float)
    norm = float(np.linalg.norm(arr))
    if arr.shape != (4,) or not np.all(np.isfinite(arr)) or not quaternion_norm_ok(norm):
        lo, hi = QUATERNION_NORM_RANGE
        raise SequenceError(f"quaternion {list(q)} (x, y, z, w) has norm {norm:.6g}: readers "
                            f"normalise norms in ({lo}, {hi}), this is not a rotation",
                            path=path, row=row, field=field)
    return arr / norm


def read_toml(path: Path, what: str, error: type[ConfigError] = ConfigError) -> dict:
    """A TOML file's document; every failure is an ``error`` naming the file: missing (``what
    is missing``), a directory or unreadable, not UTF-8, or not TOML (the parser's line and
    column)."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise error(f"{what} is missing", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"not valid TOML: {exc}", path=path) from None
    except UnicodeDecodeError:
        raise error("not a UTF-8 text file (TOML)", path=path) from None
    except OSError as exc:
        raise error(f"cannot read the {what}: {os_reason(exc)}", path=path) from None


def read_camera_toml(path: str | Path) -> tuple[Camera, np.ndarray]:
    """Read ``camera.toml``: the camera model and the a-priori ``q_cam_from_body`` (x, y, z, w)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise SequenceError("camera.toml is missing", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path=path) from None
    except UnicodeDecodeError:
        raise ConfigError("not a UTF-8 text file (TOML)", path=path) from None
    except OSError as exc:
        raise os_error(exc, path, "cannot read camera.toml") from None
    cam = doc.get("camera")
    if not isinstance(cam, dict):
        raise ConfigError("missing [camera] table", path=path, field="camera")
    try:
        camera = Camera.from_dict(cam)
    except (KeyError, TypeError, ValueError) as exc:
        field = exc.args[0] if isinstance(exc, KeyError) else getattr(exc, "field", None)
        reason = "missing key" if isinstance(exc, KeyError) else str(exc)
        raise ConfigError(f"invalid [camera]: {reason}", path=path,
                          field=f"camera.{field}" if field else None) from None
    mounting = doc.get("mounting", {})
    q = mounting.get("q_cam_from_body", [0.0, 0.0, 0.0, 1.0])
    try:
        q_arr = np.asarray(q, dtype=float)
        ok = (q_arr.shape == (4,) and bool(np.all(np.isfinite(q_arr)))
              and quaternion_norm_ok(float(np.linalg.norm(q_arr))))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(f"{q!r} is not a unit quaternion (x, y, z, w)", path=path,
                          field="mounting.q_cam_from_body")
    return camera, q_arr / np.linalg.norm(q_arr)


def write_camera_toml(path: str | Path, camera: Camera, q_cam_from_body: Sequence[float]) -> None:
    """Write ``camera.toml`` in the spec's layout, atomically."""
    q = [float(v) for v in q_cam_from_body]
    c = camera
    text = (
        "[camera]\n"
        f"width = {c.width}\n"
        f"height = {c.height}\n"
        f"principal_point = [{c.principal_point[0]!r}, {c.principal_point[1]!r}]\n"
        f"focal_length_mm = {c.focal_length_mm!r}\n"
        f"pixel_size_um = [{c.pixel_size_um[0]!r}, {c.pixel_size_um[1]!r}]\n"
        f"radial = [{c.radial[0]!r}, {c.radial[1]!r}, {c.radial[2]!r}]\n"
        f"tangential = [{c.tangential[0]!r}, {c.tangential[1]!r}]\n"
        f"saturation = {_toml_number(c.saturation)}\n"
        "\n[mounting]\n"
        f"q_cam_from_body = [{q[0]!r}, {q[1]!r}, {q[2]!r}, {q[3]!r}]\n"
    )
    with atomic_write(path) as fh:
        fh.write(text)


def _toml_number(value: float) -> str:
    """An integral float as a TOML integer (``4095``), anything else as a float."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", **kwargs) -> Iterator[io.IOBase]:
    """Open a temporary file next to ``path`` and move it over ``path`` only on success.

    A crash or exception leaves any earlier ``path`` untouched and no partial file behind. The
    file gets the permissions a plain ``open`` would give it (``0o666`` less the umask), not the
    owner-only ones of a temporary file.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError("is a directory; give a file path", path=path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write in {path.parent}: {os_reason(exc)}",
                          path=path) from None
    with contextlib.suppress(OSError):
        os.fchmod(fd, 0o666 & ~_UMASK)
    if "b" not in mode:
        kwargs.setdefault("newline", "")
        kwargs.setdefault("encoding", "utf-8")
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise OutputError(f"cannot replace the file: {os_reason(exc)}",
                              path=path) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def format_float(value: float | None, digits: int = 10) -> str:
    """Format a float for CSV: empty for None or NaN, else up to ``digits`` significant digits."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return f"{value:.{digits}g}"


def read_csv_rows(path: str | Path, required: Sequence[str], *,
                  error: type[SequenceError] = SequenceError) -> list[dict[str, str]]:
    """Read a CSV with a header, checking that the ``required`` columns exist.

    Extra columns are kept and may be ignored by the caller, as the spec requires.
    """
    path = Path(path)
    try:
        # utf-8-sig: spreadsheet exports start with a byte-order mark, which is not part of the
        # first column's name.
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = [c for c in required if c not in header]
            if missing:
                raise error(f"missing column(s) {', '.join(missing)}", path=path,
                            field=missing[0])
            return list(reader)
    except FileNotFoundError:
        raise error("file is missing", path=path) from None
    except UnicodeDecodeError:
        raise error("not a UTF-8 text CSV file", path=path) from None
    except OSError as exc:
        raise error(f"cannot read: {os_reason(exc)}", path=path) from None
