"""Meta-World's own evaluation harness on served sessions: `MetaWorldAgent` implements the
`MetaLearningAgent` protocol of `metaworld.evaluation`, so that

    envs = gym.make_vec("Meta-World/ML10-test", seed=info.benchmark_seed, vector_strategy="sync")
    with MetaWorldAgent(envs, server="127.0.0.1:50051") as agent:
        success, mean_return, per_task = metaworld.evaluation.metalearning_evaluation(agent, envs)

runs exactly as Meta-World documents it. One session per sub-env, opened at each `init()` on the
(task, variant) the sub-env holds then and seeded as `evaluate` seeds that instance
(`session_seed(benchmark seed, task, variant, seed)`); the sessions of all sub-envs form one
batch (`sdvt_client.batch`), so each action of the vector env is one round trip.

The protocol (docs/design.md, "Step protocol"):
- adaptation (`adapt_action`, `step`): every transition is encoded, so the belief after the
  adaptation episodes is the posterior of all of them; `adapt()` has nothing left to do. The
  harness hands the agent neither the terminal observation of an episode nor `infos`, and the
  vector env's autoreset replaces it, so each rollout end is sent without s_H
  (`terminal_obs_missing`: the server encodes s'_0 in its place);
- evaluation (`eval_action`, `reset`): the harness gives no rewards, so the agent acts on the
  belief the adaptation left, with act-only steps that encode nothing (the first evaluation
  action also encodes the last adaptation transition, whose reward `step` did receive). A sub-env
  that was never adapted (Meta-World's plain `evaluation(agent, envs)`) acts from the prior, and
  one whose task changed at a reset (`sample_tasks_on_reset`) gets a new session.

`evaluate(protocol="metaworld-v3")` differs in two ways, both because it drives the envs
itself: it sends s_H at every rollout end, and it keeps encoding during the evaluation episodes.
Until the first rollout end the two give the same steps. Meta-World's reward-in-observation
wrapper (`recurrent_info_in_obs`) is refused: its observation after an autoreset carries neither
r_H nor the done flag, so it cannot supply what the evaluation episodes would need.

The vector env must be built with the model's benchmark seed (`seed=info.benchmark_seed`), so
that each sub-env's goal is one of the checkpoint's variants: any other goal is an error naming
the sub-env.
"""

from __future__ import annotations

import pickle
from typing import Any, Self

import numpy as np

from .batch import SessionBatch
from .client import Client, ModelInfo, Session, StepCall
from .envs import NUM_VARIANTS, resolve_benchmark, task_variants
from .seeds import session_seed


class InstanceNames:
    """Names the Meta-World task instance each sub-env of a vector env holds: its class's task
    name and the variant of `model` whose goal vector it is (`rollout_vector` and
    `MetaWorldAgent` name their sessions and seeds after it)."""

    def __init__(self, model: ModelInfo):
        self.model = model
        self._goals: dict[str, list[np.ndarray]] = {}

    @staticmethod
    def holding(envs: Any) -> list[bool]:
        """Whether each sub-env holds a task yet (Meta-World's hold none before the first
        `sample_tasks`, or a reset that samples one)."""
        return [goal is not None for goal in envs.get_attr("_last_rand_vec")]

    def of(self, envs: Any) -> list[tuple[str, int]]:
        """(task, variant) of every sub-env; an error names a sub-env that holds no task, or a
        goal that is none of the model's variants."""
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        names_by_class = {cls.__name__: name for name, cls in ALL_V3_ENVIRONMENTS.items()}
        classes = envs.get_attr("task_name")
        goals = envs.get_attr("_last_rand_vec")
        out = []
        for i, (cls, goal) in enumerate(zip(classes, goals, strict=True)):
            task = names_by_class[cls]
            if goal is None:
                raise ValueError(
                    f"sub-env {i} ({task}) holds no task yet: call envs.call('sample_tasks') first "
                    "(metalearning_evaluation does; a vector env that does not sample on reset needs it)"
                )
            matches = [v for v, g in enumerate(self.goals(task)) if np.array_equal(g, goal)]
            if not matches:
                raise ValueError(
                    f"sub-env {i} ({task}) holds a goal that is none of the {NUM_VARIANTS} variants of model "
                    f"{self.model.id}: build the vector env with seed={self.model.benchmark_seed} (the model's "
                    "benchmark seed), e.g. gym.make_vec('Meta-World/ML10-test', seed=...)"
                )
            out.append((task, matches[0]))
        return out

    def goals(self, task: str) -> list[np.ndarray]:
        """The goal vectors of the model's variants of `task`, in variant order."""
        if task not in self._goals:
            bench = resolve_benchmark(self.model, task)
            _, variants = task_variants(bench, self.model.benchmark_seed, task)
            self._goals[task] = [np.asarray(pickle.loads(v.data)["rand_vec"]) for v in variants]
        return self._goals[task]


