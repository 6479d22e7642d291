"""Attitude Ephemeris Message (504.0-B-2, KVN, QUATERNION): ``q_body_from_j2000`` at any time
by SLERP or the message's own Lagrange interpolation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .kvn import (AEM_VERSIONS, CcsdsError, FRAME, QUATERNION_NORM_TOLERANCE, Segment,
                  _ATTITUDE_INTERPOLATIONS, _check_epochs, _check_overlaps, _check_version,
                  _coverage, _data_lines, _interp_keywords, _line_of, _read_text, _segment_times,
                  _segments, _time_system)
from .interpolation import _lagrange_weights


@dataclass
class AttitudeEphemeris:
    """An Attitude Ephemeris Message read for farnav.

    Attributes:
        path: the file.
        header: the header keywords (keyword -> value).
        segments: the segments in file order; ``segments[i].metadata`` holds its keywords.
    """

    path: Path
    header: dict[str, str]
    segments: list[Segment]
    _invert: list[bool] = field(repr=False)
    _scalar_first: list[bool] = field(repr=False)

    @property
    def t_j2000_s(self) -> np.ndarray:
        """Epochs of all data lines, TT seconds since J2000.0 (segments in file order)."""
        return np.concatenate([s.t_j2000_s for s in self.segments])

    @property
    def q_body_from_j2000(self) -> np.ndarray:
        """Attitude (n, 4) (x, y, z, w) of all data lines, normalised (parses every line)."""
        return np.concatenate([self._quats(i, np.arange(len(s.t_j2000_s)))
                               for i, s in enumerate(self.segments)])

    def _quats(self, i: int, idx: np.ndarray) -> np.ndarray:
        seg = self.segments[i]
        raw = seg._data.rows(idx.ravel())
        q = raw[:, [1, 2, 3, 0]] if self._scalar_first[i] else raw
        norm = np.linalg.norm(q, axis=1)
        bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE)
        if len(bad):
            k = int(idx.ravel()[bad[0]])
            raise CcsdsError(f"quaternion has norm {norm[bad[0]]:.6g}, not 1", path=self.path,
                             line=int(seg._data.lines[k]), keyword="QC")
        q = q / norm[:, None]
        if self._invert[i]:
            q = q * np.array([-1.0, -1.0, -1.0, 1.0])
        return q.reshape(idx.shape + (4,))

    def attitude_at(self, t_j2000_s: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q_body_from_j2000`` at the given TT times (s since J2000.0).

        Returns:
            (q, ok): q (n, 4) (x, y, z, w), NaN rows where no segment covers the time; ok (n,)
            bool, True where a segment covers it. Inside a segment, by SLERP between the two
            data lines around the time (``INTERPOLATION_METHOD`` LINEAR, SLERP, HERMITE without
            rates, or none), or by Lagrange interpolation of the sign-aligned components over
            ``INTERPOLATION_DEGREE + 1`` lines, normalised (LAGRANGE).
        """
        t = np.atleast_1d(np.asarray(t_j2000_s, dtype=float))
        q = np.full((len(t), 4), np.nan)
        ok = np.zeros(len(t), bool)
        for i, seg in enumerate(self.segments):
            sel = np.flatnonzero(seg.covers(t) & ~ok)
            if not len(sel):
                continue
            ts = t[sel]
            if seg.interpolation == "LAGRANGE" and len(seg.t_j2000_s) > 2:
                idx = seg._window(ts, seg.degree + 1)
                qw = self._quats(i, idx)
                ref = qw[:, :1, :]
                sign = np.where(np.sum(qw * ref, axis=2, keepdims=True) < 0, -1.0, 1.0)
                w = _lagrange_weights(seg.t_j2000_s[idx], ts)
                qi = np.einsum("nk,nkc->nc", w, qw * sign)
                q[sel] = qi / np.linalg.norm(qi, axis=1)[:, None]
            else:
                idx = seg._window(ts, 2)
                qw = self._quats(i, idx)
                if idx.shape[1] == 1:
                    q[sel] = qw[:, 0]
                else:
                    q[sel] = _slerp_pairs(seg.t_j2000_s[idx], qw, ts)
            ok[sel] = True
        return q, ok


