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


# --- Goals: whole sequences the project has not seen, defaults only ---

GOAL_SEED = 90_014
"""Seeds of the goal sequences (none of them used by a test or preset)."""


def _blank_attitude(seq_dir: Path, frames) -> None:
    import csv

    # The attitude comes from attitude.aem when the simulator wrote one: drop it.
    (seq_dir / "attitude.aem").unlink(missing_ok=True)
    tel = seq_dir / "telemetry.csv"
    with open(tel, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for i in frames:
        for k in "xyzw":
            rows[i][f"q_body_from_j2000_{k}"] = ""
    with open(tel, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _goal_scores(seq_dir: Path, results: Path, after: int = 0) -> dict:
    """Hit, false and x/y-within-1-px rates of a run, over the frames from ``after`` on."""
    import csv

    from farnav.errors import SequenceError
    from farnav.evaluate import evaluate_sequences

    sl = slice(after, None)
    try:
        fe = evaluate_sequences([(seq_dir, results)], write_json=False).frame_errors[0]
    except SequenceError:
        # Rows without any camera attitude (no_attitude) cannot be scored by the evaluator.
        with open(results, newline="") as fh:
            rows = list(csv.DictReader(fh))[sl]
        return {"frames": len(rows), "hit_pct": math.nan, "false_pct": math.nan,
                "xy_1px_pct": math.nan,
                "no_attitude": sum(r["status"] == "no_attitude" for r in rows),
                "mount_sigma_final_arcsec": math.nan}
    vis, hit, false = fe.visible[sl], fe.hit[sl], fe.false_target[sl]
    with np.errstate(invalid="ignore"):
        ok = hit & (np.abs(fe.err_x_px[sl]) < 1.0) & (np.abs(fe.err_y_px[sl]) < 1.0)
    found = fe.found[sl]
    with open(results, newline="") as fh:
        rows = list(csv.DictReader(fh))[sl]
    sig = [float(r["mount_sigma_arcsec"]) for r in rows if r.get("mount_sigma_arcsec")]
    return {"frames": int(len(vis)), "hit_pct": 100.0 * hit.sum() / max(1, vis.sum()),
            "false_pct": 100.0 * false.sum() / max(1, found.sum()),
            "xy_1px_pct": 100.0 * ok.sum() / max(1, vis.sum()),
            "no_attitude": sum(r["status"] == "no_attitude" for r in rows),
            "mount_sigma_final_arcsec": sig[-1] if sig else math.nan}


def run_goals(root: Path, n_frames: int) -> dict:
    """Simulate, track (with and without the cold start) and score the goal sequences."""
    import shutil

    from tqdm import tqdm

    from farnav.simulate import override, preset_scenario, replace, simulate
    from farnav.track import track_sequence

    def scenario(preset, seed, **tables):
        sc = override(preset_scenario(preset), n_frames=n_frames, seed=seed)
        tables["sequence"] = {"frame_format": "tiff", **tables.get("sequence", {})}
        return replace(sc, **tables)

    cases = {
        "mount 5 deg (far-16km)": (scenario("far-16km", GOAL_SEED + 1,
                                            camera={"mount_error_deg": 5.0}), None),
        "mount 5 deg (target-pointing)": (scenario("target-pointing", GOAL_SEED + 2,
                                                   camera={"mount_error_deg": 5.0}), None),
        "attitude outage 15 % + 5 % (far-16km, mount 0.3 deg)": (
            scenario("far-16km", GOAL_SEED + 3, camera={"mount_error_deg": 0.3}), "outage"),
        "attitude outage 15 % + 5 % (far-8km)": (scenario("far-8km", GOAL_SEED + 4), "outage"),
        "close range, 0-3 stars a frame, mount 0.25 deg": (
            scenario("far-3km", GOAL_SEED + 5, camera={"mount_error_deg": 0.25},
                     exposure={"auto": False, "fixed_s": 0.005}), "sparse"),
    }
    out = {}
    for name, (sc, kind) in tqdm(cases.items(), desc="goal sequences", file=sys.stderr):
        d = root / f"seq{len(out)}"
        seq = simulate(sc, d / "full", progress=False)[0]
        track_dir = seq
        if kind == "outage":
            track_dir = d / "blank"
            shutil.copytree(seq, track_dir)
            n = n_frames
            _blank_attitude(track_dir, list(range(int(0.15 * n)))
                            + list(range(n // 2, n // 2 + max(1, int(0.05 * n)))))
        row = {}
        for label, cold in (("farnav", True), ("without cold start", False)):
            res = d / f"results_{cold}.csv"
            t0 = time.perf_counter()
            track_sequence(track_dir, results_path=res, progress=False, cold_start=cold)
            row[label] = _goal_scores(seq, res)
            row[label]["time_s"] = time.perf_counter() - t0
            if kind == "sparse":
                # After calibration: from the first frame whose mount sigma is below 1 px.
                import csv

                with open(res, newline="") as fh:
                    sig = [float(r["mount_sigma_arcsec"] or "nan") for r in csv.DictReader(fh)]
                from farnav.camera import Camera

                px = 3600.0 * math.degrees(math.atan(1.0 / Camera.vbs().fx))
                first = next((i for i, v in enumerate(sig) if v < px), len(sig))
                row[label + ", calibrated"] = _goal_scores(seq, res, after=first)
                row[label + ", calibrated"]["from_frame"] = first
        import csv

        with open(seq / "truth.csv", newline="") as fh:
            nvis = [int(r["n_stars_visible"]) for r in csv.DictReader(fh)]
        row["stars_visible_median"] = float(np.median(nvis))
        out[name] = row
    return out


def run_real_sky(root: Path) -> dict:
    """The shared real night-sky frames without any prior, against the cedar-solve reference."""
    import csv
    import shutil

    from scipy.spatial.transform import Rotation

    from farnav.track import track_sequence

    here = Path(__file__).resolve().parents[1]
    ref = json.loads((here / "tests" / "data" / "real_sky_reference.json").read_text())["frames"]
    src = here.parent / "shared" / "data" / "real-sky"
    if not src.is_dir():
        src = Path("/work/shared/data/real-sky")
    out = {}
    for name, r in ref.items():
        seq = root / name
        shutil.copytree(src / name, seq)
        for p in seq.rglob("*"):
            p.chmod(0o755 if p.is_dir() else 0o644)
        t0 = time.perf_counter()
        track_sequence(seq, progress=False)
        dt = time.perf_counter() - t0
        with open(seq / "results.csv", newline="") as fh:
            row = next(csv.DictReader(fh))
        q = Rotation.from_quat([float(row[f"q_cam_from_j2000_{k}"]) for k in "xyzw"])
        qab = Rotation.from_quat([float(row[f"q_aberration_{k}"]) for k in "xyzw"])
        e = (qab.inv() * q) * Rotation.from_quat(r["q_cam_from_j2000"]).inv()
        bore, roll = _attitude_error_arcsec((qab.inv() * q).as_quat(), r["q_cam_from_j2000"])
        out[name] = {"status": row["status"], "n_stars": int(row["n_stars"]),
                     "err_arcsec": float(e.magnitude() * 180 / math.pi * 3600),
                     "boresight_arcsec": bore, "roll_arcsec": roll, "time_s": dt}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("solvers", "goals", "real", "all"), default="all")
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--stars", type=int, nargs="+", default=[5, 6, 8])
    ap.add_argument("--stack", type=int, default=6, help="frames stacked by farnav")
    ap.add_argument("--step-deg", type=float, default=2.0, help="camera turn between frames")
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--frames", type=int, default=200, help="frames of each goal sequence")
    ap.add_argument("--cedar-python", default=None, help="interpreter with cedar-solve")
    ap.add_argument("-o", "--output", default=None,
                    help="markdown file; the figures go to the same name with .json, where the "
                         "parts not run this time are kept")
    ap.add_argument("--cedar-worker", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.cedar_worker:
        cedar_worker(*args.cedar_worker)
        return 0

    parts: dict = {}
    if args.output and Path(args.output).with_suffix(".json").is_file():
        parts = json.loads(Path(args.output).with_suffix(".json").read_text())
    with tempfile.TemporaryDirectory(prefix="farnav-lis-bench-") as tmp:
        if args.part in ("solvers", "all"):
            parts["solvers"] = run_solvers(args, Path(tmp))
        if args.part in ("goals", "all"):
            parts["goals"] = {"frames": args.frames,
                              "cases": run_goals(Path(tmp) / "goals", args.frames)}
        if args.part in ("real", "all"):
            parts["real"] = run_real_sky(Path(tmp) / "real")
    text = format_markdown(parts)
    print(text)
    if args.output:
        from farnav.spec import atomic_write

        with atomic_write(args.output) as fh:
            fh.write(text)
        with atomic_write(Path(args.output).with_suffix(".json")) as fh:
            json.dump(parts, fh, indent=1)
    return 0


def run_solvers(args, tmp: Path) -> dict:
    """Both solvers and the stacked variant on the same synthetic fields."""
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
    if args.cedar_python:
        cedar_db = tmp / "cedar.npz"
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
    return {"camera": "VBS 752 x 580, 18.2 x 13.6 deg", "false_points": N_FALSE,
            "noise_px": NOISE_PX, "trials": args.trials, "stack": args.stack,
            "step_deg": args.step_deg, "build_tetra3rs_s": build_t3rs_s,
            "build_cedar_s": build_cedar_s, "rows": table}


def format_markdown(parts: dict) -> str:
    lines = ["# Lost-in-space identification and cold start", "",
             "Made by `benchmarks/lost_in_space.py` (figures in `lost_in_space.json`).", ""]
    r = parts.get("solvers")
    if r:
        lines += [
            "## Solvers on the same star fields", "",
            f"Per star count, {r['trials']} random attitudes of the VBS camera; each frame "
            f"holds that many stars plus {r['false_points']} false points, centroid noise "
            f"{r['noise_px']} px. 'stacked': {r['stack']} frames {r['step_deg']} deg apart, "
            "joined by the telemetry's relative rotation. Solved = a solution returned; within "
            "10\" = boresight error at most 10 arcsec (of all trials); wrong = solutions whose "
            f"boresight is more than {WRONG_ARCSEC:.0f}\" off (false identifications); errors "
            "are medians of the solved, boresight and roll about it.",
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
                t = row[key]
                lines.append(f"| {row['stars']} | {name} | {t['solved_pct']:.1f} | "
                             f"{t['within10_pct']:.1f} | {t['wrong']} | "
                             f"{t['bore_median_arcsec']:.2f} | {t['roll_median_arcsec']:.1f} | "
                             f"{t['time_median_ms']:.2f} |")
        lines += ["", f"Database build for the VBS field: tetra3rs {r['build_tetra3rs_s']:.1f} s, "
                  f"cedar-solve {r['build_cedar_s']:.1f} s.", ""]
    g = parts.get("goals")
    if g:
        lines += [
            "## Goal sequences", "",
            f"Simulated sequences of {g['frames']} frames with seeds no test or preset uses, "
            "default configuration; 'without cold start' gives the core the telemetry as it is "
            "(`track_sequence(..., cold_start=False)`). hit and x & y within 1 px are of the "
            "frames with the target visible, false of the frames reported. 'calibrated': from "
            "the first frame whose mount sigma is below one pixel.", "",
            "| sequence | run | frames | hit % | false % | x & y < 1 px % | no_attitude rows "
            "| final mount sigma \" |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, row in g["cases"].items():
            for label, t in row.items():
                if not isinstance(t, dict) or not t["frames"]:
                    continue
                extra = f" (from frame {t['from_frame']})" if "from_frame" in t else ""
                lines.append(f"| {name} | {label}{extra} | {t['frames']} | {t['hit_pct']:.1f} | "
                             f"{t['false_pct']:.1f} | {t['xy_1px_pct']:.1f} | "
                             f"{t['no_attitude']} | {t['mount_sigma_final_arcsec']:.1f} |")
        lines.append("")
    rr = parts.get("real")
    if rr:
        lines += ["## Real night-sky frames, no prior", "",
                  "farnav's apparent camera attitude against cedar-solve's "
                  "(`tests/data/real_sky_reference.json`).", "",
                  "| frame | status | stars identified | attitude difference \" "
                  "| boresight \" | roll \" |", "|---|---|---|---|---|---|"]
        for name, t in rr.items():
            lines.append(f"| {name} | {t['status']} | {t['n_stars']} | {t['err_arcsec']:.1f} | "
                         f"{t['boresight_arcsec']:.1f} | {t['roll_arcsec']:.1f} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
