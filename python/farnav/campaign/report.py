"""The campaign's summary: ``campaign.md`` and a self-contained ``campaign.html``.

Rates are pooled over the frames of a group (``farnav.evaluate``'s definitions) with 95 % Wilson
score intervals; per-run values get a mean with its 95 % t interval over runs. Each dispersed
parameter's effect on each per-run metric is its Spearman rank correlation over runs (with its
p-value) and, on the HTML page, the metric's mean in quantile bins of the parameter.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..evaluate import TABLE_ROWS, format_value
from .tables import GROUP_COLUMNS, RATES, columns, mean_interval, pooled, wilson_interval

SUMMARY_METRICS = (
    # (key, heading, kind) ; kind "rate" -> Wilson, "value" -> pooled value
    ("hit_rate_pct", "hit rate %", "rate"),
    ("false_target_of_reported_pct", "false targets % of reported", "rate"),
    ("absent_no_report_pct", "absent, no report %", "rate"),
    ("x_err_lt_1px_pct", "x < 1 px %", "rate"),
    ("y_err_lt_1px_pct", "y < 1 px %", "rate"),
    ("xy_err_lt_1px_pct", "x & y < 1 px %", "rate"),
    ("attitude_err_settled_median_arcsec", "attitude err settled median, arcsec", "value"),
)
SENSITIVITY_METRICS = ("hit_rate_pct", "false_target_of_reported_pct", "x_err_lt_1px_pct",
                       "y_err_lt_1px_pct", "attitude_err_settled_median_arcsec",
                       "nav_range_err_median_2nd_half_pct")

ARGON_FLIGHT = {
    # Tab. 2 of the paper (ARGON flight, %), days 1..5 and 1-5
    "n_frames": (1634, 2978, 3319, 5415, 2731, 16077),
    "hit_rate_pct": (94.92, 94.99, 92.22, 92.63, 96.41, 93.86),
    "x_err_lt_1px_pct": (83.50, 83.95, 85.63, 87.30, 84.96, 85.53),
    "x_err_lt_2px_pct": (92.33, 93.14, 95.46, 96.31, 96.92, 95.24),
    "y_err_lt_1px_pct": (85.36, 85.54, 64.62, 16.79, 7.93, 44.88),
    "y_err_lt_2px_pct": (91.94, 93.21, 81.80, 40.65, 34.49, 63.05),
}
ARGON_ROWS = (
    ("Nr Images", "n_frames", "int"),
    ("Hit Rate", "hit_rate_pct", "pct"),
    ("RA err < 1 px (0.024 deg)", "x_err_lt_1px_pct", "pct"),
    ("RA err < 2 px (0.048 deg)", "x_err_lt_2px_pct", "pct"),
    ("Dec err < 1 px (0.024 deg)", "y_err_lt_1px_pct", "pct"),
    ("Dec err < 2 px (0.048 deg)", "y_err_lt_2px_pct", "pct"),
)


NAV_METRICS = (
    ("nav_range_err_median_pct", "range err median %"),
    ("nav_range_err_median_2nd_half_pct", "2nd half median %"),
    ("nav_range_err_p95_2nd_half_pct", "2nd half p95 %"),
    ("nav_within_3sigma_pct", "within 3 sigma %"),
)
"""runs.parquet navigation metrics shown in the summary, with their headers."""

NAV_HEAD = ["run", "mode", "estimates", *(h for _, h in NAV_METRICS)]


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}f}"


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


class Summary:
    """Everything the two pages show, computed once from the two tables."""

    def __init__(self, spec: Any, frames: Any, runs: Any, engine: Any, camera: Any):
        self.spec, self.engine, self.camera = spec, engine, camera
        self.frames, self.runs = frames, runs
        self.fc = columns(frames, GROUP_COLUMNS) if frames.num_rows else None
        self.rc = runs.to_pydict()
        self.groups: list[tuple[str, str, dict]] = []   # (preset, mode, pooled metrics)
        if self.fc is not None:
            presets = list(dict.fromkeys(self.fc["preset"].tolist()))
            for p in presets:
                for mode in spec.modes:
                    m = (self.fc["preset"] == p) & (self.fc["mode"] == mode)
                    if m.any():
                        self.groups.append((p, mode, pooled(self.fc, m, camera)))

    # ---------------------------------------------------------------------------------------
    def failures(self) -> list[tuple[str, str]]:
        seen = {}
        for rid, st, err in zip(self.rc["run_id"], self.rc["status"], self.rc["error"]):
            if st != "ok":
                seen[rid] = err
        return list(seen.items())

    def summary_rows(self) -> tuple[list[str], list[list[str]]]:
        head = ["preset", "mode", "runs", "frames"] + [h for _, h, _ in SUMMARY_METRICS]
        rows = []
        for p, mode, m in self.groups:
            n_runs = len({r for r, pp, mm, st in zip(self.rc["run_id"], self.rc["preset"],
                                                      self.rc["mode"], self.rc["status"])
                          if pp == p and mm == mode and st == "ok"})
            cells = [p, mode, str(n_runs), str(m["n_frames"])]
            for key, _, kind in SUMMARY_METRICS:
                if kind == "rate":
                    lo, hi = wilson_interval(m[f"{key}_num"], m[f"{key}_den"])
                    cells.append(f"{_fmt(m[key])} [{_fmt(lo)}, {_fmt(hi)}]")
                else:
                    vals = self._run_values(p, mode, key)
                    mu, lo, hi = mean_interval(vals)
                    ci = f" (runs {_fmt(mu)} [{_fmt(lo)}, {_fmt(hi)}])" if len(vals) > 1 else ""
                    cells.append(_fmt(m[key]) + ci)
            rows.append(cells)
        return head, rows

    def _run_values(self, preset: str, mode: str, key: str) -> np.ndarray:
        if key not in self.rc:
            return np.zeros(0)
        return np.array([v for v, p, mm, st in zip(self.rc[key], self.rc["preset"],
                                                    self.rc["mode"], self.rc["status"])
                         if p == preset and mm == mode and st == "ok"], float)

    def day_table(self, mode: str) -> tuple[list[str], list[tuple[str, list[str]]]]:
        """Tab. 2 layout by day and in total for ``mode``, paper flight figures beside."""
        days = [d for d in dict.fromkeys(self.fc["day"].tolist()) if d]
        cols_m = []
        for d in days:
            cols_m.append(pooled(self.fc, (self.fc["day"] == d) & (self.fc["mode"] == mode),
                                 self.camera))
        cols_m.append(pooled(self.fc, self.fc["mode"] == mode, self.camera))
        head = [f"{d}" for d in days] + ["total"]
        rows = []
        for label, key, kind in ARGON_ROWS:
            sim = [format_value(m.get(key), kind) for m in cols_m]
            fl = ARGON_FLIGHT.get(key)
            paper = [format_value(v, kind) for v in fl] if fl and len(days) == 5 else []
            if paper:
                cells = [f"{s} ({f})" for s, f in zip(sim, paper)]
            else:
                cells = sim
            rows.append((label, cells))
        return head, rows

    def navigation_rows(self) -> list[list[str]]:
        """One row per successful run and mode that navigated (:data:`NAV_HEAD`), then the
        median over runs per mode when there are several."""
        if "nav_n_rows" not in self.rc:
            return []
        rows, per_mode = [], {}
        for i, st in enumerate(self.rc["status"]):
            if st != "ok" or not self.rc["nav_n_rows"][i] == self.rc["nav_n_rows"][i]:
                continue
            vals = [self.rc[k][i] for k, _ in NAV_METRICS]
            mode = self.rc["mode"][i]
            per_mode.setdefault(mode, []).append(vals)
            name = self.rc["run_id"][i]
            rows.append([name, mode, str(int(self.rc["nav_n_estimates"][i])),
                         *(_fmt(v) for v in vals)])
        for mode, vals in per_mode.items():
            if len(vals) > 1:
                med = np.nanmedian(np.array(vals, float), axis=0)
                rows.append([f"median of {len(vals)} runs", mode, "", *(_fmt(v) for v in med)])
        return rows

    def sensitivities(self) -> list[tuple[str, str, str, float, float, int]]:
        """(mode, parameter, metric, Spearman rho, p-value, runs) over successful runs."""
        from scipy import stats

        out = []
        for mode in self.spec.modes:
            ok = [i for i, (mm, st) in enumerate(zip(self.rc["mode"], self.rc["status"]))
                  if mm == mode and st == "ok"]
            for p in self.spec.parameters:
                x = self.rc.get(p)
                if x is None:
                    continue
                xv = [x[i] for i in ok]
                if not all(isinstance(v, (int, float)) for v in xv):
                    continue
                for key in SENSITIVITY_METRICS:
                    if key not in self.rc:
                        continue
                    y = np.array([self.rc[key][i] for i in ok], float)
                    xa = np.array(xv, float)
                    good = np.isfinite(y) & np.isfinite(xa)
                    if good.sum() < 3 or np.ptp(xa[good]) == 0 or np.ptp(y[good]) == 0:
                        out.append((mode, p, key, math.nan, math.nan, int(good.sum())))
                        continue
                    r = stats.spearmanr(xa[good], y[good])
                    out.append((mode, p, key, float(r.statistic), float(r.pvalue),
                                int(good.sum())))
        return out

    # ---------------------------------------------------------------------------------------
    def markdown(self) -> str:
        s, e = self.spec, self.engine
        lines = [f"# Campaign {s.name}", ""]
        where = "external cluster" if e.external else "LocalCluster"
        lines.append(f"{len(s.runs)} runs, {s.n_frames} frames, modes {', '.join(s.modes)}, "
                     f"{s.renderer} renderer; {where} at {e.scheduler} with {e.n_workers} "
                     f"workers; wall time {e.wall_time_s:.1f} s "
                     f"({s.n_frames / max(e.wall_time_s, 1e-9):.1f} frames/s simulated, "
                     f"each tracked in {len(s.modes)} modes).")
        cpu = [c for c, st in zip(self.rc.get("cpu_seconds", []), self.rc["status"])
               if st == "ok" and c == c]
        if cpu:
            # One row per mode repeats each run's task time.
            total_cpu = sum(cpu) / max(len(s.modes), 1)
            lines.append(f"Task CPU time {total_cpu:.1f} s in all "
                         f"({1e3 * total_cpu / max(s.n_frames, 1):.2f} ms per frame simulated "
                         f"and tracked in {len(s.modes)} modes).")
        lines.append("")
        lines.append("Rates pooled over frames, 95 % Wilson intervals in brackets; the attitude "
                     "error is the pooled median, with the mean of the per-run medians and its "
                     "95 % t interval.")
        lines.append("")
        head, rows = self.summary_rows()
        lines += _md_table(head, rows)
        fails = self.failures()
        lines += ["", f"## Failed runs: {len(fails)}", ""]
        if fails:
            lines += _md_table(["run_id", "error"], [[r, e.replace("|", "\\|")]
                                                     for r, e in fails])
        nav = self.navigation_rows()
        if nav:
            lines += ["", "## Navigation (farnav navigate on each mode's lines of sight)", ""]
            lines += _md_table(NAV_HEAD, nav)
            lines += ["", "Range error | |r| - |r_true| | / |r_true| over the rows with an "
                      "estimate; 2nd half: the rows in the second half of the run in time; "
                      "within 3 sigma: every RTN axis (the spec's metrics)."]
        if s.reference == "argon" and self.fc is not None:
            for mode in s.modes:
                head, rows = self.day_table(mode)
                lines += ["", f"## Tab. 2 by day, {mode} mode: simulation (ARGON flight)", ""]
                lines += _md_table(["", *head], [[lab, *c] for lab, c in rows])
            lines += ["", "The flight figures are the paper's Tab. 2. Its RA/Dec errors are our "
                      "x/y errors in the camera frame (1 px = 0.024 deg); the flight's Dec loss "
                      "on days 3-5 came from ROI truncation of the large target image. A "
                      "simulated hit is a report within 3 px of the truth and the error columns "
                      "are of hits, so a report moved more than 3 px by truncation counts as a "
                      "miss here, where the flight counted it as a detection with a large Dec "
                      "error."]
        sens = self.sensitivities()
        if sens:
            lines += ["", "## Sensitivities (Spearman rank correlation over runs)", ""]
            lines += _md_table(["mode", "parameter", "metric", "rho", "p", "runs"],
                               [[m, p, k, _fmt(r), _fmt(pv, 3), str(n)]
                                for m, p, k, r, pv, n in sens])
        lines += ["", "Tables: frames.parquet (one row per frame, run and mode), runs.parquet "
                  "(one row per run and mode).", ""]
        return "\n".join(lines)

    def html(self) -> str:
        md = self.markdown()
        figs = self._figures()
        body = [f"<h1>Campaign {html.escape(self.spec.name)}</h1>"]
        body.append(_md_to_html(md.split("\n", 2)[2]))
        for title, png in figs:
            body.append(f"<h2>{html.escape(title)}</h2><img alt='{html.escape(title)}' "
                        f"src='data:image/png;base64,{png}'/>")
        style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto}"
                 "table{border-collapse:collapse;font-size:90%}"
                 "td,th{border:1px solid #bbb;padding:3px 6px;text-align:right}"
                 "img{max-width:100%}")
        return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>Campaign "
                f"{html.escape(self.spec.name)}</title><style>{style}</style></head><body>"
                + "\n".join(body) + "</body></html>\n")

    def _figures(self) -> list[tuple[str, str]]:
        if self.fc is None:
            return []
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figs = []
        days = [d for d in dict.fromkeys(self.fc["day"].tolist()) if d] or [""]
        for mode in self.spec.modes:
            fig, axes = plt.subplots(2, len(days), figsize=(3.2 * len(days), 5), squeeze=False)
            for j, d in enumerate(days):
                m = (self.fc["mode"] == mode) & np.asarray(self.fc["hit"], bool)
                if d:
                    m &= self.fc["day"] == d
                for i, (col, lab) in enumerate((("x_err_px", "x (RA) error, px"),
                                                ("y_err_px", "y (Dec) error, px"))):
                    v = np.asarray(self.fc[col][m], float)
                    v = v[np.isfinite(v)]
                    lim = float(np.clip(np.percentile(np.abs(v), 99.5), 0.25, 3.0)) if v.size \
                        else 3.0
                    ax = axes[i][j]
                    ax.hist(np.clip(v, -lim, lim), bins=60, range=(-lim, lim), color="C0")
                    ax.set_xlabel(lab)
                    if i == 0:
                        ax.set_title(d or "all runs")
            fig.suptitle(f"Errors of hits, {mode} mode (the outer 0.5 % piled at the edges)")
            fig.tight_layout()
            figs.append((f"Error histograms, {mode} mode", _png(fig)))
            plt.close(fig)
        numeric = [p for p in self.spec.parameters
                   if all(isinstance(v, (int, float)) for v in (self.rc.get(p) or ["x"]))]
        if numeric:
            keys = [k for k in SENSITIVITY_METRICS if k in self.rc]
            fig, axes = plt.subplots(len(keys), len(numeric),
                                     figsize=(3.4 * len(numeric), 2.4 * len(keys)), squeeze=False)
            for j, p in enumerate(numeric):
                for i, k in enumerate(keys):
                    ax = axes[i][j]
                    for c, mode in enumerate(self.spec.modes):
                        ok = [n for n, (mm, st) in enumerate(zip(self.rc["mode"],
                                                                   self.rc["status"]))
                              if mm == mode and st == "ok"]
                        x = np.array([self.rc[p][n] for n in ok], float)
                        y = np.array([self.rc[k][n] for n in ok], float)
                        ax.plot(x, y, ".", color=f"C{c}", alpha=0.4, label=mode)
                        bx, by = _binned(x, y)
                        ax.plot(bx, by, "-", color=f"C{c}")
                    ax.set_xlabel(p, fontsize=8)
                    ax.set_ylabel(k, fontsize=7)
            axes[0][0].legend(fontsize=7)
            fig.suptitle("Per-run metrics against dispersed parameters (line: quantile-bin means)")
            fig.tight_layout()
            figs.append(("Sensitivities", _png(fig)))
            plt.close(fig)
        nav = self._navigation_figure(plt)
        if nav is not None:
            figs.append(("Navigation range error", nav))
        return figs

    def _navigation_figure(self, plt: Any) -> str | None:
        """Range error (%) over time, one line per run, a panel per mode (Fig. 10's bottom)."""
        if "nav_range_err_pct" not in self.frames.column_names:
            return None
        c = columns(self.frames, ("run_id", "mode", "t_j2000_s", "nav_range_err_pct"))
        fig, axes = plt.subplots(1, len(self.spec.modes), figsize=(5.5 * len(self.spec.modes), 3.4),
                                 squeeze=False, sharey=True)
        for j, mode in enumerate(self.spec.modes):
            ax = axes[0][j]
            for rid in dict.fromkeys(c["run_id"].tolist()):
                m = (c["run_id"] == rid) & (c["mode"] == mode)
                t = np.asarray(c["t_j2000_s"][m], float)
                v = np.asarray(c["nav_range_err_pct"][m], float)
                if np.isfinite(v).any():
                    ax.plot((t - t[0]) / 3600.0, v, lw=0.8, label=rid)
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylim(-25, 25)
            ax.set_xlabel("hours into the run")
            ax.set_title(f"{mode} mode")
        axes[0][0].set_ylabel("range error, % (clipped at 25)")
        axes[0][0].legend(fontsize=6)
        fig.tight_layout()
        png = _png(fig)
        plt.close(fig)
        return png


def _binned(x: np.ndarray, y: np.ndarray, n_bins: int = 5) -> tuple[np.ndarray, np.ndarray]:
    good = np.isfinite(x) & np.isfinite(y)
    x, y = x[good], y[good]
    if x.size < 2 * n_bins:
        n_bins = max(1, x.size // 2)
    if x.size == 0:
        return np.zeros(0), np.zeros(0)
    edges = np.unique(np.quantile(x, np.linspace(0, 1, n_bins + 1)))
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, max(0, len(edges) - 2))
    bx = np.array([x[idx == b].mean() for b in np.unique(idx)])
    by = np.array([y[idx == b].mean() for b in np.unique(idx)])
    return bx, by


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _md_to_html(md: str) -> str:
    """The small markdown subset of :meth:`Summary.markdown` (headings, tables, paragraphs)."""
    out: list[str] = []
    table: list[list[str]] = []

    def flush() -> None:
        if table:
            head, *body = table
            out.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                       + "</tr>" + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>"
                                                            for c in r) + "</tr>" for r in body)
                       + "</table>")
            table.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip().replace("\\|", "|") for c in line.strip("|").split(" | ")]
            if not all(set(c) <= {"-", ""} for c in cells):
                table.append(cells)
            continue
        flush()
        if line.startswith("## "):
            out.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(out)


__all__ = ["Summary", "TABLE_ROWS", "RATES"]
