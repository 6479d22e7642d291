"""The report of a run: the machine, the figures to reach and their verdicts, the markdown
table written to ``benchmarks/results.md`` and its plot.
"""

from __future__ import annotations

import io
import math
import os
import platform
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..spec import atomic_write
from .timing import MemoryResult, SizeResult, Stat, TrackResult

# Figures to reach (issue "performance harness"): (row key, ratio text, op, limit).
TARGETS = {
    "E/L": ("E <= 1.5 x L (752x580)", "<=", 1.5),
    "P1/D": ("P1 >= 10 x D", ">=", 10.0),
    "P2/D": ("P2 >= 6 x D", ">=", 6.0),
    "P3/D": ("P3 >= 15 x D", ">=", 15.0),
    "T": ("T <= 1.25 x decode-only", "<=", 1.25),
    "scale": ("E per px 4096^2 <= 1.3 x 752x580", "<=", 1.3),
    "E9/E6": ("E(Hp<=9) <= 1.2 x E(Hp<=6)", "<=", 1.2),
    "rss": ("peak RSS <= 1.10 x RSS at frame 1000", "<=", 1.10),
    "centroid": ("peer centroids within 0.05 px of farnav", "<=", 0.05),
}


# --------------------------------------------------------------------------------------------
# Machine


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(build: str | None = None) -> dict[str, str]:
    """CPU model, cores, OS, Python, the versions of the libraries compared, the farnav commit
    of the source tree and, when given, a note on how the extension was built."""
    info = {
        "cpu": _cpu_model(),
        "cores": str(os.cpu_count()),
        "usable cores": str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity")
        else str(os.cpu_count()),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    for mod in ("scipy", "cv2", "sep", "PIL"):
        try:
            info[{"cv2": "opencv", "PIL": "pillow"}.get(mod, mod)] = __import__(mod).__version__
        except Exception:  # a missing peer is reported, not fatal
            info[mod] = "missing"
    root = Path(__file__).resolve().parents[3]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    if rev:
        info["farnav commit"] = rev
    if build:
        info["farnav._core"] = build
    if os.environ.get("OPENBLAS_CORETYPE"):
        info["OPENBLAS_CORETYPE"] = os.environ["OPENBLAS_CORETYPE"] + " (irrelevant: no BLAS here)"
    return info


# --------------------------------------------------------------------------------------------
# Figures to reach and the table


@dataclass
class TargetRow:
    """One figure to reach: measured value against its limit."""

    key: str
    text: str
    measured: float
    limit: float
    op: str
    note: str = ""

    @property
    def passed(self) -> bool | None:
        if not math.isfinite(self.measured):
            return None
        return self.measured <= self.limit if self.op == "<=" else self.measured >= self.limit

    @property
    def verdict(self) -> str:
        p = self.passed
        return "n/a" if p is None else ("pass" if p else "MISS")


@dataclass
class BenchReport:
    """Everything one run measured."""

    machine: dict[str, str]
    date_utc: str
    quick: bool
    sizes: list[SizeResult]
    track: TrackResult | None
    memory: list[MemoryResult]
    targets: list[TargetRow]
    notes: list[str]
    seconds: float = 0.0

    def format_markdown(self, plot: str | None = None) -> str:
        """The results table (markdown), as printed and as written to results.md; ``plot``: the
        file name of the plot written next to it, linked under the header."""
        out = ["# farnav benchmark results", ""]
        out.append(f"Run {self.date_utc}{' (--quick)' if self.quick else ''}, "
                   f"{self.seconds:.0f} s in all. Machine: " + ", ".join(
                       f"{k} {v}" for k, v in self.machine.items()) + ".")
        out.append("")
        if plot:
            out += [f"![Per-frame medians with their quartiles, and each figure against its goal]"
                    f"({plot})", ""]
        out.append("Per-frame medians (IQR) in ms, one core, ns/px in brackets. Two groups, each "
                   "interleaved on the same frames in a random order every round: the pipeline "
                   "group (L, Lf, D, Da, E, E6, E9) and the peer group (L*, D*, Da*, P1, P2, P3); "
                   "E/L is taken in the first, the P ratios in the second.")
        out.append("")
        head = "| row | what | " + " | ".join(s.label for s in self.sizes) + " |"
        out += [head, "|" + "---|" * (2 + len(self.sizes))]
        what = {
            "L": "floor: np.count_nonzero(frame > t), t of the frame's dtype (one compare a pixel)",
            "Lf": "L with t a Python float (NumPy converts each pixel to float64 first; "
                  "the L of runs before 2026-12-14 22:00 UTC)",
            "D": "farnav _core.detect, fixed thresholds (same job as peers)",
            "Da": "farnav _core.detect, default config (auto, local background)",
            "E": "farnav FrameProcessor.process_frame (whole pipeline)",
            "E6": "E with a Hp <= 6 catalog",
            "E9": "E with a Hp <= 9 catalog",
            "P1": "scipy.ndimage.label + label-max hysteresis + bincount",
            "P2": "OpenCV connectedComponentsWithStats + same",
            "P3": "sep.extract (no filter, no deblend, no clean)",
        }
        what.update({"L*": "L timed in the peer group", "D*": "D timed in the peer group",
                     "Da*": "Da timed in the peer group"})
        for key, text in what.items():
            cells = []
            for s in self.sizes:
                group = s.peer_stats if key.endswith("*") else s.stats
                st = (group or {}).get(key.rstrip("*"))
                cells.append("-" if st is None else
                             f"{st.median_ns / 1e6:.3f} ({st.iqr_ns / 1e6:.3f}) "
                             f"[{st.median_ns / s.n_px:.2f}]")
            if any(c != "-" for c in cells):
                out.append(f"| {key} | {text} | " + " | ".join(cells) + " |")
        out.append("| | clusters per frame (median) | "
                   + " | ".join(f"{s.clusters_median:.0f}" for s in self.sizes) + " |")
        out.append("| | stars identified per frame (median) | "
                   + " | ".join(f"{s.stars_median:.0f}" for s in self.sizes) + " |")
        out.append("| | frames x repetitions | "
                   + " | ".join(f"{s.n_frames} x {s.reps}" for s in self.sizes) + " |")
        out.append("")
        out.append("Ratios of medians:")
        out.append("")
        out += ["| ratio | " + " | ".join(s.label for s in self.sizes) + " |",
                "|" + "---|" * (1 + len(self.sizes))]
        for num, den in (("E", "L"), ("E", "Lf"), ("D", "L"), ("Lf", "L"), ("P1", "D"),
                         ("P2", "D"), ("P3", "D"),
                         ("P1", "Da"), ("P2", "Da"), ("P3", "Da"), ("E9", "E6")):
            cells = [_fmt_ratio(s.ratio_stats(num), num, den) for s in self.sizes]
            if any(c != "-" for c in cells):
                out.append(f"| {num}/{den} | " + " | ".join(cells) + " |")
        if self.track is not None:
            t = self.track
            out += ["", f"T: {t.n_frames}-frame 752x580 16-bit PNG sequence, median of {t.runs} "
                    "run(s) of the CLI and the threaded decode, wall seconds:", "",
                    "| farnav track (CLI, end to end) | track_sequence in process (1 run) | "
                    f"of which in the core | decode only, 1 thread (1 run) | decode only, "
                    f"{t.workers} threads | T ratio |",
                    "|---|---|---|---|---|---|",
                    f"| {t.track_cli_s:.2f} | {t.track_lib_s:.2f} | {t.core_s:.2f} | "
                    f"{t.decode_serial_s:.2f} | {t.decode_parallel_s:.2f} | {t.ratio:.2f} |"]
        if self.memory:
            out += ["", "Memory, each run in a fresh process:", "",
                    "| run | frames | RSS at frame 1000 | max RSS after | VmHWM at end | ratio "
                    "| s |",
                    "|---|---|---|---|---|---|---|"]
            for m in self.memory:
                out.append(f"| {m.what} | {m.n_frames} | {m.rss_at_1000_kib / 1024:.1f} MiB | "
                           f"{m.rss_max_after_kib / 1024:.1f} MiB | {m.hwm_end_kib / 1024:.1f} MiB "
                           f"| {m.ratio:.3f} | {m.seconds:.1f} |")
        out += ["", "Figures to reach:", "", "| target | measured | figure | result | note |",
                "|---|---|---|---|---|"]
        for t in self.targets:
            meas = "-" if not math.isfinite(t.measured) else f"{t.measured:.3g}"
            out.append(f"| {t.text} | {meas} | {t.op} {t.limit:g} | {t.verdict} | {t.note} |")
        if self.notes:
            out += ["", "Notes:", ""] + [f"- {n}" for n in self.notes]
        return "\n".join(out) + "\n"


# Cases in the plot's left panel, in order, with the group their median is taken from.
_PLOT_CASES = (("L", "L"), ("D", "D"), ("Da", "Da"), ("E", "E"), ("P1", "P1"), ("P2", "P2"),
               ("P3", "P3"))


def plot_report(report: BenchReport):
    """Two panels: per-frame medians (ms, log scale, quartiles as whiskers) of the main cases at
    every frame size, and every figure to reach as the share of its allowance it uses (measured /
    limit for an upper limit, limit / measured for a lower one: a pass is at most 1)."""
    from ..plots import new_figure

    fig = new_figure(11.0, 4.6)
    ax, bx = fig.subplots(1, 2, width_ratios=(1.35, 1.0))
    sizes = report.sizes
    width = 0.8 / max(len(sizes), 1)
    for j, size in enumerate(sizes):
        med, lo, hi, xs = [], [], [], []
        for i, (key, _) in enumerate(_PLOT_CASES):
            st = (size.peer_stats if key.startswith("P") and size.peer_stats else size.stats).get(key)
            if st is None:
                continue
            xs.append(i + (j - (len(sizes) - 1) / 2) * width)
            med.append(st.median_ns / 1e6)
            lo.append((st.median_ns - st.q1_ns) / 1e6)
            hi.append((st.q3_ns - st.median_ns) / 1e6)
        ax.bar(xs, med, width=width, yerr=[lo, hi], capsize=2, label=size.label)
    ax.set_yscale("log")
    ax.set_xticks(range(len(_PLOT_CASES)), [k for k, _ in _PLOT_CASES])
    ax.set_ylabel("per frame, ms (median, quartiles)")
    ax.set_title("farnav (L floor, D, Da, E) and peers (P1 scipy, P2 OpenCV, P3 SEP)")
    ax.legend(title="frame", fontsize=8)
    ax.grid(axis="y", which="both", alpha=0.3)
    rows = [t for t in report.targets if math.isfinite(t.measured) and t.measured > 0]
    share = [t.measured / t.limit if t.op == "<=" else t.limit / t.measured for t in rows]
    colors = ["#2a9d4b" if t.passed else "#d03030" for t in rows]
    y = np.arange(len(rows))[::-1]
    bx.barh(y, share, color=colors)
    bx.axvline(1.0, color="k", lw=1)
    for yy, sh in zip(y, share):
        bx.text(sh, yy, f" {sh:.2f}", va="center", fontsize=7)
    bx.set_yticks(y, [f"{t.text}  ({t.measured:.3g})" for t in rows], fontsize=7)
    bx.set_xlim(0.0, 1.15 * max([1.2, *share]))
    bx.set_xlabel("share of the allowance used (pass <= 1)")
    bx.set_title(f"figures to reach ({report.date_utc})")
    return fig


def write_plot(report: BenchReport, path: Path) -> None:
    """:func:`plot_report` as SVG at ``path``, written atomically."""
    import matplotlib

    buf = io.StringIO()
    # Text as text: searchable, and a fraction of the size of glyph paths.
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        plot_report(report).savefig(buf, format="svg")
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())


