"""Lost-in-space solvers on the same synthetic star fields: tetra3rs, cedar-solve, and farnav's
multi-frame stacking, for a given number of stars per frame plus false points.

A trial is a random attitude of the camera; the frame holds the ``n`` brightest Hipparcos stars in
its field (centroid noise 0.1 px) and 3 false points (the target and hot pixels, at random places
with a brightness among the stars'). Both solvers get the same distortion-free pinhole centroids
and a database built from the same Hipparcos table (``farnav.catalog``) for the same field of view.
The stacked variant gives tetra3rs the union of ``--stack`` consecutive frames mapped into the
first by the known relative rotation (the attitude telemetry turns the camera by ``--step-deg``
a frame, as an orbit-fixed pointing does): a star seen in several frames lands on one place, a
false point (static in the image, or moving with the target) does not and is given last.

cedar-solve pins numpy < 2 and Pillow < 9, so it cannot share farnav's environment; it runs in
another interpreter (``--cedar-python``), which must have cedar-solve and numpy, fed the same
centroids through a temporary file.

Usage::

    python benchmarks/lost_in_space.py --cedar-python /path/to/venv/bin/python \
        -o benchmarks/lost_in_space.md
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

N_FALSE = 3
NOISE_PX = 0.1
STAR_MAG_LIMIT = 7.0
WRONG_ARCSEC = 600.0
"""A boresight this far off is a false identification, not noise (about 7 VBS pixels)."""


def _trials(camera, stars, n_stars: int, n_trials: int, stack: int, step_deg: float,
            seed: int) -> list[dict]:
    """Trials of ``stack`` frames each (frame 0 is the single-frame case)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    los = stars.los_j2000()
    out = []
    while len(out) < n_trials:
        q0 = Rotation.random(random_state=int(rng.integers(1 << 31)))
        axis = rng.normal(size=3)
        axis[2] = 0.0  # turn across the field (orbit-fixed pointing), not about the boresight
        axis /= np.linalg.norm(axis)
        frames = []
        false_xy = rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (N_FALSE, 2))
        good = True
        for k in range(stack):
            q = Rotation.from_rotvec(axis * math.radians(step_deg) * k) * q0
            d = q.apply(los)
            px = camera.project(d)
            m = np.flatnonzero((d[:, 2] > 0) & camera.in_image(px, 2.0))
            if m.size < n_stars:
                good = False
                break
            m = m[np.argsort(stars.mag[m], kind="stable")][:n_stars]
            xy = px[m] + rng.normal(0.0, NOISE_PX, (n_stars, 2))
            b = 10.0 ** (-0.4 * stars.mag[m])
            fb = rng.uniform(b.min(), b.max(), N_FALSE)
            # The target drifts slowly, hot pixels stay.
            fxy = false_xy + np.array([[0.5 * k, 0.3 * k]] + [[0.0, 0.0]] * (N_FALSE - 1))
            frames.append({"q": q.as_quat(), "xy": np.vstack([xy, fxy]),
                           "b": np.concatenate([b, fb]), "hip": stars.hip[m]})
        if good:
            out.append({"frames": frames})
    return out


def _attitude_error_arcsec(q_est, q_true) -> tuple[float, float]:
    """(boresight, roll) error of ``q_est`` against ``q_true``, arcsec: the angle between the
    two +z axes, and the rotation left about the boresight."""
    from scipy.spatial.transform import Rotation

    e = Rotation.from_quat(q_est) * Rotation.from_quat(q_true).inv()
    z = e.inv().apply([0.0, 0.0, 1.0])
    bore = math.atan2(math.hypot(z[0], z[1]), z[2])
    roll = abs(e.as_rotvec()[2])
    k = 180.0 / math.pi * 3600.0
    return bore * k, roll * k


