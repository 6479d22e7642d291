"""Two builds of the core timed side by side in one process, interleaved on the same frames.

Ratios between runs of ``farnav bench`` drift with the load of a shared machine; two builds loaded
together and called in alternation on the same frame see the same load, so their ratio is what a
change did to the speed. The other build is an extension module copied from an earlier checkout
(``python/farnav/_core*.so``) into a package directory of its own:

    mkdir -p /tmp/old/farnav_old && cp OLD/python/farnav/_core*.so /tmp/old/farnav_old/
    touch /tmp/old/farnav_old/__init__.py
    PYTHONPATH=/tmp/old python benchmarks/side_by_side.py farnav_old SEQUENCE [--rounds N]

Prints the median per-frame time of the whole pipeline (E) and of the detection with the default
config (Da) for each build, and the ratio new / old with its quartiles over rounds.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import random
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def _processor(core, seq, config, stars):
    c = seq.camera
    cam = core.CameraModel(c.width, c.height, list(c.principal_point), c.focal_length_mm,
                           list(c.pixel_size_um), list(c.radial), list(c.tangential),
                           c.saturation)
    cat = core.StarCatalog(np.ascontiguousarray(stars.ra_rad), np.ascontiguousarray(stars.dec_rad),
                           np.ascontiguousarray(stars.mag),
                           np.ascontiguousarray(stars.hip, dtype=np.uint32))
    from farnav.pipeline import capacities_for

    return core.FrameProcessor(config.to_core_dict(), cam, cat,
                               np.asarray(seq.q_cam_from_body, dtype=np.float64),
                               capacities_for(c))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", help="package name of the other build's extension (PKG._core)")
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--rounds", type=int, default=15, help="passes over the sequence")
    a = ap.parse_args(argv)

    from farnav import _core as new
    from farnav.config import PipelineConfig
    from farnav.frames import read_frame
    from farnav.pipeline import load_star_catalog
    from farnav.sequence import Sequence

    old = importlib.import_module(f"{a.old}._core")
    seq = Sequence.open(a.sequence)
    images = [read_frame(fr.path) for fr in seq.frames]
    config = PipelineConfig.robust()
    stars = load_star_catalog(config, seq.frames[0].t_j2000_s)
    sat = float(seq.camera.saturation)
    times: dict[str, list[float]] = {k: [] for k in ("E new", "E old", "Da new", "Da old")}
    rng = random.Random(0)
    gc.disable()
    for _ in range(a.rounds):
        procs = {"new": _processor(new, seq, config, stars), "old": _processor(old, seq, config, stars)}
        cores = {"new": new, "old": old}
        acc = {k: 0.0 for k in times}
        for fr, image in zip(seq.frames, images):
            order = ["new", "old"]
            rng.shuffle(order)
            for build in order:
                t0 = time.perf_counter()
                procs[build].process_frame(image, fr.t_j2000_s, fr.q_body_from_j2000, fr.v_j2000_mps)
                acc[f"E {build}"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                cores[build].detect(image, sat)
                acc[f"Da {build}"] += time.perf_counter() - t0
        for k in times:
            times[k].append(acc[k] / len(images))
    gc.enable()
    for k, v in times.items():
        print(f"{k:7s} median {statistics.median(v) * 1e3:.4f} ms a frame")
    for stage in ("E", "Da"):
        r = sorted(n / o for n, o in zip(times[f"{stage} new"], times[f"{stage} old"]))
        q1, med, q3 = np.percentile(r, [25, 50, 75])
        print(f"{stage:3s} new / old: median {med:.3f} (quartiles {q1:.3f} - {q3:.3f}) over {len(r)} rounds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
