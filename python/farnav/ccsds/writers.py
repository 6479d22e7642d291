"""Writers of TDM (angles, RADEC), OEM and AEM through ``ccsds_ndm`` (ccsds-ndm-py), atomic."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..spec import atomic_write
from .kvn import FRAME, ccsds_epoch, ccsds_epoch_from_tt


def _creation_date() -> str:
    from datetime import datetime, timezone

    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")


def _write_kvn(path: Path, text: str) -> None:
    with atomic_write(path) as fh:
        fh.write(text)


def radec_deg(los_j2000: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right ascension in [0, 360) and declination of unit vectors (n, 3), degrees."""
    los = np.atleast_2d(np.asarray(los_j2000, dtype=float))
    ra = np.degrees(np.arctan2(los[:, 1], los[:, 0])) % 360.0
    dec = np.degrees(np.arctan2(los[:, 2], np.hypot(los[:, 0], los[:, 1])))
    return ra, dec


def write_tdm(path: str | Path, times_utc: Sequence[str], los_j2000: np.ndarray, *,
              participant_1: str = "CHASER", participant_2: str = "TARGET",
              originator: str = "FARNAV", comments: Sequence[str] = (),
              creation_date: str | None = None) -> Path:
    """Write lines of sight as a Tracking Data Message (CCSDS 503.0-B-2, KVN), atomically.

    ``TIME_SYSTEM = UTC``, ``MODE = SEQUENTIAL``, ``PATH = 2,1`` (target to chaser),
    ``ANGLE_TYPE = RADEC``, ``REFERENCE_FRAME = EME2000``; per time ``ANGLE_1`` (right
    ascension) and ``ANGLE_2`` (declination), degrees at full double precision.

    Args:
        path: the file.
        times_utc: ISO 8601 UTC times of the sequence format (one per line of sight).
        los_j2000: unit lines of sight (n, 3), J2000.
        participant_1: the chaser's name.
        participant_2: the target's name.
        originator: the ORIGINATOR of the header.
        comments: header comment lines.
        creation_date: CREATION_DATE (CCSDS epoch); default now (UTC).
    """
    import ccsds_ndm as ndm

    los = np.asarray(los_j2000, dtype=float).reshape(-1, 3)
    if len(los) != len(times_utc):
        raise ValueError(f"{len(times_utc)} times for {len(los)} lines of sight")
    if len(los) == 0:
        raise ValueError("a TDM needs at least one line of sight")
    ra, dec = radec_deg(los)
    epochs = [ccsds_epoch(t) for t in times_utc]
    obs = []
    for e, a, d in zip(epochs, ra.tolist(), dec.tolist()):
        obs.append(ndm.TdmObservation(epoch=e, keyword="ANGLE_1", value=float(a)))
        obs.append(ndm.TdmObservation(epoch=e, keyword="ANGLE_2", value=float(d)))
    md = ndm.TdmMetadata(participant_1=participant_1, participant_2=participant_2,
                         time_system="UTC", mode="SEQUENTIAL", path="2,1", angle_type="RADEC",
                         reference_frame=FRAME,
                         start_time=epochs[0] if epochs else None,
                         stop_time=epochs[-1] if epochs else None)
    head = ndm.TdmHeader(originator=originator,
                         creation_date=creation_date or _creation_date(),
                         comment=list(comments) or None)
    msg = ndm.Tdm(header=head, body=ndm.TdmBody(segments=[ndm.TdmSegment(
        metadata=md, data=ndm.TdmData(observations=obs))]))
    path = Path(path)
    _write_kvn(path, msg.to_str("kvn"))
    return path