def _fmt_ratio(stats: dict[str, Stat], num: str, den: str) -> str:
    if num not in stats or den not in stats:
        return "-"
    return f"{stats[num].median_ns / stats[den].median_ns:.2f}"


def _ratio(stats: dict[str, Stat], num: str, den: str) -> float:
    if num not in stats or den not in stats:
        return float("nan")
    return stats[num].median_ns / stats[den].median_ns


def evaluate_targets(sizes: list[SizeResult], track: TrackResult | None,
                     memory: Sequence[MemoryResult] = ()) -> list[TargetRow]:
    """Measured value of each figure to reach."""
    rows: list[TargetRow] = []
    base = sizes[0]
    st = base.stats

    def add(key: str, measured: float, note: str = "") -> None:
        text, op, limit = TARGETS[key]
        rows.append(TargetRow(key, text, measured, limit, op, note))

    ms = lambda stats, k: stats[k].median_ns / 1e6 if k in stats else float("nan")  # noqa: E731
    add("E/L", _ratio(st, "E", "L"),
        f"detection alone (default config) is Da/L = {_ratio(st, 'Da', 'L'):.2f}; "
        f"E - Da = {ms(st, 'E') - ms(st, 'Da'):.2f} ms a frame is spent after detection "
        f"({base.clusters_median:.0f} clusters); against Lf (a float threshold, the L of "
        f"earlier runs) E/Lf = {_ratio(st, 'E', 'Lf'):.2f}")
    for p in ("P1", "P2", "P3"):
        sp = base.ratio_stats(p)
        note = f"against Da (auto, local background): {_ratio(sp, p, 'Da'):.1f}"
        if p in sp and _ratio(sp, p, "D") < TARGETS[f"{p}/D"][2]:
            need = ms(sp, p) / TARGETS[f"{p}/D"][2]
            note += (f"; needs D <= {need:.3f} ms = {need / ms(sp, 'L'):.2f} x L "
                     f"(D is {ms(sp, 'D'):.3f} ms)")
        add(f"{p}/D", _ratio(sp, p, "D"), note)
    if track is not None:
        note = (f"{track.n_frames} frames, {track.workers} decoder threads; over 1-thread decode "
                f"{track.track_cli_s / track.decode_serial_s:.2f}")
        speedup = track.decode_serial_s / track.decode_parallel_s
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        if "E" in st and track.workers >= (cores or 1):
            # When decoding alone keeps every core busy, the pipeline's CPU time cannot hide.
            bound = 1.0 + ms(st, "E") * 1e-3 * track.n_frames / track.decode_serial_s
            note += (f"; decode-only gained {speedup:.2f}x from {track.workers} threads; with "
                     f"every core decoding, T >= 1 + core CPU / decode CPU = {bound:.2f} at "
                     f"E = {ms(st, 'E'):.2f} ms")
            if speedup < 0.8 * track.workers:
                note += (" (decoding did not scale in this run: other load held a core, so the "
                         "bound does not apply)")
        add("T", track.ratio, note)
    big = [s for s in sizes if s.n_px > base.n_px]
    if big:
        s = big[-1]
        pe = (s.stats["E"].median_ns / s.n_px) / (st["E"].median_ns / base.n_px)
        pd = (s.stats["D"].median_ns / s.n_px) / (st["D"].median_ns / base.n_px)
        pl = (s.stats["L"].median_ns / s.n_px) / (st["L"].median_ns / base.n_px)
        per_cl = [(ms(x.stats, "E") - ms(x.stats, "Da")) * 1e3 / max(x.clusters_median, 1)
                  for x in (base, s)]
        grows = per_cl[0] > 0 and per_cl[1] > 1.3 * per_cl[0]
        add("scale", pe, f"at {s.label}; per px: D {pd:.2f}, L {pl:.2f}; after detection "
            f"{per_cl[0]:.1f} -> {per_cl[1]:.1f} us per cluster ({base.clusters_median:.0f} -> "
            f"{s.clusters_median:.0f} clusters)"
            + (": the stages after detection are superlinear in the clusters" if grows else ""))
        if s.label != "4096x4096":
            rows[-1].text = f"E per px {s.label} <= 1.3 x 752x580 (4096 skipped)"
    add("E9/E6", _ratio(st, "E9", "E6"))
    for m in memory:
        add("rss", m.ratio, f"{m.what}, {m.n_frames} frames, RSS at 1000 "
            f"{m.rss_at_1000_kib / 1024:.0f} MiB")
    worst = max(base.centroid_max_px.values()) if base.centroid_max_px else float("nan")
    add("centroid", worst, f"{base.centroid_n} isolated clusters of frame 0 at {base.label}: "
        + ", ".join(f"{k} {v:.2g} px" for k, v in base.centroid_max_px.items()))
    return rows
