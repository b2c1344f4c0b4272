"""`evaluate(...)`: a Meta-World or native benchmark split against the server, under the paper's
protocol or Meta-World v3's, parallel over local processes (default) or a Ray cluster.

Each (task, variant) is one trial in its own session seeded with
`session_seed(benchmark seed, task, variant, seed)`, on the variant built from the model's
benchmark seed, exactly as `sdvt-train eval` does, so both give the same episodes.
- paper: n_roll rollouts of H steps, no early termination; per task, averaged over variants:
  SF (final-rollout success, the paper's number), S (mean rollout success), R (mean rollout
  return), RF (final-rollout return).
- metaworld-v3 (`metaworld.evaluation.metalearning_evaluation`): A adaptation episodes of H
  steps, then E evaluation episodes that end on success, the belief kept across all of them;
  the success rate is counted per environment instance (task, variant), then averaged.
"""

from __future__ import annotations

import atexit
import importlib.metadata
import json
import multiprocessing
import os
import pickle
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .client import Client, ModelInfo
from .envs import NATIVE, MetaWorldTask, NativeTask, benchmark, benchmark_name, make_env
from .rollout import play
from .seeds import session_seed

PAPER = "paper"
# `evaluate("gymnasium", tasks=[env ids])`: Gymnasium envs, each variant a seed.
GYMNASIUM = "gymnasium"
METAWORLD_V3 = "metaworld-v3"
PROTOCOL_TEXT = {
    PAPER: "paper (section 5.1 of the SDVT paper: all variants, n_roll x H steps, no early termination, final-rollout success)",
    METAWORLD_V3: "metaworld-v3 (metalearning_evaluation: held-out goals, adaptation episodes, then evaluation "
    "episodes that end on success; tallied per environment instance)",
}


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


def _mean(values: Iterable[float]) -> float:
    values = list(values)
    return float(sum(values) / len(values)) if values else 0.0


def episode_scores(protocol: str, e: dict[str, Any]) -> dict[str, float]:
    """One episode's (trial's) value of each score; a task's score is their mean."""
    if protocol == PAPER:
        return {
            "final_success": float(e["rollout_success"][-1]),
            "mean_success": _mean(map(float, e["rollout_success"])),
            "mean_return": _mean(e["rollout_returns"]),
            "final_return": e["rollout_returns"][-1],
        }
    return {
        "success_rate": e["success_rate"],
        "evaluation_return": _mean(e["evaluation_returns"]),
        "adaptation_return": _mean(e["adaptation_returns"]),
    }


# Scores whose per-episode values are 0 or 1: their interval is Wilson's for a proportion.
BINARY_SCORES = {"final_success"}


def mean_scores(values: Sequence[dict[str, float]]) -> dict[str, float]:
    """A task's scores: the means of its episodes' `episode_scores`."""
    return {name: _mean(v[name] for v in values) for name in (values[0] if values else {})}


