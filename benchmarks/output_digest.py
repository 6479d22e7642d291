"""Digest of every output of the core over fixed sequences: proof that a change kept them bit for bit.

A change meant to leave behaviour alone (a re-layout, a tuning) must give the same digest before
and after. The digest hashes, per sequence and per pipeline mode, every field of every
``FrameResult`` (floats by their exact bits), every cluster and every stage statistic; and, per
frame, the clusters of ``farnav._core.detect`` with the default config and with the peers' fixed
thresholds, on the frame as uint16 and as float32.

    python benchmarks/output_digest.py --data DIR --make      # simulate the sequences into DIR once
    python benchmarks/output_digest.py --data DIR --out A.json
    python benchmarks/output_digest.py --compare A.json B.json

The sequences are simulator presets at fixed seeds; ``--make`` writes them once, so that the
digests of two builds are taken on the same frames even if the simulator changes in between.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

SEQUENCES = (("far-16km", 400), ("roi-truncation", 400), ("eclipse-intruder", 200),
             ("target-pointing", 200), ("inertial", 200), ("far-3km", 200))
MODES = ("paper", "robust")


def fixed_detect_config(frame: np.ndarray, saturation: float) -> dict:
    """The peers' job in the bench: fixed thresholds at 3 and 6 sigma of a global median/MAD."""
    sample = frame[::4, ::4].astype(np.float64).ravel()
    sample = sample[sample != 0]
    b = float(np.median(sample))
    sigma = max(1.4826 * float(np.median(np.abs(sample - b))), 1.0)
    t_low, t_high = np.floor(b + 3 * sigma) + 0.5, np.floor(b + 6 * sigma) + 0.5
    return {"threshold": "fixed", "i1": t_low / saturation, "i2": t_high / saturation,
            "background": "global", "subtract_background": True, "min_pixels": 1}


def _feed(h: "hashlib._Hash", value) -> None:
    """Hash a value exactly: floats by their bits, arrays by dtype, shape and bytes."""
    if value is None:
        h.update(b"N")
    elif isinstance(value, (bool, np.bool_)):
        h.update(b"T" if value else b"F")
    elif isinstance(value, (int, np.integer)):
        h.update(b"i" + str(int(value)).encode())
    elif isinstance(value, (float, np.floating)):
        h.update(b"f" + struct.pack("<d", float(value)))
    elif isinstance(value, str):
        h.update(b"s" + value.encode())
    elif isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(b"a" + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    elif isinstance(value, dict):
        h.update(b"{")
        for k in sorted(value):
            _feed(h, str(k))
            _feed(h, value[k])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _feed(h, v)
        h.update(b"]")
    else:
        raise TypeError(f"cannot digest {type(value).__name__}")


_RESULT_FIELDS = ("status", "target_found", "target_x", "target_y", "los_j2000",
                  "target_confidence", "target_flags", "target_cluster", "q_cam_from_j2000",
                  "q_cam_from_body", "q_aberration", "attitude_updated", "n_clusters", "n_stars",
                  "n_hotspots", "background", "noise", "i1", "i2", "cluster_overflow", "clusters",
                  "stats")


def _result_fields(r) -> list:
    out = []
    for name in _RESULT_FIELDS:
        v = getattr(r, name)
        out.append(np.asarray(v) if isinstance(v, (list, tuple)) else v)
    return out


def digest_sequence(seq_dir: Path) -> dict[str, str]:
    """The digests of one sequence: each mode's pipeline outputs and the detector's clusters."""
    from farnav import _core
    from farnav.config import PipelineConfig
    from farnav.frames import read_frame
    from farnav.pipeline import Pipeline
    from farnav.sequence import Sequence

    seq = Sequence.open(seq_dir)
    images = [read_frame(fr.path) for fr in seq.frames]
    out = {}
    for mode in MODES:
        config = PipelineConfig.for_mode(mode)
        pipe = Pipeline.from_sequence(seq, config)
        h = hashlib.sha256()
        for fr, image in zip(seq.frames, images):
            r = pipe.process(image, fr.t_j2000_s, fr.q_body_from_j2000, fr.v_j2000_mps)
            _feed(h, _result_fields(r))
        out[f"pipeline/{mode}"] = h.hexdigest()
    sat = float(seq.camera.saturation)
    for name in ("default", "fixed"):
        for dtype in ("uint16", "float32"):
            h = hashlib.sha256()
            for image in images:
                frame = image.astype(dtype) if dtype == "float32" else image
                cfg = fixed_detect_config(image, sat) if name == "fixed" else None
                clusters, stats = _core.detect(frame, sat, cfg)
                _feed(h, [clusters, stats])
            out[f"detect/{name}/{dtype}"] = h.hexdigest()
    return out


def make_data(data: Path) -> None:
    """Simulate the digest's sequences into ``data`` (once)."""
    data.mkdir(parents=True, exist_ok=True)
    for preset, n in SEQUENCES:
        if not (data / preset / "telemetry.csv").exists():
            subprocess.run([sys.executable, "-m", "farnav", "-q", "simulate", "--preset", preset,
                            "--frames", str(n), str(data / preset)], check=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("/work/identity-data"))
    ap.add_argument("--make", action="store_true", help="simulate the sequences into --data")
    ap.add_argument("--out", type=Path, help="write the digest JSON here")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"))
    a = ap.parse_args(argv)
    if a.compare:
        da, db = (json.loads(p.read_text()) for p in a.compare)
        keys = sorted(set(da) | set(db))
        bad = [k for k in keys if da.get(k) != db.get(k)]
        for k in keys:
            print(f"{'same' if k not in bad else 'DIFFERENT':9s} {k}")
        print(f"{len(keys) - len(bad)} same, {len(bad)} different")
        return 1 if bad else 0
    if a.make:
        make_data(a.data)
    digest = {}
    for preset, _ in SEQUENCES:
        for k, v in digest_sequence(a.data / preset).items():
            digest[f"{preset}/{k}"] = v
            print(f"{preset}/{k} {v[:16]}", file=sys.stderr)
    text = json.dumps(digest, indent=1, sort_keys=True) + "\n"
    if a.out:
        a.out.write_text(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
