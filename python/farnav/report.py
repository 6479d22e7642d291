"""A self-contained HTML report of one tracked sequence, with the paper's figures.

``write_report`` reads a sequence directory in the sequence format and a results CSV (any tool's),
and writes one HTML file with every figure embedded as a base64 PNG: no scripts, no external
resources. Figures that need data the inputs lack (truth, farnav's extra columns, frame files)
stay on the page with a "not available" note saying what is missing.
"""

from __future__ import annotations

import base64
import csv
import html
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from matplotlib.figure import Figure
from tqdm import tqdm

from . import __version__, plots
from .errors import FrameError, SequenceError
from .evaluate import (Evaluation, FrameErrors, Run, evaluate_runs, load_run,
                       normalise_frame_path)
from .frames import read_frame
from .spec import atomic_write, format_utc

CLUSTER_CLASSES = ("star", "target", "hotspot", "unknown")
CLUSTERS_CSV = "clusters.csv"
REPORT_HTML = "report.html"


@dataclass(frozen=True)
class FigureBlock:
    """One figure of the page: a PNG, or the reason it is not available."""

    id: str
    title: str
    caption: str
    png: bytes | None = None
    missing: str | None = None


@dataclass(frozen=True)
class Clusters:
    """clusters.csv reduced to what the report needs.

    Attributes:
        path: the file.
        counts: clusters per telemetry frame (n,).
        rows_of: telemetry frame index -> list of (row number, x text, y text, class).
    """

    path: Path
    counts: np.ndarray
    rows_of: dict[int, list[tuple[int, str, str, str]]]

    def of_frame(self, i: int) -> dict[str, np.ndarray]:
        """Cluster positions (k, 2) by class for telemetry frame ``i``; unknown classes are
        ``unknown``."""
        out: dict[str, list[tuple[float, float]]] = {c: [] for c in CLUSTER_CLASSES}
        for row, xs, ys, cls in self.rows_of.get(i, []):
            xy = []
            for name, s in (("x", xs), ("y", ys)):
                try:
                    xy.append(float(s))
                except ValueError:
                    raise SequenceError(f"'{s}' is not a number", path=self.path, row=row,
                                        field=name) from None
            out[cls if cls in out else "unknown"].append((xy[0], xy[1]))
        return {c: np.array(v, dtype=float).reshape(-1, 2) for c, v in out.items()}


def read_clusters(path: str | Path, run: Run) -> Clusters:
    """Index clusters.csv (columns ``frame, x, y, class`` used, others ignored) by frame.

    Rows of frames that are not in the telemetry are ignored. Only the frame that is drawn has
    its positions parsed.
    """
    path = Path(path)
    index = {f: i for i, f in enumerate(run.frames)}
    counts = np.zeros(run.n_frames, dtype=np.int64)
    rows_of: dict[int, list[tuple[int, str, str, str]]] = {}
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader, [])]
            missing = [c for c in ("frame", "x", "y", "class") if c not in header]
            if missing:
                raise SequenceError(f"missing column(s) {', '.join(missing)}", path=path,
                                    field=missing[0])
            jf, jx, jy, jc = (header.index(c) for c in ("frame", "x", "y", "class"))
            need = max(jf, jx, jy, jc)
            for row, cells in enumerate(reader, start=1):
                if not cells:
                    continue
                if len(cells) <= need:
                    raise SequenceError("row has fewer cells than the header", path=path,
                                        row=row)
                i = index.get(normalise_frame_path(cells[jf]))
                if i is None:
                    continue
                counts[i] += 1
                rows_of.setdefault(i, []).append(
                    (row, cells[jx], cells[jy], cells[jc].strip().lower()))
    except UnicodeDecodeError:
        raise SequenceError("not a UTF-8 text CSV file", path=path) from None
    return Clusters(path=path, counts=counts, rows_of=rows_of)


