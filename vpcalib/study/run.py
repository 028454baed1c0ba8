"""Run a study: every player's stages as Dask tasks, results gathered as they finish.

Per player the stages form a chain: the next stage is submitted when the
previous one has finished (its files are on the shared disk); players run in
parallel, one task per worker process. Later stages get a higher priority,
so players finish one by one instead of all at the end.

Fault tolerance, in three layers:

* a stage that fails on its data (bad photos) returns a ``failed``
  :class:`~vpcalib.study.stages.StageResult` with its message; that player's
  later stages are ``blocked``; the other players go on;
* an unexpected error is retried by Dask (``retries`` of the study file);
* a worker that dies mid-task: the scheduler reruns the task on another worker
  (``distributed.scheduler.allowed-failures``); the stage's outputs are written
  atomically, its stamp last, and a sampler resumes its HDF5 chain, so the
  rerun neither duplicates nor corrupts anything.
"""
from __future__ import annotations

import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from vpcalib.core.io import write_json
from vpcalib.study.spec import Study
from vpcalib.study.stages import StageResult, blocked, record_error, run_stage
from vpcalib.study.summary import build_summary

SUMMARY_NAME = "study_summary.json"
#: Dask event topic on which a worker says that it starts a stage (the progress display's "running").
STARTED_TOPIC = "vpcalib-study-started"


def run_stage_task(study: Study, player, stage: str, out: str, token: str) -> StageResult:
    """:func:`~vpcalib.study.stages.run_stage` as a Dask task: it first tells the client, through
    the scheduler's event log, that it runs now (a submitted task may wait for a free worker)."""
    from distributed import get_worker

    try:
        get_worker().log_event(STARTED_TOPIC, {"token": token, "player": player.name, "stage": stage})
    except ValueError:      # not on a worker (a synchronous client): nobody to tell
        pass
    return run_stage(study, player, stage, out)


@dataclass
class StudyRun:
    """What :func:`run_study` did.

    results : dict            (player, stage) -> StageResult, one per pair
    summary_path : Path       OUT/study_summary.json
    summary : dict            its content
    wall_s : float
    """

    results: dict = field(default_factory=dict)
    summary_path: Path | None = None
    summary: dict = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def n_finished(self) -> int:
        return sum(p["status"] == "finished" for p in self.summary.get("players", []))


def _error_result(out, player, stage: str, exc: BaseException) -> StageResult:
    """A stage whose task raised (retries spent, or its worker died too often): recorded like a
    stage that failed on its data, in the summary and in ``stamps/<stage>.error.json``."""
    msg = (f"{type(exc).__name__}: {exc}".splitlines() or [type(exc).__name__])[0][:500]
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=-3))
    try:
        record_error(out, player, stage, msg, tb)
    except OSError:         # the message stays in the summary
        pass
    return StageResult(player=player.name, stage=stage, status="failed", message=msg)


def run_study(study: Study, out_dir, client, *, on_update: Callable | None = None,
              on_start: Callable | None = None, scheduler: str = "local") -> StudyRun:
    """Run ``study`` into ``out_dir`` on a Dask ``client``; write the study summary.

    Parameters
    ----------
    study : Study                     from :func:`vpcalib.study.spec.load_study`
    out_dir : path                    per player ``out_dir/<name>/``; a shared disk for a cluster
    client : distributed.Client       see :func:`vpcalib.study.cluster.start_client`
    on_update : callable(StageResult), optional   called as each stage ends (progress display)
    on_start : callable(player name, stage), optional
        called when a worker starts a stage, from the client's event thread
    """
    from distributed import as_completed

    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run = StudyRun()
    token = uuid.uuid4().hex[:8]
    pending = {}            # future -> (player, index of stage)

    def submit(player, k):
        stage = study.player_stages(player)[k]
        fut = client.submit(run_stage_task, study, player, stage, str(out), token,
                            key=f"{stage}-{player.name}-{token}", pure=False, retries=study.retries, priority=k)
        pending[fut] = (player, k)
        return fut

    def record(res: StageResult):
        run.results[(res.player, res.stage)] = res
        if on_update is not None:
            on_update(res)

    def started(event):
        msg = event[1]
        if isinstance(msg, dict) and msg.get("token") == token:     # not another study on this scheduler
            on_start(msg["player"], msg["stage"])

    if on_start is not None:
        client.subscribe_topic(STARTED_TOPIC, started)
    try:
        firsts = [submit(p, 0) for p in study.players if study.player_stages(p)]
        queue = as_completed(firsts)
        for fut in queue:
            player, k = pending.pop(fut)
            stages = study.player_stages(player)
            try:
                res = fut.result()
            except Exception as e:      # retries spent, or the task's worker died too often
                res = _error_result(out, player, stages[k], e)
            record(res)
            fut.release()
            if res.status in ("ran", "up-to-date"):
                if k + 1 < len(stages):
                    queue.add(submit(player, k + 1))
            else:
                for later in stages[k + 1:]:
                    record(blocked(player, later, f"{stages[k]} failed"))
    finally:
        if on_start is not None:
            client.unsubscribe_topic(STARTED_TOPIC)
    run.wall_s = time.perf_counter() - t0
    n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {})) if hasattr(client, "scheduler_info") \
        else None
    run.summary = build_summary(study, out, run.results, wall_s=run.wall_s, scheduler=scheduler,
                                n_workers=n_workers)
    run.summary_path = write_json(out / SUMMARY_NAME, run.summary, "study_summary")
    return run


def run_study_serial(study: Study, out_dir, *, on_update: Callable | None = None,
                     on_start: Callable | None = None) -> StudyRun:
    """The same study, every player one after the other in this process (no Dask): the baseline
    of the throughput benchmark, and what "running each player alone" means in the tests."""
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run = StudyRun()
    for player in study.players:
        prev = None
        for stage in study.player_stages(player):
            if prev is not None and prev.status not in ("ran", "up-to-date"):
                res = blocked(player, stage, f"{prev.stage} failed")
            else:
                if on_start is not None:
                    on_start(player.name, stage)
                try:
                    res = run_stage(study, player, stage, out)
                except Exception as e:      # as run_study records a task that raised: the rest goes on
                    res = _error_result(out, player, stage, e)
            run.results[(res.player, res.stage)] = res
            if on_update is not None:
                on_update(res)
            prev = res
    run.wall_s = time.perf_counter() - t0
    run.summary = build_summary(study, out, run.results, wall_s=run.wall_s, scheduler="serial", n_workers=1)
    run.summary_path = write_json(out / SUMMARY_NAME, run.summary, "study_summary")
    return run


__all__ = ["StudyRun", "run_study", "run_study_serial", "run_stage_task", "SUMMARY_NAME", "STARTED_TOPIC"]
