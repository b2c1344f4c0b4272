"""`sdvt_client.rollout_vector(vec_env)`: a Gymnasium VectorEnv as one meta-episode per sub-env,
the sub-envs' sessions stepped together as one batch (client-py/README.md, "Vector envs").

The sub-envs step together (one `vec_env.step` per round) and each round's steps of all the
sessions go in one round trip (`sdvt_client.batch`), so the server batches them. The client owns
every rollout boundary, as in `rollout`: a rollout ends after H steps or when the env ends it.
- autoreset SAME_STEP (Meta-World's vector envs): a sub-env the env ended is already reset; its
  s_H comes from `infos["final_obs"]` and its last step's info from `infos["final_info"]`;
- NEXT_STEP and DISABLED: a sub-env whose rollout ended is reset through
  `reset(options={"reset_mask": ...})` (Gymnasium >= 1.1), which also clears a pending NEXT_STEP
  autoreset, so no sub-env is ever reset behind its session's back;
- under any mode, a rollout that ends at H while the env plays on is reset the same way.
A sub-env whose meta-episode is over keeps being stepped, with the centre of its action bounds,
until the others finish; its results are not touched by that.

Naming and seeds, as `evaluate` names and seeds its trials: a Meta-World sub-env i is the
(task, variant) it holds (`sdvt_client.metaworld.InstanceNames`; the vector env must be
built with the model's benchmark seed), kept for the whole meta-episode (task sampling on reset
is off while it plays, and restored after); any other sub-env i is (env id, i).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .batch import SessionBatch
from .client import Client, StepCall
from .envs import ActionMap, check_box_spaces, check_sizes, reset_seed
from .metaworld import InstanceNames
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


def autoreset_mode(vec_env: Any, name: str) -> Any:
    from gymnasium.vector import AutoresetMode

    mode = vec_env.metadata.get("autoreset_mode")
    if mode is None:
        raise TypeError(f"{name}: this Gymnasium has no partial resets of a VectorEnv; rollout_vector needs >= 1.1")
    return AutoresetMode(mode)


def sub_env_info(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env i's `success` from a vector env's infos (a value per sub-env, masked by `_success`)."""
    if "success" in infos and infos.get("_success", np.ones(len(infos["success"]), bool))[i]:
        return {"success": infos["success"][i]}
    return {}


def has_attr(vec_env: Any, name: str) -> list[bool]:
    """Whether each sub-env (or one of its wrappers) has attribute `name`; asked through
    `call`, since a failed `get_attr` ends an AsyncVectorEnv's worker."""
    return [bool(has) for has in vec_env.call("has_wrapper_attr", name)]


class MetaWorldTasks:
    """The Meta-World task instances of a vector env's sub-envs, held still for one
    meta-episode: `start()` has every sub-env sample a task if none holds one yet, and turns off
    task sampling on reset where a sub-env holds a task (one that holds none must sample at the
    first reset), `named()` names them after the first reset and turns sampling off everywhere,
    `restore()` puts back what the env had."""

    def __init__(self, vec_env: Any, model: Any):
        self.vec_env, self.names = vec_env, InstanceNames(model)
        # Meta-World envs without a task-select wrapper never sample.
        self.sampling: list[bool] | None = None
        if all(has_attr(vec_env, "sample_tasks_on_reset")):
            self.sampling = [bool(s) for s in vec_env.get_attr("sample_tasks_on_reset")]

    def start(self) -> None:
        holding = self.names.holding(self.vec_env)
        sampling = self.sampling or [False] * len(holding)
        idle = [
            i for i, (holds, samples) in enumerate(zip(holding, sampling, strict=True)) if not holds and not samples
        ]
        if len(idle) == len(holding):
            # A vector env fresh from make_vec: each sub-env samples its task, as Meta-World's
            # own evaluation has them do.
            self.vec_env.call("sample_tasks")
            holding = [True] * len(holding)
        elif idle:
            raise ValueError(
                f"sub-envs {idle} hold no task and do not sample one on reset: call vec_env.call('sample_tasks') first"
            )
        self._set([samples and not holds for holds, samples in zip(holding, sampling, strict=True)])

    def named(self) -> list[tuple[str, int]]:
        self._set([False] * self.vec_env.num_envs)
        return self.names.of(self.vec_env)

    def restore(self) -> None:
        self._set(self.sampling)

    def _set(self, sampling: list[bool] | None) -> None:
        if self.sampling is not None and sampling is not None:
            self.vec_env.set_attr("sample_tasks_on_reset", sampling)


