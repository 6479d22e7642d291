"""The ``farnav`` command line: parse, call the library, print. No logic lives here."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from .errors import FarnavError


def _split_sequences(paths: Sequence[str]) -> list[tuple[Path, Path | None]]:
    """Pair each sequence directory with the results CSV that follows it, if one does."""
    pairs: list[tuple[Path, Path | None]] = []
    for p in map(Path, paths):
        if p.suffix.lower() == ".csv" and not p.is_dir():
            if not pairs or pairs[-1][1] is not None:
                raise FarnavError(f"{p}: a results file must follow its sequence directory")
            pairs[-1] = (pairs[-1][0], p)
        else:
            pairs.append((p, None))
    return pairs


def _cmd_track(a: argparse.Namespace) -> int:
    from .track import track_sequence

    summary = track_sequence(a.sequence, results_path=a.output, config_path=a.config,
                             clusters_path=a.clusters, mode=a.mode, progress=not a.quiet,
                             tdm_path=a.tdm, skip_bad_frames=a.skip_bad_frames)
    print(summary.format())
    return 0


def _cmd_simulate(a: argparse.Namespace) -> int:
    from . import simulate

    if a.preset:
        if a.out is not None:
            raise FarnavError("give either --preset NAME OUT or SCENARIO.toml OUT, not both")
        scenario = simulate.preset_scenario(a.preset)
        out = a.scenario
    else:
        if a.out is None:
            raise FarnavError("usage: farnav simulate SCENARIO.toml OUT/ or --preset NAME OUT/")
        scenario = simulate.load_scenario(a.scenario)
        out = a.out
    if a.seed is not None or a.frames is not None:
        scenario = simulate.override(scenario, seed=a.seed, n_frames=a.frames)
    written = simulate.simulate(scenario, out, progress=not a.quiet,
                                fast_render=a.renderer == "fast")
    for path in written:
        print(path)
    return 0


def _cmd_presets(a: argparse.Namespace) -> int:
    from . import simulate

    for name, text in simulate.describe_presets().items():
        print(f"{name:24s} {text}")
    return 0


def _cmd_evaluate(a: argparse.Namespace) -> int:
    from .evaluate import evaluate_sequences

    evaluation = evaluate_sequences(_split_sequences(a.paths), write_json=not a.no_json)
    print(evaluation.format_table())
    for path in evaluation.json_paths:
        print(f"wrote {path}")
    return 0


def _cmd_report(a: argparse.Namespace) -> int:
    from .report import write_report

    pairs = _split_sequences(a.paths)
    if len(pairs) != 1:
        raise FarnavError("farnav report takes one SEQUENCE [RESULTS.csv]")
    seq, results = pairs[0]
    out = write_report(seq, results_path=results, out_path=a.output, progress=not a.quiet)
    print(out)
    return 0


def _cmd_navigate(a: argparse.Namespace) -> int:
    from .navigate import navigate

    print(navigate(a.sequence, results=a.results, out=a.output, config=a.config,
                   oem=a.oem).format())
    return 0


def _cmd_demo(a: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(out_dir=a.out, progress=not a.quiet)
    return 0


def _cmd_campaign(a: argparse.Namespace) -> int:
    from .campaign import load_campaign, preset_campaign, run_campaign

    if a.preset is not None:
        if a.out is not None:
            raise FarnavError("give either --preset NAME OUT or CAMPAIGN.toml OUT, not both")
        spec = preset_campaign(a.preset, frames=a.frames)
        out = Path(a.campaign)
    elif a.out is None:
        path = Path(a.campaign)
        if path.suffix.lower() == ".toml" or path.is_file():
            raise FarnavError("usage: farnav campaign CAMPAIGN.toml OUT/ or --preset NAME OUT/")
        # `farnav campaign OUT/`: the README's table of every preset in both modes.
        spec = preset_campaign("presets", frames=a.frames)
        out = path
    else:
        spec = load_campaign(a.campaign, frames=a.frames)
        out = a.out
    if a.save_sequences:
        spec = dataclasses.replace(spec, save_sequences=True)
    result = run_campaign(spec, out, scheduler=a.scheduler, workers=a.workers,
                          progress=not a.quiet)
    print(result.markdown)
    return 1 if result.n_failed else 0


def _cmd_visibility(a: argparse.Namespace) -> int:
    from . import simulate
    from .visibility import analyse_visibility

    if a.preset:
        if a.out is not None:
            raise FarnavError("give either --preset NAME OUT or SCENARIO.toml OUT, not both")
        scenario = simulate.preset_scenario(a.preset)
        out = Path(a.scenario) if a.scenario else Path(f"visibility-{a.preset}")
    else:
        scenario = simulate.load_scenario(a.scenario)
        out = a.out if a.out is not None else Path(a.scenario).with_suffix("")
    if a.frames is not None:
        scenario = simulate.override(scenario, n_frames=a.frames)
    result = analyse_visibility(scenario, out, progress=not a.quiet)
    print(result.format())
    return 0


def _cmd_bench(a: argparse.Namespace) -> int:
    from .bench import main as bench_main

    return bench_main(a.args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``farnav`` command."""
    p = argparse.ArgumentParser(prog="farnav", description=(
        "Far-range optical navigation: find an uncooperative target among stars and hot pixels "
        "and deliver its line of sight in J2000 and the camera attitude."))
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.add_argument("--version", action="version", version=f"farnav {_version()}")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("track", help="run the pipeline over a sequence directory")
    t.add_argument("sequence", type=Path, help="sequence directory (camera.toml, telemetry.csv)")
    t.add_argument("-o", "--output", type=Path, default=None,
                   help="results CSV (default SEQUENCE/results.csv)")
    t.add_argument("--config", type=Path, default=None, help="pipeline TOML")
    t.add_argument("--clusters", type=Path, default=None,
                   help="also write a per-cluster CSV (what the pipeline saw)")
    t.add_argument("--mode", choices=("paper", "robust"), default=None,
                   help="override the config's mode")
    t.add_argument("--tdm", type=Path, default=None,
                   help="also write the lines of sight as a CCSDS TDM (KVN, RADEC, EME2000)")
    t.add_argument("--skip-bad-frames", action="store_true",
                   help="an unreadable, wrong-sized or rejected frame becomes a results row with "
                        "status bad_frame and tracking goes on (default: stop, write nothing)")
    t.set_defaults(func=_cmd_track)

    s = sub.add_parser("simulate", help="render a scenario into a sequence directory")
    s.add_argument("scenario", help="scenario TOML, or OUT when --preset is given")
    s.add_argument("out", nargs="?", type=Path, default=None, help="output directory")
    s.add_argument("--preset", default=None, help="a named preset (see farnav presets)")
    s.add_argument("--seed", type=int, default=None, help="override the scenario seed")
    s.add_argument("--frames", type=int, default=None, help="override the number of frames")
    s.add_argument("--renderer", choices=("reference", "fast"), default="reference",
                   help="reference: the numpy renderer (default); fast: the Rust one campaigns "
                        "use (the same truth, statistically equal images)")
    s.set_defaults(func=_cmd_simulate)

    pr = sub.add_parser("presets", help="list the simulator presets")
    pr.set_defaults(func=_cmd_presets)

    e = sub.add_parser("evaluate", help="score results against truth (the paper's Tab. 2)")
    e.add_argument("paths", nargs="+",
                   help="SEQUENCE [RESULTS.csv] [SEQUENCE [RESULTS.csv] ...]")
    e.add_argument("--no-json", action="store_true", help="do not write metrics.json")
    e.set_defaults(func=_cmd_evaluate)

    r = sub.add_parser("report", help="write a self-contained HTML report with the paper's figures")
    r.add_argument("paths", nargs="+", help="SEQUENCE [RESULTS.csv]")
    r.add_argument("-o", "--output", type=Path, default=None,
                   help="HTML file (default SEQUENCE/report.html)")
    r.set_defaults(func=_cmd_report)

    nv = sub.add_parser("navigate", help="estimate the target's relative orbit from the lines "
                        "of sight (writes nav.csv)")
    nv.add_argument("sequence", type=Path, help="sequence directory (orbit.csv, maneuvers.csv)")
    nv.add_argument("--results", type=Path, default=None,
                    help="results CSV (default SEQUENCE/results.csv)")
    nv.add_argument("-o", "--output", type=Path, default=None,
                    help="nav CSV (default SEQUENCE/nav.csv)")
    nv.add_argument("--config", type=Path, default=None, help="navigation TOML ([navigation])")
    nv.add_argument("--oem", type=Path, default=None,
                    help="also write the target's estimated states as a CCSDS OEM")
    nv.set_defaults(func=_cmd_navigate)

    d = sub.add_parser("demo", help="simulate, track, evaluate and report an ARGON-like sequence")
    d.add_argument("--out", type=Path, default=None, help="work directory (default ./farnav-demo)")
    d.set_defaults(func=_cmd_demo)

    c = sub.add_parser("campaign", help=(
        "Monte Carlo: simulate runs, track each in paper and robust mode, score, tabulate "
        "(on a dask cluster)"))
    c.add_argument("campaign", help="campaign TOML (see farnav.campaign.spec), or OUT with "
                                    "--preset, or OUT alone for every simulator preset")
    c.add_argument("out", nargs="?", type=Path, default=None, help="output directory")
    c.add_argument("--preset", default=None,
                   help="a shipped campaign: presets, argon, dispersed-16km")
    c.add_argument("--scheduler", default=None,
                   help="address of an existing dask scheduler, tcp://HOST:PORT (starts nothing)")
    c.add_argument("--workers", type=int, default=2,
                   help="LocalCluster worker processes without --scheduler (default 2)")
    c.add_argument("--frames", type=int, default=None, help="override the frames per run")
    c.add_argument("--save-sequences", action="store_true",
                   help="also write every run's sequence (frames, telemetry, truth) into "
                        "OUT/sequences/RUN_ID ([campaign] save_sequences)")
    c.set_defaults(func=_cmd_campaign)

    v = sub.add_parser("visibility", help=(
        "radiometric visibility: expected target and star SNR per time step, and the verdict"))
    v.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML, or OUT when --preset is given")
    v.add_argument("out", nargs="?", type=Path, default=None,
                   help="output directory for visibility.csv and visibility.png")
    v.add_argument("--preset", default=None, help="a simulator preset")
    v.add_argument("--frames", type=int, default=None, help="override the number of frames")
    v.set_defaults(func=_cmd_visibility)

    b = sub.add_parser("bench", add_help=False,
                       help="performance harness against peers, in one run "
                            "(farnav bench --help for its options)")
    b.set_defaults(func=_cmd_bench, args=[])
    _quiet_after_the_command(sub)
    return p


def _version() -> str:
    from . import __version__

    return __version__


def _quiet_after_the_command(sub: argparse._SubParsersAction) -> None:
    """``-q`` also after the subcommand (``farnav track -q SEQ``); SUPPRESS keeps a ``-q`` given
    before it."""
    for name, sp in sub.choices.items():
        if name != "bench":
            sp.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                            help="no progress bars")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line each on stderr, without the source location."""
    print(f"farnav: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``farnav`` command; returns the exit status."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "bench":
        args.args = extra  # the harness parses its own options
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return int(args.func(args) or 0)
    except FarnavError as exc:
        print(f"farnav: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # The library turns the OS errors it expects into FarnavErrors; any other is still the
        # user's file, not a bug worth a traceback.
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"farnav: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("farnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
