"""Campaign throughput, measured as ratios in one run: writes benchmarks/campaign.md.

1. One worker: a run of N far-16km frames simulated in memory (fast renderer), tracked in robust
   mode and scored (``farnav.campaign.tasks.run_task``, what a campaign worker does), against
   decoding the same frames from PNG alone (``farnav.frames.read_frame``, written beforehand by
   ``farnav simulate`` with the same renderer). Goal: ratio <= 1.0. The two alternate,
   ``--repeats`` times each, and the median of the paired ratios is quoted (the machine is a
   shared VM whose speed drifts by 10-20 % within minutes); and interleaved frame by frame (one
   PNG frame decoded after each frame of the task, the CPU time of each summed), which cancels
   that drift.
2. Scaling: the same campaign of R runs on a LocalCluster of one worker and of two workers (one
   thread each), alternating on fresh clusters; submission to last result; the median of the
   paired ratios. Goal: two workers >= 1.8 x one.
3. The ARGON campaign (``farnav campaign --preset argon``), both modes, two workers: wall time
   (only with ``--argon``; it takes minutes).

    python benchmarks/campaign.py [--frames 1000] [--repeats 5] [--runs 8] [--run-frames 150]
                                  [--argon | --argon-wall-s S]
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import statistics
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


def bench_one_worker(n_frames: int, tmp: Path, repeats: int) -> dict:
    from farnav import simulate
    from farnav.campaign import tasks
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

    def interleaved() -> float:
        """The task with one PNG frame decoded after each of its frames: CPU time of the task
        (less the decoding) over that of the decoding, both taken in the same milliseconds."""
        decoding = [0.0]
        pngs = itertools.cycle(frames)
        plain = tasks.simulated_frames

        def with_decoding(sim):
            for fr in plain(sim):
                yield fr
                c = time.process_time()
                read_frame(next(pngs))
                decoding[0] += time.process_time() - c

        tasks.simulated_frames = with_decoding
        try:
            c0 = time.process_time()
            run_task(run, ("robust",), "fast")
            total = time.process_time() - c0
        finally:
            tasks.simulated_frames = plain
        return (total - decoding[0]) / decoding[0]

    pairs = []
    for _ in range(repeats):
        d, dc = decode()
        t, tc, res = task()
        pairs.append({"decode_s": d, "decode_cpu_s": dc, "task_s": t, "task_cpu_s": tc})
    mixed = [interleaved() for _ in range(repeats)]
    med = {k: statistics.median(p[k] for p in pairs) for k in pairs[0]}
    m = res["metrics"]["robust"]
    return {"frames": len(frames), **med, "interleaved": mixed,
            "interleaved_ratio": statistics.median(mixed),
            "ratio": statistics.median(p["task_s"] / p["decode_s"] for p in pairs),
            "cpu_ratio": statistics.median(p["task_cpu_s"] / p["decode_cpu_s"] for p in pairs),
            "cpu_ratios": [p["task_cpu_s"] / p["decode_cpu_s"] for p in pairs],
            "hit_rate_pct": m["hit_rate_pct"], "repeats": repeats}


def bench_scaling(n_runs: int, run_frames: int, tmp: Path, repeats: int) -> dict:
    """Submission to last result on warm workers (imports and catalog loaded by a first, tiny
    campaign on the same cluster), so that the figure is the throughput, not the start-up. One
    worker and two alternate, ``repeats`` times each, each on a fresh cluster; the speed-up is
    the median of the paired ratios."""
    from farnav.campaign.engine import open_client, run_tasks

    spec = _spec(run_frames, list(range(1, n_runs + 1)), ["robust"])
    out: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(repeats):
        for w in (1, 2):
            with open_client(None, w) as (client, info):
                run_tasks(_spec(2, list(range(100, 100 + w)), ["robust"]), client, info,
                          progress=False)
                run_tasks(spec, client, info, progress=False)
                out[w].append(info.wall_time_s)
    ratios = [a / b for a, b in zip(out[1], out[2])]
    return {"runs": n_runs, "run_frames": run_frames, "one_s": statistics.median(out[1]),
            "two_s": statistics.median(out[2]), "speedup": statistics.median(ratios),
            "ratios": ratios, "all": out}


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
    ap.add_argument("--repeats", type=int, default=5,
                    help="alternations of each pair measured (medians are quoted)")
    ap.add_argument("--out", type=Path, default=HERE / "campaign.md")
    a = ap.parse_args(argv)
    lines = ["# Campaign throughput", "",
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, load average before {_load()} (1 / 5 / 15 min); "
             "python benchmarks/campaign.py" + (" --argon" if a.argon else ""), ""]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        print("one worker ...", file=sys.stderr)
        r = bench_one_worker(a.frames, tmp, a.repeats)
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
                  f"Ratio task / decode: CPU time **{r['cpu_ratio']:.2f}**, wall time "
                  f"{r['ratio']:.2f} (goal <= 1.0: "
                  f"{'met' if r['cpu_ratio'] <= 1.0 else 'missed'} in CPU time, which a loaded "
                  f"machine disturbs less than wall time): medians of {r['repeats']} paired "
                  f"measurements, decode and task alternately (times in the table are medians "
                  f"too); the CPU-time ratios of the pairs: "
                  f"{', '.join(f'{x:.2f}' for x in r['cpu_ratios'])}; robust hit rate "
                  f"{r['hit_rate_pct']:.2f} %. The task includes building the world (orbit, "
                  "catalog) and the pipeline.", "",
                  f"Interleaved, frame by frame (the task with one PNG frame decoded after each "
                  f"of its frames, CPU time of each summed over the same run, so that both see "
                  f"the machine in the same state): **{r['interleaved_ratio']:.2f}**, the "
                  f"median of {len(r['interleaved'])} runs "
                  f"({', '.join(f'{x:.2f}' for x in r['interleaved'])}).", ""]
        s = None if a.no_scaling else bench_scaling(a.runs, a.run_frames, tmp, a.repeats)
        lines += [] if s is None else ["## Scaling: one worker against two", "",
                  f"{s['runs']} far-16km runs of {s['run_frames']} frames, robust mode, "
                  "LocalCluster, warm workers, submission to last result, medians of "
                  f"{len(s['ratios'])} alternations on fresh clusters:", "",
                  "| workers | s |", "|---|---|", f"| 1 | {s['one_s']:.2f} |",
                  f"| 2 | {s['two_s']:.2f} |", "",
                  f"Speed-up {s['speedup']:.2f} (goal >= 1.8: "
                  f"{'met' if s['speedup'] >= 1.8 else 'missed'}; the median of the paired "
                  f"ratios {', '.join(f'{x:.2f}' for x in s['ratios'])}); all runs "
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
