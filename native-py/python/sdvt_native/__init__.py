"""The native benchmark of composed subtasks as Gymnasium environments: the trainer's own Rust
environment (the `sdvt-native` crate) through an extension module, not a Python port, so
observations, rewards and success are the trainer's bit for bit (docs/native-benchmark.md,
"From Python").

`NativeTaskEnv("press-reach", variant=3)` is one (task, variant) of the 2-D arena: every reset
returns the variant's same initial state (the goal is hidden, the layout fixed by the
benchmark seed, the task name and the variant), there is no termination, and
`info["success"]` says whether the task is done at that step. Registered with Gymnasium as
`sdvt/Native-v2` and `sdvt/Native-v1` (100 steps per episode, the trainer's H):
`gymnasium.make("sdvt/Native-v2", task="push-home", variant=0)`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from ._native import NUM_VARIANTS, Env, subtask_names

__all__ = ["NUM_VARIANTS", "NativeTaskEnv", "for_record", "subtask_names"]

# The trainer's H on the native benchmark (core/presets/benchmarks/native.toml).
MAX_EPISODE_STEPS = 100


class NativeTaskEnv(gym.Env):
    """One variant of one task of the native benchmark (see the module docstring). `world` is
    `v2` (default) or `v1`; `oracle` (`full` or `current`) appends a calibration oracle's
    observation, for which `train_tasks` and `test_tasks` give the split (default: the
    world's default split)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str,
        variant: int = 0,
        *,
        seed: int = 0,
        world: str = "v2",
        train_tasks: list[str] | None = None,
        test_tasks: list[str] | None = None,
        oracle: str | None = None,
        render_mode: str | None = None,
    ):
        self._init(Env(task, variant, seed, world, train_tasks, test_tasks, oracle), seed, render_mode)

    def _init(self, env: Env, seed: int, render_mode: str | None) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.native = env
        self.benchmark_seed = seed
        self.render_mode = render_mode
        self._subtasks = env.subtasks
        self._obs = np.zeros(env.obs_dim, dtype=np.float32)
        # Bounds as the world file's arena and flags allow; the oracle's one-hots lie in [0, 1].
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(env.obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(env.action_dim,), dtype=np.float32)

    @classmethod
    def _from_env(cls, env: Env, seed: int, render_mode: str | None) -> NativeTaskEnv:
        self = cls.__new__(cls)
        self._init(env, seed, render_mode)
        return self

    @property
    def task(self) -> str:
        return self.native.task

    @property
    def variant(self) -> int:
        return self.native.variant

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """`seed` is accepted for Gymnasium's interface and does not change the layout: a
        variant's initial state is fixed (pick another variant for another layout)."""
        super().reset(seed=seed)
        self._obs = np.asarray(self.native.reset(), dtype=np.float32)
        return self._obs, self._info(False)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        flat = np.asarray(action, dtype=np.float32).reshape(-1)
        obs, reward, success = self.native.step(flat.tolist())
        self._obs = np.asarray(obs, dtype=np.float32)
        return self._obs, float(reward), False, False, self._info(success)

    def render(self) -> np.ndarray | None:
        """With `render_mode="rgb_array"`, the arena seen from above as an RGB image
        ([RENDER_SIZE, RENDER_SIZE, 3] uint8): the home pad (green), the button (red, dark once
        pressed), the hidden goal (an orange ring: shown here, never in the observation), the puck
        (blue) and the gripper (black; filled when closed); in v2 the progress lamps along the
        top edge."""
        if self.render_mode != "rgb_array":
            return None
        return draw_arena(self._obs[: self.native.world_obs_dim], self.native.goal)

    def scripted_action(self) -> np.ndarray:
        """The scripted calibration policy's action now (it solves every task)."""
        return np.asarray(self.native.scripted_action(), dtype=np.float32)

    def _info(self, success: bool) -> dict[str, Any]:
        return {"success": bool(success), "stage": self.native.stage, "subtasks": self._subtasks}


def for_record(
    task: str,
    variant: int,
    seed: int,
    train_tasks: list[str],
    test_tasks: list[str],
    versions: dict[str, str],
    render_mode: str | None = None,
) -> tuple[NativeTaskEnv, bool]:
    """The env a trained model's benchmark record describes (seed, task lists and versions, as
    the server's model info reports them): world, split and observation as the trainer's
    evaluation builds them. Returns (env, whether the built-in world is the model's)."""
    env, same_world = Env.for_record(task, variant, seed, list(train_tasks), list(test_tasks), dict(versions))
    return NativeTaskEnv._from_env(env, seed, render_mode), same_world


RENDER_SIZE = 160
# The arena's half extent (docs/native-benchmark.md, "The world (common to every version)") and
# the radii drawn: the drawing is for people, the world file's radii decide what counts as done.
HALF_EXTENT = 0.6
DRAWN_RADIUS = 0.05


def draw_arena(obs: np.ndarray, goal: tuple[float, float] | list[float]) -> np.ndarray:
    """An RGB picture of one observation (the world's floats: v2's lamps after the eleventh)
    and the hidden goal."""
    size = RENDER_SIZE
    image = np.full((size, size, 3), 245, dtype=np.uint8)
    centres = (np.arange(size) + 0.5) / size * 2 * HALF_EXTENT - HALF_EXTENT
    x, y = np.meshgrid(centres, centres[::-1])

    def disc(at, colour, radius=DRAWN_RADIUS, ring=False) -> None:
        d = np.hypot(x - at[0], y - at[1])
        mask = (d <= radius) & (d >= radius * 0.6) if ring else d <= radius
        image[mask] = colour

    disc(obs[8:10], (150, 220, 150), radius=DRAWN_RADIUS * 1.4)  # home pad
    disc(obs[5:7], (120, 20, 20) if obs[7] > 0.5 else (230, 60, 60))  # button
    disc(goal, (255, 150, 0), radius=DRAWN_RADIUS * 1.2, ring=True)  # hidden goal
    disc(obs[3:5], (40, 90, 220), radius=DRAWN_RADIUS * 0.9)  # puck
    disc(obs[0:2], (20, 20, 20), radius=DRAWN_RADIUS * 0.7, ring=obs[2] < 0.5)  # gripper
    for j, lamp in enumerate(obs[11:]):
        image[2:8, 2 + 9 * j : 9 + 9 * j] = (250, 200, 0) if lamp > 0.5 else (190, 190, 190)
    return image


for _version in ("v1", "v2"):
    if f"sdvt/Native-{_version}" not in gym.registry:
        gym.register(
            id=f"sdvt/Native-{_version}",
            entry_point=NativeTaskEnv,
            kwargs={"task": "push", "world": _version},
            max_episode_steps=MAX_EPISODE_STEPS,
        )
