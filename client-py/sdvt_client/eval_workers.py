"""Where `evaluate(...)`'s trials run: `Job` (one trial, picklable) and `run_job` (played in a
worker process or a Ray task), the kept pools of spawned worker processes, their progress
events, and the Ray path."""

from __future__ import annotations

import atexit
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .client import Client
from .envs import NATIVE, MetaWorldTask, NativeTask, make_env
from .eval_table import GYMNASIUM, PAPER
from .rollout import play
from .seeds import session_seed


@dataclass(frozen=True)
class Job:
    """One trial: everything a worker process needs (picklable)."""

    server: str
    model: str
    benchmark: str
    task: str
    split: str
    variant: int
    seed: int
    deterministic: bool
    protocol: str
    horizon: int
    n_roll: int
    adaptation_episodes: int
    evaluation_episodes: int
    mcap_dir: str | None = None
    render_every: int | None = None
    # A Gymnasium env factory named `task` (None: `task` is an env id or a Meta-World task).
    factory: Callable[[], Any] | None = None
    # Which evaluation the job belongs to, so that progress events of an earlier one on the
    # same (kept) pool are not counted.
    run_id: str = ""


_CLIENTS: dict[str, Client] = {}
# Set in pool workers (`_init_worker`): where they report the stages of their jobs.
_EVENTS: Any = None


def _init_worker(events: Any) -> None:
    global _EVENTS
    _EVENTS = events


def _report(job: Job, event: str, **extra: Any) -> None:
    """Tell the evaluating process that `job` reached `event` (SimpleQueue.put writes to the
    pipe at once, so the event is there before the job's result)."""
    if _EVENTS is not None:
        _EVENTS.put({"run_id": job.run_id, "event": event, "task": job.task, "variant": job.variant, **extra})


def run_job(job: Job) -> dict[str, Any]:
    """Play one trial in this process (a pool worker or a Ray task) and return its episode."""
    _report(job, "started")
    begun = time.perf_counter()
    client = _CLIENTS.get(job.server)
    if client is None:
        for stale in _CLIENTS.values():
            stale.close()
        _CLIENTS.clear()
        client = _CLIENTS[job.server] = Client(job.server)
    info = client.model(job.model)
    seed = session_seed(info.benchmark_seed, job.task, job.variant, job.seed)
    if job.benchmark == GYMNASIUM:
        env, _ = make_env(job.factory or job.task, info, None)
        env.seed_first_reset(seed)
    elif job.benchmark == NATIVE:
        env = NativeTask(info, job.task, job.variant)
    else:
        render_mode = "rgb_array" if job.render_every else None
        env = MetaWorldTask(info, job.task, job.variant, benchmark_name=job.benchmark, render_mode=render_mode)
    _report(job, "built", build_s=time.perf_counter() - begun)
    if job.protocol == PAPER:
        schedule = [False] * job.n_roll
    else:
        schedule = [False] * job.adaptation_episodes + [True] * job.evaluation_episodes
    mcap_path = None if job.mcap_dir is None else Path(job.mcap_dir) / f"{job.task}-v{job.variant}-seed{job.seed}.mcap"
    trial = play(
        client, info, env, job.horizon, schedule,
        task=job.task, variant=job.variant, seed=seed, deterministic=job.deterministic, mcap_path=mcap_path,
        render_every=job.render_every,
    )  # fmt: skip
    omega = [] if trial.final_omega is None else trial.final_omega.tolist()
    episode: dict[str, Any] = {"task": job.task, "split": job.split, "variant": job.variant, "final_omega": omega}
    if job.protocol == PAPER:
        episode["rollout_returns"] = trial.rollout_returns
        episode["rollout_success"] = trial.rollout_success
    else:
        a = job.adaptation_episodes
        episode["adaptation_returns"] = trial.rollout_returns[:a]
        episode["adaptation_success"] = trial.rollout_success[:a]
        episode["evaluation_returns"] = trial.rollout_returns[a:]
        episode["evaluation_success"] = trial.rollout_success[a:]
        episode["evaluation_lengths"] = trial.rollout_lengths[a:]
        episode["success_rate"] = sum(trial.rollout_success[a:]) / job.evaluation_episodes
    episode["mcap_path"] = None if mcap_path is None else str(mcap_path)
    episode["steps"] = trial.steps
    episode["wall_s"] = trial.wall_s
    return episode


@dataclass
class Pool:
    """Worker processes kept for later evaluations, and the queue they report progress on."""

    executor: ProcessPoolExecutor
    events: Any


