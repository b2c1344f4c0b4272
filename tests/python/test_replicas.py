"""Replicated serving (docs/replicas.md): real sdvt-server replicas behind a real HAProxy on
loopback (sdvt_client.replicas), routed by the session key; replicas SIGKILLed and SIGTERMed
mid-use; the client's failover checked bit for bit against runs without a failure."""

from __future__ import annotations

import re
import subprocess
import threading
import time

import numpy as np
import pytest
import requests
import sdvt_client as sc
from conftest import OBS_DIM, SMALL, TRAIN_BIN, make_checkpoint
from sdvt_client.replicas import Replicas, haproxy_binary

try:
    haproxy_binary()
except FileNotFoundError as missing:
    pytest.fail(str(missing), pytrace=False)


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("replicas") / "small")


@pytest.fixture
def replicas(tmp_path, small_checkpoint):
    started: list[Replicas] = []

    def start(n: int, checkpoint=small_checkpoint) -> Replicas:
        r = Replicas(n, ["--model", f"m={checkpoint}"], workdir=tmp_path / f"replicas-{len(started)}")
        started.append(r)
        return r

    yield start
    for r in started:
        r.stop()


def meta_episode(client: sc.Client, *, seed: int, steps: int = 60, on_step=None) -> tuple[list, sc.Session]:
    """A meta-episode of 3 rollouts on made-up observations (the same for the same seed); every
    answer, and the session. `on_step(t, session)` runs before step t."""
    rng = np.random.default_rng(seed)
    session = client.create_session(seed=seed)
    answers = [session.first(rng.standard_normal(OBS_DIM))]
    for t in range(1, steps):
        if on_step is not None:
            on_step(t, session)
        obs = rng.standard_normal(OBS_DIM)
        if t % 20 == 0:
            answers.append(session.rollout_end(obs, 0.5, rng.standard_normal(OBS_DIM)))
        else:
            answers.append(session.step(obs, float(rng.uniform())))
    answers.append(session.final(1.0, rng.standard_normal(OBS_DIM)))
    session.close()
    return answers, session


def assert_identical(ours: list, theirs: list) -> None:
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs, strict=True):
        for name in ["action", "action_raw"]:
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None and y is None) or x.tobytes() == y.tobytes(), name
        for name in ["omega", "mu", "logvar"]:
            assert getattr(a.belief, name).tobytes() == getattr(b.belief, name).tobytes(), name
        assert (a.seq, a.steps, a.rollouts, a.finished) == (b.seq, b.steps, b.rollouts, b.finished)


@pytest.mark.parametrize("streaming", [True, False], ids=["stream", "unary"])
@pytest.mark.parametrize("kill_at", [5, 20, 41], ids=["mid-rollout", "at-rollout-end", "after-snapshot"])
def test_a_session_whose_replica_is_killed_continues_on_another_with_identical_answers(replicas, streaming, kill_at):
    r = replicas(3)
    with sc.Client(r.grpc, timeout=10, streaming=streaming) as client:
        undisturbed, session = meta_episode(client, seed=11)
        assert session.failover is not None and session.failovers == 0  # on: the proxy says replicated
        slots = []

        def kill(t: int, session: sc.Session) -> None:
            if t == kill_at:
                slots.append(r.sticky_slot(session.key))
                r.replicas[slots[0]].proc.kill()  # SIGKILL; the proxy notices within about 0.5 s

        moved, session = meta_episode(client, seed=11, on_step=kill)
    assert session.failovers == 1
    assert r.sticky_slot(session.key) not in (None, slots[0])
    assert_identical(moved, undisturbed)


def test_a_replica_that_answers_differently_is_refused_with_data_loss(replicas):
    r = replicas(1)
    # The second replica runs every batch on libtorch, whose bits differ from the dense copy's
    # (docs/serving.md, "Determinism"): a replay there cannot match.
    with sc.Client(r.grpc, timeout=10) as client:
        session = client.create_session(seed=3)
        rng = np.random.default_rng(0)
        session.first(rng.standard_normal(OBS_DIM))
        session.step(rng.standard_normal(OBS_DIM), 0.1)
        r.add(["--dense-max-batch", "0"])
        r.kill(1)
        with pytest.raises(sc.SdvtError) as err:
            session.step(rng.standard_normal(OBS_DIM), 0.1)
    assert err.value.code == "DATA_LOSS" and "replayed on another replica" in err.value.message


def test_without_failover_a_killed_replica_is_an_error(replicas):
    r = replicas(2)
    with sc.Client(r.grpc, timeout=10, failover=False) as client:
        session = client.create_session(seed=3)
        session.first(np.zeros(OBS_DIM))
        r.kill(r.sticky_slot(session.key))
        with pytest.raises(sc.SdvtError) as err:
            session.step(np.zeros(OBS_DIM), 0.0)
    assert err.value.code in {"CANCELLED", "UNAVAILABLE", "NOT_FOUND"}