def rollout_vector(
    vec_env: Any,
    *,
    server: str | None = None,
    model: str | None = None,
    n_roll: int = 10,
    seeds: Sequence[int] | None = None,
    seed: int = 0,
    deterministic: bool = False,
    horizon: int | None = None,
    client: Client | None = None,
    rescale_actions: bool = True,
) -> list[RolloutResult]:
    """One meta-episode of `n_roll` rollouts of H steps per sub-env of `vec_env` (a Gymnasium
    VectorEnv of Box spaces: `gymnasium.make_vec(id, num_envs=4)`, or Meta-World's own,
    `gymnasium.make_vec("Meta-World/ML10-test", seed=<the model's benchmark seed>)`); one
    result per sub-env, in order, named (task, variant) as the module docstring says. Sub-env
    i's session seed is `seeds[i]`, by default `session_seed(benchmark seed, task, variant,
    seed)`, `evaluate`'s seed of that trial, so that its result equals `evaluate`'s episode of
    (task, variant) (and `rollout(task, variant)`) bit for bit; a Gymnasium sub-env's first
    reset is seeded from it. Other arguments as for `rollout`; no MCAP log (log a sub-env with
    `rollout`)."""
    import gymnasium as gym

    if not isinstance(vec_env, gym.vector.VectorEnv):
        raise TypeError(f"{type(vec_env).__name__} is not a Gymnasium VectorEnv: use sdvt_client.rollout")
    name = vector_env_name(vec_env)
    check_box_spaces(name, vec_env.single_observation_space, vec_env.single_action_space)
    same_step = autoreset_mode(vec_env, name) == gym.vector.AutoresetMode.SAME_STEP
    if n_roll < 1:
        raise ValueError(f"n_roll must be at least 1, got {n_roll}")
    to_env = ActionMap(vec_env.single_action_space, name, rescale_actions)
    count = vec_env.num_envs
    own = client is None
    client = client or Client(server)
    try:
        info = client.model(model)
        check_sizes(vec_env.single_observation_space, vec_env.single_action_space, info, name)
        if seeds is not None and len(seeds) != count:
            raise ValueError(f"{name} has {count} sub-envs and {len(seeds)} seeds were given")
        steps_per_rollout = horizon or info.max_episode_steps
        if steps_per_rollout < 1:
            raise ValueError("the model records no max_episode_steps: pass horizon=")
        play = VectorRounds(vec_env, to_env, same_step)
        metaworld = MetaWorldTasks(vec_env, info) if all(has_attr(vec_env, "_last_rand_vec")) else None
        try:
            if metaworld is not None:
                metaworld.start()
                first_obs = play.reset()  # Meta-World's goals and object positions come from the task
                instances = metaworld.named()
            else:
                instances = [(name, i) for i in range(count)]
            chosen = (
                list(seeds)
                if seeds is not None
                else [session_seed(info.benchmark_seed, task, v, seed) for task, v in instances]
            )
            if metaworld is None:
                first_obs = play.reset(seed=[reset_seed(s) for s in chosen])
            with SessionBatch.create(client, chosen, info.id, deterministic=deterministic) as batch:
                players = [TrialPlayer(s, steps_per_rollout, [False] * n_roll) for s in batch.sessions]
                play.run(batch, players, first_obs)
        finally:
            if metaworld is not None:
                metaworld.restore()
        results = []
        for (task, variant), player, chosen_seed in zip(instances, players, chosen, strict=True):
            player.out.env_s = play.env_s  # the sub-envs step together: each trial took all of it
            results.append(rollout_result(player.out, info, task, variant, chosen_seed, deterministic))
        return results
    finally:
        if own:
            client.close()


class VectorRounds:
    """The rounds of a vector env's meta-episodes: one `vec_env.step` for all sub-envs, then one
    batch step for all their sessions (see the module docstring); `env_s` is the time spent in
    the vector env."""

    def __init__(self, vec_env: Any, to_env: ActionMap, same_step: bool):
        self.vec_env, self.to_env, self.same_step = vec_env, to_env, same_step
        self.idle = to_env(np.zeros(vec_env.single_action_space.shape))  # for sub-envs already finished
        self.env_s = 0.0

    def _timed(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        begun = time.perf_counter()
        value = fn(*args, **kwargs)
        self.env_s += time.perf_counter() - begun
        return value

    def reset(self, **kwargs: Any) -> np.ndarray:
        return self._timed(self.vec_env.reset, **kwargs)[0]

    def run(self, batch: SessionBatch, players: list[TrialPlayer], first_obs: np.ndarray) -> None:
        """Drive every player to its final step."""
        self._send(batch, players, {i: p.begin(first_obs[i]) for i, p in enumerate(players)})
        while not all(p.done for p in players):
            actions = np.stack([self.idle if p.done else self.to_env(p.action) for p in players])
            obs, rewards, terminated, truncated, infos = self._timed(self.vec_env.step, actions)
            ended = terminated | truncated
            sends: dict[int, StepCall] = {}
            next_rollout = []
            for i, player in enumerate(players):
                if player.done:
                    continue
                reset_already = self.same_step and ended[i]
                s_next, step_info = obs[i], sub_env_info(infos, i)
                if reset_already:
                    s_next, step_info = infos["final_obs"][i], sub_env_info(infos["final_info"], i)
                step = player.observe(s_next, rewards[i], bool(terminated[i]), bool(truncated[i]), step_info)
                if step is None:
                    next_rollout.append(i)
                else:
                    sends[i] = step
            # The sub-envs whose rollout ended start the next one from a reset (unless the env
            # already reset them); a finished one is reset when its env ends, so that it stays
            # steppable (DISABLED autoreset refuses an ended env) while the others play on.
            mask = np.zeros(len(players), dtype=bool)
            mask[next_rollout] = True
            finished = np.array([p.done or sends.get(i, ("",))[0] == "final" for i, p in enumerate(players)])
            if self.same_step:
                mask &= ~ended
            else:
                mask |= finished & ended
            if mask.any():
                reset_obs = self.reset(options={"reset_mask": mask})
                obs = np.where(mask[:, None], reset_obs, obs)
            for i in next_rollout:
                sends[i] = players[i].next_rollout(obs[i])
            self._send(batch, players, sends)

    @staticmethod
    def _send(batch: SessionBatch, players: list[TrialPlayer], sends: Mapping[int, StepCall]) -> None:
        out = batch.send_rows(sends)
        for i, step in sends.items():
            players[i].received(step, out.results[i], out.latency_s)
