"""Running a campaign on ``dask.distributed``: an existing cluster or a LocalCluster.

One task per run (one sequence, tracked in every mode). Tasks take the whole scenario and return
their per-frame table, so workers need no filesystem in common with the client; only the client
writes OUT. Tasks are submitted longest first, so that a long run does not start last. A task
whose worker dies is rescheduled by dask (up to ``distributed.scheduler.allowed-failures`` lost
workers) and one that raises is retried ``retries`` times; a task that still fails is recorded
with its error and the campaign goes on.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from .spec import CampaignError, CampaignSpec, RunSpec
from .tasks import format_exception, run_task

CONNECT_TIMEOUT_S = 10.0


@dataclass
class TaskOutcome:
    """What came back for one run.

    Attributes:
        run: the run.
        result: the task's return value (see :func:`~farnav.campaign.tasks.run_task`), or None.
        error: the error of a failed task, one line, or "".
    """

    run: RunSpec
    result: dict | None = None
    error: str = ""


@dataclass
class EngineInfo:
    """How the campaign ran.

    Attributes:
        scheduler: the scheduler address.
        external: an existing cluster (``--scheduler``) rather than a LocalCluster.
        n_workers: workers at the start.
        wall_time_s: submitting to the last result, s.
    """

    scheduler: str = ""
    external: bool = False
    n_workers: int = 0
    wall_time_s: float = 0.0
    worker_pids: set = field(default_factory=set)


@contextlib.contextmanager
def open_client(scheduler: str | None, workers: int) -> Iterator[tuple[Any, EngineInfo]]:
    """A dask client: connected to ``scheduler`` (starting nothing), or to a new LocalCluster of
    ``workers`` processes with one thread each.

    Raises:
        CampaignError: the scheduler cannot be reached (field ``--scheduler``), or ``workers`` < 1.
    """
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot reach the dask scheduler {scheduler}: {exc}",
                                field="--scheduler") from None
        try:
            info = EngineInfo(scheduler=scheduler, external=True,
                              n_workers=len(client.scheduler_info().get("workers", {})))
            yield client, info
        finally:
            client.close()
        return
    if workers < 1:
        raise CampaignError("need at least one worker", field="--workers")
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        yield client, EngineInfo(scheduler=cluster.scheduler_address, external=False,
                                 n_workers=workers)


def run_tasks(spec: CampaignSpec, client: Any, info: EngineInfo, progress: bool = True,
              retries: int = 2, fault: dict | None = None) -> list[TaskOutcome]:
    """Submit every run of ``spec`` to ``client`` and collect the outcomes, in run order.

    The progress bar (stderr) counts frames: tasks report every few hundred frames through dask's
    event log, and each run's remainder is counted when it completes.
    """
    import threading
    import uuid

    from dask.distributed import as_completed
    from tqdm import tqdm

    order = sorted(range(len(spec.runs)), key=lambda i: -spec.runs[i].n_frames)
    bar = tqdm(total=spec.n_frames, desc=f"campaign {spec.name}", unit="frame",
               disable=not progress)
    counted: dict[str, int] = {}
    lock = threading.Lock()
    topic = f"farnav-campaign-progress-{uuid.uuid4().hex}"

    def on_progress(event: Any) -> None:
        msg = event[1] if isinstance(event, tuple) else event
        with lock:
            rid = msg["run_id"]
            cap = next(r.n_frames for r in spec.runs if r.run_id == rid)
            n = min(msg["frames"], cap - counted.get(rid, 0))
            if n > 0:
                counted[rid] = counted.get(rid, 0) + n
                bar.update(n)

    if progress:
        client.subscribe_topic(topic, on_progress)
    futures = {}
    t0 = time.perf_counter()
    for i in order:
        run = spec.runs[i]
        fut = client.submit(run_task, run, spec.modes, spec.renderer, fault,
                            topic if progress else None, spec.navigation,
                            save_sequence=spec.save_sequences, pure=False,
                            retries=retries,
                            key=f"farnav-campaign-{run.run_id}-{uuid.uuid4().hex[:8]}")
        futures[fut] = i
    outcomes = [TaskOutcome(run=r) for r in spec.runs]
    try:
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                res = fut.result()
                outcomes[i].result = res
                info.worker_pids.add(res.get("worker_pid"))
            except Exception as exc:  # any task error is reported, the rest completes
                outcomes[i].error = format_exception(exc)
            run = spec.runs[i]
            with lock:
                rest = run.n_frames - counted.get(run.run_id, 0)
                counted[run.run_id] = run.n_frames
                bar.update(max(rest, 0))
    finally:
        if progress:
            client.unsubscribe_topic(topic)
        bar.close()
    info.wall_time_s = time.perf_counter() - t0
    return outcomes
