"""A long run with injected faults: memory stays flat and the run finishes.

Not a CI test (minutes, and memory figures depend on the machine): run it by hand,

    python benchmarks/long_run.py --frames 100000

Frames are rendered in memory (a 320 x 240 cut of the VBS camera slewing slowly over the
Hipparcos sky, a moving target, hot pixels, noise) and given to the pipeline one by one, as
``farnav track`` does, with faults every few hundred frames: frames of another camera size and
frames that are not images (the error ``--skip-bad-frames`` turns into a ``bad_frame`` row),
clock jumps and near-repeated times (the pipeline is reset, as ``farnav track`` does at a time
discontinuity), one-row attitude spikes of 4 degrees, and bursts of cosmic rays. The resident
set size is sampled every ``--sample`` frames; the report gives its growth after warm-up, the
frames per second and what each fault did to the target.

Measured (2026-12-22, robust mode, a loaded 2-core machine, 100 000 frames, a fault every 250
frames): 63 frames/s with rendering; resident set 105.2 MiB at the start, 106.6 MiB from frame
10 000 to frame 100 000 (+0.0 MiB over 90 000 frames); the target within 2 px in 99.3 % of the
frames; 134 bad frames refused; after each of the 399 faults the target back within 1 frame
(median), at most 4 (a clock jump), none lost until the next fault.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from farnav.camera import Camera
from farnav.catalog import load_hipparcos
from farnav.config import PipelineConfig
from farnav.errors import FarnavError
from farnav.pipeline import Pipeline, load_star_catalog
from farnav.spec import julian_epoch_year, parse_utc

W, H = 320, 240
DT_S = 2.0
FAULTS = ("other_size", "not_an_image", "clock_jump", "short_step", "attitude_spike",
          "cosmic_rays")


def rss_mib() -> float:
    """Resident set size of this process, MiB (Linux)."""
    with open("/proc/self/status", encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class Scene:
    """A slowly slewing camera over the real sky, a moving target, hot pixels, noise."""

    def __init__(self, camera: Camera, t0: float, seed: int):
        self.cam = camera
        self.rng = np.random.default_rng(seed)
        stars = load_hipparcos(mag_limit=7.5, epoch_jyear=julian_epoch_year(t0))
        self.u = stars.los_j2000()
        self.flux = 1.2e6 * 10.0 ** (-0.4 * stars.mag)
        self.r0 = Rotation.from_euler("ZYZ", [60.0, 70.0, 15.0], degrees=True).inv()
        yy, xx = np.mgrid[-3:4, -3:4]
        self.stamp_offsets = (yy.ravel(), xx.ravel())
        # Background shot noise and read noise from a bank of frames (drawing them anew for
        # every frame would take most of the run).
        self.noise = self.rng.normal(0.0, math.sqrt(100.0 + 5.0**2), (16, H, W))

    def attitude(self, k: int) -> Rotation:
        # About 0.2 px of star motion a frame, round the sky every 72 000 frames.
        return Rotation.from_rotvec([0.0, math.radians(0.005) * k, 0.0]) * self.r0

    def target_px(self, k: int) -> tuple[float, float]:
        # An ellipse in the image at about 1.3 px a frame against the stars' 0.2 px.
        return (W / 2 + 90 * math.cos(k / 60.0), H / 2 + 70 * math.sin(k / 60.0))

    def render(self, k: int) -> np.ndarray:
        img = np.full((H, W), 100.0)
        d = self.attitude(k).apply(self.u)
        front = d[:, 2] > 0.9
        px = self.cam.project(d[front])
        ok = self.cam.in_image(px, margin_px=3.5)
        pts = list(zip(px[ok, 0], px[ok, 1], self.flux[front][ok]))
        pts.append((*self.target_px(k), 1.2e6 * 10 ** (-0.4 * 5.0)))
        dy, dx = self.stamp_offsets
        for x, y, f in pts:
            ix, iy = int(round(x)), int(round(y))
            g = np.exp(-((ix + dx - x) ** 2 + (iy + dy - y) ** 2) / (2 * 0.9**2))
            img[iy + dy, ix + dx] += f * g / g.sum()
        img[30, 40] += 1500.0  # hot pixels, one of them listed
        img[200, 250] += 1200.0
        img += self.noise[self.rng.integers(len(self.noise))]
        return np.clip(np.rint(img), 0, 4095).astype(np.uint16)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--fault-every", type=int, default=250, help="frames between faults")
    ap.add_argument("--sample", type=int, default=5000, help="frames between memory samples")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)

    cam = Camera(width=W, height=H, principal_point=(W / 2 - 0.5, H / 2 - 0.5),
                 focal_length_mm=20.187, pixel_size_um=(8.6, 8.3), radial=(0.0, 0.0, 0.0),
                 tangential=(0.0, 0.0))
    t0 = parse_utc("2012-04-25T12:18:54.000Z")
    scene = Scene(cam, t0, a.seed)
    config = PipelineConfig.for_mode("robust")
    pipe = Pipeline(config, cam, load_star_catalog(config, t0), [0.0, 0.0, 0.0, 1.0])
    pipe.set_hotspots(np.array([[40.0, 30.0]]))
    rng = np.random.default_rng(a.seed + 1)

    t = t0
    counts = {f: 0 for f in FAULTS}
    recovery: dict[str, list[int]] = {f: [] for f in FAULTS}
    pending: tuple[str, int] | None = None
    n_found = n_bad = 0
    rss = [(0, rss_mib())]
    t_start = time.perf_counter()
    for k in tqdm(range(a.frames), unit="frame", file=sys.stderr, mininterval=2.0):
        due = k and k % a.fault_every == 0
        fault = FAULTS[(k // a.fault_every - 1) % len(FAULTS)] if due else None
        image = scene.render(k)
        t += DT_S
        q_body = scene.attitude(k).as_quat()
        if fault == "other_size":
            image = np.zeros((120, 160), dtype=np.uint16)
        elif fault == "not_an_image":
            image = np.zeros((H, W, 3), dtype=np.uint16)
        elif fault == "clock_jump":
            t += 600.0
            pipe.reset()
        elif fault == "short_step":
            t -= DT_S - 0.001
            pipe.reset()
        elif fault == "attitude_spike":
            q_body = (Rotation.from_rotvec(np.radians([0.0, 4.0, 0.0]))
                      * scene.attitude(k)).as_quat()
        elif fault == "cosmic_rays":
            for _ in range(300):
                image[rng.integers(0, H), rng.integers(0, W)] = 4095
        if fault:
            counts[fault] += 1
            if pending is not None:
                recovery[pending[0]].append(-1)  # not back before the next fault
            pending = (fault, k)
        try:
            r = pipe.process(image, t, q_body, None)
        except FarnavError:
            n_bad += 1
            continue
        found = bool(r.target_found) and math.hypot(
            r.target_x - scene.target_px(k)[0], r.target_y - scene.target_px(k)[1]) < 2.0
        n_found += found
        if pending is not None and found:
            recovery[pending[0]].append(k - pending[1])
            pending = None
        if (k + 1) % a.sample == 0:
            rss.append((k + 1, rss_mib()))
            print(f"frame {k + 1}: RSS {rss[-1][1]:.1f} MiB, target within 2 px so far "
                  f"{n_found}, bad frames {n_bad}", flush=True)
    wall = time.perf_counter() - t_start

    warm = [m for n, m in rss if n >= min(10_000, a.frames // 4)]
    print(f"frames {a.frames}, wall {wall:.0f} s, {a.frames / wall:.0f} frames/s "
          f"(rendering included)")
    print(f"target within 2 px in {n_found} frames ({100 * n_found / a.frames:.1f} %), "
          f"{n_bad} bad frames refused")
    print("RSS MiB at frame: " + ", ".join(f"{n}: {m:.1f}" for n, m in rss))
    if len(warm) >= 2:
        print(f"RSS growth after warm-up: {warm[-1] - warm[0]:+.1f} MiB over "
              f"{rss[-1][0] - rss[-len(warm)][0]} frames")
    for f in FAULTS:
        rec = recovery[f]
        back = [v for v in rec if v >= 0]
        print(f"  {f:15s} {counts[f]:4d} injected; back on the target after "
              f"median {np.median(back) if back else float('nan'):.0f}, max "
              f"{max(back) if back else float('nan')} frames; not back before the next fault "
              f"{rec.count(-1)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
