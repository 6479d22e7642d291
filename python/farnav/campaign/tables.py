"""Campaign results as tables: ``frames.parquet`` (one row per frame per run per mode) and
``runs.parquet`` (one row per run and mode), and metrics pooled over groups of their rows.

The metrics are those of :mod:`farnav.evaluate`: pooled metrics are computed by
``evaluate.pooled_metrics`` from per-frame errors rebuilt from the frame table, so a group of
rows is scored exactly like ``farnav evaluate`` scores several sequences together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..evaluate import FrameErrors, pooled_metrics
from .engine import TaskOutcome
from .spec import CampaignSpec
from .tasks import ARCSEC_PER_RAD, FRAME_COLUMNS

RUN_COLUMNS = ("run_id", "preset", "day", "seed", "mode", "status", "error", "n_frames",
               "seconds", "cpu_seconds", "worker_pid")
"""Columns of ``runs.parquet`` before the metrics of ``farnav.evaluate`` and the dispersed
parameters."""

RATES = (
    # (metrics key, numerator mask, denominator mask) over frame-table columns
    ("hit_rate_pct", "hit", "target_visible"),
    ("false_target_of_reported_pct", "false_target", "target_found"),
    ("absent_no_report_pct", "absent_no_report", "absent"),
    ("x_err_lt_1px_pct", "x_lt_1px", "hit"),
    ("y_err_lt_1px_pct", "y_lt_1px", "hit"),
    ("xy_err_lt_1px_pct", "xy_lt_1px", "hit"),
)
"""Rates with the frame masks of their numerator and denominator (for Wilson intervals)."""


def _param_column(values: list[Any]) -> Any:
    import pyarrow as pa

    if all(isinstance(v, bool) for v in values):
        return pa.array(values, pa.bool_())
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return pa.array([float(v) for v in values], pa.float64())
    return pa.array([str(v) for v in values], pa.string())


def frames_table(spec: CampaignSpec, outcomes: Sequence[TaskOutcome]) -> Any:
    """The pyarrow table of every frame of every successful run, each mode, with one column per
    dispersed parameter."""
    import pyarrow as pa

    parts = []
    for o in outcomes:
        if o.result is None:
            continue
        cols = dict(o.result["frames"])
        n = len(cols["frame"])
        t = pa.table({c: pa.array(v) if not isinstance(v, np.ndarray) else pa.array(v)
                      for c, v in cols.items()})
        for p in spec.parameters:
            v = o.run.params.get(p)
            t = t.append_column(p, _param_column([v] * n) if v is not None
                                else pa.nulls(n, pa.float64()))
        parts.append(t)
    if not parts:
        schema = pa.schema([(c, pa.string()) for c in FRAME_COLUMNS])
        return schema.empty_table()
    return pa.concat_tables(parts, promote_options="permissive")


def runs_table(spec: CampaignSpec, outcomes: Sequence[TaskOutcome]) -> Any:
    """The pyarrow table of one row per run and mode: status, error, the metrics of
    ``farnav.evaluate`` and the dispersed parameters. A failed run has one row per mode with
    its error and no metrics."""
    import pyarrow as pa

    rows: list[dict] = []
    keys: list[str] = []
    for o in outcomes:
        for mode in spec.modes:
            row = {"run_id": o.run.run_id, "preset": o.run.preset, "day": o.run.day_name,
                   "seed": o.run.seed, "mode": mode,
                   "status": "ok" if o.result is not None else "failed", "error": o.error,
                   "n_frames": o.run.n_frames,
                   "seconds": o.result["seconds"] if o.result else math.nan,
                   "cpu_seconds": o.result.get("cpu_seconds", math.nan) if o.result else math.nan,
                   "worker_pid": o.result["worker_pid"] if o.result else -1}
            if o.result is not None:
                m = o.result["metrics"][mode]
                for k, v in m.items():
                    if k not in keys:
                        keys.append(k)
                    row[k] = math.nan if v is None else float(v)
            rows.append(row)
    cols: dict[str, Any] = {c: [r[c] for r in rows] for c in RUN_COLUMNS}
    for k in keys:
        cols[k] = [r.get(k, math.nan) for r in rows]
    table = pa.table(cols)
    for p in spec.parameters:
        vals = []
        for o in outcomes:
            vals += [o.run.params.get(p)] * len(spec.modes)
        table = table.append_column(p, _param_column(vals))
    return table


def write_parquet(table: Any, path: Path) -> None:
    """Write a pyarrow table atomically (temporary file, then rename)."""
    import os
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def columns(table: Any, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Columns of a pyarrow table as numpy arrays."""
    return {n: table.column(n).to_numpy(zero_copy_only=False) for n in names}


