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

import importlib.metadata
import pickle
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from .client import Client, ModelInfo
from .envs import NATIVE, benchmark, benchmark_name
from .eval_table import (
    GYMNASIUM,
    METAWORLD_V3,
    PAPER,
    PROTOCOL_TEXT,
    EvalTable,
    TaskRow,
    episode_scores,
    interval95,
    mean_of,
    mean_scores,
    task_scores,
)
from .eval_workers import Job, refuse_in_a_spawned_import, run_job, run_jobs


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
    refuse_in_a_spawned_import()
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
    episodes = run_jobs(jobs, workers, ray_address, progress)
    rows = []
    for t, s in pairs:
        mine = sorted((e for e in episodes if e["task"] == t), key=lambda e: e["variant"])
        k = len(mine[0]["final_omega"]) if mine else 0
        comp = [mean_of(e["final_omega"][j] for e in mine) for j in range(k)]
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
        means[s] = {name: mean_of(r.scores[name] for r in chosen) for name in chosen[0].scores}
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


__all__ = ["GYMNASIUM", "METAWORLD_V3", "PAPER", "EvalTable", "Job", "evaluate", "run_job", "task_scores"]