def _stack_field(camera, trial: dict, merge_px: float = 3.0):
    """The stacked virtual field of a trial in frame 0's pinhole frame: (m, 3) (u, v, rank)."""
    from scipy.spatial.transform import Rotation

    q0 = Rotation.from_quat(trial["frames"][0]["q"])
    pts: list[np.ndarray] = []
    bright: list[float] = []
    count: list[int] = []
    for fr in trial["frames"]:
        d = camera.unproject(fr["xy"])
        # Relative rotation from the telemetry: frame k's camera to frame 0's camera.
        rel = q0 * Rotation.from_quat(fr["q"]).inv()
        d0 = rel.apply(d)
        uv = np.stack([camera.fx * d0[:, 0] / d0[:, 2], camera.fx * d0[:, 1] / d0[:, 2]], -1)
        for p, b in zip(uv, fr["b"]):
            for i, q in enumerate(pts):
                if np.hypot(*(p - q)) < merge_px:
                    count[i] += 1
                    bright[i] = max(bright[i], b)
                    break
            else:
                pts.append(p)
                bright.append(b)
                count.append(1)
    uv = np.array(pts)
    # Points seen in several frames first (stars), single sightings (false points, or stars at
    # the edge) after, each group by brightness.
    rank = np.array(count) * 1e6 + np.array(bright) / max(bright)
    order = np.argsort(-rank, kind="stable")
    return uv[order], rank[order]


def run_tetra3rs(db, camera, trials: list[dict], stack: int) -> list[dict]:
    out = []
    for tr in trials:
        fr = tr["frames"][0]
        t0 = time.perf_counter()
        if stack <= 1:
            s = db.solve(fr["xy"], fr["b"])
        else:
            uv, rank = _stack_field(camera, tr)
            half_w = max(camera.width / 2.0, float(np.max(np.abs(uv[:, 0]))) + 2.0)
            half_h = max(camera.height / 2.0, float(np.max(np.abs(uv[:, 1]))) + 2.0)
            s = db.solve_pinhole(np.column_stack([uv, rank]), width=int(2 * half_w) + 1,
                                 height=int(2 * half_h) + 1)
        dt = 1e3 * (time.perf_counter() - t0)
        out.append({"solved": s is not None, "time_ms": dt,
                    "err_arcsec": _attitude_error_arcsec(s.q_cam_from_j2000, fr["q"])
                    if s is not None else (math.nan, math.nan)})
    return out


def run_cedar(python: str, camera, cedar_db: Path, trials: list[dict]) -> list[dict]:
    """Solve frame 0 of every trial with cedar-solve in ``python``; the attitude is the q-method
    fit of its matched stars (farnav's camera model, scipy), independent of its RA/Dec/roll."""
    from farnav.lost_in_space import pinhole_centroids

    with tempfile.TemporaryDirectory() as tmp:
        req = Path(tmp) / "in.npz"
        res = Path(tmp) / "out.json"
        uvs = [pinhole_centroids(camera, tr["frames"][0]["xy"]) for tr in trials]
        bs = [tr["frames"][0]["b"] for tr in trials]
        np.savez(req, n=len(trials), width=camera.width, height=camera.height,
                 fx=camera.fx, **{f"uv{i}": u for i, u in enumerate(uvs)},
                 **{f"b{i}": b for i, b in enumerate(bs)})
        subprocess.run([python, __file__, "--cedar-worker", str(cedar_db), str(req), str(res)],
                       check=True)
        answers = json.loads(res.read_text())
    return [_fit_answer(camera, tr, a) for tr, a in zip(trials, answers)]


_STARS_BY_HIP: dict[int, np.ndarray] = {}
"""J2000 direction of each benchmark star by Hipparcos number (filled by main)."""


