"""`sdvt_client.rollout_vector(vec_env)`: a Gymnasium VectorEnv as one meta-episode per sub-env,
each in its own server session (client-py/README.md, "Vector envs").

The sub-envs step together (one `vec_env.step` per round) and each round's steps go to their
sessions concurrently, one stream each, so the server may batch them. The client owns every
rollout boundary, as in `rollout`: a sub-env whose rollout ends (H steps, or the env ended it)
is reset through `reset(options={"reset_mask": ...})` (Gymnasium >= 1.1), which also clears a
pending NEXT_STEP autoreset, so no sub-env is ever reset behind its session's back. SAME_STEP
autoreset resets inside `step` and is refused. A sub-env whose meta-episode is over keeps being
stepped, with the centre of its action bounds, until the others finish; its results are not
touched by that.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from .client import Client, Session
from .envs import ActionMap, check_box_spaces, check_sizes, reset_seed
from .rollout import RolloutResult, rollout_result
from .seeds import session_seed
from .trial import TrialPlayer


def vector_env_name(vec_env: Any) -> str:
    """The env id of `make_vec`'s spec, else that of the first sub-env (a VectorEnv built from
    factories has no spec of its own), else the class name."""
    spec = getattr(vec_env, "spec", None)
    if spec is None:
        spec = vec_env.get_attr("spec")[0]
    return getattr(spec, "id", None) or type(vec_env).__name__


def check_autoreset_mode(vec_env: Any, name: str) -> None:
    from gymnasium.vector import AutoresetMode

    mode = vec_env.metadata.get("autoreset_mode")
    if mode is None:
        raise TypeError(f"{name}: this Gymnasium has no partial resets of a VectorEnv; rollout_vector needs >= 1.1")
    if AutoresetMode(mode) == AutoresetMode.SAME_STEP:
        raise ValueError(
            f"{name} resets its sub-envs inside step() (autoreset SAME_STEP), before their session ends the "
            "rollout; make it with autoreset_mode NEXT_STEP (the default) or DISABLED"
        )


def sub_env_info(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env i's `success` from a vector env's infos (a value per sub-env, masked by `_success`)."""
    if "success" in infos and infos.get("_success", np.ones(len(infos["success"]), bool))[i]:
        return {"success": infos["success"][i]}
    return {}


def rollout_vector(
    vec_env: Any,
    *,
    server: str | None = None,
    model: str | None = None,
    n_roll: int = 10,
    seeds: Sequence[int] | None = None,
    deterministic: bool = False,
    horizon: int | None = None,
    client: Client | None = None,
    rescale_actions: bool = True,
) -> list[RolloutResult]:
    """One meta-episode of `n_roll` rollouts of H steps per sub-env of `vec_env` (a Gymnasium
    VectorEnv of Box spaces, e.g. `gymnasium.make_vec(id, num_envs=4)`); one result per sub-env,
    in order. Sub-env i's session seed is `seeds[i]`, by default
    `session_seed(benchmark seed, env id, i, 0)`, and its first reset is seeded from it, so its
    result equals `rollout(<the same env>, i)` (or `rollout(env, seed=seeds[i])`) bit for bit.
    Other arguments as for `rollout`; no MCAP log (log a sub-env with `rollout`)."""
    import gymnasium as gym

    if not isinstance(vec_env, gym.vector.VectorEnv):
        raise TypeError(f"{type(vec_env).__name__} is not a Gymnasium VectorEnv: use sdvt_client.rollout")
    name = vector_env_name(vec_env)
    check_box_spaces(name, vec_env.single_observation_space, vec_env.single_action_space)
    check_autoreset_mode(vec_env, name)
    if n_roll < 1:
        raise ValueError(f"n_roll must be at least 1, got {n_roll}")
    to_env = ActionMap(vec_env.single_action_space, name, rescale_actions)
    count = vec_env.num_envs
    own = client is None
    client = client or Client(server)
    try:
        info = client.model(model)
        check_sizes(vec_env.single_observation_space, vec_env.single_action_space, info, name)
        seeds = (
            list(seeds) if seeds is not None else [session_seed(info.benchmark_seed, name, i, 0) for i in range(count)]
        )
        if len(seeds) != count:
            raise ValueError(f"{name} has {count} sub-envs and {len(seeds)} seeds were given")
        steps_per_rollout = horizon or info.max_episode_steps
        if steps_per_rollout < 1:
            raise ValueError("the model records no max_episode_steps: pass horizon=")
        sessions: list[Session] = []
        with ThreadPoolExecutor(max_workers=count, thread_name_prefix="sdvt-sub-env") as pool:
            try:
                for seed in seeds:
                    sessions.append(client.create_session(info.id, seed=seed, deterministic=deterministic))
                players = [TrialPlayer(s, steps_per_rollout, [False] * n_roll) for s in sessions]
                env_s = _play(vec_env, players, seeds, to_env, pool)
            except BaseException:
                for session in sessions:
                    session.close(best_effort=True)
                raise
            list(pool.map(Session.close, sessions))
        results = []
        for i, player in enumerate(players):
            player.out.env_s = env_s  # the sub-envs step together: each trial took all of it
            results.append(rollout_result(player.out, info, name, i, seeds[i], deterministic))
        return results
    finally:
        if own:
            client.close()


def _play(
    vec_env: Any, players: list[TrialPlayer], seeds: list[int], to_env: ActionMap, pool: ThreadPoolExecutor
) -> float:
    """Drive every player to its final step; returns the time spent in the vector env."""
    everyone = range(len(players))
    idle = to_env(np.zeros(vec_env.single_action_space.shape))  # for sub-envs already finished
    env_s = 0.0

    def timed(fn: Any, *args: Any, **kwargs: Any) -> Any:
        nonlocal env_s
        begun = time.perf_counter()
        value = fn(*args, **kwargs)
        env_s += time.perf_counter() - begun
        return value

    obs, _ = timed(vec_env.reset, seed=[reset_seed(s) for s in seeds])
    list(pool.map(lambda player, first: player.send(player.begin(first)), players, obs))
    while not all(p.done for p in players):
        live = [i for i in everyone if not players[i].done]
        actions = np.stack([idle if p.done else to_env(p.action) for p in players])
        obs, rewards, terminated, truncated, infos = timed(vec_env.step, actions)
        more = pool.map(
            _observe,
            [players[i] for i in live],
            obs[live],
            rewards[live],
            terminated[live].tolist(),
            truncated[live].tolist(),
            [sub_env_info(infos, i) for i in live],
        )
        next_rollout = [i for i, another in zip(live, more, strict=True) if another]
        # The sub-envs whose rollout ended start the next one from a reset; a finished one is
        # reset when its env ends, so that it stays steppable (DISABLED autoreset refuses an
        # ended env) while the others play on.
        mask = np.zeros(len(players), dtype=bool)
        mask[next_rollout] = True
        mask |= np.array([p.done for p in players]) & (terminated | truncated)
        if not mask.any():
            continue
        obs, _ = timed(vec_env.reset, options={"reset_mask": mask})
        reset = [players[i] for i in next_rollout]
        list(pool.map(lambda player, first: player.send(player.next_rollout(first)), reset, obs[next_rollout]))
    return env_s


def _observe(player: TrialPlayer, *observed: Any) -> bool:
    """Feed one sub-env's step to its player and send what it asks for; True when its rollout
    ended and another follows (the sub-env must be reset first)."""
    step = player.observe(*observed)
    if step is None:
        return True
    player.send(step)
    return False
