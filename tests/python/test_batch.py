"""Batches of sessions (sdvt_client.batch): N sessions stepped with arrays over one stream, sync
and asyncio, against a real sdvt-server; every answer equals that of the same session stepped on
its own."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import sdvt_client as sc
from conftest import ACTION_DIM, OBS_DIM
from sdvt_client.aio import AsyncSessionBatch
from sdvt_client.batch import BatchStepError, SessionBatch

SEEDS = [11, 12, 13, 14]


@pytest.fixture
def server(start_server, checkpoint):
    return start_server("--model", f"m={checkpoint}")


def script(n: int) -> list[tuple[list[str | None], dict]]:
    """A fixed sequence of mixed batch steps over `n` rows: kinds per row and their arrays.
    Row 1 sits out two rounds; rows end rollouts with and without s_H, act, and end."""
    rng = np.random.default_rng(0)

    def obs() -> np.ndarray:
        return rng.normal(size=(n, OBS_DIM)).astype(np.float32)

    def rewards() -> np.ndarray:
        return rng.normal(size=n).astype(np.float32)

    rounds: list[tuple[list[str | None], dict]] = [(["first"] * n, {"obs": obs()})]
    rounds.append((["step"] * n, {"obs": obs(), "reward": rewards()}))
    rounds.append((["step", None, "act", "step"], {"obs": obs(), "reward": rewards()}))
    rounds.append(
        (
            ["rollout_end", None, "rollout_end", "step"],
            {
                "obs": obs(),
                "reward": rewards(),
                "terminal_obs": obs(),
                "missing": np.array([False, False, True, False]),
            },
        )
    )
    rounds.append((["step", "step", "act", "final"], {"obs": obs(), "reward": rewards(), "terminal_obs": obs()}))
    rounds.append((["final", "final", "final", None], {"reward": rewards(), "terminal_obs": obs()}))
    return rounds


def play_alone(session: sc.Session, i: int, rounds) -> list[sc.StepResult | None]:
    """Row i of `rounds` on one session, step by step."""
    out = []
    for kinds, arrays in rounds:
        kind = kinds[i]
        if kind is None:
            out.append(None)
            continue
        o, r, t = (arrays.get(name) for name in ("obs", "reward", "terminal_obs"))
        if kind in ("first", "act"):
            args = (o[i],)
        elif kind == "step":
            args = (o[i], r[i])
        elif kind == "rollout_end":
            args = (o[i], r[i], None if arrays["missing"][i] else t[i])
        else:
            args = (r[i], t[i])
        out.append(getattr(session, kind)(*args))
    return out


def assert_same(batch_result: sc.batch.BatchResult, i: int, alone: sc.StepResult | None) -> None:
    got = batch_result.results[i]
    if alone is None:
        assert got is None and not batch_result.mask[i]
        assert np.isnan(batch_result.action[i]).all() and batch_result.steps[i] == -1
        return
    assert batch_result.mask[i] and (got.seq, got.steps, got.rollouts, got.finished) == (
        alone.seq,
        alone.steps,
        alone.rollouts,
        alone.finished,
    )
    for name in ("omega", "mu", "logvar"):
        np.testing.assert_array_equal(getattr(got.belief, name), getattr(alone.belief, name))
        np.testing.assert_array_equal(getattr(batch_result, name)[i], getattr(alone.belief, name))
    if alone.action is None:
        assert got.action is None and np.isnan(batch_result.action[i]).all()
    else:
        np.testing.assert_array_equal(got.action, alone.action)
        np.testing.assert_array_equal(batch_result.action[i], alone.action)
        np.testing.assert_array_equal(batch_result.action_raw[i], alone.action_raw)


def test_a_batch_of_mixed_steps_answers_as_each_session_alone(server):
    rounds = script(len(SEEDS))
    with sc.Client(server.grpc) as client:
        alone = []
        for i, seed in enumerate(SEEDS):
            with client.create_session(seed=seed) as session:
                alone.append(play_alone(session, i, rounds))
        with SessionBatch.create(client, SEEDS) as batch:
            assert len(batch) == len(SEEDS) and len(set(batch.ids)) == len(SEEDS)
            assert [s.seed for s in batch.sessions] == SEEDS
            for t, (kinds, arrays) in enumerate(rounds):
                out = batch.send(kinds, arrays.get("obs"), arrays.get("reward"), arrays.get("terminal_obs"),
                                 missing=arrays.get("missing"))  # fmt: skip
                assert out.action.shape == (len(SEEDS), ACTION_DIM) and out.latency_s > 0
                for i in range(len(SEEDS)):
                    assert_same(out, i, alone[i][t])
            # The sessions are ordinary ones: each says where it stands.
            assert [s.info().finished for s in batch.sessions] == [True] * len(SEEDS)


def test_the_uniform_calls_and_masks(server):
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(3, OBS_DIM)).astype(np.float32)
    with sc.Client(server.grpc) as client:
        with client.create_session(seed=SEEDS[2]) as session:
            first = session.first(obs[2])
            stepped = session.step(obs[1], 0.5)
            acted = session.act(obs[0])
        with SessionBatch.create(client, SEEDS[:3]) as batch:
            out = batch.first(obs)
            np.testing.assert_array_equal(out.action[2], first.action)
            out = batch.step(np.stack([obs[1]] * 3), np.full(3, 0.5, np.float32), mask=[False, True, True])
            np.testing.assert_array_equal(out.action[2], stepped.action)
            assert out.mask.tolist() == [False, True, True] and out.steps.tolist() == [-1, 1, 1]
            assert [s.next_seq for s in batch.sessions] == [1, 2, 2]
            out = batch.act(np.stack([obs[0]] * 3), mask=np.array([False, False, True]))
            np.testing.assert_array_equal(out.action[2], acted.action)
            out = batch.rollout_end(obs, np.zeros(3), None, mask=[False, True, False])
            assert out.rollouts.tolist() == [-1, 1, -1]
            out = batch.final(np.zeros(3), obs)
            assert out.finished.all() and np.isnan(out.action).all()


def test_bad_rows_are_refused_and_a_refused_step_names_the_rows_left(server):
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(3, OBS_DIM)).astype(np.float32)
    with sc.Client(server.grpc) as client, SessionBatch.create(client, SEEDS[:3]) as batch:
        with pytest.raises(ValueError, match="obs has 2 rows and the batch 3 sessions"):
            batch.first(obs[:2])
        with pytest.raises(ValueError, match="mask of shape"):
            batch.first(obs, mask=[True])
        with pytest.raises(ValueError, match="row 0: a `step` step needs obs and reward"):
            batch.send(["step", None, None], obs)
        with pytest.raises(ValueError, match="unknown step kind 'jump'"):
            batch.send(["jump", None, None], obs)
        batch.first(obs)
        # Row 1's observation has the wrong size: the server refuses it and ends the stream.
        bad = [obs[0], obs[1][:3], obs[2]]
        with pytest.raises(BatchStepError) as err:
            batch.step(bad, np.zeros(3))
        assert err.value.code == "INVALID_ARGUMENT" and 1 in err.value.unanswered
        answered = [i for i in range(3) if err.value.answered.mask[i]]
        assert sorted(answered + err.value.unanswered) == [0, 1, 2]
        for i in answered:
            assert batch.sessions[i].next_seq == 2
        # The next batch step opens another stream; the sessions not answered resend their step.
        retry = [None if i in answered else "step" for i in range(3)]
        out = batch.send(retry, obs, np.zeros(3))
        assert [s.next_seq for s in batch.sessions] == [2, 2, 2] and out.mask.sum() == len(err.value.unanswered)
    with pytest.raises(ValueError, match="at least one session"):
        SessionBatch.create(sc.Client(server.grpc), [])


def test_a_batch_creation_that_fails_closes_the_sessions_it_made(start_server, checkpoint):
    """With room for 3 sessions, a batch of 4 fails (RESOURCE_EXHAUSTED) and leaves none open,
    so that a batch of 3 fits afterwards."""
    server = start_server("--model", f"m={checkpoint}", "--max-sessions", "3")
    with sc.Client(server.grpc) as client:
        with pytest.raises(sc.SdvtError) as err:
            SessionBatch.create(client, SEEDS)
        assert err.value.code == "RESOURCE_EXHAUSTED", err.value
        with SessionBatch.create(client, SEEDS[:3]) as batch:
            assert len(batch) == 3
        with pytest.raises(sc.SdvtError) as err:
            SessionBatch.create(client, [1, 2], model="no-such-model")
        assert err.value.code == "NOT_FOUND" and err.value.field == "model"


def test_the_asyncio_batch_answers_as_the_sync_one(server):
    rounds = script(len(SEEDS))

    async def main() -> list:
        answers = []
        async with sc.AsyncClient(server.grpc) as client:
            async with await AsyncSessionBatch.create(client, SEEDS) as batch:
                for kinds, arrays in rounds:
                    answers.append(await batch.send(kinds, arrays.get("obs"), arrays.get("reward"),
                                                    arrays.get("terminal_obs"), missing=arrays.get("missing")))  # fmt: skip
            with pytest.raises(sc.SdvtError, match="NOT_FOUND"):
                await AsyncSessionBatch.create(client, [1], model="no-such-model")
        return answers

    answers = asyncio.run(main())
    with sc.Client(server.grpc) as client:
        for i, seed in enumerate(SEEDS):
            with client.create_session(seed=seed) as session:
                for t, alone in enumerate(play_alone(session, i, rounds)):
                    assert_same(answers[t], i, alone)


def test_reopening_a_row_gives_it_a_new_session_and_leaves_the_others(server):
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(3, OBS_DIM)).astype(np.float32)
    with sc.Client(server.grpc) as client:
        with client.create_session(seed=99) as alone:
            fresh = alone.first(obs[1])
        with SessionBatch.create(client, SEEDS[:3]) as batch:
            batch.first(obs)
            batch.step(obs, np.zeros(3))
            old = batch.sessions[1]
            new = batch.reopen(1, 99)
            assert old.closed and batch.sessions[1] is new and new.seed == 99 and new.id != old.id
            out = batch.send(["step", "first", "step"], obs, np.zeros(3))
            np.testing.assert_array_equal(out.action[1], fresh.action)
            assert out.steps.tolist() == [2, 0, 2] and [s.next_seq for s in batch.sessions] == [3, 1, 3]