def task_scores(protocol: str, episodes: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Per-task scores from its episodes (one per variant), as the trainer computes them."""
    return mean_scores([episode_scores(protocol, e) for e in episodes])


def interval95(name: str, values: Sequence[float]) -> tuple[float, float] | None:
    """The 95% confidence interval of a task's score from its per-episode values: Wilson's for
    a success that is 0 or 1 per episode, Student's t for the others (None below 2 episodes)."""
    from scipy import stats

    n = len(values)
    if name in BINARY_SCORES and n >= 1:
        ci = stats.binomtest(round(sum(values)), n).proportion_ci(0.95, method="wilson")
        return float(ci.low), float(ci.high)
    if n < 2:
        return None
    mean, sem = float(np.mean(values)), float(stats.sem(values))
    if sem == 0.0:
        return mean, mean
    low, high = stats.t.interval(0.95, n - 1, loc=mean, scale=sem)
    return float(low), float(high)


@dataclass
class TaskRow:
    """One task: its scores (means over `count` episodes, one per variant), their 95%
    intervals (see `interval95`), the mean terminal omega and the episodes themselves."""

    task: str
    split: str
    scores: dict[str, float]
    composition: list[float]
    episodes: list[dict[str, Any]]
    count: int = 0
    ci95: dict[str, tuple[float, float] | None] = field(default_factory=dict)


@dataclass
class EvalTable:
    """A table like the paper's Table 6 with its provenance: protocol, Meta-World version, the
    model's frame budget, the benchmark seed that fixed the variants."""

    protocol: str
    protocol_description: str
    benchmark: str
    benchmark_seed: int
    model: str
    checkpoint_sha256: str
    preset: str
    frames: int
    versions: dict[str, str]
    deterministic: bool
    seed: int
    max_episode_steps: int
    episodes_per_trial: dict[str, int]
    variants: list[int]
    tasks: list[TaskRow]
    split_means: dict[str, dict[str, float]] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def score_names(self) -> list[str]:
        return list(self.tasks[0].scores) if self.tasks else []

    def task(self, name: str) -> TaskRow:
        return next(t for t in self.tasks if t.task == name)

    def markdown(self) -> str:
        label = {
            "final_success": "SF",
            "mean_success": "S",
            "mean_return": "R",
            "final_return": "RF",
            "success_rate": "success",
            "evaluation_return": "eval return",
            "adaptation_return": "adapt return",
        }
        mw = self.versions.get("metaworld", "?")
        count = f"{len(self.variants)} variant{'s' if len(self.variants) != 1 else ''} per task"
        if self.benchmark == GYMNASIUM:
            where = f"Benchmark: Gymnasium {self.versions.get('gymnasium', '?')} envs, {count} (a variant is a seed)"
        elif self.benchmark == NATIVE:
            where = (
                f"Benchmark: native world {self.versions.get('native_world', 'v1')} (seed {self.benchmark_seed}, split "
                f"{self.versions.get('native_split', '?')}), {count}"
            )
        else:
            where = (
                f"Benchmark: Meta-World {mw} {self.benchmark} (seed {self.benchmark_seed}, reward "
                f"{self.versions.get('metaworld_reward_version', '?')}, MuJoCo {self.versions.get('mujoco', '?')}), "
                f"{count}"
            )
        lines = [
            f"Protocol: {self.protocol_description}",
            where,
            (
                f"Model: {self.model} ({self.preset}, {self.frames:,} frames, checkpoint {self.checkpoint_sha256[:12]}), "
                f"{'deterministic' if self.deterministic else 'stochastic'} actions, seed {self.seed}, "
                f"H = {self.max_episode_steps}, episodes per trial: "
                + ", ".join(f"{count} {kind}" for kind, count in self.episodes_per_trial.items())
            ),
            "",
            "| task | split | n | " + " | ".join(label[s] for s in self.score_names) + " |",
            "|---|---|---:|" + "---:|" * len(self.score_names),
        ]
        for row in self.tasks:
            lines.append(
                f"| {row.task} | {row.split} | {row.count} | "
                + " | ".join(_fmt(row.scores[s]) for s in self.score_names)
                + " |"
            )
        for split, means in self.split_means.items():
            n = sum(r.count for r in self.tasks if r.split == split)
            lines.append(
                f"| **{split} mean** | {split} | {n} | " + " | ".join(_fmt(means[s]) for s in self.score_names) + " |"
            )
        first = self.score_names[0] if self.score_names else None
        if first is not None:
            lines.append("")
            lines.append(f"95% intervals of {label[first]} per task (eval.csv has every score's):")
            lines.extend(f"- {row.task}: {_interval(row.ci95.get(first))}" for row in self.tasks)
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def rows(self) -> list[dict[str, Any]]:
        """One flat record per task: task, split, n, then each score with its 95% bounds."""
        out = []
        for row in self.tasks:
            record: dict[str, Any] = {"task": row.task, "split": row.split, "n": row.count}
            for name in self.score_names:
                ci = row.ci95.get(name)
                record[name] = row.scores[name]
                record[f"{name}_ci95_low"] = None if ci is None else ci[0]
                record[f"{name}_ci95_high"] = None if ci is None else ci[1]
            out.append(record)
        return out

    def to_csv(self, path: str | Path) -> Path:
        """`rows()` as CSV (empty cells where an interval is undefined)."""
        import csv

        path = Path(path)
        records = self.rows()
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(records[0]) if records else ["task", "split", "n"])
            writer.writeheader()
            writer.writerows(records)
        return path

    def to_pandas(self) -> Any:
        """`rows()` as a pandas DataFrame (`pip install sdvt-client[pandas]`)."""
        try:
            import pandas as pd
        except ImportError as error:
            raise ImportError("to_pandas needs pandas: `pip install sdvt-client[pandas]`") from error
        return pd.DataFrame(self.rows())

    def save(self, out: str | Path) -> dict[str, Path]:
        """Write eval.json, eval.md and composition.png into `out`; returns the paths."""
        from .plots import composition_heatmap

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = {
            "json": out / "eval.json",
            "csv": out / "eval.csv",
            "markdown": out / "eval.md",
            "heatmap": out / "composition.png",
        }
        paths["json"].write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        self.to_csv(paths["csv"])
        paths["markdown"].write_text(self.markdown())
        title = f"{self.model}: terminal omega per task ({self.protocol}, mean over variants)"
        composition_heatmap([t.task for t in self.tasks], [t.composition for t in self.tasks], title, paths["heatmap"])
        return paths