def choose_frame(found: np.ndarray, n_clusters: np.ndarray) -> int:
    """Index of the frame with the most clusters among frames with a reported target.

    Falls back to all frames when no frame reports a target; ties go to the earliest frame.
    """
    found = np.asarray(found, bool)
    counts = np.nan_to_num(np.asarray(n_clusters, dtype=float), nan=-1.0)
    candidates = np.flatnonzero(found) if found.any() else np.arange(found.size)
    return int(candidates[np.argmax(counts[candidates])])


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def _fig3(run: Run, fe: FrameErrors | None) -> Figure | str:
    res = run.results
    if not res.found.any():
        return "no frame of the results reports a target"
    tru = run.truth
    return plots.target_track(
        run.t_s, res.target_px, res.found, width=run.camera.width, height=run.camera.height,
        false_target=None if fe is None else fe.false_target,
        truth_px=None if tru is None else tru.target_px,
        truth_visible=None if tru is None else tru.visible)


def _fig5(run: Run, fe: FrameErrors | None) -> Figure | str:
    if fe is None:
        return "the sequence has no truth.csv"
    if not fe.hit.any():
        return "no frame is a hit (reported within 3 px of the true target)"
    px, py = run.camera.pixel_angle_rad
    return plots.angle_errors(run.t_s, fe.err_x_rad, fe.err_y_rad, pixel_x_rad=px,
                              pixel_y_rad=py)


def _fig7(run: Run, fe: FrameErrors | None) -> Figure | str:
    nsv = None if run.truth is None else run.truth.n_stars_visible
    return plots.star_counts(run.t_s, run.results.n_stars, window=100, n_stars_visible=nsv)


