"""Environments for rollouts: Meta-World v3 task instances built exactly as the trainer's
workers build them (the benchmark object from the model's benchmark seed, the variant's frozen
task, `seeded_rand_vec`, the recorded reward version), native benchmark tasks (`native:<task>`,
the trainer's own Rust environment through `sdvt_native`), or any Gymnasium env.

Meta-World traps handled here: `reset(seed=...)` alone does not fix goals (the benchmark's
tasks do); task names are lower-case and end in `-v3`; the goal must be hidden (checked); the
env raises past its 500 steps, so every rollout ends with an explicit reset.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from .client import ModelInfo

METAWORLD_VERSION = "3.1.1"
NUM_VARIANTS = 50
GOAL_DIMS = slice(36, 39)
DEFAULT_REWARD_VERSION = "v2"


def import_metaworld() -> Any:
    try:
        import metaworld
    except ImportError as error:
        raise ImportError(
            f"Meta-World tasks need `pip install metaworld=={METAWORLD_VERSION} mujoco==3.3.0` "
            "(or `pip install sdvt-client[metaworld]`)"
        ) from error
    return metaworld


@functools.lru_cache(maxsize=4)
def benchmark(name: str, seed: int) -> Any:
    """The Meta-World benchmark object `ML10`, `ML45` or `ML1/<task>` built with `seed` (cached:
    ML45 takes tens of seconds)."""
    mw = import_metaworld()
    if name == "ML10":
        return mw.ML10(seed=seed)
    if name == "ML45":
        return mw.ML45(seed=seed)
    if name.startswith("ML1/"):
        task = name[len("ML1/") :]
        check_task_name(task, mw.ML1.ENV_NAMES)
        return mw.ML1(task, seed=seed)
    raise ValueError(f"unknown Meta-World benchmark `{name}` (ML1/<task>, ML10 or ML45)")


def check_task_name(task: str, known: list[str]) -> None:
    if task in known:
        return
    close = [t for t in known if task.lower().replace("_", "-").removesuffix("-v3").removesuffix("-v2") in t]
    hint = f"; did you mean {', '.join(close[:5])}?" if close else ""
    raise ValueError(f"unknown Meta-World v3 task `{task}` (names are lower-case and end in -v3{hint})")


def benchmark_name(model: ModelInfo) -> str | None:
    """`metaworld:ML10` -> `ML10`; None when the model was not trained on Meta-World."""
    prefix = "metaworld:"
    return model.benchmark[len(prefix) :] if model.benchmark.startswith(prefix) else None


def resolve_benchmark(model: ModelInfo, task: str, benchmark_hint: str | None = None) -> str:
    """Which benchmark object holds `task`'s variants: the given one, else the model's own when it
    lists the task, else ML1/<task> (built with the model's benchmark seed)."""
    if benchmark_hint:
        return benchmark_hint
    own = benchmark_name(model)
    if own and model.split_of(task):
        return own
    check_task_name(task, import_metaworld().ML1.ENV_NAMES)
    return f"ML1/{task}"


def task_variants(bench_name: str, seed: int, task: str) -> tuple[type, list[Any]]:
    """The env class and the 50 frozen variants of `task` in the benchmark, train split first."""
    bench = benchmark(bench_name, seed)
    for classes, tasks in ((bench.train_classes, bench.train_tasks), (bench.test_classes, bench.test_tasks)):
        if task in classes:
            variants = [t for t in tasks if t.env_name == task]
            if len(variants) != NUM_VARIANTS:
                raise RuntimeError(f"{task}: {len(variants)} goal variants in {bench_name}, expected {NUM_VARIANTS}")
            return classes[task], variants
    check_task_name(task, sorted([*bench.train_classes, *bench.test_classes]))
    raise AssertionError("unreachable")


class EnvAdapter:
    """An env a rollout drives through `self.env`, whose spaces it reports."""

    env: Any

    @property
    def observation_space(self) -> Any:
        return self.env.observation_space

    @property
    def action_space(self) -> Any:
        return self.env.action_space


class MetaWorldTask(EnvAdapter):
    """One Meta-World task instance (task, variant) as the trainer's workers build it. Envs are
    kept per process and reused across variants of a class (`set_task` replaces the goal)."""

    _envs: ClassVar[dict[tuple[str, str, int], Any]] = {}

    # The view camera frames come from when rendering (one of Meta-World's fixed cameras).
    CAMERA = "corner"

    def __init__(
        self,
        model: ModelInfo,
        task: str,
        variant: int = 0,
        *,
        benchmark_name: str | None = None,
        render_mode: str | None = None,
    ):
        if not 0 <= variant < NUM_VARIANTS:
            raise ValueError(f"variant must be in 0..{NUM_VARIANTS - 1}, got {variant}")
        self.task = task
        self.variant = variant
        self.benchmark = resolve_benchmark(model, task, benchmark_name)
        self.seed = model.benchmark_seed
        self.reward_version = model.versions.get("metaworld_reward_version", DEFAULT_REWARD_VERSION)
        cls, variants = task_variants(self.benchmark, self.seed, task)
        key = (task, self.reward_version, self.seed, render_mode)
        env = self._envs.get(key)
        if env is None:
            camera = {"camera_name": self.CAMERA} if render_mode else {}
            env = cls(reward_function_version=self.reward_version, render_mode=render_mode, **camera)
            # Goals come frozen from the task; nothing may draw from the global np.random.
            env.seeded_rand_vec = True
            env.seed(self.seed)
            self._envs[key] = env
        env.set_task(variants[variant])
        if not env._partially_observable:
            raise RuntimeError(f"{task} variant {variant}: the goal is visible (task not partially observable)")
        self.env = env

    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """`seed` is accepted for Gymnasium's interface and unused: the goal and the object
        positions come from the frozen task (see the module docstring)."""
        obs, info = self.env.reset()
        self._check_hidden(obs)
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._check_hidden(obs)
        return obs, reward, terminated, truncated, info

    def _check_hidden(self, obs: np.ndarray) -> None:
        if np.any(np.asarray(obs)[GOAL_DIMS] != 0.0):
            raise RuntimeError(f"{self.task}: the goal is visible in the observation")


# A model's benchmark name for the native benchmark, and the prefix of its task names here.
NATIVE = "native"
NATIVE_PREFIX = "native:"


def import_native() -> Any:
    try:
        import sdvt_native
    except ImportError as error:
        raise ImportError(
            "native tasks need the sdvt_native module (`pip install ./native-py` from the sdvt checkout; "
            "the setup builds it)"
        ) from error
    return sdvt_native


class NativeTask(EnvAdapter):
    """One (task, variant) of the native benchmark of composed subtasks, built from the model's
    benchmark record exactly as the trainer's evaluation builds it (the same Rust environment,
    `sdvt_native`): its world version, its seed, and for calibration models the oracle's
    observation. Any composition of the six subtasks runs, seen in training or not."""

    def __init__(self, model: ModelInfo, task: str, variant: int = 0):
        if model.benchmark != NATIVE:
            raise ValueError(
                f"native tasks need a model trained on the native benchmark; `{model.id}` was trained on {model.benchmark}"
            )
        native = import_native()  # it checks the task name and the variant
        self.task, self.variant = task, variant
        self.env, same_world = native.for_record(
            task, variant, model.benchmark_seed, model.train_tasks, model.test_tasks, model.versions,
            render_mode="rgb_array",
        )  # fmt: skip
        if not same_world:
            warnings.warn(
                f"model `{model.id}`: the native world file differs from the one it was trained on", stacklevel=2
            )

    def reset(self) -> tuple[np.ndarray, dict]:
        return self.env.reset()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.env.step(action)


EnvLike = Any  # a Gymnasium env (reset/step, observation_space, action_space)


def check_box_spaces(name: str, observation_space: Any, action_space: Any) -> None:
    """Refuse what SDVT's policy cannot drive: it is a Gaussian over a flat Box."""
    import gymnasium as gym

    for what, space in [("observation", observation_space), ("action", action_space)]:
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(
                f"{name}: its {what} space is {space}; SDVT's policy is a Gaussian over a flat Box, "
                "so only Box observation and action spaces are supported (wrap the env, e.g. with "
                "gymnasium.wrappers.FlattenObservation for a Dict observation)"
            )


class ActionMap:
    """The policy's actions, in [-1, 1], as a Box action space receives them: mapped affinely
    onto its bounds (`rescale`), else as they are; clipped to the bounds either way."""

    def __init__(self, action_space: Any, name: str, rescale: bool):
        low, high = (np.asarray(b, dtype=np.float64) for b in (action_space.low, action_space.high))
        if rescale and not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"{name}: unbounded action space {action_space}; pass rescale_actions=False")
        self.low, self.high, self.rescale, self.dtype = low, high, rescale, action_space.dtype

    def __call__(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if self.rescale:
            a = self.low + (a + 1.0) * 0.5 * (self.high - self.low)
        return np.clip(a, self.low, self.high).astype(self.dtype)


def reset_seed(session_seed: int) -> int:
    """The env seed of a meta-episode's first reset: Gymnasium takes 32 bits."""
    return session_seed % 2**32


class GymnasiumEnv(EnvAdapter):
    """A Gymnasium env as a rollout drives it (client-py/README.md, "Gymnasium"): the policy's
    actions, in [-1, 1], are mapped affinely onto the env's Box bounds (`rescale_actions`;
    off: sent as they are, clipped to the bounds); the first reset of the meta-episode is
    seeded with `seed` (later resets continue the env's own generator), so a rollout with the
    same session seed reproduces. Only flat Box observation and action spaces are supported."""

    def __init__(self, env: Any, name: str, *, rescale_actions: bool = True):
        import gymnasium as gym

        if isinstance(env, gym.vector.VectorEnv):
            raise TypeError(f"{name} is a VectorEnv: use sdvt_client.rollout_vector (one session per sub-env)")
        check_box_spaces(name, env.observation_space, env.action_space)
        self.env, self.name = env, name
        self.env_action = ActionMap(env.action_space, name, rescale_actions)
        self.seed: int | None = None

    def seed_first_reset(self, seed: int) -> None:
        """The next reset (the meta-episode's first) is seeded from the session seed."""
        self.seed = reset_seed(seed)

    def reset(self) -> tuple[np.ndarray, dict]:
        seed, self.seed = self.seed, None
        return self.env.reset(seed=seed)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.env.step(self.env_action(action))


def make_env(
    task: str | EnvLike | Callable[[], EnvLike],
    model: ModelInfo,
    variant: int | None,
    *,
    rescale_actions: bool = True,
    render: bool = False,
) -> tuple[Any, str]:
    """The env for a rollout and its display name: `native:<task>` (a composition of the native
    benchmark, for a model trained on it; named `<task>`), a Meta-World v3 task name, else a Gymnasium
    env id (through `gymnasium.make`), a Gymnasium env, or a factory of one (wrapped in
    `GymnasiumEnv`); checks its sizes against the model before anything
    is sent. `render` makes a Meta-World task's env render RGB arrays (camera frames); a
    Gymnasium env renders as it was made."""
    if isinstance(task, str) and task.startswith(NATIVE_PREFIX):
        name = task[len(NATIVE_PREFIX) :]
        env: Any = NativeTask(model, name, variant or 0)
    elif isinstance(task, str) and is_metaworld_task(task):
        env = MetaWorldTask(model, task, variant or 0, render_mode="rgb_array" if render else None)
        name = task
    else:
        if isinstance(task, str):
            import gymnasium as gym

            made = gym.make(task)
        else:
            made = task() if callable(task) and not hasattr(task, "step") else task
        name = getattr(getattr(made, "spec", None), "id", None) or type(made).__name__
        env = GymnasiumEnv(made, name, rescale_actions=rescale_actions)
    check_sizes(env.observation_space, env.action_space, model, name)
    return env, name


def is_metaworld_task(task: str) -> bool:
    """A Meta-World v3 name (`reach-v3`), or a name that is not a Gymnasium id either (so that
    a misspelt Meta-World task gets Meta-World's hint, not Gymnasium's)."""
    if task.endswith("-v3") and "/" not in task:
        return True
    import gymnasium as gym

    return task not in gym.registry


def check_sizes(observation_space: Any, action_space: Any, model: ModelInfo, name: str) -> None:
    obs_shape = tuple(getattr(observation_space, "shape", ()) or ())
    act_shape = tuple(getattr(action_space, "shape", ()) or ())
    obs_dim = int(np.prod(obs_shape)) if obs_shape else None
    act_dim = int(np.prod(act_shape)) if act_shape else None
    if obs_dim != model.obs_dim or act_dim != model.action_dim:
        raise ValueError(
            f"{name} has observation size {obs_dim} and action size {act_dim} (spaces {observation_space} / "
            f"{action_space}); model `{model.id}` expects {model.obs_dim} and {model.action_dim}"
        )