class MetaWorldAgent:
    """`metaworld.evaluation.MetaLearningAgent` on one served session per sub-env of `envs`
    (see the module docstring), the sessions of all sub-envs stepped as one batch
    (`sdvt_client.batch`: one round trip per `adapt_action` or `eval_action`). `client` or
    `server` (default: SDVT_SERVER) and `model` (may be omitted when the server serves one) pick
    the agent; `seed` is the session seed index, as in `evaluate`. `instances` names each
    sub-env's (task, variant) since the last `init()`, `sessions` are their sessions, and
    `adaptation_returns[i]` lists sub-env i's adaptation episode returns since then."""

    def __init__(
        self,
        envs: Any,
        *,
        model: str | None = None,
        server: str | None = None,
        client: Client | None = None,
        seed: int = 0,
        deterministic: bool = False,
    ):
        self.envs = envs
        self.num_envs = int(envs.num_envs)
        self._own_client = client is None
        self.client = client if client is not None else Client(server)
        self.info = self.client.model(model)
        if not self.info.benchmark.startswith("metaworld:"):
            raise ValueError(f"model {self.info.id} was trained on {self.info.benchmark}, not on Meta-World")
        self.seed, self.deterministic = seed, deterministic
        self._names = InstanceNames(self.info)
        self.batch: SessionBatch | None = None
        self.instances: list[tuple[str, int]] = []
        self.adaptation_returns: list[list[float]] = [[] for _ in range(self.num_envs)]
        # Per sub-env: the reward of its last transition, not yet encoded (None: none pending),
        # and whether that transition ended the episode.
        self._reward: list[float | None] = [None] * self.num_envs
        self._ended = [False] * self.num_envs
        self._return = [0.0] * self.num_envs
        self._reset_since_act = [False] * self.num_envs

    @property
    def sessions(self) -> list[Session]:
        return [] if self.batch is None else list(self.batch.sessions)

    # --- MetaLearningAgent ------------------------------------------------------------------

    def init(self) -> None:
        """New sessions on the (task, variant) each sub-env holds now (called by the harness
        after `sample_tasks`)."""
        self._open()
        self.adaptation_returns = [[] for _ in range(self.num_envs)]

    def adapt_action(self, observations: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The action for each sub-env's observation, encoding the transition `step` reported."""
        obs = self._check(observations)
        return self._act(obs, acting=False).astype(np.float64), {}

    def step(self, timestep: Any) -> None:
        """The rewards and episode ends of the actions just taken (a `metaworld.evaluation.Timestep`)."""
        done = np.logical_or(timestep.terminated, timestep.truncated)
        for i in range(self.num_envs):
            reward = float(np.float32(timestep.reward[i]))
            self._reward[i], self._ended[i] = reward, bool(done[i])
            self._return[i] += reward
            if done[i]:
                self.adaptation_returns[i].append(self._return[i])
                self._return[i] = 0.0

    def adapt(self) -> None:
        """Nothing to do: the belief is already the posterior of every adaptation transition."""

    def eval_action(self, observations: np.ndarray) -> np.ndarray:
        """The action for each sub-env's observation from the belief the adaptation left."""
        obs = self._check(observations)
        if any(self._reset_since_act) and self.batch is not None:
            self._follow_task_changes()
        self._reset_since_act = [False] * self.num_envs
        return self._act(obs, acting=True).astype(np.float64)

    def reset(self, env_mask: np.ndarray) -> None:
        """The sub-envs in `env_mask` were reset (their next observation starts an episode)."""
        for i in np.flatnonzero(np.asarray(env_mask, dtype=bool)):
            self._reset_since_act[i] = True

    # --- steps ------------------------------------------------------------------------------

    def _act(self, obs: np.ndarray, *, acting: bool) -> np.ndarray:
        """Every sub-env's step on its observation, in one batch step: the first, else the
        transition `step` reported (in evaluation, the last adaptation transition), else an
        act-only step while acting."""
        if self.batch is None:
            self._open()
        assert self.batch is not None
        rows: dict[int, StepCall] = {}
        for i, session in enumerate(self.batch.sessions):
            reward, self._reward[i] = self._reward[i], None
            if session.next_seq == 0:
                rows[i] = ("first", (obs[i],))
            elif reward is not None:
                rows[i] = ("rollout_end", (obs[i], reward, None)) if self._ended[i] else ("step", (obs[i], reward))
            elif acting:
                rows[i] = ("act", (obs[i],))
            else:
                raise RuntimeError(f"sub-env {i}: adapt_action twice without step() between (the harness calls step)")
        return self.batch.send_rows(rows).action

    # --- sessions and instances -------------------------------------------------------------

    def _seed(self, instance: tuple[str, int]) -> int:
        return session_seed(self.info.benchmark_seed, instance[0], instance[1], self.seed)

    def _open(self) -> None:
        """A batch of new sessions on the instances the sub-envs hold now."""
        self._close_sessions()
        self.instances = self._current_instances()
        seeds = [self._seed(instance) for instance in self.instances]
        self.batch = SessionBatch.create(self.client, seeds, self.info.id, deterministic=self.deterministic)
        self._reward, self._ended = [None] * self.num_envs, [False] * self.num_envs
        self._return = [0.0] * self.num_envs

    def _follow_task_changes(self) -> None:
        """A sub-env reset onto another task (plain `evaluation` with task sampling on reset)
        starts a new session there, in its row of the batch."""
        assert self.batch is not None
        now = self._current_instances()
        for i, (held, current) in enumerate(zip(self.instances, now, strict=True)):
            if self._reset_since_act[i] and held != current:
                self.instances[i] = current
                self.batch.reopen(i, self._seed(current))
                self._reward[i], self._ended[i], self._return[i] = None, False, 0.0

    def _current_instances(self) -> list[tuple[str, int]]:
        return self._names.of(self.envs)

    def _check(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.float32)
        if obs.shape != (self.num_envs, self.info.obs_dim):
            raise ValueError(
                f"observations of shape {obs.shape}, expected ({self.num_envs}, {self.info.obs_dim}) for model "
                f"{self.info.id} (Meta-World's reward-in-observation wrapper is not supported: see "
                "sdvt_client.metaworld)"
            )
        return obs

    def _close_sessions(self) -> None:
        batch, self.batch = self.batch, None
        if batch is not None:
            batch.close(best_effort=True)

    def close(self) -> None:
        self._close_sessions()
        if self._own_client:
            self.client.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
