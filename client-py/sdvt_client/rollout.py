"""`sdvt_client.rollout(task)`: one meta-episode of a Meta-World v3 task (or any Gymnasium env)
against the server, with an optional MCAP log."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .client import Client, ModelInfo
from .envs import EnvLike, GymnasiumEnv, make_env
from .mcap_log import McapRecorder, step_ns_of
from .seeds import session_seed
from .trial import TrialResult, run_trial


@dataclass
class Timings:
    wall_s: float
    env_s: float
    server_s: float
    steps: int
    step_latency_p50_ms: float
    step_latency_p99_ms: float


@dataclass
class RolloutResult:
    """One meta-episode: per-rollout success, return and length (env steps), the final
    (last-rollout) success, the per-step composition omega (one row per step sent: first step
    to final) and timings. `to_dict()` is its JSON-serialisable form."""

    task: str
    variant: int | None
    split: str | None
    seed: int
    deterministic: bool
    model: str
    checkpoint_sha256: str
    rollout_returns: list[float]
    rollout_success: list[bool]
    rollout_lengths: list[int]
    final_success: bool
    omega: np.ndarray
    final_omega: np.ndarray
    timings: Timings
    mcap_path: Path | None

    @property
    def mean_success(self) -> float:
        return float(np.mean(self.rollout_success)) if self.rollout_success else 0.0

    def top_subtasks(self, n: int = 3) -> list[tuple[int, float]]:
        order = np.argsort(-self.final_omega)[:n]
        return [(int(i), float(self.final_omega[i])) for i in order]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only (arrays as nested lists, the path as a string)."""
        out = dataclasses.asdict(self)
        out["omega"] = self.omega.tolist()
        out["final_omega"] = self.final_omega.tolist()
        out["mcap_path"] = None if self.mcap_path is None else str(self.mcap_path)
        out["mean_success"] = self.mean_success
        return out


def timings_of(trial: TrialResult) -> Timings:
    lat = np.asarray(trial.latencies_s) * 1e3 if trial.latencies_s else np.zeros(1)
    return Timings(
        wall_s=trial.wall_s,
        env_s=trial.env_s,
        server_s=trial.server_s,
        steps=trial.steps,
        step_latency_p50_ms=float(np.percentile(lat, 50)),
        step_latency_p99_ms=float(np.percentile(lat, 99)),
    )


def rollout_result(
    trial: TrialResult,
    info: ModelInfo,
    task: str,
    variant: int | None,
    seed: int,
    deterministic: bool,
    mcap_path: Path | None = None,
) -> RolloutResult:
    return RolloutResult(
        task=task,
        variant=variant,
        split=info.split_of(task),
        seed=seed,
        deterministic=deterministic,
        model=info.id,
        checkpoint_sha256=info.checkpoint_sha256,
        rollout_returns=trial.rollout_returns,
        rollout_success=trial.rollout_success,
        rollout_lengths=trial.rollout_lengths,
        final_success=bool(trial.rollout_success[-1]),
        omega=np.stack(trial.omega),
        final_omega=trial.final_omega if trial.final_omega is not None else np.zeros(0, np.float32),
        timings=timings_of(trial),
        mcap_path=mcap_path,
    )


def mcap_metadata(
    model: ModelInfo, task: str, variant: int | None, seed: int, deterministic: bool, *, env: Any, **extra: Any
):
    # A Gymnasium env is named as what it is, not as the benchmark the model was trained on.
    benchmark = f"gymnasium:{task}" if isinstance(env, GymnasiumEnv) else model.benchmark
    return {
        "model_id": model.id,
        "checkpoint_sha256": model.checkpoint_sha256,
        "preset": model.preset,
        "benchmark": benchmark,
        "model_benchmark": model.benchmark,
        "benchmark_seed": model.benchmark_seed,
        "task": task,
        "variant": "" if variant is None else variant,
        "seed": seed,
        "deterministic": deterministic,
        "max_episode_steps": model.max_episode_steps,
        "client": f"sdvt_client {__version__}",
        **extra,
    }


def check_camera(env: Any, task: str, mcap_path: str | Path | None, render_every: int | None) -> None:
    """Camera frames go into the MCAP log, from an env that renders RGB arrays."""
    if render_every is None:
        return
    if render_every < 1:
        raise ValueError(f"render_every must be at least 1, got {render_every}")
    if mcap_path is None:
        raise ValueError("render_every logs camera frames to the MCAP file: pass mcap_path (or mcap_dir)")
    mode = getattr(env.env, "render_mode", None)
    if mode != "rgb_array":
        raise ValueError(
            f"{task}: render_every needs an env made with render_mode='rgb_array' (its render_mode is {mode!r})"
        )


def open_recorder(
    info: ModelInfo,
    env: EnvLike,
    *,
    task: str,
    variant: int | None,
    seed: int,
    deterministic: bool,
    mcap_path: str | Path | None,
    episodes: int,
    render_every: int | None,
) -> McapRecorder | None:
    """The trial's MCAP log (with a camera frame every `render_every` steps; `check_camera`
    first), or None."""
    if mcap_path is None:
        return None
    metadata = mcap_metadata(info, task, variant, seed, deterministic, env=env, episodes=episodes)
    camera = env.env.render if render_every else None
    return McapRecorder(mcap_path, metadata, step_ns=step_ns_of(env), camera=camera, render_every=render_every)


