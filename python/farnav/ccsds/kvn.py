"""CCSDS KVN messages: constants, the error, epochs and time systems, KVN blocks, data lines
and segments, shared by the AEM and OEM readers."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path

import erfa
import numpy as np

from ..errors import InputError, SequenceError
from ..spec import format_utc


AEM_VERSIONS = ("2.0",)
"""Accepted ``CCSDS_AEM_VERS`` (504.0-B-2)."""

OEM_VERSIONS = ("2.0", "3.0")
"""Accepted ``CCSDS_OEM_VERS`` (502.0-B-2 and 502.0-B-3: the same KVN ephemeris lines)."""

FRAME = "EME2000"
"""The one inertial frame accepted (the spec's J2000)."""

DEFAULT_HERMITE_DEGREE = 7
"""Orbit interpolation degree when a message gives no ``INTERPOLATION_DEGREE``."""

EPOCH_TOLERANCE_S = 1e-6
"""A time this close to a coverage edge is inside: epochs written to the microsecond, read back
as TT seconds since J2000.0 (resolution 6e-8 s), must cover the times they were written for."""

QUATERNION_NORM_TOLERANCE = 0.01
"""Largest accepted | |q| - 1 | of a message quaternion (as for telemetry.csv)."""

_TT_MINUS_TAI_S = 32.184
_TAI_MINUS_GPS_S = 19.0
_J2000_JD = 2451545.0
_DAY_S = 86400.0
_TIME_SYSTEMS = ("UTC", "TAI", "TT", "GPS")
_ORBIT_INTERPOLATIONS = ("HERMITE", "LAGRANGE")
_ATTITUDE_INTERPOLATIONS = ("LINEAR", "SLERP", "LAGRANGE", "HERMITE")


class CcsdsError(SequenceError):
    """A CCSDS message that farnav cannot use: names the file, the line and the keyword.

    Attributes:
        line: 1-based line of the file, or None.
        keyword: the KVN keyword (or data column) concerned, or None.
    """

    def __init__(self, message: str, *, path: str | Path | None = None,
                 line: int | None = None, keyword: str | None = None):
        InputError.__init__(self, message, path=path, field=keyword)
        self.line = line
        self.keyword = keyword
        where = [str(self.path)] if self.path is not None else []
        if line is not None:
            where.append(f"line {line}")
        if keyword is not None:
            where.append(f"keyword {keyword}")
        prefix = ", ".join(where)
        self.args = (f"{prefix}: {message}" if prefix else message,)


# ------------------------------------------------------------------------------------------
# Time


def _tt_from_fields(path: Path, year: np.ndarray, month: np.ndarray, day: np.ndarray,
                    sod: np.ndarray, time_system: str) -> np.ndarray:
    """TT seconds since J2000.0 of calendar dates and seconds of day in ``time_system``.

    The TAI - UTC offset is constant within a UTC day (a leap second ends the day), so one ERFA
    call per distinct day converts every epoch, including those in a leap second (sod >= 86400).
    """
    key = (year.astype(np.int64) * 10000 + month.astype(np.int64) * 100 + day.astype(np.int64))
    uniq, inv = np.unique(key, return_inverse=True)
    day_tt = np.empty(len(uniq))
    for i, k in enumerate(uniq.tolist()):
        y, m, d = k // 10000, (k // 100) % 100, k % 100
        try:
            if time_system == "UTC":
                u1, u2 = erfa.dtf2d("UTC", y, m, d, 0, 0, 0.0)
                a1, a2 = erfa.utctai(u1, u2)
            else:
                a1, a2 = erfa.dtf2d("", y, m, d, 0, 0, 0.0)
                if time_system == "TAI":
                    pass
                elif time_system == "GPS":
                    a2 = a2 + _TAI_MINUS_GPS_S / _DAY_S
                else:  # TT: back to TAI so that the sum below is uniform
                    a2 = a2 - _TT_MINUS_TAI_S / _DAY_S
        except (erfa.ErfaError, ValueError) as exc:
            raise CcsdsError(f"{y:04d}-{m:02d}-{d:02d} is not a valid date ({exc})",
                             path=path) from None
        t1, t2 = erfa.taitt(a1, a2)
        day_tt[i] = ((t1 - _J2000_JD) + t2) * _DAY_S
    return day_tt[inv] + sod


_EPOCH_RE = re.compile(
    r"^(\d{4})-(?:(\d{2})-(\d{2})|(\d{3}))T(\d{2}):(\d{2}):(\d{2}(?:\.\d*)?)Z?$")


def _epoch_fields(text: str) -> tuple[int, int, int, float] | None:
    """(year, month, day, second of day) of a CCSDS ASCII epoch, or None if it is not one."""
    m = _EPOCH_RE.match(text)
    if m is None:
        return None
    y, mo, d, doy, hh, mi, ss = m.groups()
    year = int(y)
    if doy is not None:
        try:
            dd = date.fromordinal(date(year, 1, 1).toordinal() + int(doy) - 1)
        except ValueError:
            return None
        if dd.year != year or int(doy) < 1:
            return None
        month, day = dd.month, dd.day
    else:
        month, day = int(mo), int(d)
    h, mi_, s = int(hh), int(mi), float(ss)
    if not (h < 24 and mi_ < 60 and s < 61.0):
        return None
    return year, month, day, h * 3600.0 + mi_ * 60.0 + s


def parse_epoch(text: str, time_system: str, *, path: Path, line: int | None,
                keyword: str) -> float:
    """One CCSDS epoch (``YYYY-MM-DDThh:mm:ss[.d]`` or ``YYYY-DDDThh:mm:ss[.d]``) to TT s."""
    f = _epoch_fields(text.strip())
    if f is None:
        raise CcsdsError(f"{text.strip()!r} is not a CCSDS epoch (YYYY-MM-DDThh:mm:ss.sss)",
                         path=path, line=line, keyword=keyword)
    return float(_tt_from_fields(path, *(np.array([v]) for v in f), time_system)[0])


def ccsds_epoch(time_utc: str) -> str:
    """The CCSDS form of a sequence-format time: the same digits without the trailing ``Z``."""
    s = time_utc.strip()
    return s[:-1] if s.endswith("Z") else s


def ccsds_epoch_from_tt(t_j2000_s: float) -> str:
    """TT seconds since J2000.0 as a CCSDS UTC epoch with microseconds."""
    days = t_j2000_s / _DAY_S
    tai1, tai2 = erfa.tttai(_J2000_JD, days)
    utc1, utc2 = erfa.taiutc(tai1, tai2)
    year, month, day, hmsf = erfa.d2dtf("UTC", 6, utc1, utc2)
    h, m, s, f = (int(v) for v in hmsf)
    return f"{int(year):04d}-{int(month):02d}-{int(day):02d}T{h:02d}:{m:02d}:{s:02d}.{f:06d}"


# ------------------------------------------------------------------------------------------
# KVN structure


@dataclass
class _Kvn:
    """The keywords of one header or metadata block: keyword -> (value, line)."""

    values: dict[str, tuple[str, int]] = field(default_factory=dict)
    comments: list[str] = field(default_factory=list)

    def get(self, key: str) -> str | None:
        v = self.values.get(key)
        return None if v is None else v[0]

    def line(self, key: str) -> int | None:
        v = self.values.get(key)
        return None if v is None else v[1]


def _line_of(text: bytes, offset: int) -> int:
    return text.count(b"\n", 0, offset) + 1


def _kvn_block(path: Path, text: bytes, start: int, stop: int, first_line: int) -> _Kvn:
    """Parse ``KEY = VALUE`` and ``COMMENT`` lines of ``text[start:stop]``."""
    out = _Kvn()
    for i, raw in enumerate(text[start:stop].split(b"\n")):
        line_no = first_line + i
        s = raw.decode("utf-8", "replace").strip()
        if not s:
            continue
        if s.startswith("COMMENT"):
            out.comments.append(s[7:].strip())
            continue
        key, eq, value = s.partition("=")
        key = key.strip()
        if not eq or not key or " " in key:
            raise CcsdsError(f"{s!r} is not a 'KEYWORD = value' line", path=path, line=line_no,
                             keyword=key.split()[0] if key else None)
        if key in out.values:
            raise CcsdsError("keyword given twice in one block", path=path, line=line_no,
                             keyword=key)
        out.values[key] = (value.strip(), line_no)
    return out


def _find_marker(text: bytes, marker: bytes, start: int, stop: int | None = None) -> int:
    """Offset of the first line ``marker`` (alone on its line) in ``text[start:stop]``, or -1."""
    stop = len(text) if stop is None else stop
    pos = start
    while True:
        i = text.find(marker, pos, stop)
        if i < 0:
            return -1
        j = i + len(marker)
        before = text[text.rfind(b"\n", 0, i) + 1:i]
        after_end = text.find(b"\n", j)
        after = text[j:after_end if after_end >= 0 else len(text)]
        if not before.strip() and not after.strip():
            return i
        pos = j


def _next_line(text: bytes, offset: int) -> int:
    """Offset of the line after the one containing ``offset`` (len(text) at the end)."""
    j = text.find(b"\n", offset)
    return len(text) if j < 0 else j + 1


def _read_text(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise CcsdsError("file is missing", path=path) from None
    except OSError as exc:
        raise CcsdsError(f"cannot read: {exc}", path=path) from None


def _check_version(path: Path, text: bytes, key: str, accepted: Sequence[str]) -> tuple[_Kvn, int]:
    """Header keywords and the offset of the first META_START; checks the version keyword."""
    meta = _find_marker(text, b"META_START", 0)
    if meta < 0:
        raise CcsdsError("no META_START: not a KVN ephemeris message", path=path,
                         line=_line_of(text, len(text)), keyword="META_START")
    header = _kvn_block(path, text, 0, meta, 1)
    first = next(iter(header.values), None)
    version = header.get(key)
    if version is None:
        kw = first if first is not None else key
        raise CcsdsError(f"the message does not start with {key}", path=path,
                         line=header.line(first) if first else 1, keyword=kw)
    if first != key:
        raise CcsdsError(f"{key} must be the first keyword", path=path, line=header.line(key),
                         keyword=key)
    if version not in accepted:
        raise CcsdsError(f"version {version} is not supported (accepted: {', '.join(accepted)})",
                         path=path, line=header.line(key), keyword=key)
    return header, meta


# ------------------------------------------------------------------------------------------
# Data lines


@dataclass
class _DataLines:
    """The data lines of one segment: epochs parsed, numbers parsed on demand.

    ``starts``/``ends`` are byte offsets of each data line in ``text``; ``lines`` the 1-based
    file lines; ``values`` the numbers after the epoch (NaN rows not yet parsed).
    """

    path: Path
    text: bytes
    starts: np.ndarray
    ends: np.ndarray
    lines: np.ndarray
    t_j2000_s: np.ndarray
    n_values: tuple[int, ...]
    columns: tuple[str, ...]
    values: np.ndarray
    parsed: np.ndarray

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """The numbers of data lines ``idx`` (parsing the lines not yet parsed)."""
        idx = np.asarray(idx, dtype=np.int64)
        todo = np.unique(idx[~self.parsed[idx]])
        width = self.values.shape[1]
        if len(todo) > max(1000, len(self.starts) // 8) and self._parse_all():
            return self.values[idx]
        for i in todo.tolist():
            raw = self.text[self.starts[i]:self.ends[i]].split()
            if len(raw) - 1 not in self.n_values:
                raise CcsdsError(
                    f"data line has {len(raw) - 1} numbers after the epoch, expected "
                    f"{' or '.join(map(str, self.n_values))} ({', '.join(self.columns)})",
                    path=self.path, line=int(self.lines[i]), keyword=self.columns[0])
            try:
                nums = [float(v) for v in raw[1:width + 1]]
            except ValueError:
                bad = next(k for k, v in enumerate(raw[1:width + 1]) if not _is_float(v))
                raise CcsdsError(f"{raw[bad + 1].decode('utf-8', 'replace')!r} is not a number",
                                 path=self.path, line=int(self.lines[i]),
                                 keyword=self.columns[bad]) from None
            if not all(math.isfinite(v) for v in nums):
                raise CcsdsError("data line has a non-finite number", path=self.path,
                                 line=int(self.lines[i]), keyword=self.columns[0])
            self.values[i, :len(nums)] = nums
            self.parsed[i] = True
        return self.values[idx]


    def _parse_all(self) -> bool:
        """Every line at once (numpy's text reader); False if some line is irregular."""
        import io
        import warnings

        width = min(self.n_values)
        region = self.text[self.starts[0]:self.ends[-1]]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                vals = np.loadtxt(io.BytesIO(region), usecols=range(1, width + 1),
                                  dtype=np.float64, ndmin=2)
        except ValueError:
            return False
        if vals.shape != (len(self.starts), width) or not np.all(np.isfinite(vals)):
            return False
        self.values[:, :width] = vals
        self.parsed[:] = True
        return True


def _is_float(v: bytes) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def _data_lines(path: Path, text: bytes, start: int, stop: int, time_system: str,
                n_values: tuple[int, ...], columns: tuple[str, ...]
                ) -> tuple[_DataLines, list[str]]:
    """The data lines of ``text[start:stop]`` (leading COMMENT lines returned separately).

    The epochs are read from a byte matrix when every line starts with an epoch of one length
    (the usual case); otherwise line by line, with the same result.
    """
    first_line = _line_of(text, start)
    comments: list[str] = []
    # Leading comments and blank lines.
    pos = start
    while pos < stop:
        end = text.find(b"\n", pos, stop)
        end = stop if end < 0 else end
        s = text[pos:end].strip()
        if s and not s.startswith(b"COMMENT"):
            break
        if s:
            comments.append(s[7:].strip().decode("utf-8", "replace"))
        pos = end + 1
    first_line += text.count(b"\n", start, min(pos, stop))
    buf = np.frombuffer(text, dtype=np.uint8, count=stop, offset=0)[pos:stop] if pos < stop \
        else np.zeros(0, np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], nl + 1))
    ends = np.concatenate((nl, [len(buf)]))
    line_no = first_line + np.arange(len(starts))
    # Drop blank lines ("" or "\r").
    length = ends - starts
    cr = np.zeros(len(starts), bool)
    nz = length > 0
    cr[nz] = buf[ends[nz] - 1] == 13
    keep = (length - cr) > 0
    starts, ends, line_no = starts[keep], ends[keep], line_no[keep]
    ends = ends - cr[keep]
    n = len(starts)
    t = _epochs_fast(buf, starts, ends, path, time_system)
    if t is None:
        t = _epochs_slow(buf, starts, ends, line_no, path, time_system)
    width = max(n_values)
    data = _DataLines(path=path, text=text, starts=starts + pos, ends=ends + pos, lines=line_no,
                      t_j2000_s=t, n_values=n_values, columns=columns,
                      values=np.full((n, width), np.nan), parsed=np.zeros(n, bool))
    return data, comments


def _epochs_fast(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, path: Path,
                 time_system: str) -> np.ndarray | None:
    """Epochs of lines that all begin with ``YYYY-MM-DDThh:mm:ss[.f]`` of one length, else None."""
    n = len(starts)
    if n == 0:
        return np.zeros(0)
    first = bytes(buf[starts[0]:ends[0]])
    tok = first.split()[0] if first.split() else b""
    width = len(tok)
    if (width < 19 or not first.startswith(tok) or np.any(ends - starts <= width)
            or np.any(starts + width >= len(buf))):
        return None
    # One byte column at a time (a full index matrix would be 8 bytes per character).
    col = [buf[starts + k] for k in range(width + 1)]
    # Punctuation at fixed places, a blank after the epoch, digits elsewhere (uint8 arithmetic:
    # a byte below '0' wraps above 9).
    ok = (col[4] == 45) & (col[7] == 45) & (col[10] == 84) & (col[13] == 58) & (col[16] == 58)
    ok &= (col[width] == 32) | (col[width] == 9)
    digit_cols = [0, 1, 2, 3, 5, 6, 8, 9, 11, 12, 14, 15, 17, 18]
    if width > 19:
        ok &= col[19] == 46
        digit_cols += list(range(20, width))
    d = {}
    for k in digit_cols:
        d[k] = col[k] - np.uint8(48)
        ok &= d[k] <= 9
    if not np.all(ok):
        return None

    def num(*cols: int) -> np.ndarray:
        out = np.zeros(n, np.int32)
        for c in cols:
            out = out * 10 + d[c]
        return out

    year, month, day = num(0, 1, 2, 3), num(5, 6), num(8, 9)
    hh, mi, ss = num(11, 12), num(14, 15), num(17, 18)
    if np.any((month < 1) | (month > 12) | (day < 1) | (day > 31) | (hh > 23) | (mi > 59)
              | (ss > 60)):
        return None
    sod = (hh * 3600 + mi * 60 + ss).astype(np.float64)
    for j, k in enumerate(range(20, width)):
        sod += d[k] * 10.0 ** -(j + 1)
    return _tt_from_fields(path, year, month, day, sod, time_system)


def _epochs_slow(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, lines: np.ndarray,
                 path: Path, time_system: str) -> np.ndarray:
    fields = np.empty((len(starts), 4))
    for i in range(len(starts)):
        s = bytes(buf[starts[i]:ends[i]]).decode("utf-8", "replace")
        tok = s.split()
        f = _epoch_fields(tok[0]) if tok else None
        if f is None:
            raise CcsdsError(f"{s.strip()!r} does not start with a CCSDS epoch", path=path,
                             line=int(lines[i]), keyword="EPOCH")
        fields[i] = f
    return _tt_from_fields(path, fields[:, 0], fields[:, 1], fields[:, 2], fields[:, 3],
                           time_system)


# ------------------------------------------------------------------------------------------
# Segments and messages


@dataclass
class Segment:
    """One segment of an ephemeris message.

    Attributes:
        metadata: the metadata keywords as written (keyword -> value).
        comments: the metadata and data comments.
        t_j2000_s: the epochs of the data lines, TT seconds since J2000.0.
        start_s, stop_s: the coverage (USEABLE_START/STOP_TIME, else START/STOP_TIME, within
            the data), TT seconds since J2000.0.
        interpolation: the interpolation method used (upper case).
        degree: the interpolation degree.
        line: the file line of the segment's META_START.
        keyword_lines: the file line of each metadata keyword.
    """

    metadata: dict[str, str]
    comments: list[str]
    t_j2000_s: np.ndarray
    start_s: float
    stop_s: float
    interpolation: str
    degree: int
    line: int
    keyword_lines: dict[str, int]
    _data: _DataLines = field(repr=False)

    def covers(self, t: np.ndarray) -> np.ndarray:
        """Which of the TT times ``t`` (s) lie in the coverage (to within a microsecond)."""
        return (t >= self.start_s - EPOCH_TOLERANCE_S) & (t <= self.stop_s + EPOCH_TOLERANCE_S)

    def _window(self, t: np.ndarray, m: int) -> np.ndarray:
        """Indices (len(t), m) of the ``m`` data lines around each time, inside the segment."""
        n = len(self.t_j2000_s)
        m = min(m, n)
        k = np.searchsorted(self.t_j2000_s, t, side="right")
        lo = np.clip(k - m // 2, 0, n - m)
        return lo[:, None] + np.arange(m)


def _segment_times(path: Path, meta: _Kvn, t: np.ndarray, time_system: str,
                   meta_line: int, data_line: int) -> tuple[float, float]:
    """Coverage of a segment; checks START/STOP_TIME against its data and the epoch order."""
    def epoch(key: str) -> float | None:
        v = meta.get(key)
        return None if v is None else parse_epoch(v, time_system, path=path,
                                                   line=meta.line(key), keyword=key)

    start, stop = epoch("START_TIME"), epoch("STOP_TIME")
    for key, v in (("START_TIME", start), ("STOP_TIME", stop)):
        if v is None:
            raise CcsdsError("mandatory keyword missing", path=path, line=meta_line, keyword=key)
    if len(t) == 0:
        raise CcsdsError("segment has no data lines", path=path, line=data_line, keyword="EPOCH")
    return start, stop


def _check_epochs(path: Path, data: _DataLines, start: float, stop: float) -> None:
    t = data.t_j2000_s
    step = np.diff(t)
    bad = np.flatnonzero(step <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        raise CcsdsError("epoch is not after the previous data line's; epochs must increase",
                         path=path, line=int(data.lines[i]), keyword="EPOCH")
    tol = EPOCH_TOLERANCE_S
    if t[0] < start - tol:
        raise CcsdsError("first data epoch lies before START_TIME", path=path,
                         line=int(data.lines[0]), keyword="START_TIME")
    if t[-1] > stop + tol:
        raise CcsdsError("last data epoch lies after STOP_TIME", path=path,
                         line=int(data.lines[-1]), keyword="STOP_TIME")


def _interp_keywords(path: Path, meta: _Kvn, key: str, allowed: Sequence[str],
                     default: str, default_degree: int) -> tuple[str, int]:
    method = (meta.get(key) or default).upper()
    if method not in allowed:
        raise CcsdsError(f"interpolation {method!r} is not supported "
                         f"(supported: {', '.join(allowed)})", path=path, line=meta.line(key),
                         keyword=key)
    deg_text = meta.get("INTERPOLATION_DEGREE")
    if deg_text is None:
        return method, default_degree
    try:
        degree = int(deg_text)
    except ValueError:
        degree = -1
    if degree < 1:
        raise CcsdsError(f"{deg_text!r} is not a positive integer degree", path=path,
                         line=meta.line("INTERPOLATION_DEGREE"), keyword="INTERPOLATION_DEGREE")
    return method, degree


def _time_system(path: Path, meta: _Kvn, meta_line: int) -> str:
    ts = meta.get("TIME_SYSTEM")
    if ts is None:
        raise CcsdsError("mandatory keyword missing", path=path, line=meta_line,
                         keyword="TIME_SYSTEM")
    if ts.upper() not in _TIME_SYSTEMS:
        raise CcsdsError(f"time system {ts!r} has no conversion to UTC here "
                         f"(supported: {', '.join(_TIME_SYSTEMS)})", path=path,
                         line=meta.line("TIME_SYSTEM"), keyword="TIME_SYSTEM")
    return ts.upper()


def _segments(path: Path, text: bytes, meta_pos: int,
              kind: str) -> list[tuple[_Kvn, int, int, int]]:
    """(metadata, META_START line, data start, data stop) of every segment of an AEM or OEM."""
    out = []
    pos = meta_pos
    while pos >= 0:
        meta_line = _line_of(text, pos)
        stop_m = _find_marker(text, b"META_STOP", pos)
        if stop_m < 0:
            raise CcsdsError("META_START without META_STOP", path=path, line=meta_line,
                             keyword="META_STOP")
        meta = _kvn_block(path, text, _next_line(text, pos), stop_m, meta_line + 1)
        body = _next_line(text, stop_m)
        if kind == "AEM":
            # The data block first: the next META_START is searched after it only.
            ds = _find_marker(text, b"DATA_START", body)
            de = _find_marker(text, b"DATA_STOP", ds) if ds >= 0 else -1
            early = _find_marker(text, b"META_START", body, ds) if ds >= 0 else -1
            nxt = _find_marker(text, b"META_START", de) if de >= 0 else -1
            if ds < 0 or de < 0 or early >= 0 or _find_marker(text, b"META_START", ds, de) >= 0:
                raise CcsdsError("segment without DATA_START ... DATA_STOP", path=path,
                                 line=_line_of(text, body), keyword="DATA_START")
            out.append((meta, meta_line, _next_line(text, ds), de))
        else:
            nxt = _find_marker(text, b"META_START", body)
            end = len(text) if nxt < 0 else nxt
            cov = _find_marker(text, b"COVARIANCE_START", body, end)
            out.append((meta, meta_line, body, cov if cov >= 0 else end))
        pos = nxt
    return out


def _check_overlaps(path: Path, segs: Sequence[Segment]) -> None:
    order = sorted(segs, key=lambda s: s.start_s)
    for a, b in zip(order, order[1:]):
        if b.start_s < a.stop_s:
            key = "USEABLE_START_TIME" if "USEABLE_START_TIME" in b.keyword_lines else "START_TIME"
            raise CcsdsError(f"segment overlaps the segment of line {a.line} "
                             f"({format_utc(b.start_s)} < {format_utc(a.stop_s)})",
                             path=path, line=b.keyword_lines.get(key, b.line), keyword=key)


def _coverage(path: Path, meta: _Kvn, data: _DataLines, start: float, stop: float,
              time_system: str) -> tuple[float, float]:
    us, ue = meta.get("USEABLE_START_TIME"), meta.get("USEABLE_STOP_TIME")
    a = start if us is None else parse_epoch(us, time_system, path=path,
                                             line=meta.line("USEABLE_START_TIME"),
                                             keyword="USEABLE_START_TIME")
    b = stop if ue is None else parse_epoch(ue, time_system, path=path,
                                            line=meta.line("USEABLE_STOP_TIME"),
                                            keyword="USEABLE_STOP_TIME")
    if b < a:
        raise CcsdsError("coverage ends before it starts", path=path,
                         line=meta.line("USEABLE_STOP_TIME") or meta.line("STOP_TIME"),
                         keyword="USEABLE_STOP_TIME" if ue is not None else "STOP_TIME")
    # One cannot interpolate beyond the data lines.
    return max(a, float(data.t_j2000_s[0])), min(b, float(data.t_j2000_s[-1]))
