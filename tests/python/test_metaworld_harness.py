"""Meta-World's own evaluation harness (`metaworld.evaluation`) driving a served agent through
`sdvt_client.metaworld.MetaWorldAgent`, on real ML10 vector envs as Meta-World builds them
(`gym.make_vec("Meta-World/ML10-test")`, SAME_STEP autoreset) against a real sdvt-server."""

from __future__ import annotations

import gymnasium as gym
import metaworld  # noqa: F401 (registers the Meta-World envs)
import numpy as np
import pytest
import sdvt_client as sc
from metaworld.evaluation import evaluation, metalearning_evaluation
from sdvt_client.metaworld import MetaWorldAgent

H = 10  # the tiny Meta-World checkpoint's horizon (conftest.TINY_METAWORLD)
A, E = 2, 2  # adaptation and evaluation episodes per goal


def ml10_test(seed: int, **kwargs):
    """ML10's test split with one sub-env per task, episodes of H steps."""
    return gym.make_vec("Meta-World/ML10-test", seed=seed, meta_batch_size=5, max_episode_steps=H, **kwargs)


class RecordingAgent(MetaWorldAgent):
    """Keeps each evaluation round's instances and adaptation returns (the harness reports only
    means over rounds)."""

    rounds: list[tuple[list[tuple[str, int]], list[list[float]]]]

    def adapt(self) -> None:
        super().adapt()
        self.rounds = [*getattr(self, "rounds", []), (list(self.instances), [list(r) for r in self.adaptation_returns])]


def play_like_the_harness(client, info, task, variant):
    """The adapter's protocol played directly on the instance as `evaluate` builds it: A
    adaptation episodes of H steps encoded, each rollout end without s_H; then E evaluation
    episodes that end on success, acted on with act-only steps (the first evaluation action also
    encodes the last adaptation transition). Returns the adaptation returns, the evaluation
    returns and successes."""
    env = sc.envs.MetaWorldTask(info, task, variant)
    seed = sc.session_seed(info.benchmark_seed, task, variant, 0)
    adaptation, returns, successes = [], [], []
    with client.create_session(info.id, seed=seed) as session:
        obs, _ = env.reset()
        out = session.first(obs)
        reward = None
        for episode in range(A + E):
            evaluating = episode >= A
            ret, success = 0.0, False
            for t in range(H):
                obs, r, _, _, step_info = env.step(out.action)
                reward = float(np.float32(r))
                ret += reward
                success |= float(step_info["success"]) > 0.0
                if t + 1 == H or (evaluating and success):
                    break
                out = session.act(obs) if evaluating else session.step(obs, reward)
            obs, _ = env.reset()
            if evaluating:
                returns.append(ret)
                successes.append(success)
                out = session.act(obs)
            else:
                adaptation.append(ret)
                out = session.rollout_end(obs, reward, None)
    return adaptation, returns, successes


def test_metalearning_evaluation_on_served_sessions_equals_the_protocol_played_directly(metaworld_server):
    """`metalearning_evaluation` exactly as Meta-World documents it, two rounds of newly sampled
    goals: its success rates and returns equal those of the adapter's protocol played on the same
    (task, variant)s with the same session seeds through `Session` (every adaptation episode's
    return too); until the first rollout end both give `evaluate(protocol="metaworld-v3")`'s steps
    (the first adaptation episode's return is the same), after it they differ by design (s'_0
    encoded for s_H, no encoding in the evaluation episodes: sdvt_client.metaworld)."""
    with sc.Client(metaworld_server.grpc) as client:
        info = client.model()
        envs = ml10_test(info.benchmark_seed)
        with RecordingAgent(envs, client=client) as agent:
            mean_success, mean_return, per_task = metalearning_evaluation(
                agent, envs, num_evals=2, adaptation_episodes=A, evaluation_episodes=E
            )
            sessions = agent.sessions
        assert all(s.closed for s in sessions)
        envs.close()
        assert len(agent.rounds) == 2 and {t for t, _ in agent.rounds[0][0]} == set(per_task)

        success_by_task: dict[str, list[float]] = {task: [] for task in per_task}
        round_success, round_return = [], []
        for instances, adaptation_returns in agent.rounds:
            rates, returns = [], []
            for (task, variant), recorded in zip(instances, adaptation_returns, strict=True):
                adaptation, evaluation_returns, successes = play_like_the_harness(client, info, task, variant)
                np.testing.assert_allclose(recorded, adaptation, rtol=1e-5)
                rate = sum(successes) / E
                success_by_task[task].append(rate)
                rates.append(rate)
                returns.extend(evaluation_returns)
            round_success.append(np.mean(rates))
            round_return.append(np.mean(returns))
    assert mean_success == pytest.approx(np.mean(round_success))
    assert mean_return == pytest.approx(np.mean(round_return), rel=1e-5)
    for task, rate in per_task.items():
        assert rate == pytest.approx(np.mean(success_by_task[task])), task

    # Where the protocols coincide: the first adaptation episode equals evaluate's.
    instances, adaptation_returns = agent.rounds[0]
    for (task, variant), recorded in zip(instances[:2], adaptation_returns[:2], strict=True):
        table = sc.evaluate(
            "ML10", "test", [variant], protocol="metaworld-v3", workers=1, tasks=[task],
            server=metaworld_server.grpc, adaptation_episodes=A, evaluation_episodes=E, progress=False,
        )  # fmt: skip
        (episode,) = table.tasks[0].episodes
        assert episode["adaptation_returns"][0] == pytest.approx(recorded[0], rel=1e-5), task


