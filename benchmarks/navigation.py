"""Navigation goals measured on the simulator's sequences (issue: relative navigation).

Lines of sight are synthetic: the simulator's true line of sight (both spacecraft propagated
with J2) plus 20 arcsec of white noise per axis where the target is visible (eclipses and the
field of view respected), and 2 % of rows reporting a false target 0.2 to 2 deg off; the image
pipeline is not run. The chaser's orbit carries GNSS noise (3 m, 3 cm/s) and the maneuvers
execution errors (3 %, 1 deg). Each case is navigated with the prior the simulator writes (20 %
off in range) and without it.

With ``--pipeline DAY [DAY ...]`` the lines of sight come instead from the image pipeline: the
argon-campaign days named are rendered and tracked in robust mode in memory, as a campaign task
does (fast renderer; ``tests/test_campaign_navigation.py`` checks that a task navigates exactly
as ``farnav simulate``, ``track``, ``navigate`` and ``evaluate`` do on the written sequence),
navigated and scored each with and without the prior; the table goes to ``--out`` (default
``navigation-pipeline.md``). ``--mode paper`` tracks in paper mode instead, ``--frames N``
shortens each day (a quick look). The preset's flight image effects, calibrated against the
paper's Tab. 2 (the ROI product that cuts the blooming target from day 3 on, the attitude
telemetry's noise and outliers), are switched off
(``farnav.simulate.scenario.ARGON_CLEAN_OPTICS``): the goals are stated for unbiased lines of
sight with noise. ``--flight-effects`` keeps them: from day 3 on the lines
of sight are then biased by up to a few pixels in y, as in flight.

Run: ``python benchmarks/navigation.py [--seeds 23 24 25] [--out benchmarks/navigation.md]``,
``python benchmarks/navigation.py --pipeline day1 day3 --seeds 23``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from farnav.evaluate import navigation_metrics
from farnav.navigate import navigate
from farnav.simulate.formation import write_synthetic_sequences
from farnav.simulate.scenario import (ARGON_CLEAN_OPTICS, Day, Waypoint, preset_scenario,
                                      replace)


def _cases(seed: int) -> dict:
    argon = preset_scenario("argon-campaign")
    argon = dataclasses.replace(argon, sequence=dataclasses.replace(argon.sequence, seed=seed))
    # One day of approach with eclipses (LTAN 21 h: about 30 min of shadow per orbit), the
    # relative orbit reshaped and a drift from 30 km to about 20 km by 1-3 cm/s maneuvers.
    day = replace(argon, orbit={"ltan_h": 21.0})
    day = dataclasses.replace(
        day,
        relative=dataclasses.replace(day.relative, waypoints=(
            Waypoint(time_s=3600.0, dlambda_m=30000.0, de_m=300.0, di_m=400.0),
            Waypoint(time_s=43200.0, dlambda_m=24000.0, de_m=250.0, di_m=300.0),
            Waypoint(time_s=86400.0, dlambda_m=20000.0, de_m=200.0, di_m=250.0))),
        campaign=dataclasses.replace(day.campaign, days=(
            Day(name="approach", start_offset_s=0.0, n_frames=2880, cadence_s=30.0),)))
    # Two days without any maneuver, 30 km, eclipses.
    still = replace(argon, orbit={"ltan_h": 21.0})
    still = dataclasses.replace(
        still, relative=dataclasses.replace(still.relative, waypoints=()),
        campaign=dataclasses.replace(still.campaign, days=(
            Day(name="no-maneuvers", start_offset_s=0.0, n_frames=5760, cadence_s=30.0),)))
    return {"argon-campaign": argon, "approach-day": day, "two-days-no-maneuvers": still}




def _pipeline(days: list[str], seeds: list[int], out: Path, frames: int | None = None,
              mode: str = "robust", flight_effects: bool = False) -> int:
    """Navigation on lines of sight from the image pipeline (see the module doc)."""
    from farnav.campaign import campaign_from_dict
    from farnav.campaign.navigation import navigate_run, navigation_inputs
    from farnav.campaign.tasks import run_task
    from farnav.simulate.engine import SequenceSimulator, World

    rows = []
    for seed in seeds:
        head = {"modes": [mode], "navigation": False}
        if frames:
            head["frames"] = frames
        spec = campaign_from_dict({"campaign": head,
                                   "run": [{"preset": "argon-campaign", "seeds": [seed],
                                            "days": list(days),
                                            "dispersions": ({} if flight_effects
                                                            else dict(ARGON_CLEAN_OPTICS))}]})
        for run in tqdm(spec.runs, desc=f"pipeline seed {seed}", unit="day"):
            res = run_task(run, (mode,), "fast", keep_los=True)
            los = res["los_j2000"][mode]
            t = np.asarray(res["frames"]["t_j2000_s"], float)
            sim = SequenceSimulator(World(run.scenario, fast_render=True), run.day)
            orbit, maneuvers, prior = navigation_inputs(sim)
            false = np.asarray(res["frames"]["false_target"], bool)
            for with_prior in (True, False):
                t0 = time.perf_counter()
                cols, m = navigate_run(t, los, sim,
                                       (orbit, maneuvers, prior if with_prior else None))
                dt = time.perf_counter() - t0
                used = np.asarray(cols["nav_measurement_used"], bool)
                rows.append(dict(seq=run.day_name, seed=seed, prior=with_prior, rows=len(t),
                                 used=int(used.sum()), found=int(np.isfinite(los).all(1).sum()),
                                 false_used=int((used & false).sum()),
                                 hit=res["metrics"][mode]["hit_rate_pct"], secs=dt,
                                 t_track=res["seconds"], **m))
    lines = ["# Navigation on lines of sight from the image pipeline", "",
             "Produced by `benchmarks/navigation.py --pipeline` (argon-campaign days rendered by "
             "the simulator in memory, fast renderer, "
             + ("with the preset's flight image effects (ROI product, blooming target, attitude "
                "telemetry noise and outliers), " if flight_effects else
                "without the preset's flight image effects (ARGON_CLEAN_OPTICS), ")
             + f"tracked in {mode} mode as a campaign task does, navigated with and without the prior 20 % off in range; GNSS noise 3 m / "
             "3 cm/s, maneuver execution errors 3 % / 1 deg). Seeds: "
             + ", ".join(map(str, seeds)) + ".", "",
             "| sequence | seed | prior | rows | lines of sight | used | false targets used "
             "| hit rate % | range err median % | p95 % | 2nd half median % | 2nd half p95 % "
             "| within 3 sigma % | navigate s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['seq']} | {r['seed']} | {'yes' if r['prior'] else 'no'} | {r['rows']} "
            f"| {r['found']} | {r['used']} | {r['false_used']} | {r['hit']:.1f} "
            f"| {r['nav_range_err_median_pct']:.2f} | {r['nav_range_err_p95_pct']:.2f} "
            f"| {r['nav_range_err_median_2nd_half_pct']:.2f} "
            f"| {r['nav_range_err_p95_2nd_half_pct']:.2f} | {r['nav_within_3sigma_pct']:.1f} "
            f"| {r['secs']:.1f} |")
    lines += ["", "## Summary (over days and seeds)", "",
              "| prior | 2nd half median range error %: median | worst | within 3 sigma %: "
              "median | worst | rows/s |", "|---|---|---|---|---|---|"]
    for with_prior in (True, False):
        sel = [r for r in rows if r["prior"] == with_prior]
        med = [r["nav_range_err_median_2nd_half_pct"] for r in sel]
        win = [r["nav_within_3sigma_pct"] for r in sel]
        rate = sum(r["rows"] for r in sel) / sum(r["secs"] for r in sel)
        lines.append(f"| {'yes' if with_prior else 'no'} | {np.nanmedian(med):.2f} "
                     f"| {np.nanmax(med):.2f} | {np.nanmedian(win):.1f} | {np.nanmin(win):.1f} "
                     f"| {rate:.0f} |")
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[23, 24, 25])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--mode", choices=("robust", "paper"), default="robust",
                    help="with --pipeline: the pipeline mode (default robust)")
    ap.add_argument("--frames", type=int, default=None,
                    help="with --pipeline: frames per day (default the days' own)")
    ap.add_argument("--pipeline", nargs="+", metavar="DAY", default=None,
                    help="argon-campaign days to render and track instead of synthetic lines "
                         "of sight")
    ap.add_argument("--flight-effects", action="store_true",
                    help="with --pipeline: keep the preset's flight image effects (see above)")
    a = ap.parse_args()
    if a.pipeline:
        name = "navigation-pipeline" + ("" if a.mode == "robust" else f"-{a.mode}")
        name += "-flight.md" if a.flight_effects else ".md"
        return _pipeline(a.pipeline, a.seeds, a.out or Path(__file__).with_name(name), a.frames,
                         a.mode, a.flight_effects)
    a.out = a.out or Path(__file__).with_name("navigation.md")
    rows = []
    work = Path(tempfile.mkdtemp(prefix="farnav-nav-bench-"))
    try:
        jobs = [(s, name, sc) for s in a.seeds for name, sc in _cases(s).items()]
        for seed, name, sc in tqdm(jobs, desc="navigation", unit="case"):
            dirs = write_synthetic_sequences(sc, work / f"{name}-{seed}", sigma_los_arcsec=20.0,
                                             false_target_rate=0.02)
            for d in dirs:
                for prior in (True, False):
                    if not prior:
                        (d / "target_prior.toml").unlink(missing_ok=True)
                    t0 = time.perf_counter()
                    s = navigate(d, out=d / "nav.csv")
                    dt = time.perf_counter() - t0
                    m = navigation_metrics(d / "nav.csv", d / "truth.csv")
                    rows.append(dict(case=name, seq=d.name, seed=seed, prior=prior,
                                     rows=s.rows, secs=dt, **m))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines = ["# Navigation benchmark", "",
             "Produced by `benchmarks/navigation.py` (synthetic lines of sight from the simulator's "
             "J2 truth, 20 arcsec, 2 % false targets, GNSS noise 3 m / 3 cm/s, maneuver execution "
             "errors 3 % / 1 deg; see the script's doc). Seeds: "
             + ", ".join(map(str, a.seeds)) + ".", "",
             "| case | sequence | seed | prior | rows | estimates | range err median % | p95 % "
             "| 2nd half median % | 2nd half p95 % | within 3 sigma % | time s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['seq']} | {r['seed']} | {'yes' if r['prior'] else 'no'} "
            f"| {r['rows']} | {r['nav_n_estimates']} | {r['nav_range_err_median_pct']:.2f} "
            f"| {r['nav_range_err_p95_pct']:.2f} | {r['nav_range_err_median_2nd_half_pct']:.2f} "
            f"| {r['nav_range_err_p95_2nd_half_pct']:.2f} | {r['nav_within_3sigma_pct']:.1f} "
            f"| {r['secs']:.1f} |")
    lines += ["", "## Summary (median over sequences and seeds)", "",
              "| case | prior | 2nd half median range error % | within 3 sigma % | "
              "rows/s |", "|---|---|---|---|---|"]
    for case in dict.fromkeys(r["case"] for r in rows):
        for prior in (True, False):
            sel = [r for r in rows if r["case"] == case and r["prior"] == prior]
            med = np.nanmedian([r["nav_range_err_median_2nd_half_pct"] for r in sel])
            win = np.nanmedian([r["nav_within_3sigma_pct"] for r in sel])
            rate = sum(r["rows"] for r in sel) / sum(r["secs"] for r in sel)
            lines.append(f"| {case} | {'yes' if prior else 'no'} | {med:.2f} | {win:.1f} "
                         f"| {rate:.0f} |")
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