def write_oem(path: str | Path, t_j2000_s: np.ndarray, r_m: np.ndarray, v_mps: np.ndarray,
              object_name: str, center: str = "EARTH", *, object_id: str = "UNKNOWN",
              interpolation: str | None = "HERMITE", interpolation_degree: int | None = 7,
              originator: str = "FARNAV", comments: Sequence[str] = (),
              creation_date: str | None = None) -> Path:
    """Write states as an Orbit Ephemeris Message (CCSDS 502.0-B-3, KVN, EME2000, UTC).

    States with a non-finite component (e.g. a filter's rows before its first estimate) are left
    out.

    Args:
        path: the file (written atomically).
        t_j2000_s: epochs (n,), TT seconds since J2000.0, strictly increasing.
        r_m: positions (n, 3), m, J2000 (written in km).
        v_mps: velocities (n, 3), m/s, J2000 (written in km/s).
        object_name: OBJECT_NAME (e.g. the target's name).
        center: CENTER_NAME, the origin of the states (EARTH for inertial states).
        object_id: OBJECT_ID.
        interpolation: INTERPOLATION (HERMITE, LAGRANGE) or None for none.
        interpolation_degree: INTERPOLATION_DEGREE (with ``interpolation``).
        originator: ORIGINATOR.
        comments: metadata comment lines.
        creation_date: CREATION_DATE (CCSDS epoch); default now (UTC).
    """
    import ccsds_ndm as ndm

    t = np.asarray(t_j2000_s, dtype=float).ravel()
    r = np.asarray(r_m, dtype=float).reshape(-1, 3)
    v = np.asarray(v_mps, dtype=float).reshape(-1, 3)
    if not (len(t) == len(r) == len(v)):
        raise ValueError("write_oem needs as many epochs as positions and velocities")
    keep = np.isfinite(r).all(axis=1) & np.isfinite(v).all(axis=1)
    t, r, v = t[keep], r[keep], v[keep]
    if len(t) == 0:
        raise ValueError("write_oem needs at least one finite state")
    if np.any(np.diff(t) <= 0):
        raise ValueError("write_oem needs strictly increasing epochs")
    epochs = [ccsds_epoch_from_tt(x) for x in t.tolist()]
    md = ndm.OemMetadata(object_name=object_name, object_id=object_id, start_time=epochs[0],
                         stop_time=epochs[-1], center_name=center, ref_frame=FRAME,
                         time_system="UTC", interpolation=interpolation,
                         interpolation_degree=interpolation_degree if interpolation else None,
                         comment=list(comments) or None)
    data = ndm.OemData.from_numpy(epochs, np.hstack([r, v]) / 1000.0)
    msg = ndm.Oem(ndm.OdmHeader(creation_date=creation_date or _creation_date(),
                                originator=originator),
                  [ndm.OemSegment(md, data)])
    path = Path(path)
    _write_kvn(path, msg.to_str("kvn"))
    return path


def write_aem(path: str | Path, t_j2000_s: np.ndarray, q_body_from_j2000: np.ndarray,
              object_name: str, *, object_id: str = "UNKNOWN", body_frame: str = "SC_BODY_1",
              interpolation: str | None = None, interpolation_degree: int | None = None,
              originator: str = "FARNAV", comments: Sequence[str] = (),
              creation_date: str | None = None) -> Path:
    """Write attitudes as an Attitude Ephemeris Message (CCSDS 504.0-B-2, KVN), atomically.

    ``REF_FRAME_A = EME2000``, ``REF_FRAME_B = body_frame``, ``ATTITUDE_TYPE = QUATERNION``,
    ``TIME_SYSTEM = UTC``; data lines ``EPOCH Q1 Q2 Q3 QC`` = ``q_body_from_j2000`` (x, y, z, w).

    Args:
        path: the file.
        t_j2000_s: epochs (n,), TT seconds since J2000.0, strictly increasing.
        q_body_from_j2000: attitudes (n, 4) (x, y, z, w).
        object_name: OBJECT_NAME.
        object_id: OBJECT_ID.
        body_frame: REF_FRAME_B.
        interpolation: INTERPOLATION_METHOD (e.g. LINEAR, LAGRANGE) or None.
        interpolation_degree: INTERPOLATION_DEGREE (with ``interpolation``).
        originator: ORIGINATOR.
        comments: metadata comment lines.
        creation_date: CREATION_DATE (CCSDS epoch); default now (UTC).
    """
    import ccsds_ndm as ndm

    t = np.asarray(t_j2000_s, dtype=float).ravel()
    q = np.asarray(q_body_from_j2000, dtype=float).reshape(-1, 4)
    if len(t) != len(q) or len(t) == 0:
        raise ValueError("write_aem needs as many epochs as quaternions (>= 1)")
    if np.any(np.diff(t) <= 0):
        raise ValueError("write_aem needs strictly increasing epochs")
    q = q / np.linalg.norm(q, axis=1)[:, None]
    epochs = [ccsds_epoch_from_tt(x) for x in t.tolist()]
    md = ndm.AemMetadata(object_name=object_name, object_id=object_id, ref_frame_a=FRAME,
                         ref_frame_b=body_frame, start_time=epochs[0], stop_time=epochs[-1],
                         time_system="UTC", attitude_type="QUATERNION",
                         interpolation_method=interpolation,
                         interpolation_degree=(interpolation_degree if interpolation
                                               else None),
                         comment=list(comments) or None)
    data = ndm.AemData.from_numpy(epochs, q, attitude_type="QUATERNION")
    msg = ndm.Aem(ndm.AdmHeader(creation_date=creation_date or _creation_date(),
                                originator=originator),
                  [ndm.AemSegment(md, data)])
    path = Path(path)
    _write_kvn(path, msg.to_str("kvn"))
    return path