def test_plain_evaluation_acts_from_the_prior_and_encodes_nothing(metaworld_server):
    """Meta-World's `evaluation(agent, envs)` without adaptation: sessions open on first use and
    act from the prior; nothing is ever encoded (no rewards reach the agent)."""
    with sc.Client(metaworld_server.grpc) as client:
        info = client.model()
        envs = ml10_test(info.benchmark_seed)
        envs.call("toggle_sample_tasks_on_reset", False)
        with MetaWorldAgent(envs, client=client) as agent:
            with pytest.raises(ValueError, match="sample_tasks"):
                agent.eval_action(np.zeros((5, info.obs_dim)))
            envs.call("sample_tasks")
            success, _, per_task, returns = evaluation(agent, envs, num_episodes=1)
            infos = [s.info() for s in agent.sessions]
        envs.close()
    assert set(per_task) == {t for t, _ in agent.instances} and all(len(r) == 1 for r in returns.values())
    assert all(i.steps == 0 and i.rollouts == 0 and i.next_seq >= H for i in infos)
    assert 0.0 <= success <= 1.0


def test_vector_envs_the_agent_cannot_serve_are_refused_saying_why(metaworld_server):
    with sc.Client(metaworld_server.grpc) as client:
        info = client.model()
        other_seed = ml10_test(info.benchmark_seed + 1)
        other_seed.call("sample_tasks")
        with pytest.raises(ValueError, match=f"seed={info.benchmark_seed}"):
            MetaWorldAgent(other_seed, client=client).init()
        other_seed.close()
        rewards_in_obs = ml10_test(info.benchmark_seed, recurrent_info_in_obs=True)
        rewards_in_obs.call("sample_tasks")
        obs, _ = rewards_in_obs.reset()
        with MetaWorldAgent(rewards_in_obs, client=client) as agent:
            agent.init()
            with pytest.raises(ValueError, match="reward-in-observation"):
                agent.adapt_action(obs)
        rewards_in_obs.close()


_EVALUATED: dict[tuple, sc.EvalTable] = {}


def evaluated(server: str, instances: list[tuple[str, int]]) -> sc.EvalTable:
    """`evaluate` (paper protocol, 2 rollouts) over the tasks and variants of `instances`, once
    per set of instances (the same vector env seed gives the same ones; the checkpoint is the
    session's)."""
    key = tuple(sorted(instances))
    if key not in _EVALUATED:
        _EVALUATED[key] = sc.evaluate(
            "ML10", "test", sorted({v for _, v in instances}), tasks=sorted({t for t, _ in instances}), n_roll=2,
            workers=1, server=server, progress=False,
        )  # fmt: skip
    return _EVALUATED[key]


@pytest.mark.parametrize(
    ("episode_steps", "vectorization", "autoreset"),
    [(H, "sync", "SameStep"), (None, "sync", "SameStep"), (H, "async", "NextStep")],
    ids=["same-step-episodes-of-H", "same-step-longer-episodes", "async-next-step"],
)
def test_rollout_vector_on_meta_worlds_own_vector_envs_equals_evaluate(
    metaworld_server, episode_steps, vectorization, autoreset
):
    """`rollout_vector` on ML10-test as Meta-World builds it: each sub-env's result is named
    after the (task, variant) it holds, seeded as `evaluate` seeds that trial, and equals
    `evaluate`'s episode bit for bit: with episodes of H steps (s_H from `infos["final_obs"]`),
    with Meta-World's own 500-step episodes (the rollout ends at H and the sub-env is reset), and
    with NEXT_STEP autoreset in subprocesses. Task sampling on reset is as it was afterwards."""
    with sc.Client(metaworld_server.grpc) as client:
        info = client.model()
    kwargs = {} if episode_steps is None else {"max_episode_steps": episode_steps}
    envs = gym.make_vec(
        "Meta-World/ML10-test", seed=info.benchmark_seed, meta_batch_size=5, vector_strategy=vectorization,
        autoreset_mode=gym.vector.AutoresetMode(autoreset), **kwargs,
    )  # fmt: skip
    try:
        sampling = envs.get_attr("sample_tasks_on_reset")
        results = sc.rollout_vector(envs, server=metaworld_server.grpc, n_roll=2)
        assert envs.get_attr("sample_tasks_on_reset") == sampling
    finally:
        envs.close()
    instances = [(r.task, r.variant) for r in results]
    assert len({t for t, _ in instances}) == 5 and all(r.split == "test" for r in results)
    table = evaluated(metaworld_server.grpc, instances)
    for result in results:
        (episode,) = [e for e in table.task(result.task).episodes if e["variant"] == result.variant]
        assert result.seed == sc.session_seed(info.benchmark_seed, result.task, result.variant, 0)
        assert result.rollout_lengths == [H, H], result.task
        assert result.rollout_returns == episode["rollout_returns"], result.task
        assert result.rollout_success == episode["rollout_success"], result.task
        assert result.final_omega.tolist() == episode["final_omega"], result.task


def test_rollout_vector_refuses_sub_envs_of_which_only_some_hold_a_task(metaworld_server):
    envs = ml10_test(0, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs.call("toggle_sample_tasks_on_reset", False)
    envs.envs[2].get_wrapper_attr("sample_tasks")()
    try:
        with pytest.raises(ValueError, match=r"sub-envs \[0, 1, 3, 4\] hold no task .*sample_tasks"):
            sc.rollout_vector(envs, server=metaworld_server.grpc, n_roll=1)
    finally:
        envs.close()
