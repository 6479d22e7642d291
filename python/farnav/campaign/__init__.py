"""Campaigns: many runs of the simulator, each tracked in the pipeline's modes and scored, on a
``dask.distributed`` cluster (an existing one or a LocalCluster).

``farnav campaign CAMPAIGN.toml OUT`` (or ``--preset NAME OUT``) parses the campaign
(:mod:`.spec`: scenarios, seeds, dispersions), submits one task per run (:mod:`.engine`); each
task simulates its frames in memory, tracks them in every mode and scores them
(:mod:`.tasks`); the client alone writes ``OUT/frames.parquet``, ``OUT/runs.parquet``
(:mod:`.tables`), ``OUT/campaign.md`` and ``OUT/campaign.html`` (:mod:`.report`).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..spec import atomic_write
from .engine import EngineInfo, TaskOutcome, open_client, run_tasks
from .spec import (MODES, PRESET_NAMES, CampaignError, CampaignSpec, RunSpec, campaign_from_dict,
                   load_campaign, preset_campaign)

__all__ = [
    "MODES", "PRESET_NAMES", "CampaignError", "CampaignResult", "CampaignSpec", "RunSpec",
    "campaign_from_dict", "load_campaign", "preset_campaign", "run_campaign",
]


@dataclass
class CampaignResult:
    """A finished campaign.

    Attributes:
        spec: what ran.
        frames: the frame table (pyarrow), also in ``OUT/frames.parquet``.
        runs: the run table (pyarrow), also in ``OUT/runs.parquet``.
        engine: scheduler, workers, wall time.
        outcomes: per run, the task result or its error.
        markdown: the text of ``OUT/campaign.md``.
        out_dir: OUT.
    """

    spec: CampaignSpec
    frames: Any
    runs: Any
    engine: EngineInfo
    outcomes: list[TaskOutcome]
    markdown: str
    out_dir: Path

    @property
    def n_failed(self) -> int:
        """Runs whose task failed."""
        return sum(o.result is None for o in self.outcomes)


def run_campaign(spec: CampaignSpec, out_dir: str | Path, *, scheduler: str | None = None,
                 workers: int = 2, progress: bool = True, retries: int = 2,
                 fault: dict | None = None) -> CampaignResult:
    """Run a campaign and write its tables and summary into ``out_dir``.

    Args:
        spec: the campaign (:func:`load_campaign`, :func:`preset_campaign`).
        out_dir: output directory (created).
        scheduler: address of an existing dask scheduler (``tcp://HOST:PORT``); None starts a
            LocalCluster of ``workers`` processes, one thread each.
        workers: LocalCluster size.
        progress: progress bar on stderr (counting frames).
        retries: re-runs of a task that raised.
        fault: test hook passed to every task (see :func:`.tasks.run_task`).

    Raises:
        CampaignError: the scheduler cannot be reached (before any work is submitted).
    """
    from ..simulate.engine import build_camera
    from .report import Summary
    from .tables import frames_table, runs_table, write_parquet
    from .tasks import unpack_sequence

    out = Path(out_dir)
    with open_client(scheduler, workers) as (client, info):
        outcomes = run_tasks(spec, client, info, progress=progress, retries=retries, fault=fault)
    out.mkdir(parents=True, exist_ok=True)
    for o in outcomes:
        data = o.result.pop("sequence_tar", None) if o.result else None
        if data is not None:
            unpack_sequence(data, out / "sequences" / _dir_name(o.run.run_id))
    frames = frames_table(spec, outcomes)
    runs = runs_table(spec, outcomes)
    write_parquet(frames, out / "frames.parquet")
    write_parquet(runs, out / "runs.parquet")
    camera = build_camera(spec.runs[0].scenario.camera)
    summary = Summary(spec, frames, runs, info, camera)
    md = summary.markdown()
    with atomic_write(out / "campaign.md") as fh:
        fh.write(md)
    with atomic_write(out / "campaign.html") as fh:
        fh.write(summary.html())
    with atomic_write(out / "campaign.json") as fh:
        json.dump({"name": spec.name, "modes": list(spec.modes), "renderer": spec.renderer,
                   "n_runs": len(spec.runs), "n_frames": spec.n_frames,
                   "n_failed": sum(o.result is None for o in outcomes),
                   "scheduler": info.scheduler, "external": info.external,
                   "n_workers": info.n_workers, "wall_time_s": info.wall_time_s}, fh, indent=2)
        fh.write("\n")
    return CampaignResult(spec=spec, frames=frames, runs=runs, engine=info, outcomes=outcomes,
                          markdown=md, out_dir=out)


def _dir_name(run_id: str) -> str:
    """``run_id`` as one directory name (path separators and other odd characters as ``_``)."""
    return re.sub(r"[^A-Za-z0-9._#+-]", "_", run_id)
