"""``farnav demo``: the embedded default scenario, end to end, with no arguments and no network.

Simulates a short ARGON-like far range sequence (hot pixels, cosmic rays, a mount error), tracks
it with the default (robust) pipeline, navigates from its lines of sight, scores it against the truth, prints the paper's Tab. 2 and
writes the HTML report.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

DEMO_PRESET = "demo"


def run_demo(out_dir: str | Path | None = None, progress: bool = True) -> Path:
    """Run the demo in ``out_dir`` (default ``./farnav-demo``); returns the report path."""
    from . import simulate
    from .evaluate import evaluate_sequences
    from .report import write_report
    from .track import track_sequence

    from .outputs import check_writable_dir

    out = Path(out_dir) if out_dir is not None else Path.cwd() / "farnav-demo"
    check_writable_dir(out, option="--out")
    seq = out / "sequence"
    if seq.exists():
        shutil.rmtree(seq)
    t0 = time.perf_counter()

    print(f"[1/4] simulating the '{DEMO_PRESET}' scenario into {seq}")
    scenario = simulate.preset_scenario(DEMO_PRESET)
    (seq,) = simulate.simulate(scenario, seq, progress=progress)

    print("[2/4] tracking")
    results = seq / "results.csv"
    summary = track_sequence(seq, results_path=results, clusters_path=seq / "clusters.csv",
                             progress=progress)
    print(summary.format())

    print("[3/4] navigating (nav.csv) and evaluating against the truth (the paper's Tab. 2)")
    from .navigate import navigate

    print(navigate(seq, results=results).format())
    evaluation = evaluate_sequences([(seq, results)], write_json=True)
    print(evaluation.format_table())

    print("[4/4] writing the report")
    report = write_report(seq, results_path=results, out_path=out / "report.html",
                          progress=progress)
    print(f"report: {report}")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return report