def _relative_to(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """``q * q_ref^-1`` for a series ``q`` (n, 4) or a constant (4,), as (n, 4) or (4,)."""
    q = np.asarray(q, dtype=float)
    out = np.full(q.shape, np.nan)
    flat = np.atleast_2d(q)
    ok = np.isfinite(flat).all(axis=1)
    rel = np.atleast_2d(out)
    if ok.any():
        rel[ok] = (Rotation.from_quat(flat[ok]) * Rotation.from_quat(q_ref).inv()).as_quat()
    return rel.reshape(q.shape)


def _fig8(run: Run, fe: FrameErrors | None) -> Figure | str:
    # Angles of the mount relative to the a-priori mount: what the calibration changes, free of
    # the gimbal lock that a boresight 90 deg off a body axis gives Euler 1-2-3 of the mount.
    q_ref = np.asarray(run.q_cam_from_body_apriori, dtype=float)
    series = {"estimated (reported attitude, telemetry)": run.q_cam_from_body_est()}
    styles = {"estimated (reported attitude, telemetry)": dict(color="#1f77b4", lw=1.0),
              "filter (results q_cam_from_body)": dict(color="#2ca02c", lw=1.4, ls="--"),
              "truth": dict(color="#d62728", lw=1.6),
              "a priori (camera.toml)": dict(color="0.5", lw=1.0, ls=":")}
    if run.results.q_cam_from_body is not None:
        series["filter (results q_cam_from_body)"] = run.results.q_cam_from_body
    errors = {}
    if run.truth is not None and run.truth.q_cam_from_body is not None:
        series["truth"] = run.truth.q_cam_from_body
        errors["estimated"] = fe.mount_err_arcsec
        styles["estimated error"] = dict(color="#1f77b4")
        if fe.mount_filter_err_arcsec is not None:
            errors["filter"] = fe.mount_filter_err_arcsec
            styles["filter error"] = dict(color="#2ca02c", ls="--")
    series["a priori (camera.toml)"] = q_ref
    series = {k: _relative_to(v, q_ref) for k, v in series.items()}
    return plots.euler_series(run.t_s, series, styles=styles, error_arcsec=errors or None,
                              unit="arcsec",
                              title="Camera mount w.r.t. its a-priori value (Euler 1-2-3)")


def _fig9(run: Run, fe: FrameErrors | None) -> Figure | str:
    if run.results.q_aberration is None:
        return "the results have no q_aberration_x/_y/_z/_w columns"
    series = {"correction (results)": run.results.q_aberration}
    styles = {"correction (results)": dict(color="#1f77b4", lw=1.2),
              "truth": dict(color="#d62728", lw=1.2, ls="--")}
    if run.truth is not None and run.truth.q_aberration_true is not None:
        # The truth column is the camera-frame rotation from the geometric to the apparent star
        # field; the correction undoes it, so the comparable truth is its inverse.
        q_true = np.asarray(run.truth.q_aberration_true, dtype=float).copy()
        q_true[:, :3] *= -1.0
        series["truth"] = q_true
    return plots.euler_series(run.t_s, series, styles=styles,
                              title="Aberration correction angles (Euler 1-2-3)")


def _fig10(run: Run) -> Figure | str:
    """Fig. 10 from ``nav.csv`` and the truth's RTN columns, when both exist."""
    from .navigate import read_maneuvers, read_nav_csv
    from .spec import NAV_TRUTH_COLUMNS, parse_utc_many, read_csv_rows

    nav_path = run.seq_dir / "nav.csv"
    truth_path = run.seq_dir / "truth.csv"
    if not nav_path.is_file():
        return "no nav.csv in the sequence (run farnav navigate)"
    if not truth_path.is_file():
        return "no truth.csv"
    nav = read_nav_csv(nav_path)
    try:
        rows = read_csv_rows(truth_path, ("time_utc", *NAV_TRUTH_COLUMNS[:3]))
    except SequenceError:
        return "truth.csv has no navigation truth columns"
    by_time = {r["time_utc"]: r for r in rows}
    n = len(nav["time_utc"])
    tru = np.full((n, 3), np.nan)
    ecl = np.zeros(n, bool)
    for k, tu in enumerate(nav["time_utc"]):
        r = by_time.get(tu)
        if r is not None:
            tru[k] = [float(r[c]) if r[c] else np.nan for c in NAV_TRUTH_COLUMNS[:3]]
            ecl[k] = r.get("eclipse", "0") == "1"
    est = np.stack([nav["r_rtn_x"], nav["r_rtn_y"], nav["r_rtn_z"]], axis=1)
    sig = np.stack([nav["sigma_r_rtn_x"], nav["sigma_r_rtn_y"], nav["sigma_r_rtn_z"]], axis=1)
    t = parse_utc_many(list(nav["time_utc"])) if n else np.zeros(0)
    t_s = t - t[0] if n else t
    rt = np.linalg.norm(tru, axis=1)
    rerr = (np.linalg.norm(est, axis=1) - rt) / rt * 100.0
    mt, _ = read_maneuvers(run.seq_dir / "maneuvers.csv")
    return plots.navigation_errors(t_s, est - tru, sig, rerr, maneuver_t_s=mt - t[0] if n else mt,
                                   eclipse=ecl)


def _frame_figure(run: Run, clusters: Clusters | None) -> tuple[Figure | str, str]:
    res, tru = run.results, run.truth
    counts = clusters.counts if clusters is not None else res.n_clusters
    i = choose_frame(res.found, counts)
    name = run.frames[i]
    label = f"frame {name} (row {i + 1} of telemetry.csv, {format_utc(run.t_j2000_s[i])})"
    where = f"{label}: {int(counts[i])} clusters"
    try:
        image = read_frame(run.seq_dir / name)
    except FrameError as exc:
        return f"cannot read {label}: {exc}", where
    marks = clusters.of_frame(i) if clusters is not None else None
    rep = res.target_px[i] if res.found[i] else None
    true = tru.target_px[i] if tru is not None and tru.visible[i] else None
    return plots.annotated_frame(image, clusters=marks, reported_px=rep, truth_px=true,
                                 title=where), where


# --------------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------------

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 62em; padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.7em; }
th[scope="row"] { text-align: left; font-weight: 500; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.sep td, tr.sep th { border-top: 2px solid #777; }
dl.meta { display: grid; grid-template-columns: max-content auto; gap: 0.15em 1em; }
dl.meta dt { font-weight: 600; } dl.meta dd { margin: 0; word-break: break-all; }
figure { margin: 1.6em 0; border-top: 1px solid #ddd; padding-top: 0.8em; }
figure img { max-width: 100%; height: auto; display: block; }
figcaption { font-size: 0.92em; color: #444; margin-top: 0.4em; }
p.na { background: #f4f4f4; border-left: 4px solid #c90; padding: 0.6em 1em; }
"""


def _metrics_html(ev: Evaluation) -> str:
    cols, rows = ev.table_rows()
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = []
    for k, (label, cells) in enumerate(rows):
        cls = ' class="sep"' if k == 6 else ""
        tds = "".join(f'<td class="num">{html.escape(c)}</td>' for c in cells)
        body.append(f"<tr{cls}><th scope=\"row\">{html.escape(label)}</th>{tds}</tr>")
    return ('<table id="metrics">\n<caption>Hit rate and accuracy in % (rows as in the '
            "paper's Tab. 2), then extras</caption>\n"
            f"<thead><tr><th></th>{head}</tr></thead>\n<tbody>\n" + "\n".join(body)
            + "\n</tbody>\n</table>")


def _figure_html(b: FigureBlock) -> str:
    cap = f"<figcaption>{b.caption}</figcaption>"
    if b.png is None:
        return (f'<figure id="{b.id}">\n<p class="na">Not available: {html.escape(b.missing or "")}'
                f"</p>\n{cap}\n</figure>")
    data = base64.b64encode(b.png).decode("ascii")
    return (f'<figure id="{b.id}">\n<img alt="{html.escape(b.title)}" '
            f'src="data:image/png;base64,{data}">\n{cap}\n</figure>')


def _summary_html(run: Run) -> str:
    res = run.results
    items = [
        ("sequence", str(run.seq_dir)),
        ("results", str(run.results_path)),
        ("frames", f"{run.n_frames} ({format_utc(run.t_j2000_s[0])} to "
                   f"{format_utc(run.t_j2000_s[-1])})"),
        ("target reported", f"{int(res.found.sum())} frames"),
        ("stars per frame", f"median {float(np.median(res.n_stars)):.1f}, "
                            f"max {int(res.n_stars.max())}"),
        ("truth", "yes" if run.truth is not None else "no truth.csv"),
    ]
    if res.status is not None:
        common = Counter(res.status).most_common(6)
        items.append(("status", ", ".join(f"{s or '(empty)'}: {c}" for s, c in common)))
    return ('<dl class="meta">' + "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd>"
                                          for k, v in items) + "</dl>")


def write_report(seq_dir: str | Path, results_path: str | Path | None = None,
                 out_path: str | Path | None = None, progress: bool = True, *,
                 clusters_path: str | Path | None = None) -> Path:
    """Write a self-contained HTML report of one sequence and its results.

    Args:
        seq_dir: sequence directory (camera.toml, telemetry.csv, frames, optional truth.csv).
        results_path: results CSV; None means ``seq_dir/results.csv``.
        out_path: HTML file; None means ``seq_dir/report.html``.
        progress: show a progress bar over the figures.
        clusters_path: per-cluster CSV; None means ``clusters.csv`` next to the results, used
            when it exists.

    Returns:
        The path of the written HTML file (written atomically).

    Raises:
        SequenceError: bad or inconsistent input files (naming file, row and field).
    """
    from .outputs import check_outputs

    seq_dir = Path(seq_dir)
    out_path = seq_dir / REPORT_HTML if out_path is None else Path(out_path)
    check_outputs({"-o/--output": out_path}, sequence=seq_dir,
                  inputs=[seq_dir / "results.csv" if results_path is None else results_path,
                          clusters_path])
    run = load_run(seq_dir, results_path)
    ev = evaluate_runs([run]) if run.truth is not None else None
    fe = ev.frame_errors[0] if ev is not None else None
    cpath = run.results_path.parent / CLUSTERS_CSV if clusters_path is None else Path(clusters_path)
    if clusters_path is not None and not cpath.is_file():
        raise SequenceError("clusters file is missing", path=cpath)
    clusters = read_clusters(cpath, run) if cpath.is_file() else None

    truth_note = "" if run.truth is not None else " No truth.csv: measured values only."
    specs: list[tuple[str, str, str, Callable[[], Figure | str]]] = [
        ("fig-3", "Target track", "Fig. 3: measured 2-D target position in image pixels, "
         "coloured by time; grey line: true track; red crosses: false targets (reported, "
         "not within 3 px of the truth)." + truth_note, lambda: _fig3(run, fe)),
        ("fig-5", "Angle errors", "Fig. 5: x (right ascension) and y (declination) angle "
         "error of the target line of sight in the true camera frame, for hits, in degrees "
         "(left) and pixels (right, 1 px = atan(1/f)); dashed: ±1 px.",
         lambda: _fig5(run, fe)),
        ("fig-7", "Stars per image", "Fig. 7: catalog stars identified per image (red), "
         "their mean over the last 100 images (blue), and stars visible above 5 sigma in "
         "truth (grey) when known.", lambda: _fig7(run, fe)),
        ("fig-8", "Camera mount", "Fig. 8: camera attitude w.r.t. the spacecraft body, as "
         "Euler 1-2-3 angles in arcsec of the mount relative to the a-priori mount of "
         "camera.toml (phi about x, then theta about the new y, then psi about the new "
         "z). Estimated = reported "
         "q_cam_from_j2000 times inverse telemetry q_body_from_j2000; the filter's own "
         "q_cam_from_body and the truth when present; bottom: angle error vs truth.",
         lambda: _fig8(run, fe)),
        ("fig-9", "Aberration correction", "Fig. 9: aberration correction angles, Euler "
         "1-2-3 of q_aberration (eq. 24) from the results, with the exact correction from "
         "truth (the inverse of q_aberration_true, fitted to erfa.ab directions) when present, "
         "degrees.", lambda: _fig9(run, fe)),
        ("fig-10", "Relative navigation", "Fig. 10: relative navigation errors (nav.csv "
         "minus truth) in the chaser's R, T, N axes with the filter's 3-sigma bounds (dashed), "
         "and the range error in percent of the true range; maneuvers as purple lines, "
         "eclipses shaded.", lambda: _fig10(run)),
    ]
    blocks: list[FigureBlock] = []
    with tqdm(total=len(specs) + 1, desc="report", unit="fig", disable=not progress) as bar:
        for fid, title, caption, build in specs:
            fig = build()
            blocks.append(_block(fid, title, html.escape(caption), fig))
            bar.update()
        fig, where = _frame_figure(run, clusters)
        legend = ("clusters from " + html.escape(str(cpath)) + " marked as star (green circle), "
                  "target (red square), hot spot (orange triangle), unknown (blue diamond); "
                  if clusters is not None else
                  f"no {CLUSTERS_CSV} next to the results, so only ")
        caption = (f"Annotated {html.escape(where)}, the frame with the most clusters among "
                   f"those with a reported target; {legend}the reported target (magenta +) and "
                   "the true target (yellow x) when known. Display: asinh stretch.")
        blocks.append(_block("fig-frame", "Annotated frame", caption, fig))
        bar.update()

    name = html.escape(run.name)
    parts = [
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        f"<title>farnav report: {name}</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
        f"<h1>farnav report: {name}</h1>", _summary_html(run),
        "<h2>Metrics</h2>",
        _metrics_html(ev) if ev is not None else
        '<p class="na" id="metrics-unavailable">Not available: the sequence has no truth.csv.</p>',
        "<h2>Figures</h2>", *(_figure_html(b) for b in blocks),
        f"<footer><p>Written by farnav {html.escape(__version__)}.</p></footer>",
        "</body>", "</html>",
    ]
    with atomic_write(out_path) as fh:
        fh.write("\n".join(parts) + "\n")
    return out_path


def _block(fid: str, title: str, caption: str, fig: Figure | str) -> FigureBlock:
    if isinstance(fig, str):
        return FigureBlock(fid, title, caption, missing=fig)
    return FigureBlock(fid, title, caption, png=plots.figure_png(fig))