def _slerp_pairs(tt: np.ndarray, qq: np.ndarray, t: np.ndarray) -> np.ndarray:
    """SLERP at ``t`` between the pairs of attitudes ``qq`` (n, 2, 4) at times ``tt`` (n, 2)."""
    r0 = Rotation.from_quat(qq[:, 0])
    r1 = Rotation.from_quat(qq[:, 1])
    delta = (r0.inv() * r1).as_rotvec()
    f = (t - tt[:, 0]) / (tt[:, 1] - tt[:, 0])
    return (r0 * Rotation.from_rotvec(delta * f[:, None])).as_quat()


def read_aem(path: str | Path) -> AttitudeEphemeris:
    """Read an Attitude Ephemeris Message (CCSDS 504.0-B-2, KVN) of ``q_body_from_j2000``.

    Raises:
        CcsdsError: another version, frames other than EME2000 and a body frame, an attitude
            type other than QUATERNION, a time system without conversion (not UTC, TAI, TT,
            GPS), overlapping segments, non-increasing epochs, a malformed line; the message
            names the file, the line and the keyword.
    """
    path = Path(path)
    text = _read_text(path)
    header, meta_pos = _check_version(path, text, "CCSDS_AEM_VERS", AEM_VERSIONS)
    segs: list[Segment] = []
    invert: list[bool] = []
    scalar_first: list[bool] = []
    for meta, meta_line, ds, de in _segments(path, text, meta_pos, "AEM"):
        for key in ("OBJECT_NAME", "REF_FRAME_A", "REF_FRAME_B", "ATTITUDE_TYPE"):
            if meta.get(key) is None:
                raise CcsdsError("mandatory keyword missing", path=path, line=meta_line,
                                 keyword=key)
        atype = meta.get("ATTITUDE_TYPE").upper()
        if atype != "QUATERNION":
            raise CcsdsError(f"attitude type {atype!r} is not supported (QUATERNION only)",
                             path=path, line=meta.line("ATTITUDE_TYPE"), keyword="ATTITUDE_TYPE")
        fa, fb = meta.get("REF_FRAME_A").upper(), meta.get("REF_FRAME_B").upper()
        if fa == FRAME and fb != FRAME:
            inv = False
        elif fb == FRAME and fa != FRAME:
            inv = True
        else:
            key = "REF_FRAME_A" if fa != FRAME else "REF_FRAME_B"
            raise CcsdsError(f"frames {fa} -> {fb}: one of REF_FRAME_A and REF_FRAME_B must be "
                             f"{FRAME} and the other the body frame", path=path,
                             line=meta.line(key), keyword=key)
        direction = (meta.get("ATTITUDE_DIR") or "A2B").upper()
        if direction not in ("A2B", "B2A"):
            raise CcsdsError(f"{direction!r} is neither A2B nor B2A", path=path,
                             line=meta.line("ATTITUDE_DIR"), keyword="ATTITUDE_DIR")
        inv ^= direction == "B2A"
        qtype = (meta.get("QUATERNION_TYPE") or "LAST").upper()
        if qtype not in ("FIRST", "LAST"):
            raise CcsdsError(f"{qtype!r} is neither FIRST nor LAST", path=path,
                             line=meta.line("QUATERNION_TYPE"), keyword="QUATERNION_TYPE")
        ts = _time_system(path, meta, meta_line)
        cols = (("QC", "Q1", "Q2", "Q3") if qtype == "FIRST" else ("Q1", "Q2", "Q3", "QC"))
        data, dcom = _data_lines(path, text, ds, de, ts, (4,), cols)
        start, stop = _segment_times(path, meta, data.t_j2000_s, ts, meta_line,
                                     _line_of(text, ds))
        _check_epochs(path, data, start, stop)
        method, degree = _interp_keywords(path, meta, "INTERPOLATION_METHOD",
                                          _ATTITUDE_INTERPOLATIONS, "LINEAR", 1)
        a, b = _coverage(path, meta, data, start, stop, ts)
        segs.append(Segment(metadata={k: v for k, (v, _) in meta.values.items()},
                            comments=meta.comments + dcom, t_j2000_s=data.t_j2000_s,
                            start_s=a, stop_s=b, interpolation=method, degree=degree,
                            line=meta_line,
                            keyword_lines={k: n for k, (_, n) in meta.values.items()},
                            _data=data))
        invert.append(inv)
        scalar_first.append(qtype == "FIRST")
    _check_overlaps(path, segs)
    return AttitudeEphemeris(path=path, header={k: v for k, (v, _) in header.values.items()},
                             segments=segs, _invert=invert, _scalar_first=scalar_first)
