"""Orbit Ephemeris Message (502.0-B-2/-B-3, KVN, EME2000): the chaser's state at any time by
the message's Hermite or Lagrange interpolation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .kvn import (CcsdsError, DEFAULT_HERMITE_DEGREE, FRAME, OEM_VERSIONS, Segment,
                  _ORBIT_INTERPOLATIONS, _check_epochs, _check_overlaps, _check_version, _coverage,
                  _data_lines, _interp_keywords, _line_of, _read_text, _segment_times, _segments,
                  _time_system)
from .interpolation import _lagrange_weights, hermite


@dataclass
class OrbitEphemeris:
    """An Orbit Ephemeris Message read for farnav (positions and velocities in EME2000).

    Attributes:
        path: the file.
        header: the header keywords.
        segments: the segments in file order.
    """

    path: Path
    header: dict[str, str]
    segments: list[Segment]

    @property
    def t_j2000_s(self) -> np.ndarray:
        """Epochs of all data lines, TT seconds since J2000.0."""
        return np.concatenate([s.t_j2000_s for s in self.segments])

    def _states(self, i: int, idx: np.ndarray) -> np.ndarray:
        raw = self.segments[i]._data.rows(idx.ravel())[:, :6] * 1000.0  # km, km/s -> m, m/s
        return raw.reshape(idx.shape + (6,))

    @property
    def r_m(self) -> np.ndarray:
        """Positions (n, 3), m, EME2000, of all data lines."""
        return np.concatenate([self._states(i, np.arange(len(s.t_j2000_s)))[:, :3]
                               for i, s in enumerate(self.segments)])

    @property
    def v_mps(self) -> np.ndarray:
        """Velocities (n, 3), m/s, EME2000, of all data lines."""
        return np.concatenate([self._states(i, np.arange(len(s.t_j2000_s)))[:, 3:]
                               for i, s in enumerate(self.segments)])

    def state_at(self, t_j2000_s: Sequence[float] | np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and velocity at the given TT times (s since J2000.0).

        Returns:
            (r_m, v_mps, ok): (n, 3) each, NaN rows where no segment covers the time; ok (n,)
            bool. Inside a segment by the segment's INTERPOLATION: HERMITE (positions and
            velocities, ``ceil((degree + 1) / 2)`` lines, at least 2) or LAGRANGE (each
            component over ``degree + 1`` lines); HERMITE of degree 7 without the keyword.
        """
        t = np.atleast_1d(np.asarray(t_j2000_s, dtype=float))
        r = np.full((len(t), 3), np.nan)
        v = np.full((len(t), 3), np.nan)
        ok = np.zeros(len(t), bool)
        for i, seg in enumerate(self.segments):
            sel = np.flatnonzero(seg.covers(t) & ~ok)
            if not len(sel):
                continue
            ts = t[sel]
            if seg.interpolation == "LAGRANGE":
                idx = seg._window(ts, seg.degree + 1)
                s = self._states(i, idx)
                w = _lagrange_weights(seg.t_j2000_s[idx], ts)
                y = np.einsum("nk,nkc->nc", w, s)
                r[sel], v[sel] = y[:, :3], y[:, 3:]
            else:
                idx = seg._window(ts, max(2, (seg.degree + 2) // 2))
                s = self._states(i, idx)
                r[sel], v[sel] = hermite(seg.t_j2000_s[idx], s[:, :, :3], s[:, :, 3:], ts)
            ok[sel] = True
        return r, v, ok


def read_oem(path: str | Path) -> OrbitEphemeris:
    """Read an Orbit Ephemeris Message (CCSDS 502.0, KVN, version 2.0 or 3.0) in EME2000.

    Raises:
        CcsdsError: another version, a frame other than EME2000, a time system without
            conversion, overlapping segments, non-increasing epochs, a malformed line (names
            the file, the line and the keyword).
    """
    path = Path(path)
    text = _read_text(path)
    header, meta_pos = _check_version(path, text, "CCSDS_OEM_VERS", OEM_VERSIONS)
    segs: list[Segment] = []
    for meta, meta_line, ds, de in _segments(path, text, meta_pos, "OEM"):
        for key in ("OBJECT_NAME", "CENTER_NAME", "REF_FRAME"):
            if meta.get(key) is None:
                raise CcsdsError("mandatory keyword missing", path=path, line=meta_line,
                                 keyword=key)
        frame = meta.get("REF_FRAME").upper()
        if frame != FRAME:
            raise CcsdsError(f"frame {frame!r} is not {FRAME}", path=path,
                             line=meta.line("REF_FRAME"), keyword="REF_FRAME")
        center = meta.get("CENTER_NAME").upper()
        if center != "EARTH":
            raise CcsdsError(f"center {center!r} is not EARTH", path=path,
                             line=meta.line("CENTER_NAME"), keyword="CENTER_NAME")
        ts = _time_system(path, meta, meta_line)
        data, dcom = _data_lines(path, text, ds, de, ts, (6, 9),
                                 ("X", "Y", "Z", "X_DOT", "Y_DOT", "Z_DOT", "X_DDOT", "Y_DDOT",
                                  "Z_DDOT"))
        start, stop = _segment_times(path, meta, data.t_j2000_s, ts, meta_line,
                                     _line_of(text, ds))
        _check_epochs(path, data, start, stop)
        method, degree = _interp_keywords(path, meta, "INTERPOLATION", _ORBIT_INTERPOLATIONS,
                                          "HERMITE", DEFAULT_HERMITE_DEGREE)
        a, b = _coverage(path, meta, data, start, stop, ts)
        segs.append(Segment(metadata={k: v for k, (v, _) in meta.values.items()},
                            comments=meta.comments + dcom, t_j2000_s=data.t_j2000_s,
                            start_s=a, stop_s=b, interpolation=method, degree=degree,
                            line=meta_line,
                            keyword_lines={k: n for k, (_, n) in meta.values.items()},
                            _data=data))
    _check_overlaps(path, segs)
    return OrbitEphemeris(path=path, header={k: v for k, (v, _) in header.values.items()},
                          segments=segs)