def play(
    client: Client,
    info: ModelInfo,
    env: EnvLike,
    horizon: int,
    end_on_success: list[bool],
    *,
    task: str,
    variant: int | None,
    seed: int,
    deterministic: bool,
    mcap_path: str | Path | None,
    on_step: Callable[[int], None] | None = None,
    render_every: int | None = None,
) -> TrialResult:
    """One trial in a new session (closed at its end, also when it fails), logged to `mcap_path`
    when given (with a camera frame every `render_every` steps); shared by `rollout` and
    `evaluate`."""
    check_camera(env, task, mcap_path, render_every)
    session = client.create_session(info.id, seed=seed, deterministic=deterministic)
    recorder = None
    try:
        recorder = open_recorder(
            info, env, task=task, variant=variant, seed=seed, deterministic=deterministic, mcap_path=mcap_path,
            episodes=len(end_on_success), render_every=render_every,
        )  # fmt: skip
        trial = run_trial(session, env, horizon, end_on_success, recorder=recorder, on_step=on_step)
    except BaseException:
        session.close(best_effort=True)
        raise
    finally:
        if recorder is not None:
            recorder.close()
    session.close()
    return trial


@dataclass
class Prepared:
    """What a rollout settles before its first step: the env and its display name, the variant,
    the session seed and the steps per rollout."""

    env: EnvLike
    name: str
    variant: int | None
    seed: int
    horizon: int


def prepare(
    info: ModelInfo,
    task: str | EnvLike | Callable[[], EnvLike],
    variant: int | None,
    seed: int | None,
    horizon: int | None,
    rescale_actions: bool,
    render: bool = False,
) -> Prepared:
    """The env of `task` for `info`'s model and the rollout's defaults (see `rollout`)."""
    env, name = make_env(task, info, variant, rescale_actions=rescale_actions, render=render)
    if variant is None and not isinstance(env, GymnasiumEnv):
        variant = 0
    session_seed_value = seed if seed is not None else session_seed(info.benchmark_seed, name, variant or 0, 0)
    if isinstance(env, GymnasiumEnv):
        env.seed_first_reset(session_seed_value)
    steps_per_rollout = horizon or info.max_episode_steps
    if steps_per_rollout < 1:
        raise ValueError("the model records no max_episode_steps: pass horizon=")
    return Prepared(env, name, variant, session_seed_value, steps_per_rollout)


def rollout(
    task: str | EnvLike | Callable[[], EnvLike],
    variant: int | None = None,
    *,
    server: str | None = None,
    model: str | None = None,
    n_roll: int = 10,
    seed: int | None = None,
    deterministic: bool = False,
    mcap_path: str | Path | None = None,
    horizon: int | None = None,
    client: Client | None = None,
    rescale_actions: bool = True,
    progress: bool = False,
    render_every: int | None = None,
) -> RolloutResult:
    """Play one meta-episode of `n_roll` rollouts of H steps (the model's `max_episode_steps`
    unless `horizon` is given) and return its result.

    `task` is a Meta-World v3 task name (the variants come from the model's benchmark seed: from
    the model's own ML10/ML45 split when it lists the task, else from ML1/<task>), or a
    Gymnasium env or a factory of one whose sizes match the model (checked before the first
    step). `variant` defaults to 0 for Meta-World. `seed` is the session seed; by default it is
    `session_seed(benchmark seed, task, variant, 0)`, the seed the trainer's `eval --seed 0`
    gives the same episode. A Gymnasium env (or env id, through `gymnasium.make`) gets its first
    reset seeded from the session seed and, with `rescale_actions`, the policy's [-1, 1] actions
    mapped onto its Box bounds. The server address comes from `server` or `SDVT_SERVER`.
    `progress` shows a tqdm bar: first while the environment is built (Meta-World builds its
    benchmark, seconds for ML10), then over the meta-episode's env steps. `render_every=N` logs
    the env's frame every N steps to the MCAP file as `foxglove.CompressedImage` on `/camera`
    (a Meta-World or native task renders itself; a Gymnasium env must be made with
    `render_mode="rgb_array"`)."""
    if n_roll < 1:
        raise ValueError(f"n_roll must be at least 1, got {n_roll}")
    own = client is None
    client = client or Client(server)
    bar = None
    try:
        info = client.model(model)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=None, desc=f"building {task if isinstance(task, str) else 'the env'}", unit="step")
        ready = prepare(info, task, variant, seed, horizon, rescale_actions, render=render_every is not None)
        on_step = None
        if bar is not None:
            bar.reset(total=ready.horizon * n_roll)
            bar.set_description(f"{ready.name}: {n_roll} rollouts of {ready.horizon} steps")
            on_step = lambda _steps: bar.update(1)
        trial = play(
            client, info, ready.env, ready.horizon, [False] * n_roll,
            task=ready.name, variant=ready.variant, seed=ready.seed, deterministic=deterministic, mcap_path=mcap_path,
            on_step=on_step, render_every=render_every,
        )  # fmt: skip
        return rollout_result(
            trial,
            info,
            ready.name,
            ready.variant,
            ready.seed,
            deterministic,
            None if mcap_path is None else Path(mcap_path),
        )
    finally:
        if bar is not None:
            bar.close()
        if own:
            client.close()