def frame_errors(cols: dict[str, np.ndarray], mask: np.ndarray) -> FrameErrors:
    """The ``evaluate.FrameErrors`` of the frame-table rows selected by ``mask``."""
    def f(name: str) -> np.ndarray:
        return np.asarray(cols[name][mask], float)

    def b(name: str) -> np.ndarray:
        return np.asarray(cols[name][mask], bool)

    return FrameErrors(visible=b("target_visible"), found=b("target_found"), hit=b("hit"),
                       false_target=b("false_target"), dist_px=f("dist_px"),
                       err_x_rad=f("x_err_arcsec") / ARCSEC_PER_RAD,
                       err_y_rad=f("y_err_arcsec") / ARCSEC_PER_RAD,
                       err_x_px=f("x_err_px"), err_y_px=f("y_err_px"),
                       attitude_err_arcsec=f("attitude_err_arcsec"), settled=b("settled"),
                       mount_err_arcsec=f("mount_err_arcsec"),
                       mount_filter_err_arcsec=f("mount_filter_err_arcsec"))


GROUP_COLUMNS = ("run_id", "preset", "day", "mode", "target_visible", "target_found", "hit",
                 "false_target", "dist_px", "x_err_px", "y_err_px", "x_err_arcsec",
                 "y_err_arcsec", "attitude_err_arcsec", "settled", "mount_err_arcsec",
                 "mount_filter_err_arcsec")


def pooled(cols: dict[str, np.ndarray], mask: np.ndarray, camera: Any) -> dict:
    """``farnav.evaluate`` metrics pooled over the selected rows, run by run (so that "final"
    values are per run), plus the counts behind each rate (``<key>_num``, ``<key>_den``)."""
    runs = np.unique(cols["run_id"][mask])
    parts = []
    for rid in runs:
        m = mask & (cols["run_id"] == rid)
        parts.append((SimpleNamespace(camera=camera), frame_errors(cols, m)))
    if not parts:
        return {}
    out = pooled_metrics(parts)
    vis = np.asarray(cols["target_visible"][mask], bool)
    found = np.asarray(cols["target_found"][mask], bool)
    hit = np.asarray(cols["hit"][mask], bool)
    hx = np.abs(np.asarray(cols["x_err_px"][mask], float))
    hy = np.abs(np.asarray(cols["y_err_px"][mask], float))
    with np.errstate(invalid="ignore"):
        masks = {"target_visible": vis, "target_found": found, "hit": hit,
                 "false_target": np.asarray(cols["false_target"][mask], bool),
                 "absent": ~vis, "absent_no_report": ~vis & ~found,
                 "x_lt_1px": hit & (hx < 1.0), "y_lt_1px": hit & (hy < 1.0),
                 "xy_lt_1px": hit & (hx < 1.0) & (hy < 1.0)}
    for key, num, den in RATES:
        out[f"{key}_num"] = int(masks[num].sum())
        out[f"{key}_den"] = int(masks[den].sum())
    return out


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k / n`` at 95 % (``z``), as percentages."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def mean_interval(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and its 95 % t interval over finite values (NaN interval with fewer than two)."""
    from scipy import stats

    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    m = float(v.mean())
    if v.size < 2:
        return m, math.nan, math.nan
    h = float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return m, m - h, m + h
