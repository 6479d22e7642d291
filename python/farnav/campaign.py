"""Campaigns: many scenarios, simulated, tracked in both modes and scored, in parallel.

``farnav campaign`` produces the README's "paper mode vs robust mode" table with one command:
for each preset it runs ``farnav simulate``, then ``farnav track --config paper.toml`` and
``farnav track --config robust.toml``, then ``farnav evaluate``, and tabulates the metrics.
Work is spread over a local ``dask.distributed`` cluster, one task per (preset, mode).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .spec import atomic_write

MODES = ("paper", "robust")
DEFAULT_PRESETS = (
    "far-30km", "far-16km", "far-8km", "far-3km", "target-pointing", "inertial",
    "eclipse-intruder", "roi-truncation", "mount-1deg",
)
# Metric keys of farnav.evaluate shown in the comparison table, with their headings.
TABLE_COLUMNS = (
    ("hit_rate_pct", "hit rate %"),
    ("false_target_of_reported_pct", "false targets % of reported"),
    ("absent_no_report_pct", "absent frames with no report %"),
    ("x_err_lt_1px_pct", "x < 1 px %"),
    ("y_err_lt_1px_pct", "y < 1 px %"),
    ("xy_err_lt_1px_pct", "x & y < 1 px %"),
    ("attitude_err_settled_median_arcsec", "attitude err, arcsec"),
)


@dataclass
class CampaignResult:
    """Metrics per preset and mode, as dicts of ``farnav.evaluate`` totals."""

    metrics: dict[str, dict[str, dict]] = field(default_factory=dict)

    def format_table(self) -> str:
        """Markdown table: one row per preset and mode."""
        head = "| preset | mode | " + " | ".join(h for _, h in TABLE_COLUMNS) + " |"
        rule = "|" + "---|" * (2 + len(TABLE_COLUMNS))
        rows = [head, rule]
        for preset, by_mode in self.metrics.items():
            for mode, m in by_mode.items():
                cells = []
                for key, _ in TABLE_COLUMNS:
                    v = m.get(key)
                    cells.append("—" if v is None else f"{v:.2f}")
                rows.append(f"| {preset} | {mode} | " + " | ".join(cells) + " |")
        return "\n".join(rows)


def _simulate_task(preset: str, out_dir: str, n_frames: int | None) -> str:
    from . import simulate

    scenario = simulate.preset_scenario(preset)
    if n_frames is not None:
        scenario = simulate.override(scenario, n_frames=n_frames)
    (seq,) = simulate.simulate(scenario, Path(out_dir) / preset / "sequence", progress=False)
    return str(seq)


def _track_task(seq: str, mode: str, config_dir: str) -> tuple[str, str, dict]:
    from .evaluate import evaluate_sequences
    from .track import track_sequence

    seq_path = Path(seq)
    results = seq_path.parent / f"results-{mode}.csv"
    track_sequence(seq_path, results_path=results, config_path=Path(config_dir) / f"{mode}.toml",
                   clusters_path=None, progress=False)
    evaluation = evaluate_sequences([(seq_path, results)], write_json=False)
    return seq_path.parent.name, mode, evaluation.to_dict()["total"]


def run_campaign(out_dir: str | Path, presets: Sequence[str] = DEFAULT_PRESETS,
                 modes: Sequence[str] = MODES, n_frames: int | None = None, workers: int = 2,
                 progress: bool = True) -> CampaignResult:
    """Simulate each preset, track it in each mode, evaluate; returns the metrics table.

    Writes ``OUT/<preset>/sequence``, ``OUT/<preset>/results-<mode>.csv``, ``OUT/paper.toml``,
    ``OUT/robust.toml``, ``OUT/campaign.json`` and ``OUT/campaign.md``.
    """
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    from .config import PipelineConfig, save_config

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for mode in modes:
        cfg = PipelineConfig.paper() if mode == "paper" else PipelineConfig.robust()
        save_config(cfg, out / f"{mode}.toml")

    result = CampaignResult(metrics={p: {} for p in presets})
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        sims = [client.submit(_simulate_task, p, str(out), n_frames, pure=False) for p in presets]
        tracks = [client.submit(_track_task, s, m, str(out), pure=False)
                  for s in sims for m in modes]
        bar = tqdm(total=len(tracks), desc="campaign", unit="run", disable=not progress)
        for fut in as_completed(tracks):
            preset, mode, metrics = fut.result()
            result.metrics[preset][mode] = metrics
            bar.update(1)
        bar.close()
    for preset in presets:  # stable order regardless of completion order
        result.metrics[preset] = {m: result.metrics[preset][m] for m in modes}

    with atomic_write(out / "campaign.json") as fh:
        json.dump(result.metrics, fh, indent=2)
    with atomic_write(out / "campaign.md") as fh:
        fh.write(result.format_table() + "\n")
    return result
