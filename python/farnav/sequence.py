"""A sequence directory of the sequence format: camera, telemetry, frames, hot spots, truth.

:meth:`Sequence.open` checks everything that can be checked without decoding an image, so a bad
row is reported before any work is done; frames are decoded lazily with :meth:`Sequence.read_frame`,
which also checks the image size against ``camera.toml``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import FrameError, SequenceError
from .frames import read_frame
from .spec import (HOTSPOT_COLUMNS, QUATERNION_NORM_RANGE, TELEMETRY_COLUMNS, TRUTH_COLUMNS,
                   parse_utc, parse_utc_many, quaternion_norm_ok, read_camera_toml, read_csv_rows)

_Q_FIELDS = ("q_body_from_j2000_x", "q_body_from_j2000_y", "q_body_from_j2000_z",
             "q_body_from_j2000_w")
_V_FIELDS = ("v_j2000_x", "v_j2000_y", "v_j2000_z")


@dataclass(frozen=True)
class FrameRecord:
    """One telemetry row.

    Attributes:
        index: 0-based position in telemetry.csv.
        row: 1-based data row of telemetry.csv (header excluded), for messages.
        frame: the frame path as written in telemetry.csv (relative to the sequence).
        path: the frame file.
        time_utc: the time as written (ISO 8601 UTC).
        t_j2000_s: the same time, TT seconds since J2000.0.
        q_body_from_j2000: spacecraft attitude (x, y, z, w), normalised, or None when the
            attitude system gave none (empty fields, or a time outside attitude.aem).
        v_j2000_mps: spacecraft orbital velocity in J2000, m/s, or None when not given
            (empty fields, or a time outside orbit.oem).
    """

    index: int
    row: int
    frame: str
    path: Path
    time_utc: str
    t_j2000_s: float
    q_body_from_j2000: np.ndarray | None
    v_j2000_mps: np.ndarray | None


def _number(text: str | None, *, path: Path, row: int, field: str) -> float:
    if text is None:  # csv.DictReader's value of a cell the row does not have
        raise SequenceError("the row ends before this column (fewer cells than the header)",
                            path=path, row=row, field=field)
    try:
        value = float((text or "").strip())
    except ValueError:
        raise SequenceError(f"{text!r} is not a number", path=path, row=row,
                            field=field) from None
    if not math.isfinite(value):
        raise SequenceError(f"{text!r} is not a finite number", path=path, row=row, field=field)
    return value


def _parse_row(root: Path, tel: Path, index: int, rec: Mapping[str, str],
               t_prev: tuple[float, str] | None, t: float | None = None) -> FrameRecord:
    """Row ``index`` of the telemetry; ``t``: its time already parsed, if it was."""
    row = index + 1
    frame = (rec.get("frame") or "").strip()
    if not frame:
        raise SequenceError("empty frame path", path=tel, row=row, field="frame")
    fpath = root / frame
    if not fpath.is_file():
        raise SequenceError(f"frame file {fpath} " + ("is a directory" if fpath.is_dir()
                                                      else "does not exist"),
                            path=tel, row=row, field="frame")
    time_utc = (rec.get("time_utc") or "").strip()
    if t is None:
        try:
            t = parse_utc(time_utc)
        except ValueError as exc:
            raise SequenceError(str(exc), path=tel, row=row, field="time_utc") from None
    if t_prev is not None and not t > t_prev[0]:
        raise SequenceError(f"time {time_utc} is not after the previous row's {t_prev[1]}; "
                            "times must be strictly increasing", path=tel, row=row,
                            field="time_utc")
    q_texts = [(rec.get(f) or "").strip() for f in _Q_FIELDS]
    if not any(q_texts):
        q = None  # no attitude for this frame (spec v2)
    else:
        q = np.array([_number(rec.get(f), path=tel, row=row, field=f) for f in _Q_FIELDS])
        norm = float(np.linalg.norm(q))
        if not quaternion_norm_ok(norm):
            raise SequenceError(f"quaternion {q.tolist()} (x, y, z, w) has norm {norm:.6g}; "
                                f"norms in {QUATERNION_NORM_RANGE} are normalised, this is not "
                                "a rotation", path=tel, row=row, field="q_body_from_j2000_*")
        q = q / norm
    texts = [(rec.get(f) or "").strip() for f in _V_FIELDS]
    if not any(texts):
        v = None
    else:
        for f, text in zip(_V_FIELDS, texts):
            if not text:
                raise SequenceError("velocity must be all three components or none", path=tel,
                                    row=row, field=f)
        v = np.array([_number(text, path=tel, row=row, field=f)
                      for f, text in zip(_V_FIELDS, texts)])
    return FrameRecord(index=index, row=row, frame=frame, path=fpath, time_utc=time_utc,
                       t_j2000_s=t, q_body_from_j2000=q, v_j2000_mps=v)


def _from_messages(root: Path, frames: list[FrameRecord]) -> list[FrameRecord]:
    """Attitude from attitude.aem and velocity from orbit.oem, when present (spec: CCSDS).

    A message present is the source of its quantity; a frame outside its coverage has none.
    """
    aem, oem = root / "attitude.aem", root / "orbit.oem"
    if not aem.is_file() and not oem.is_file():
        return frames
    from .ccsds import read_aem, read_oem

    t = np.array([fr.t_j2000_s for fr in frames])
    q = ok_q = v = ok_v = None
    if aem.is_file():
        q, ok_q = read_aem(aem).attitude_at(t)
    if oem.is_file():
        _, v, ok_v = read_oem(oem).state_at(t)
    out = []
    for k, fr in enumerate(frames):
        change = {}
        if q is not None:
            change["q_body_from_j2000"] = q[k].copy() if ok_q[k] else None
        if v is not None:
            change["v_j2000_mps"] = v[k].copy() if ok_v[k] else None
        out.append(dataclasses.replace(fr, **change))
    return out


def _read_optional_truth(path: Path) -> tuple[dict[str, str], ...] | None:
    """The rows of an optional truth.csv, or None (with a warning) when it cannot be read:
    tracking never needs the truth, and the evaluator reports the problem in full."""
    if not path.is_file():
        return None
    try:
        return tuple(read_csv_rows(path, TRUTH_COLUMNS))
    except SequenceError as exc:
        warnings.warn(f"ignoring the optional truth: {exc}", stacklevel=3)
        return None


def _read_hotspots(path: Path) -> np.ndarray:
    rows = read_csv_rows(path, HOTSPOT_COLUMNS)
    xy = np.empty((len(rows), 2))
    for i, rec in enumerate(rows):
        for j, f in enumerate(HOTSPOT_COLUMNS):
            xy[i, j] = _number(rec.get(f), path=path, row=i + 1, field=f)
    return xy


@dataclass(frozen=True)
class Sequence:
    """An opened, checked sequence directory.

    Attributes:
        root: the sequence directory.
        camera: the camera model of camera.toml.
        q_cam_from_body: the a-priori mount of camera.toml (x, y, z, w).
        frames: the telemetry rows, in file (= time) order.
        hotspots: known hot pixels (n, 2) as (x, y) pixels; (0, 2) without hotspots.csv.
        truth: the rows of truth.csv as text, or None without it.
    """

    root: Path
    camera: Camera
    q_cam_from_body: np.ndarray
    frames: tuple[FrameRecord, ...]
    hotspots: np.ndarray
    truth: tuple[dict[str, str], ...] | None

    @property
    def telemetry_path(self) -> Path:
        """The telemetry.csv file."""
        return self.root / "telemetry.csv"

    def __len__(self) -> int:
        return len(self.frames)

    @classmethod
    def open(cls, root: str | Path) -> Sequence:
        """Open and check a sequence directory (no frame is decoded).

        Raises:
            SequenceError: a missing file, missing column, bad row (names file, row, field),
                or no frames at all; a bad attitude.aem or orbit.oem (``CcsdsError``, names
                file, line, keyword).
            ConfigError: an invalid camera.toml.
        """
        root = Path(root)
        if not root.is_dir():
            raise SequenceError("is a file, not a sequence directory" if root.exists()
                                else "sequence directory does not exist", path=root)
        camera, q_cam_from_body = read_camera_toml(root / "camera.toml")
        tel = root / "telemetry.csv"
        rows = read_csv_rows(tel, TELEMETRY_COLUMNS)
        if not rows:
            raise SequenceError("no frames: telemetry.csv has a header but no rows", path=tel)
        # Every time in one ERFA call; if any is bad, row by row, so that the error names the
        # first bad row after the rows before it were checked in full.
        try:
            times = parse_utc_many([(rec.get("time_utc") or "").strip() for rec in rows]).tolist()
        except ValueError:
            times = [None] * len(rows)
        frames: list[FrameRecord] = []
        prev = None
        for i, rec in enumerate(rows):
            fr = _parse_row(root, tel, i, rec, prev, times[i])
            frames.append(fr)
            prev = (fr.t_j2000_s, fr.time_utc)
        frames = _from_messages(root, frames)
        hot = root / "hotspots.csv"
        hotspots = _read_hotspots(hot) if hot.is_file() else np.empty((0, 2))
        truth = _read_optional_truth(root / "truth.csv")
        return cls(root=root, camera=camera, q_cam_from_body=q_cam_from_body,
                   frames=tuple(frames), hotspots=hotspots, truth=truth)

    def read_frame(self, index: int) -> np.ndarray:
        """Decode frame ``index`` as a 2-D uint8/uint16/float32 array (rows = y).

        Raises:
            FrameError: the image cannot be decoded, or its size differs from camera.toml
                (names the frame file and both sizes).
        """
        fr = self.frames[index]
        img = read_frame(fr.path)
        want = (self.camera.height, self.camera.width)
        if img.shape != want:
            raise FrameError(
                f"image is {img.shape[1]}x{img.shape[0]} (columns x rows), camera.toml says "
                f"{want[1]}x{want[0]}", path=fr.path)
        return img