def _fmt(value: float) -> str:
    return f"{value:.2f}" if abs(value) < 1e4 else f"{value:.3g}"


def _interval(ci: tuple[float, float] | None) -> str:
    return "undefined (one episode)" if ci is None else f"[{_fmt(ci[0])}, {_fmt(ci[1])}]"


def _installed(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def version_warnings(model: ModelInfo) -> list[str]:
    """Loud warnings for every Meta-World/MuJoCo version that differs from the model's."""
    out = []
    for key in ["metaworld", "mujoco"]:
        recorded, installed = model.versions.get(key), _installed(key)
        if recorded and recorded != installed:
            out.append(
                f"WARNING: {key} differs: the model was trained with {recorded} and this evaluation uses "
                f"{installed}; results are not comparable bit for bit"
            )
    return out


def split_tasks(model: ModelInfo, bench: str, split: str) -> list[tuple[str, str]]:
    """(task, split) pairs of the benchmark: the model's recorded lists for its own benchmark."""
    if bench == NATIVE and model.benchmark != NATIVE:
        raise ValueError(f"model `{model.id}` was trained on {model.benchmark}, not the native benchmark")
    if bench == NATIVE or (benchmark_name(model) == bench and (model.train_tasks or model.test_tasks)):
        train, test = model.train_tasks, model.test_tasks
    else:
        built = benchmark(bench, model.benchmark_seed)
        train, test = list(built.train_classes), list(built.test_classes)
    chosen = {"train": [("train", train)], "test": [("test", test)], "all": [("train", train), ("test", test)]}
    if split not in chosen:
        raise ValueError(f"split must be train, test or all, not `{split}`")
    return [(t, s) for s, names in chosen[split] for t in names]


def gymnasium_tasks(
    tasks: Sequence[str | Callable[[], Any] | tuple[str, Callable[[], Any]]], *, pickled: bool
) -> dict[str, Callable[[], Any] | None]:
    """Row name -> factory (None for an env id) of `evaluate("gymnasium", tasks=...)`; with
    `pickled`, each factory must survive pickling for the spawned worker processes."""
    out: dict[str, Callable[[], Any] | None] = {}
    for task in tasks:
        if isinstance(task, str):
            name, factory = task, None
        elif isinstance(task, tuple) and len(task) == 2 and isinstance(task[0], str) and callable(task[1]):
            name, factory = task
        elif callable(task) and getattr(task, "__name__", "<lambda>") != "<lambda>":
            name, factory = task.__name__, task
        else:
            raise TypeError(
                f"{task!r}: Gymnasium tasks are env ids, zero-argument env factories with a name (a def), "
                "or (name, factory) pairs"
            )
        if name in out:
            raise ValueError(f"two Gymnasium tasks are named {name!r}: name them apart with (name, factory) pairs")
        if factory is not None and pickled:
            try:
                pickle.dumps(factory)
            except (pickle.PicklingError, AttributeError, TypeError) as error:
                raise TypeError(
                    f"the env factory of {name!r} cannot be sent to the spawned worker processes ({error}): "
                    "define it at a module's top level (or use functools.partial of such a function)"
                ) from None
        out[name] = factory
    return out


def evaluate(
    benchmark: str | None = "ML10",
    split: str = "test",
    variants: Iterable[int] = range(50),
    protocol: str = PAPER,
    deterministic: bool = False,
    seed: int = 0,
    workers: int | None = None,
    ray_address: str | None = None,
    *,
    server: str | None = None,
    model: str | None = None,
    tasks: Sequence[str | Callable[[], Any] | tuple[str, Callable[[], Any]]] | None = None,
    n_roll: int | None = None,
    adaptation_episodes: int = 10,
    evaluation_episodes: int = 3,
    progress: bool | Callable[[dict[str, Any]], None] = True,
    mcap_dir: str | Path | None = None,
    render_every: int | None = None,
) -> EvalTable:
    """Evaluate the served model on `split` ("train", "test", "all") of `benchmark` (None: the
    model's own), over `variants`, `tasks` (default: all of the split).

    Trials run in `workers` local processes (default: one per CPU, at most one per trial), or
    as Ray tasks when `ray_address` is given ("local" starts a local Ray; the package must be
    importable on the cluster's workers and `server` reachable from them).

    With benchmark "native" (the default None picks it for a model trained there), the split is
    the model's own list of native tasks, each built from its benchmark record as `sdvt-train
    eval` builds it, so both give the same episodes.

    With benchmark "gymnasium", `tasks` are Gymnasium env ids, zero-argument factories of an env
    (a table row is named by the factory's `__name__`), or `(name, factory)` pairs; each variant
    is a seed: trial (name, v) plays `rollout(factory or name, seed=session_seed(benchmark seed,
    name, v, seed))`. The trials run in spawned processes, so a factory must be picklable: a
    function at a module's top level or a `functools.partial` of one, not a lambda or a local
    function (refused at once; Ray pickles those too).

    `progress` is a tqdm bar (True), nothing (False), or a callback receiving an event dict per
    stage of each trial: `{"event": "started" | "built" | "finished", "task", "variant"}`
    ("built" once its env is built, with `build_s`; "finished" with its `episode`). Started and
    built come from the local worker processes (not from Ray tasks), so the bar moves while the
    envs are built. With `mcap_dir`, every trial is logged to
    `<mcap_dir>/<task>-v<variant>-seed<seed>.mcap` (a folder every worker can reach), with a
    camera frame every `render_every` steps as in `rollout` (Gymnasium factories of envs made
    with `render_mode="rgb_array"`). In a
    script, call it under `if __name__ == "__main__":` (the worker processes are spawned)."""
    _refuse_in_a_spawned_import()
    if protocol not in PROTOCOL_TEXT:
        raise ValueError(f"protocol must be `{PAPER}` or `{METAWORLD_V3}`, not `{protocol}`")
    if render_every is not None and mcap_dir is None:
        raise ValueError("render_every logs camera frames to the trials' MCAP files: pass mcap_dir")
    started = time.perf_counter()
    with Client(server) as client:
        info = client.model(model)
        address = client.address
    bench = benchmark or benchmark_name(info) or (NATIVE if info.benchmark == NATIVE else None)
    if bench is None:
        raise ValueError(f"model `{info.id}` was trained on {info.benchmark}, not Meta-World: pass benchmark=")
    factories: dict[str, Callable[[], Any] | None] = {}
    if bench == GYMNASIUM:
        if not tasks or protocol != PAPER:
            raise ValueError(
                "evaluate('gymnasium', ...) takes the env ids or factories as tasks= and the paper protocol"
            )
        factories = gymnasium_tasks(tasks, pickled=ray_address is None)
        pairs = [(t, GYMNASIUM) for t in factories]
        tasks = None
    else:
        for warning in version_warnings(info):
            print(warning, flush=True)
        pairs = split_tasks(info, bench, split)
    if tasks is not None:
        known = {t for t, _ in pairs}
        unknown = [t for t in tasks if t not in known]
        if unknown:
            raise ValueError(f"tasks {unknown} are not in the {split} split of {bench} ({sorted(known)})")
        pairs = [(t, s) for t, s in pairs if t in set(tasks)]
    variant_list = sorted({int(v) for v in variants})
    most = None if bench == GYMNASIUM else 50  # a Gymnasium variant is a seed
    if not variant_list or variant_list[0] < 0 or (most is not None and variant_list[-1] >= most):
        raise ValueError("variants must be a non-empty set of indices in 0..49 (any seeds >= 0 for Gymnasium)")
    rollouts = n_roll or info.max_rollouts_per_task
    run_id = uuid.uuid4().hex
    jobs = [
        Job(
            server=address,
            model=info.id,
            benchmark=bench,
            task=t,
            split=s,
            variant=v,
            seed=seed,
            deterministic=deterministic,
            protocol=protocol,
            horizon=info.max_episode_steps,
            n_roll=rollouts,
            adaptation_episodes=adaptation_episodes,
            evaluation_episodes=evaluation_episodes,
            mcap_dir=None if mcap_dir is None else str(Path(mcap_dir).resolve()),
            factory=factories.get(t),
            run_id=run_id,
            render_every=render_every,
        )
        for t, s in pairs
        for v in variant_list
    ]
    episodes = _run(jobs, workers, ray_address, progress)
    rows = []
    for t, s in pairs:
        mine = sorted((e for e in episodes if e["task"] == t), key=lambda e: e["variant"])
        k = len(mine[0]["final_omega"]) if mine else 0
        comp = [_mean(e["final_omega"][j] for e in mine) for j in range(k)]
        values = [episode_scores(protocol, e) for e in mine]
        intervals = {name: interval95(name, [v[name] for v in values]) for name in (values[0] if values else {})}
        rows.append(
            TaskRow(
                task=t,
                split=s,
                scores=mean_scores(values),
                composition=comp,
                episodes=mine,
                count=len(mine),
                ci95=intervals,
            )
        )
    means = {}
    for s in dict.fromkeys(s for _, s in pairs):
        chosen = [r for r in rows if r.split == s]
        means[s] = {name: _mean(r.scores[name] for r in chosen) for name in chosen[0].scores}
    versions = dict(info.versions)
    if bench == GYMNASIUM:
        versions["gymnasium"] = _installed("gymnasium") or "?"
    elif bench != NATIVE:
        versions.setdefault("metaworld", _installed("metaworld") or "?")
        versions["metaworld_installed"] = _installed("metaworld") or "none"
    per_trial = (
        {"rollouts": rollouts}
        if protocol == PAPER
        else {"adaptation": adaptation_episodes, "evaluation": evaluation_episodes}
    )
    return EvalTable(
        protocol=protocol,
        protocol_description=PROTOCOL_TEXT[protocol],
        benchmark=bench,
        benchmark_seed=info.benchmark_seed,
        model=info.id,
        checkpoint_sha256=info.checkpoint_sha256,
        preset=info.preset,
        frames=info.frames,
        versions=versions,
        deterministic=deterministic,
        seed=seed,
        max_episode_steps=info.max_episode_steps,
        episodes_per_trial=per_trial,
        variants=variant_list,
        tasks=rows,
        split_means=means,
        wall_s=time.perf_counter() - started,
    )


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


def _refuse_in_a_spawned_import() -> None:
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


def _run(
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


__all__ = ["GYMNASIUM", "METAWORLD_V3", "PAPER", "EvalTable", "Job", "evaluate", "run_job", "task_scores"]