def _fit_answer(camera, trial: dict, a: dict) -> dict:
    from scipy.spatial.transform import Rotation

    if not a["solved"] or len(a["hip"]) < 2:
        return {"solved": False, "time_ms": a["time_ms"], "err_arcsec": (math.nan, math.nan)}
    uv = np.asarray(a["uv"], dtype=float)
    d = np.column_stack([uv[:, 0] / camera.fx, uv[:, 1] / camera.fx, np.ones(len(uv))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.array([_STARS_BY_HIP[int(h)] for h in a["hip"]])
    rot, _ = Rotation.align_vectors(d, r)
    return {"solved": True, "time_ms": a["time_ms"],
            "err_arcsec": _attitude_error_arcsec(rot.as_quat(), trial["frames"][0]["q"])}


def cedar_worker(db_path: str, req_path: str, res_path: str) -> None:
    """Runs inside cedar-solve's interpreter: solve each request, write the matches."""
    import tetra3

    t3 = tetra3.Tetra3(load_database=db_path)
    z = np.load(req_path)
    w, h, fx = int(z["width"]), int(z["height"]), float(z["fx"])
    fov = math.degrees(2.0 * math.atan(w / (2.0 * fx)))
    out = []
    for i in range(int(z["n"])):
        uv, b = z[f"uv{i}"], z[f"b{i}"]
        order = np.argsort(-b, kind="stable")
        uv = uv[order]
        yx = np.column_stack([uv[:, 1] + h / 2.0, uv[:, 0] + w / 2.0])
        t0 = time.perf_counter()
        r = t3.solve_from_centroids(yx, (h, w), fov_estimate=fov, return_matches=True,
                                    distortion=0)
        dt = 1e3 * (time.perf_counter() - t0)
        if r.get("RA") is None:
            out.append({"solved": False, "time_ms": dt})
            continue
        m = np.asarray(r["matched_centroids"], dtype=float)
        out.append({"solved": True, "time_ms": dt,
                    "uv": np.column_stack([m[:, 1] - w / 2.0, m[:, 0] - h / 2.0]).tolist(),
                    "hip": [int(x) for x in np.asarray(r["matched_catID"]).ravel()]})
    Path(res_path).write_text(json.dumps(out))


def cedar_build(python: str, camera, stars, path: Path) -> None:
    """Build cedar-solve's database for ``camera`` from the same star table, in ``python``."""
    from farnav.lost_in_space import horizontal_fov_deg

    with tempfile.TemporaryDirectory() as tmp:
        cat = Path(tmp) / "hip_main.dat"
        with open(cat, "w") as fh:
            for h, ra, de, m in zip(stars.hip, np.degrees(stars.ra_rad),
                                    np.degrees(stars.dec_rad), stars.mag):
                fields = ["H", str(int(h)), "", "", "", f"{m:.3f}", "", "", f"{ra:.9f}",
                          f"{de:.9f}", "", "", "0", "0"]
                fh.write("|".join(fields) + "\n")
        fov = horizontal_fov_deg(camera)
        code = ("import tetra3,sys; t=tetra3.Tetra3(load_database=None); "
                f"t.generate_database(max_fov={fov!r}, min_fov={fov!r}, star_catalog=sys.argv[1],"
                " epoch_proper_motion=None, save_as=sys.argv[2])")
        subprocess.run([python, "-c", code, str(cat), str(path)], check=True,
                       stderr=subprocess.DEVNULL)


def _summary(rows: list[dict]) -> dict:
    n = len(rows)
    solved = [r for r in rows if r["solved"]]
    errs = np.array([r["err_arcsec"] for r in solved]).reshape(-1, 2)
    bore, roll = errs[:, 0], errs[:, 1]
    good = int(np.sum(bore <= 10.0))
    return {"n": n, "solved_pct": 100.0 * len(solved) / n if n else 0.0,
            "within10_pct": 100.0 * good / n if n else 0.0,
            "wrong": int(np.sum(bore > WRONG_ARCSEC)),
            "bore_median_arcsec": float(np.median(bore)) if bore.size else math.nan,
            "roll_median_arcsec": float(np.median(roll)) if roll.size else math.nan,
            "time_median_ms": float(np.median([r["time_ms"] for r in rows])) if rows else 0.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--stars", type=int, nargs="+", default=[5, 6, 8])
    ap.add_argument("--stack", type=int, default=4, help="frames stacked by farnav")
    ap.add_argument("--step-deg", type=float, default=2.0, help="camera turn between frames")
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--cedar-python", default=None, help="interpreter with cedar-solve")
    ap.add_argument("--cache", default=None, help="database cache directory")
    ap.add_argument("-o", "--output", default=None, help="write the markdown table here")
    ap.add_argument("--cedar-worker", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.cedar_worker:
        cedar_worker(*args.cedar_worker)
        return 0

    from tqdm import tqdm

    from farnav.camera import Camera
    from farnav.catalog import load_hipparcos
    from farnav.lost_in_space import DEFAULT_MAG_LIMIT, StarDatabase

    camera = Camera.vbs()
    epoch = 2012.3
    t0 = time.perf_counter()
    db = StarDatabase.build(camera, epoch)
    build_t3rs_s = time.perf_counter() - t0
    stars = load_hipparcos(STAR_MAG_LIMIT, epoch)
    _STARS_BY_HIP.update({int(h): v for h, v in zip(stars.hip, stars.los_j2000())})
    build_cedar_s = math.nan
    cedar_db = None
    tmpdir = tempfile.TemporaryDirectory()
    if args.cedar_python:
        cedar_db = Path(tmpdir.name) / "cedar.npz"
        t0 = time.perf_counter()
        cedar_build(args.cedar_python, camera, load_hipparcos(DEFAULT_MAG_LIMIT, epoch),
                    cedar_db)
        build_cedar_s = time.perf_counter() - t0

    table = []
    for n in tqdm(args.stars, desc="lost in space", unit="star count", file=sys.stderr):
        trials = _trials(camera, stars, n, args.trials, args.stack, args.step_deg,
                         args.seed + n)
        row = {"stars": n, "tetra3rs": _summary(run_tetra3rs(db, camera, trials, 1)),
               "farnav_stacked": _summary(run_tetra3rs(db, camera, trials, args.stack))}
        if cedar_db is not None:
            row["cedar"] = _summary(run_cedar(args.cedar_python, camera, cedar_db, trials))
        table.append(row)
    result = {"camera": "VBS 752 x 580, 18.2 x 13.6 deg", "false_points": N_FALSE,
              "noise_px": NOISE_PX, "trials": args.trials, "stack": args.stack,
              "step_deg": args.step_deg, "build_tetra3rs_s": build_t3rs_s,
              "build_cedar_s": build_cedar_s, "rows": table}
    text = format_markdown(result)
    print(text)
    if args.output:
        from farnav.spec import atomic_write

        with atomic_write(args.output) as fh:
            fh.write(text)
        with atomic_write(Path(args.output).with_suffix(".json")) as fh:
            json.dump(result, fh, indent=1)
    return 0


def format_markdown(r: dict) -> str:
    lines = [
        f"Per star count, {r['trials']} random attitudes; each frame holds that many stars plus "
        f"{r['false_points']} false points, centroid noise {r['noise_px']} px. "
        f"'stacked': {r['stack']} frames {r['step_deg']} deg apart, joined by the telemetry's "
        "relative rotation. Solved = a solution returned; within 10\" = boresight error at most "
        "10 arcsec (of all trials); wrong = solutions whose boresight is more than "
        f"{WRONG_ARCSEC:.0f}\" off (false identifications); errors are medians of the solved, "
        "boresight and roll about it.",
        "",
        "| stars | solver | solved % | within 10\" % | wrong | boresight \" | roll \" "
        "| median time ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        for key, name in (("cedar", "cedar-solve"), ("tetra3rs", "tetra3rs"),
                          ("farnav_stacked", f"tetra3rs, {r['stack']} frames stacked")):
            if key not in row:
                continue
            s = row[key]
            lines.append(f"| {row['stars']} | {name} | {s['solved_pct']:.1f} | "
                         f"{s['within10_pct']:.1f} | {s['wrong']} | "
                         f"{s['bore_median_arcsec']:.2f} | {s['roll_median_arcsec']:.1f} | "
                         f"{s['time_median_ms']:.2f} |")
    lines += ["", f"Database build for the VBS field: tetra3rs {r['build_tetra3rs_s']:.1f} s, "
              f"cedar-solve {r['build_cedar_s']:.1f} s.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
