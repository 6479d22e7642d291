"""Campaign throughput, measured as ratios in one run: writes benchmarks/campaign.md.

1. One worker: a run of N far-16km frames simulated in memory (fast renderer), tracked in robust
   mode and scored (``farnav.campaign.tasks.run_task``, what a campaign worker does), against
   decoding the same frames from PNG alone (``farnav.frames.read_frame``, written beforehand by
   ``farnav simulate`` with the same renderer). Goal: ratio <= 1.0. The two are timed
   alternately, twice each, and the better of each pair is kept (the machine is shared).
2. Scaling: the same campaign of R runs on a LocalCluster of one worker and of two workers (one
   thread each); submission to last result. Goal: two workers >= 1.8 x one.
3. The ARGON campaign (``farnav campaign --preset argon``), both modes, two workers: wall time
   (only with ``--argon``; it takes minutes).

    python benchmarks/campaign.py [--frames 1000] [--runs 8] [--run-frames 150] [--argon]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# One thread per BLAS/OpenMP pool, as dask's nanny sets for every campaign worker it spawns
# (``distributed.nanny.pre-spawn-environ``): the one-worker task below runs in this process and
# would otherwise count idle BLAS threads spinning as its CPU time. Set before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def _spec(frames: int, seeds: list[int], modes: list[str], renderer: str = "fast"):
    from farnav.campaign import campaign_from_dict

    return campaign_from_dict({"campaign": {"frames": frames, "modes": modes,
                                            "renderer": renderer},
                               "run": [{"preset": "far-16km", "seeds": seeds}]})


def bench_one_worker(n_frames: int, tmp: Path) -> dict:
    from farnav import simulate
    from farnav.campaign.tasks import run_task
    from farnav.frames import read_frame

    spec = _spec(n_frames, [1], ["robust"])
    run = spec.runs[0]
    seq = tmp / "seq"
    world = simulate.World(run.scenario, fast_render=True)
    simulate.engine.write_sequence(simulate.SequenceSimulator(world, 0), seq, progress=False)
    frames = sorted((seq / "frames").glob("*.png"))
    run_task(_spec(5, [1], ["robust"]).runs[0], ("robust",), "fast")  # warm the catalog cache

    def decode() -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        for f in frames:
            read_frame(f)
        return time.perf_counter() - t0, time.process_time() - c0

    def task() -> tuple[float, float, dict]:
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_task(run, ("robust",), "fast")
        return time.perf_counter() - t0, time.process_time() - c0, res

    d1, dc1 = decode()
    t1, tc1, res = task()
    d2, dc2 = decode()
    t2, tc2, _ = task()
    dec, sim = min(d1, d2), min(t1, t2)
    dec_cpu, sim_cpu = min(dc1, dc2), min(tc1, tc2)
    m = res["metrics"]["robust"]
    return {"frames": len(frames), "decode_s": dec, "task_s": sim, "ratio": sim / dec,
            "decode_cpu_s": dec_cpu, "task_cpu_s": sim_cpu, "cpu_ratio": sim_cpu / dec_cpu,
            "hit_rate_pct": m["hit_rate_pct"], "pairs": [(d1, t1), (d2, t2)]}


def bench_scaling(n_runs: int, run_frames: int, tmp: Path) -> dict:
    """Submission to last result on warm workers (imports and catalog loaded by a first, tiny
    campaign on the same cluster), so that the figure is the throughput, not the start-up."""
    from farnav.campaign.engine import open_client, run_tasks

    spec = _spec(run_frames, list(range(1, n_runs + 1)), ["robust"])
    out: dict[int, list[float]] = {}
    for w in (1, 2):
        with open_client(None, w) as (client, info):
            run_tasks(_spec(2, list(range(100, 100 + w)), ["robust"]), client, info,
                      progress=False)
            for _ in range(2):
                run_tasks(spec, client, info, progress=False)
                out.setdefault(w, []).append(info.wall_time_s)
    one, two = min(out[1]), min(out[2])
    return {"runs": n_runs, "run_frames": run_frames, "one_s": one, "two_s": two,
            "speedup": one / two, "all": out}


def bench_argon(tmp: Path) -> dict:
    out = tmp / "argon"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "farnav", "-q", "campaign", "--preset", "argon",
                    str(out), "--workers", "2"], check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    md = (out / "campaign.md").read_text()
    return {"wall_s": wall, "markdown": md}


def _load() -> str:
    try:
        return " / ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--run-frames", type=int, default=150)
    ap.add_argument("--argon", action="store_true", help="also run the ARGON campaign")
    ap.add_argument("--argon-wall-s", type=float, default=None,
                    help="quote an ARGON wall time measured separately instead of running it")
    ap.add_argument("--no-scaling", action="store_true", help="skip the scaling measurement")
    ap.add_argument("--out", type=Path, default=HERE / "campaign.md")
    a = ap.parse_args(argv)
    lines = ["# Campaign throughput", "",
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, load average before {_load()} (1 / 5 / 15 min); "
             "python benchmarks/campaign.py" + (" --argon" if a.argon else ""), ""]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        print("one worker ...", file=sys.stderr)
        r = bench_one_worker(a.frames, tmp)
        nf = r["frames"]
        lines += ["## One worker: simulate + track + score against PNG decoding", "",
                  "| | frames | wall s | wall ms / frame | CPU s | CPU ms / frame |",
                  "|---|---|---|---|---|---|",
                  f"| decode the PNG frames (read_frame) | {nf} | {r['decode_s']:.2f} | "
                  f"{1e3 * r['decode_s'] / nf:.2f} | {r['decode_cpu_s']:.2f} | "
                  f"{1e3 * r['decode_cpu_s'] / nf:.2f} |",
                  f"| simulate in memory + track (robust) + score | {nf} | "
                  f"{r['task_s']:.2f} | {1e3 * r['task_s'] / nf:.2f} | {r['task_cpu_s']:.2f} | "
                  f"{1e3 * r['task_cpu_s'] / nf:.2f} |", "",
                  f"Ratio task / decode: CPU time {r['cpu_ratio']:.2f}, wall time "
                  f"{r['ratio']:.2f} (goal <= 1.0: "
                  f"{'met' if r['cpu_ratio'] <= 1.0 else 'missed'} in CPU time, which a loaded "
                  f"machine disturbs far less than wall time); each timed twice, alternately, "
                  f"best of each kept; wall (decode, task): "
                  f"{', '.join(f'({d:.1f} s, {t:.1f} s)' for d, t in r['pairs'])}; "
                  f"robust hit rate {r['hit_rate_pct']:.2f} %. The task includes building the "
                  "world (orbit, catalog) and the pipeline.", ""]
        s = None if a.no_scaling else bench_scaling(a.runs, a.run_frames, tmp)
        lines += [] if s is None else ["## Scaling: one worker against two", "",
                  f"{s['runs']} far-16km runs of {s['run_frames']} frames, robust mode, "
                  "LocalCluster, warm workers, submission to last result, best of two:", "",
                  "| workers | s |", "|---|---|", f"| 1 | {s['one_s']:.2f} |",
                  f"| 2 | {s['two_s']:.2f} |", "",
                  f"Speed-up {s['speedup']:.2f} (goal >= 1.8: "
                  f"{'met' if s['speedup'] >= 1.8 else 'missed'}); all runs "
                  f"{ {k: [round(x, 1) for x in v] for k, v in s['all'].items()} }.", ""]
        if a.argon_wall_s is not None:
            lines += ["## The ARGON campaign", "",
                      f"`farnav campaign --preset argon OUT --workers 2`, measured separately: "
                      f"16077 frames, each tracked in paper and robust mode: wall time "
                      f"{a.argon_wall_s:.0f} s ({a.argon_wall_s / 60:.1f} min).", ""]
        if a.argon:
            print("argon ...", file=sys.stderr)
            g = bench_argon(tmp)
            lines += ["## The ARGON campaign", "",
                      f"`farnav campaign --preset argon OUT --workers 2`: 16077 frames, each "
                      f"tracked in paper and robust mode: wall time {g['wall_s']:.0f} s "
                      f"({g['wall_s'] / 60:.1f} min, cluster start and tables included).", "",
                      "Its summary:", ""]
            lines += ["> " + ln if ln else ">" for ln in g["markdown"].splitlines()]
    lines.append(f"\nLoad average after: {_load()}.")
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