def test_a_restore_reaches_the_live_sessions_replica_and_its_stale_writer_is_refused(replicas):
    """The split-brain case: a restore of a live session through the proxy lands on the replica
    that holds it (the snapshot carries the routing key), so the older writer's next step is a
    stale epoch there instead of a second copy of the session on another replica."""
    r = replicas(2)
    # Failover off: a stale writer must fail, not move. Eight sessions: a restore routed at
    # random would have reached the other replica for about half of them. The stale writer
    # steps unary: on a stream, HAProxy sometimes resets the stream (CANCELLED) before the
    # server's status reaches the client.
    with sc.Client(r.grpc, timeout=10, failover=False) as client:
        slots = set()
        for seed in range(8):
            writer = client.create_session(seed=seed, streaming=False)
            writer.first(np.zeros(OBS_DIM))
            restored = client.restore_session(writer.snapshot())
            assert restored.key == writer.key and restored.epoch == writer.epoch + 1
            restored.step(np.ones(OBS_DIM), 0.5)
            with pytest.raises(sc.SdvtError) as stale:
                writer.step(np.ones(OBS_DIM), 0.5)
            assert stale.value.code == "FAILED_PRECONDITION" and "stale epoch 1" in stale.value.message
            assert restored.info().steps == 1, "one transition, the restored one's: the stale step was not taken"
            slots.add(r.sticky_slot(restored.key))
            restored.close()
            writer.close(best_effort=True)
        assert slots == {1, 2}, "sessions on both replicas"


def test_adding_a_replica_keeps_open_sessions_on_their_replica(replicas):
    r = replicas(2)
    # Failover off: a session routed anywhere but its replica would fail (NOT_FOUND).
    with sc.Client(r.grpc, timeout=10, failover=False) as client:
        sessions = [client.create_session(seed=s) for s in range(24)]
        for s in sessions:
            s.first(np.zeros(OBS_DIM))
        before = {s.key: r.sticky_slot(s.key) for s in sessions}
        assert set(before.values()) == {1, 2}
        added = r.add()
        for s in sessions:
            for _ in range(3):
                s.step(np.ones(OBS_DIM), 0.5)
            assert s.info().steps == 3
        assert {s.key: r.sticky_slot(s.key) for s in sessions} == before
        # New sessions reach the new replica too ((2/3)^30 ~ 5e-6 that none would).
        fresh = [client.create_session(seed=100 + s) for s in range(30)]
        assert added in {r.sticky_slot(s.key) for s in fresh}
        for s in sessions + fresh:
            s.close()


def test_a_draining_replica_gets_no_new_sessions_while_its_open_stream_finishes(replicas):
    r = replicas(2)
    with sc.Client(r.grpc, timeout=10) as client:
        session = client.create_session(seed=5)
        session.first(np.zeros(OBS_DIM))
        slot = r.sticky_slot(session.key)
        draining = r.drain(slot)  # SIGTERM: not ready, then at most 10 s for open requests
        r._wait(lambda: r.server_states()[slot] == "down", f"HAProxy to stop routing to r{slot}")
        fresh = [client.create_session(seed=50 + s) for s in range(10)]
        assert {r.sticky_slot(s.key) for s in fresh} == {3 - slot}
        # The open stream still reaches the draining replica: no failover yet.
        for _ in range(5):
            session.step(np.ones(OBS_DIM), 0.5)
        assert session.failovers == 0 and draining.proc.poll() is None
        for s in fresh:
            s.close()
        session.close()
    assert draining.proc.wait(timeout=20) == 0


TASKS = ["reach-v3", "push-v3"]


@pytest.fixture(scope="module")
def metaworld_shaped_checkpoint(tmp_path_factory):
    """An untrained checkpoint with Meta-World's shapes and 100-step rollouts (so that a kill
    lands inside a trial)."""
    out = tmp_path_factory.mktemp("mw-shaped") / "ckpt"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "39", "--action-dim", "4", "--profile", "cpu", *SMALL]
    cmd += ["--set", "max_episode_steps=100", "--set", "max_rollouts_per_task=2", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True)
    return out


def metric(replica: sc.LocalServer, name: str) -> float:
    text = requests.get(f"{replica.base}/metrics", timeout=5).text
    return sum(float(v) for v in re.findall(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, re.MULTILINE))


@pytest.mark.slow
def test_an_evaluation_survives_a_replica_killed_midway(replicas, metaworld_shaped_checkpoint):
    r = replicas(3, metaworld_shaped_checkpoint)
    kwargs = {"tasks": TASKS, "workers": 2, "server": r.grpc, "progress": False}
    undisturbed = sc.evaluate("ML10", "train", range(2), **kwargs)
    killed: list[tuple[int, float]] = []

    def kill_a_busy_replica() -> None:
        # Once trials are under way: SIGKILL a replica that holds an open session.
        start = sum(metric(s, "sdvt_steps_total") for s in r.replicas.values())
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            steps = sum(metric(s, "sdvt_steps_total") for s in r.replicas.values())
            for slot, server in list(r.replicas.items()):
                open_sessions = metric(server, "sdvt_model_open_sessions")
                if steps - start >= 150 and open_sessions >= 1:
                    server.proc.kill()
                    killed.append((slot, open_sessions))
                    break
            time.sleep(0.005)

    killer = threading.Thread(target=kill_a_busy_replica)
    killer.start()
    disturbed = sc.evaluate("ML10", "train", range(2), **kwargs)
    killer.join()
    assert killed, "no replica was killed"
    restored = sum(metric(s, "sdvt_sessions_restored_total") for slot, s in r.replicas.items() if slot != killed[0][0])
    for ours, theirs in zip(disturbed.tasks, undisturbed.tasks, strict=True):
        assert ours.task == theirs.task
        for a, b in zip(ours.episodes, theirs.episodes, strict=True):
            for key in ["variant", "rollout_success", "rollout_returns", "final_omega"]:
                assert a[key] == b[key], key
    print(f"killed r{killed[0][0]} with {killed[0][1]:.0f} open sessions; {restored:.0f} sessions restored elsewhere")
