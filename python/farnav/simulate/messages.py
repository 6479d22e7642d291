"""The CCSDS messages of a simulated sequence: ``attitude.aem`` and ``orbit.oem``.

They sample the same motion as telemetry.csv (spec: "CCSDS interchange"), so that a sequence can
be tracked from either. The attitude is the attitude system's (``q_body_from_j2000`` of the
telemetry): at a frame time exactly the telemetry's; between frames the nominal attitude at that
time composed with the deviation (jitter and telemetry noise) interpolated on the rotation between
the two frames. The orbit is the chaser's integrated J2 orbit.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .. import ccsds, spec

if TYPE_CHECKING:
    from .engine import SequenceSimulator

AEM_NAME = "attitude.aem"
OEM_NAME = "orbit.oem"
OBJECT_NAME = "CHASER"


def message_times(sim: SequenceSimulator, cadence_s: float | None = None,
                  offset_s: float = 0.0) -> np.ndarray:
    """Times (s after the scenario epoch) at which the messages sample the motion.

    Without ``cadence_s`` the frame times as telemetry.csv writes them (millisecond UTC);
    otherwise the first and last frame times and every ``cadence_s`` from the first plus
    ``offset_s`` in between.
    """
    t0 = sim.w.epoch_j2000_s
    frames = np.array([spec.parse_utc(sim.frame_time_utc(k)) for k in range(sim.n_frames)]) - t0
    if cadence_s is None:
        return frames
    inner = np.arange(frames[0] + offset_s, frames[-1], cadence_s)
    return np.unique(np.concatenate(([frames[0]], inner, [frames[-1]])))


def attitude_at(sim: SequenceSimulator, t_s: np.ndarray) -> np.ndarray:
    """The attitude system's ``q_body_from_j2000`` (n, 4) at times ``t_s`` (s after the epoch)."""
    t_s = np.asarray(t_s, float)
    nominal = sim._nominal(sim.w.geometry(t_s))
    if sim.n_frames == 1:
        deviation = Rotation.from_quat(np.repeat(
            (sim.rot_body_measured * sim.rot_body_nominal.inv()).as_quat(), len(t_s), axis=0))
    else:
        dev = Slerp(sim.t_s, sim.rot_body_measured * sim.rot_body_nominal.inv())
        deviation = dev(np.clip(t_s, sim.t_s[0], sim.t_s[-1]))
    return (deviation * nominal).as_quat()


def write_messages(sim: SequenceSimulator, out_dir: str | Path, *, cadence_s: float | None = None,
                   offset_s: float = 0.0) -> list[Path]:
    """Write ``attitude.aem`` and ``orbit.oem`` of ``sim`` into ``out_dir``.

    Args:
        sim: the sequence.
        out_dir: the sequence directory.
        cadence_s: the messages' sampling interval; default the frame times.
        offset_s: the first inner sample after the first frame, s.

    Returns:
        The two files.
    """
    out = Path(out_dir)
    t = message_times(sim, cadence_s, offset_s)
    t_j2000 = sim.w.epoch_j2000_s + t
    created = ccsds.ccsds_epoch(sim.sc.sequence.epoch_utc)  # fixed: same scenario, same bytes
    comment = [f"farnav simulator, scenario {sim.sc.sequence.name}"]
    # At the frame times the telemetry's attitude, labelled with the telemetry's times.
    q = sim.rot_body_measured.as_quat() if cadence_s is None else attitude_at(sim, t)
    aem = ccsds.write_aem(out / AEM_NAME, t_j2000, q, OBJECT_NAME,
                          interpolation="LINEAR", interpolation_degree=1, comments=comment,
                          creation_date=created)
    r, v = sim.w.orbit.state(t)
    oem = ccsds.write_oem(out / OEM_NAME, t_j2000, r, v, OBJECT_NAME, comments=comment,
                          creation_date=created)
    return [aem, oem]
