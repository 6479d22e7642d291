"""CCSDS Navigation Data Messages: attitude (AEM) and orbit (OEM) in, TDM, OEM and AEM out.

The spec's section "CCSDS interchange (version 2)": ``attitude.aem`` (504.0-B-2, KVN,
``ATTITUDE_TYPE = QUATERNION``, EME2000 to the body frame) gives ``q_body_from_j2000`` at each
frame time by rotation interpolation, ``orbit.oem`` (502.0-B-2/-B-3, KVN, EME2000, km, km/s) the
chaser's orbit by the message's ``INTERPOLATION`` (Hermite by default).

Reading: the message libraries compared in ``benchmarks/ccsds.md`` take 5 to 30 s for a one-day
10 Hz AEM (864 000 lines), so the data lines are read here: metadata keyword by keyword, the epochs
of all data lines at once from a byte matrix, and the numbers of a data line only when a line is
needed (the lines around the requested times, or all of them when an array property is read).
Writing goes through ``ccsds_ndm`` (the ccsds-ndm-py package), which writes and validates KVN.

Quaternion convention (the spec's): with ``REF_FRAME_A = EME2000``, ``REF_FRAME_B`` the body and
the rotation from A to B (the only direction of version 2; ``ATTITUDE_DIR = B2A`` of a message
that still carries the keyword inverts it), the data line ``Q1 Q2 Q3 QC`` is ``q_body_from_j2000``
as ``(x, y, z, w)`` in scipy's meaning. A message with the frames the other way round
(``REF_FRAME_A`` the body, ``REF_FRAME_B = EME2000``) holds ``q_j2000_from_body``, which is
inverted on reading.

Every error about a message is a :class:`CcsdsError` naming the file, the line and the keyword."""

from __future__ import annotations

from .kvn import (AEM_VERSIONS, DEFAULT_HERMITE_DEGREE, FRAME, OEM_VERSIONS, CcsdsError, Segment,
                  ccsds_epoch, ccsds_epoch_from_tt, parse_epoch)
from .interpolation import hermite
from .aem import AttitudeEphemeris, read_aem
from .oem import OrbitEphemeris, read_oem
from .writers import radec_deg, write_aem, write_oem, write_tdm

__all__ = ["AEM_VERSIONS", "DEFAULT_HERMITE_DEGREE", "FRAME", "OEM_VERSIONS", "AttitudeEphemeris",
           "CcsdsError", "OrbitEphemeris", "Segment", "ccsds_epoch", "ccsds_epoch_from_tt",
           "hermite", "parse_epoch", "radec_deg", "read_aem", "read_oem", "write_aem",
           "write_oem", "write_tdm"]