_POOLS: dict[int, Pool] = {}

SPAWN_HINT = (
    "evaluate() runs its trials in processes started with the spawn method, which import the "
    "calling script again: in a script, call it under `if __name__ == '__main__':` (or pass "
    "ray_address=...)"
)


def refuse_in_a_spawned_import() -> None:
    """A worker re-importing a script whose top level calls evaluate() would start a pool of
    its own; it stops at once instead, and the caller gets SPAWN_HINT."""
    if multiprocessing.parent_process() is not None and sys.modules["__main__"].__name__ == "__mp_main__":
        raise RuntimeError(SPAWN_HINT)


def _process_pool(size: int) -> Pool:
    """A pool of `size` worker processes kept for later evaluations, so that each builds the
    Meta-World benchmark (tens of seconds for ML45) and its envs once; replaced if broken."""
    pool = _POOLS.get(size)
    if pool is None or getattr(pool.executor, "_broken", False):
        # spawn: gRPC channels and MuJoCo do not survive fork.
        context = multiprocessing.get_context("spawn")
        events = context.SimpleQueue()
        executor = ProcessPoolExecutor(
            max_workers=size, mp_context=context, initializer=_init_worker, initargs=(events,)
        )
        pool = _POOLS[size] = Pool(executor, events)
    return pool


@atexit.register
def _shutdown_pools() -> None:
    for pool in _POOLS.values():
        pool.executor.shutdown(wait=False, cancel_futures=True)
    _POOLS.clear()


# How often the evaluating process looks at its workers' progress events while trials run.
EVENT_POLL_S = 0.2


class Progress:
    """The tqdm bar (trials finished, with how many are building their env or playing) or the
    caller's callback, fed every stage event of the evaluation's trials."""

    def __init__(self, progress: bool | Callable[[dict[str, Any]], None], total: int):
        self.callback = progress if callable(progress) else None
        self.bar = None
        if progress is True:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="trials", unit="trial")
        self.building, self.playing = 0, 0

    def __call__(self, event: dict[str, Any]) -> None:
        kind = event["event"]
        if kind == "started":
            self.building += 1
        elif kind == "built":
            self.building, self.playing = self.building - 1, self.playing + 1
        elif self.playing:  # a Ray task's finish comes without its start
            self.playing -= 1
        if self.bar is not None:
            if kind == "finished":
                self.bar.update(1)
            self.bar.set_postfix_str(
                f"envs: {self.building} building, {self.playing} playing; last {event['event']}: "
                f"{event['task']} v{event['variant']}"
            )
        elif self.callback is not None:
            self.callback(event)

    def finished(self, episode: dict[str, Any]) -> None:
        self({"event": "finished", "task": episode["task"], "variant": episode["variant"], "episode": episode})

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_jobs(
    jobs: list[Job], workers: int | None, ray_address: str | None, progress: bool | Callable[[dict[str, Any]], None]
) -> list[dict[str, Any]]:
    shown = Progress(progress, len(jobs))
    try:
        if ray_address is not None:
            return _run_ray(jobs, ray_address, workers, shown.finished)
        pool = _process_pool(max(1, min(workers or os.cpu_count() or 1, len(jobs))))
        run_id = jobs[0].run_id if jobs else ""

        def drain_events() -> None:
            while not pool.events.empty():
                event = pool.events.get()
                if event.pop("run_id") == run_id:
                    shown(event)

        results = []
        try:
            pending = {pool.executor.submit(run_job, job) for job in jobs}
            while pending:
                finished, pending = wait(pending, timeout=EVENT_POLL_S, return_when=FIRST_COMPLETED)
                # A worker's events are in the queue before its result: the stages come in order.
                drain_events()
                for future in finished:
                    results.append(future.result())
                    shown.finished(results[-1])
        except BrokenProcessPool as error:
            raise RuntimeError(f"the evaluation's worker processes died ({error}); {SPAWN_HINT}") from error
        return results
    finally:
        shown.close()


def _run_ray(
    jobs: list[Job], address: str, workers: int | None, done: Callable[[dict[str, Any]], None]
) -> list[dict[str, Any]]:
    try:
        import ray
    except ImportError as error:
        raise ImportError("ray_address needs Ray: `pip install sdvt-client[ray]`") from error
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_job)
        pending = [remote.remote(job) for job in jobs]
        results = []
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            results.append(ray.get(ready[0]))
            done(results[-1])
        return results
    finally:
        if started_here:
            ray.shutdown()
