"""Sequences for the cold-start tests: a preset as TIFF frames, and telemetry without attitude."""

from __future__ import annotations

import csv
from pathlib import Path

from farnav.simulate import override, preset_scenario, replace

Q_COLUMNS = ("q_body_from_j2000_x", "q_body_from_j2000_y", "q_body_from_j2000_z",
             "q_body_from_j2000_w")


def tiff_scenario(preset: str, n_frames: int, seed: int, **tables):
    """``preset`` with ``n_frames`` frames and ``seed``, written as TIFF, other tables replaced."""
    sc = override(preset_scenario(preset), n_frames=n_frames, seed=seed)
    tables["sequence"] = {"frame_format": "tiff", **tables.get("sequence", {})}
    return replace(sc, **tables)


def blank_attitude(seq_dir: Path, frames) -> None:
    """Empty the telemetry attitude of rows ``frames`` of a written sequence."""
    # The attitude comes from attitude.aem when the simulator wrote one: drop it.
    (seq_dir / "attitude.aem").unlink(missing_ok=True)
    tel = seq_dir / "telemetry.csv"
    with open(tel, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for i in frames:
        for k in Q_COLUMNS:
            rows[i][k] = ""
    with open(tel, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
