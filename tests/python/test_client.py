"""sdvt_client against a real sdvt-server on loopback and real Meta-World v3: rollouts, MCAP logs
read back with the official reader, compositions, evaluation equal to the trainer's own (in
processes and on a local Ray), Gymnasium envs, and server errors as exceptions."""

from __future__ import annotations

import asyncio
import csv
import functools
import io
import json
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import sdvt_client as sc
from conftest import REPO, SMALL, TRAIN_BIN, freeze
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set
from sdvt_client import aio
from sdvt_client._proto import policy_pb2 as pb
from sdvt_client.aio import AsyncClient

H, N_ROLL = 10, 2  # the tiny Meta-World checkpoint's horizon and rollouts


class Spy:
    """Records what the env returned and the actions it was given; `on_step(n)` runs after step n."""

    def __init__(self, env, on_step=None):
        self.env, self.observation_space, self.action_space = env, env.observation_space, env.action_space
        self.spec = gym.envs.registration.EnvSpec(env.task)  # the name the rollout reports
        self.resets, self.steps, self.actions, self.on_step = [], [], [], on_step

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.resets.append(np.asarray(obs, dtype=np.float32))
        return obs, info

    def step(self, action):
        self.actions.append(np.array(action, dtype=np.float32))
        out = self.env.step(action)
        self.steps.append((np.asarray(out[0], dtype=np.float32), np.float32(out[1]), float(out[4]["success"])))
        if self.on_step is not None:
            self.on_step(len(self.steps))
        return out


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def metaworld_env(server, task, variant, on_step=None):
    with sc.Client(server.grpc) as client:
        info = client.model()
    return Spy(sc.envs.MetaWorldTask(info, task, variant), on_step)


def test_session_seed_matches_the_core():
    # The golden value the Rust core checks too (core/src/noise.rs).
    assert sc.session_seed(7, "pick-place", 3, 2) == 4505362016042228034


def test_rollout_result_and_mcap_read_back_with_the_official_reader(metaworld_server, tmp_path):
    path = tmp_path / "reach.mcap"
    spy = metaworld_env(metaworld_server, "reach-v3", 1)
    result = sc.rollout(lambda: spy, 1, server=metaworld_server.grpc, n_roll=N_ROLL, mcap_path=path)
    assert result.task == "reach-v3" and result.split == "train" and result.variant == 1
    assert result.seed == sc.session_seed(0, "reach-v3", 1, 0)
    assert len(result.rollout_returns) == len(result.rollout_success) == N_ROLL
    assert result.final_success == result.rollout_success[-1]
    assert result.omega.shape == (N_ROLL * H + 1, 5)
    np.testing.assert_allclose(result.omega.sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(result.final_omega, result.omega[-1])
    assert result.timings.steps == N_ROLL * H and result.timings.wall_s > 0
    np.testing.assert_allclose(result.rollout_returns[0], sum(float(r) for _, r, _ in spy.steps[:H]), rtol=1e-9)

    # The official reader, protobuf messages decoded from the schemas stored in the file.
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        (meta,) = [m for m in reader.iter_metadata() if m.name == "sdvt"]
        decoded = {"/sdvt/step_record": [], "/sdvt/step_response": [], "/sdvt/env": []}
        for _schema, channel, message, proto in reader.iter_decoded_messages():
            decoded[channel.topic].append((message.sequence, proto))
    # Metadata values are typed JSON.
    values = {k: json.loads(v) for k, v in meta.metadata.items()}
    assert values["model_id"] == "mw" and values["task"] == "reach-v3" and values["deterministic"] is False
    assert values["variant"] == 1 and values["seed"] == result.seed
    assert values["checkpoint_sha256"] == result.checkpoint_sha256
    records = [p for _, p in sorted(decoded["/sdvt/step_record"], key=lambda x: x[0])]
    responses = [p for _, p in sorted(decoded["/sdvt/step_response"], key=lambda x: x[0])]
    assert {r.session_id for r in responses} == {responses[0].session_id} and len(responses[0].session_id) == 32
    # log_time is simulation time (Meta-World steps 12.5 ms), publish_time the wall clock.
    with open(path, "rb") as f:
        times = sorted((m.sequence, m.log_time, m.publish_time) for _, _, m in make_reader(f).iter_messages())
    assert all(log == seq * 12_500_000 for seq, log, _ in times)
    assert all(publish > 1.7e18 for _, _, publish in times)
    env_side = [p for _, p in sorted(decoded["/sdvt/env"], key=lambda x: x[0])]
    assert len(records) == len(responses) == len(env_side) == N_ROLL * H + 1

    # What was sent: s_0, then per env step its obs and reward (rollout ends: terminal + reset obs).
    sent_obs = [spy.resets[0]]
    for t, (obs, reward, _) in enumerate(spy.steps, start=1):
        record = records[t]
        assert record.reward == reward
        if t % H == 0:
            np.testing.assert_array_equal(record.terminal_obs, obs)
            assert record.final == (t == N_ROLL * H) and record.episode_start == (t < N_ROLL * H)
            if t < N_ROLL * H:
                sent_obs.append(spy.resets[t // H])
        else:
            sent_obs.append(obs)
            assert not record.terminal_obs and not record.episode_start
    assert records[0].episode_start and not records[0].HasField("reward")
    np.testing.assert_array_equal([list(r.obs) for r in records if r.obs], sent_obs)
    # What was received: the clipped actions the env got, the raw ones, the beliefs.
    np.testing.assert_array_equal([list(r.action) for r in responses[:-1]], spy.actions)
    np.testing.assert_array_equal([list(r.action) for r in records[:-1]], [list(r.action_raw) for r in responses[:-1]])
    np.testing.assert_array_equal([list(r.belief.omega_y) for r in responses], result.omega)
    assert [e["success"] for e in env_side[1:]] == [s > 0 for _, _, s in spy.steps]

    # The package's reader gives the same values as arrays.
    rec = sc.read_mcap(path)
    assert rec.complete and len(rec) == N_ROLL * H + 1
    np.testing.assert_array_equal(rec.omega, result.omega)
    np.testing.assert_array_equal(rec.action[:-1], np.stack(spy.actions))
    assert np.isnan(rec.obs[-1]).all() and np.isnan(rec.reward[0])


def test_composition_of_a_recorded_file_equals_the_recorded_beliefs(metaworld_server, tmp_path, monkeypatch):
    path = tmp_path / "door.mcap"
    result = sc.rollout("door-close-v3", 2, server=metaworld_server.grpc, n_roll=N_ROLL, mcap_path=path)
    assert result.split == "test"
    # Over gRPC on the rollout's own server, by default.
    from_file = sc.composition(path, server=metaworld_server.grpc)
    np.testing.assert_allclose(from_file.omega, result.omega, atol=1e-5)
    np.testing.assert_allclose(from_file.composition, result.final_omega, atol=1e-5)
    assert from_file.top_subtasks[0][0] == int(np.argmax(result.final_omega))
    assert from_file.checkpoint_sha256 == result.checkpoint_sha256
    # Over REST when given its URL; the same records as a list, with the recorded session seed.
    records = sc.read_mcap(path).trajectory()
    again = sc.composition(records, seed=result.seed, rest=metaworld_server.base, top=2)
    np.testing.assert_array_equal(again.omega, from_file.omega)
    assert len(again.top_subtasks) == 2 and again.checkpoint_sha256 == result.checkpoint_sha256
    # SDVT_REST_URL stands for rest=: the gRPC address given is never dialled.
    monkeypatch.setenv("SDVT_REST_URL", metaworld_server.base)
    via_env = sc.composition(path, server="127.0.0.1:1")
    np.testing.assert_array_equal(via_env.omega, from_file.omega)


def test_composition_of_a_file_from_another_checkpoint_is_refused(metaworld_server, start_server, tmp_path):
    path = tmp_path / "reach.mcap"
    sc.rollout("reach-v3", 0, server=metaworld_server.grpc, n_roll=1, horizon=3, mcap_path=path)
    model_id = sc.read_mcap(path).metadata["model_id"]
    # A second server with the same model id but other weights.
    other = tmp_path / "other"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "39", "--action-dim", "4", "--profile", "cpu", *SMALL]
    subprocess.run([*cmd, "--set", "seed=9", "--out", str(other)], check=True, capture_output=True)
    impostor = start_server("--model", f"{model_id}={other}")
    with pytest.raises(sc.SdvtError) as err:
        sc.composition(path, server=impostor.grpc)
    assert err.value.code == "FAILED_PRECONDITION" and "played by checkpoint" in err.value.message
    with pytest.raises(sc.SdvtError, match="does not know"):
        sc.composition([{"obs": [0.0] * 39, "episode_start": True, "bogus": 1}], server=impostor.grpc)


def _trainer_eval(checkpoint, out, *args):
    cmd = [
        str(TRAIN_BIN),
        "eval",
        str(checkpoint),
        "--split",
        "train",
        "--variants",
        "2",
        "--out",
        str(out),
        "--workers",
        "1",
    ]
    subprocess.run([*cmd, *args], check=True, capture_output=True)
    (report,) = out.glob("*.json")
    return json.loads(report.read_text())


TASKS = ["reach-v3", "push-v3"]


@pytest.mark.parametrize("deterministic", [True, False], ids=["deterministic", "stochastic"])
def test_evaluate_equals_the_trainers_eval(metaworld_server, metaworld_checkpoint, tmp_path, deterministic):
    table = sc.evaluate(
        "ML10", "train", range(2), deterministic=deterministic, workers=2, tasks=TASKS,
        server=metaworld_server.grpc, progress=False,
    )  # fmt: skip
    flags = ["--deterministic"] if deterministic else []
    trainer = _trainer_eval(metaworld_checkpoint, tmp_path / "trainer", *flags)
    assert [t.task for t in table.tasks] == TASKS
    for row in table.tasks:
        (theirs,) = [t for t in trainer["tasks"] if t["task"] == row.task]
        for ours, ref in zip(row.episodes, theirs["episodes"], strict=True):
            assert ours["variant"] == ref["variant"]
            assert ours["rollout_success"] == ref["rollout_success"]
            np.testing.assert_allclose(ours["rollout_returns"], ref["rollout_returns"], rtol=1e-5)
            np.testing.assert_allclose(ours["final_omega"], ref["final_omega"], atol=1e-5)
        for name, value in theirs["scores"].items():
            assert row.scores[name] == pytest.approx(value, rel=1e-5, abs=1e-9), name
    assert table.protocol == "paper" and table.frames == trainer["frames"]
    assert table.versions["metaworld"] == "3.1.1" and "Meta-World 3.1.1" in table.markdown()
    paths = table.save(tmp_path / "client")
    assert all(p.stat().st_size > 0 for p in paths.values())


def test_evaluate_metaworld_v3_protocol_equals_the_trainers(metaworld_server, metaworld_checkpoint, tmp_path):
    table = sc.evaluate(
        "ML10", "train", range(2), protocol="metaworld-v3", workers=2, tasks=TASKS, server=metaworld_server.grpc,
        adaptation_episodes=2, evaluation_episodes=2, progress=False,
    )  # fmt: skip
    trainer = _trainer_eval(
        metaworld_checkpoint, tmp_path / "trainer", "--protocol", "metaworld-v3",
        "--adaptation-episodes", "2", "--evaluation-episodes", "2",
    )  # fmt: skip
    for row in table.tasks:
        (theirs,) = [t for t in trainer["tasks"] if t["task"] == row.task]
        for ours, ref in zip(row.episodes, theirs["instances"], strict=True):
            assert len(ours["adaptation_returns"]) == 2 and len(ours["evaluation_returns"]) == 2
            for key in ["adaptation_success", "evaluation_success", "evaluation_lengths"]:
                assert ours[key] == ref[key], key
            np.testing.assert_allclose(ours["evaluation_returns"], ref["evaluation_returns"], rtol=1e-5)
        assert row.scores["success_rate"] == pytest.approx(theirs["success_rate"])
    assert "metaworld-v3" in table.markdown()


def test_evaluate_on_a_local_ray_equals_processes(metaworld_server):
    kwargs = {"tasks": TASKS, "server": metaworld_server.grpc, "progress": False, "deterministic": True}
    on_ray = sc.evaluate("ML10", "train", range(2), workers=2, ray_address="local", **kwargs)
    in_processes = sc.evaluate("ML10", "train", range(2), workers=2, **kwargs)
    for a, b in zip(on_ray.tasks, in_processes.tasks, strict=True):
        assert [e["rollout_success"] for e in a.episodes] == [e["rollout_success"] for e in b.episodes]
        for x, y in zip(a.episodes, b.episodes, strict=True):
            np.testing.assert_allclose(x["rollout_returns"], y["rollout_returns"], rtol=1e-5)


def test_server_errors_are_exceptions_with_the_servers_code(metaworld_server):
    with sc.Client(metaworld_server.grpc) as client:
        with pytest.raises(sc.SdvtError) as err:
            client.model("no-such-model")
        assert err.value.code == "NOT_FOUND" and "no-such-model" in err.value.message
        session = client.create_session(seed=1)
        with pytest.raises(sc.SdvtError) as err:
            session.first(np.zeros(5, dtype=np.float32))  # the model takes 39 values
        assert err.value.code == "INVALID_ARGUMENT" and "39" in err.value.message
    with pytest.raises(sc.SdvtError) as err:
        sc.composition([{"obs": [0.0] * 39, "episode_start": True, "bogus": 1}], rest=metaworld_server.base)
    assert err.value.http_status == 400 and err.value.code == "INVALID_ARGUMENT"
    assert err.value.field is not None and "bogus" in err.value.field


@pytest.fixture
def pendulum_checkpoint(tmp_path):
    ckpt = tmp_path / "pendulum"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "3", "--action-dim", "1", "--profile", "cpu", *SMALL]
    subprocess.run([*cmd, "--out", str(ckpt)], check=True, capture_output=True)
    return ckpt


@pytest.fixture
def pendulum_server(start_server, pendulum_checkpoint):
    return start_server("--model", f"pendulum={pendulum_checkpoint}")


def test_rollout_of_a_gymnasium_env(pendulum_server, capsys):
    result = sc.rollout(lambda: gym.make("Pendulum-v1"), server=pendulum_server.grpc, n_roll=3, horizon=20, seed=5)
    assert result.task == "Pendulum-v1" and result.split is None and result.seed == 5
    assert len(result.rollout_returns) == 3 and result.omega.shape[0] == 3 * 20 + 1
    capsys.readouterr()
    shown = sc.rollout("Pendulum-v1", server=pendulum_server.grpc, n_roll=3, horizon=20, seed=5, progress=True)
    bar = capsys.readouterr().err
    assert "building Pendulum-v1" in bar and "Pendulum-v1: 3 rollouts of 20 steps" in bar and "60/60" in bar, bar
    assert shown.rollout_returns == result.rollout_returns
    with pytest.raises(ValueError, match="observation size 2 .* expects 3"):
        sc.rollout(gym.make("MountainCarContinuous-v0"), server=pendulum_server.grpc, horizon=5)
    # The mismatch was caught before any session was opened.
    with sc.Client(pendulum_server.grpc) as client:
        assert client._call("GetModel", pb.GetModelRequest(model="pendulum")).open_sessions == 0


def test_server_killed_mid_rollout_gives_a_clear_error_and_a_readable_file(metaworld_server, tmp_path):
    path = tmp_path / "killed.mcap"
    kill_at = H + 4
    spy = metaworld_env(
        metaworld_server, "reach-v3", 0, on_step=lambda n: n == kill_at and metaworld_server.proc.kill()
    )
    with pytest.raises(sc.SdvtError) as err:
        sc.rollout(spy, server=metaworld_server.grpc, n_roll=N_ROLL, mcap_path=path)
    assert err.value.code == "UNAVAILABLE" and "went away" in err.value.message
    with open(path, "rb") as f:
        messages = list(make_reader(f).iter_messages(topics=["/sdvt/step_record"]))
    assert len(messages) == kill_at  # s_0 and every step answered before the kill
    rec = sc.read_mcap(path)
    assert not rec.complete and len(rec) == kill_at and rec.metadata["task"] == "reach-v3"


def test_sdvt_eval_cli_writes_json_markdown_and_heatmap(metaworld_server, tmp_path):
    out = tmp_path / "eval"
    cmd = ["sdvt-eval", "--server", metaworld_server.grpc, "--split", "train", "--tasks", "reach-v3"]
    extra = ["--variants", "2", "--n-roll", "3", "--workers", "1", "--out", str(out)]
    extra += ["--mcap-dir", str(tmp_path / "logs")]
    proc = subprocess.run([*cmd, *extra], check=False, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "| reach-v3 | train | 2 |" in proc.stdout and "trials" in proc.stderr  # the progress bar
    # It says so while the worker builds ML10 and the env, before any trial has finished.
    assert "0/2 [" in proc.stderr and "envs: 1 building, 0 playing; last started: reach-v3 v0" in proc.stderr
    report = json.loads((out / "eval.json").read_text())
    assert report["protocol"] == "paper" and report["tasks"][0]["episodes"][0]["variant"] == 0
    assert report["episodes_per_trial"] == {"rollouts": 3} and report["tasks"][0]["count"] == 2
    assert (out / "composition.png").read_bytes()[:4] == b"\x89PNG"
    # The CSV: one row per task, each score with its 95% interval around it.
    with open(out / "eval.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert row["task"] == "reach-v3" and row["n"] == "2"
    for name in ["final_success", "mean_return"]:
        low, value, high = (float(row[k]) for k in [f"{name}_ci95_low", name, f"{name}_ci95_high"])
        assert low <= value <= high, (name, low, value, high)
    # One MCAP file per trial, the one its episode names, complete.
    logged = sc.read_mcap(report["tasks"][0]["episodes"][0]["mcap_path"])
    assert logged.complete and logged.metadata["task"] == "reach-v3" and len(logged) == 3 * H + 1
    bad = subprocess.run([*cmd[:-2], "--tasks", "nope-v3"], check=False, capture_output=True, text=True)
    assert bad.returncode == 2 and "nope-v3" in bad.stderr


def test_the_shipped_checkpoint_is_served_as_its_provenance_says(start_server):
    shipped = REPO / "models" / "ml10-sdvt-lw"
    provenance = json.loads((shipped / "provenance.json").read_text())
    server = start_server("--model", f"ml10={shipped / 'checkpoint'}")
    with sc.Client(server.grpc) as client:
        info = client.model()
    assert info.checkpoint_sha256 == provenance["checkpoint_sha256"]
    assert info.frames == provenance["frames"] and info.benchmark == "metaworld:ML10"
    assert (info.obs_dim, info.action_dim, info.max_episode_steps) == (39, 4, 500)


def test_the_shipped_native_agent_replays_its_own_evaluation_through_the_server(start_server, tmp_path):
    """The shipped native v2 checkpoint, served: a train task and an unseen test composition
    played through sdvt_client give the episodes its archived final evaluation recorded for
    variant 0 (same session seeds), and their MCAP logs carry camera frames."""
    shipped = REPO / "models" / "native-v2-sdvt-lw"
    provenance = json.loads((shipped / "provenance.json").read_text())
    report = json.loads((shipped / "eval" / "paper.json").read_text())
    server = start_server("--model", f"native-v2={shipped / 'checkpoint'}")
    with sc.Client(server.grpc) as client:
        info = client.model()
    assert info.checkpoint_sha256 == provenance["checkpoint_sha256"] and info.frames == provenance["frames"]
    assert info.versions == provenance["versions"] and info.benchmark == "native"
    for task in ["grasp-press", "push-press"]:
        (recorded,) = [t["episodes"][0] for t in report["tasks"] if t["task"] == task]
        path = tmp_path / f"{task}.mcap"
        result = sc.rollout(
            f"native:{task}", 0, server=server.grpc, n_roll=info.max_rollouts_per_task, mcap_path=path, render_every=50
        )
        assert result.split == ("train" if task in info.train_tasks else "test")
        assert result.rollout_success == recorded["rollout_success"], task
        np.testing.assert_allclose(result.rollout_returns, recorded["rollout_returns"], rtol=1e-5)
        np.testing.assert_allclose(result.final_omega, recorded["final_omega"], atol=1e-5)
        with open(path, "rb") as f:
            topics = [channel.topic for _, channel, _ in make_reader(f).iter_messages()]
        assert topics.count("/camera") == 4 * 100 // 50 + 1, task


def test_async_rollouts_sharing_one_loop_equal_the_sync_rollout(start_server, tmp_path):
    """Two `aio.rollout`s at once on one AsyncClient (a native train task and an unseen
    composition, with MCAP logs): each equals `sdvt_client.rollout` with the same defaults, step
    for step (every action and belief in the logs), and a bad argument fails as in the sync one."""
    shipped = REPO / "models" / "native-v2-sdvt-lw"
    server = start_server("--model", f"native-v2={shipped / 'checkpoint'}")
    tasks = ["native:grasp-press", "native:push-press"]

    async def both():
        async with AsyncClient(server.grpc) as client:
            return await asyncio.gather(
                *(
                    aio.rollout(t, 3, client=client, n_roll=4, mcap_path=tmp_path / f"async-{i}.mcap")
                    for i, t in enumerate(tasks)
                )
            )

    concurrent = asyncio.run(both())
    for i, (task, got) in enumerate(zip(tasks, concurrent, strict=True)):
        want = sc.rollout(task, 3, server=server.grpc, n_roll=4, mcap_path=tmp_path / f"sync-{i}.mcap")
        assert (got.task, got.variant, got.seed, got.split) == (want.task, want.variant, want.seed, want.split)
        assert got.rollout_returns == want.rollout_returns and got.rollout_success == want.rollout_success
        np.testing.assert_array_equal(got.omega, want.omega)
        a, b = sc.read_mcap(tmp_path / f"async-{i}.mcap"), sc.read_mcap(tmp_path / f"sync-{i}.mcap")
        assert a.complete and b.complete and len(a) == len(b) == 4 * 100 + 1
        for name in ["obs", "reward", "action_raw", "omega", "mu", "logvar"]:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    with pytest.raises(ValueError, match="n_roll"):
        asyncio.run(aio.rollout(tasks[0], server=server.grpc, n_roll=0))


def test_a_session_snapshot_continues_on_another_server(pendulum_checkpoint, start_server):
    """Half a trial on one server, snapshot, the rest on a second one with the same snapshot
    key: the same actions and beliefs as the uninterrupted session with the same seed."""
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(12, 3)).astype(np.float32)
    args = ("--model", f"pendulum={pendulum_checkpoint}", "--snapshot-key", "shared by both test servers")
    pendulum_server, other = start_server(*args), start_server(*args)

    def play(session, start, stop):
        out = []
        for t in range(start, stop):
            step = session.first(observations[0]) if t == 0 else session.step(observations[t], 0.1 * t)
            out.append((step.action_raw, step.belief.omega))
        return out

    with sc.Client(pendulum_server.grpc) as client:
        with client.create_session(seed=11) as session:
            whole = play(session, 0, 12)
        first = client.create_session(seed=11)
        head = play(first, 0, 5)
        snapshot = first.snapshot()
    with sc.Client(other.grpc) as client:
        restored = client.restore_session(snapshot)
        assert restored.next_seq == 5 and restored.epoch > first.epoch and restored.seed is None
        with restored:
            tail = play(restored, 5, 12)
    for (a, omega), (b, omega_b) in zip(whole, head + tail, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(omega, omega_b)


@pytest.mark.parametrize("streaming", [True, False], ids=["stream", "unary"])
def test_a_frozen_server_gives_deadline_exceeded_naming_the_step(pendulum_server, streaming):
    pid = pendulum_server.proc.pid
    with sc.Client(pendulum_server.grpc, timeout=1.0, streaming=streaming) as client:
        session = client.create_session("pendulum", seed=1)
        session.first(np.zeros(3))
        freeze(pid)  # frozen: the connection stays open, nothing answers
        try:
            started = time.monotonic()
            with pytest.raises(sc.SdvtError) as err:
                session.step(np.zeros(3), 0.0)
            waited = time.monotonic() - started
        finally:
            os.kill(pid, signal.SIGCONT)
        assert err.value.code == "DEADLINE_EXCEEDED", err.value
        assert "step 1" in err.value.message and session.id in err.value.message
        assert waited < 20, f"the 1 s timeout bounded the wait ({waited:.1f} s), also on a stream"
        session.close(best_effort=True)
        # The server, thawed, serves a new session on the same client.
        fresh = client.create_session("pendulum", seed=2)
        assert fresh.first(np.zeros(3)).action.shape == (1,)
        fresh.close()


class ActionLog(gym.Wrapper):
    """Records the actions the env itself receives."""

    def __init__(self, env):
        super().__init__(env)
        self.received = []

    def step(self, action):
        self.received.append(np.array(action, dtype=np.float64))
        return self.env.step(action)


def test_gymnasium_envs_get_rescaled_actions_seeded_resets_and_their_own_name(pendulum_server, tmp_path):
    grpc_addr = pendulum_server.grpc
    log = ActionLog(gym.make("Pendulum-v1"))
    path = tmp_path / "pendulum.mcap"
    result = sc.rollout(log, server=grpc_addr, n_roll=2, horizon=15, seed=11, mcap_path=path)
    rec = sc.read_mcap(path)
    # Pendulum's torque is in [-2, 2]: the policy's clipped action in [-1, 1] is doubled.
    sent = rec.action[:-1].astype(np.float64)
    np.testing.assert_allclose(np.stack(log.received), 2.0 * sent, rtol=1e-6)
    assert np.abs(np.stack(log.received)).max() > 1.0, "the env sees torques beyond [-1, 1]"
    assert rec.metadata["benchmark"] == "gymnasium:Pendulum-v1" and rec.metadata["task"] == "Pendulum-v1"
    assert (rec.log_time_ns == rec.seq * 50_000_000).all(), "Pendulum steps 50 ms of simulated time"
    as_json = json.loads(json.dumps(result.to_dict()))
    assert as_json["rollout_lengths"] == [15, 15] and len(as_json["omega"]) == 2 * 15 + 1
    assert as_json["mcap_path"] == str(path) and as_json["timings"]["steps"] == 30
    # The same session seed reproduces the meta-episode, its resets included; another does not.
    again = sc.rollout("Pendulum-v1", server=grpc_addr, n_roll=2, horizon=15, seed=11)
    assert again.task == "Pendulum-v1"
    np.testing.assert_array_equal(again.omega, result.omega)
    assert again.rollout_returns == result.rollout_returns
    other = sc.rollout("Pendulum-v1", server=grpc_addr, n_roll=2, horizon=15, seed=12)
    assert other.rollout_returns != result.rollout_returns
    # Without rescaling the env gets the policy's actions as they are.
    raw = ActionLog(gym.make("Pendulum-v1"))
    raw_path = tmp_path / "raw.mcap"
    sc.rollout(raw, server=grpc_addr, n_roll=1, horizon=5, seed=11, rescale_actions=False, mcap_path=raw_path)
    np.testing.assert_array_equal(np.stack(raw.received), sc.read_mcap(raw_path).action[:-1])
    np.testing.assert_allclose(raw.received[0], 0.5 * log.received[0], rtol=1e-6)  # the same first state


def test_spaces_other_than_box_are_refused_saying_what_is_supported(pendulum_server):
    with pytest.raises(TypeError, match="only Box observation and action spaces"):
        sc.rollout("CartPole-v1", server=pendulum_server.grpc, horizon=5)
    vector = gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync")
    with pytest.raises(TypeError, match="VectorEnv: use sdvt_client.rollout_vector"):
        sc.rollout(vector, server=pendulum_server.grpc, horizon=5)


def test_evaluate_at_a_scripts_top_level_fails_at_once_saying_what_to_do(metaworld_server, tmp_path):
    script = tmp_path / "top_level.py"
    script.write_text(
        "import sdvt_client as sc\n"
        f"sc.evaluate('ML10', 'train', range(1), tasks=['reach-v3'], server={metaworld_server.grpc!r}, progress=False)\n"
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode != 0
    assert "if __name__ == '__main__':" in done.stderr.splitlines()[-1], done.stderr[-2000:]


def _obs(t: int) -> np.ndarray:
    return np.array([np.cos(0.3 * t), np.sin(0.3 * t), (0.1 * t) % 1.0], dtype=np.float32)


def test_asyncio_sessions_from_one_loop_give_the_sync_clients_bits(pendulum_server):
    steps = 12

    async def one(client, seed):
        async with await client.create_session("pendulum", seed=seed, streaming=seed % 2 == 0) as session:
            actions = [(await session.first(_obs(0))).action]
            for t in range(1, steps):
                actions.append((await session.step(_obs(t), 0.5)).action)
        return np.stack(actions)

    async def many():
        async with AsyncClient(pendulum_server.grpc) as client:
            assert (await client.model()).id == "pendulum"
            return await asyncio.gather(*[one(client, seed) for seed in range(32)])

    together = asyncio.run(many())
    with sc.Client(pendulum_server.grpc) as client:
        for seed in [0, 1, 30, 31]:
            session = client.create_session("pendulum", seed=seed)
            alone = [session.first(_obs(0)).action] + [session.step(_obs(t), 0.5).action for t in range(1, steps)]
            session.close()
            # 32 sessions batched together give each the bits it gets alone (docs/serving.md, "Determinism").
            np.testing.assert_array_equal(together[seed], np.stack(alone))


def test_an_asyncio_step_on_a_frozen_server_gives_deadline_exceeded(pendulum_server):
    pid = pendulum_server.proc.pid

    async def frozen():
        async with AsyncClient(pendulum_server.grpc, timeout=1.0) as client:
            session = await client.create_session("pendulum", seed=3)
            await session.first(_obs(0))
            freeze(pid)
            try:
                with pytest.raises(sc.SdvtError) as err:
                    await session.step(_obs(1), 0.0)
            finally:
                os.kill(pid, signal.SIGCONT)
            await session.close(best_effort=True)
            return err.value

    error = asyncio.run(frozen())
    assert error.code == "DEADLINE_EXCEEDED" and "step 1" in error.message


def test_read_only_calls_are_retried_on_unavailable_and_session_calls_never(tmp_path):
    """The client's retry policy against a gRPC server of the same service that answers
    UNAVAILABLE to the first two GetModel calls and to every CreateSession."""
    from concurrent import futures

    import grpc
    from sdvt_client._proto import policy_pb2_grpc as pb_grpc

    calls = {"GetModel": 0, "CreateSession": 0}

    class Flaky(pb_grpc.PolicyServiceServicer):
        def GetModel(self, request, context):
            calls["GetModel"] += 1
            if calls["GetModel"] <= 2:
                context.abort(grpc.StatusCode.UNAVAILABLE, "restarting")
            return pb.ModelInfo(id="m")

        def CreateSession(self, request, context):
            calls["CreateSession"] += 1
            context.abort(grpc.StatusCode.UNAVAILABLE, "restarting")

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    pb_grpc.add_PolicyServiceServicer_to_server(Flaky(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with sc.Client(f"127.0.0.1:{port}", timeout=10.0) as client:
            assert client.model().id == "m" and calls["GetModel"] == 3, calls
            with pytest.raises(sc.SdvtError) as err:
                client.create_session(seed=1)
            assert err.value.code == "UNAVAILABLE" and calls["CreateSession"] == 1, calls
    finally:
        server.stop(grace=None)


def test_evaluate_over_gymnasium_env_ids_with_variants_as_seeds(pendulum_server, tmp_path):
    grpc_addr = pendulum_server.grpc
    kwargs = {"tasks": ["Pendulum-v1"], "server": grpc_addr, "n_roll": 2, "progress": False, "workers": 1}
    table = sc.evaluate("gymnasium", "all", [0, 7, 123], **kwargs)
    (row,) = table.tasks
    assert row.task == "Pendulum-v1" and row.split == "gymnasium" and row.count == 3
    assert "Gymnasium" in table.markdown() and "3 variants per task (a variant is a seed)" in table.markdown()
    # Each trial is the rollout of the same env, variant and session seed.
    for episode in row.episodes:
        alone = sc.rollout("Pendulum-v1", episode["variant"], server=grpc_addr, n_roll=2)
        assert episode["rollout_returns"] == alone.rollout_returns, episode["variant"]
    assert len({tuple(e["rollout_returns"]) for e in row.episodes}) == 3, "the seeds differ"
    with pytest.raises(ValueError, match="env ids or factories as tasks="):
        sc.evaluate("gymnasium", "all", [0], server=grpc_addr, progress=False)


def _pendulum_with_time_limit(steps: int):
    """A factory (picklable, for AsyncVectorEnv) of Pendulum truncating after `steps` steps."""
    return functools.partial(gym.make, "Pendulum-v1", max_episode_steps=steps)


@pytest.mark.parametrize(
    ("vectorization", "autoreset"),
    [("sync", "NextStep"), ("sync", "Disabled"), ("sync", "SameStep"), ("async", "NextStep"), ("async", "SameStep")],
    ids=["sync-next-step", "sync-disabled", "sync-same-step", "async-next-step", "async-same-step"],
)
def test_a_vector_env_plays_each_sub_env_as_its_own_rollout(pendulum_server, vectorization, autoreset):
    """Sub-envs truncating at 7, 11 and 15 steps (H = 15) end their rollouts at different
    rounds; each sub-env's meta-episode equals the single-env rollout with its seed."""
    limits = [7, 11, 15]
    factories = [_pendulum_with_time_limit(k) for k in limits]
    make = gym.vector.SyncVectorEnv if vectorization == "sync" else gym.vector.AsyncVectorEnv
    vec_env = make(factories, autoreset_mode=gym.vector.AutoresetMode(autoreset))
    try:
        results = sc.rollout_vector(vec_env, server=pendulum_server.grpc, n_roll=3, horizon=15, seeds=[3, 4, 5])
    finally:
        vec_env.close()
    assert [r.seed for r in results] == [3, 4, 5] and {r.task for r in results} == {"Pendulum-v1"}
    for limit, factory, result in zip(limits, factories, results, strict=True):
        assert result.rollout_lengths == [limit] * 3
        alone = sc.rollout(factory, server=pendulum_server.grpc, n_roll=3, horizon=15, seed=result.seed)
        assert result.rollout_returns == alone.rollout_returns
        np.testing.assert_array_equal(result.omega, alone.omega)
    assert len({tuple(r.rollout_returns) for r in results}) == 3


def test_a_vector_env_defaults_to_the_seeds_of_its_variants(pendulum_server):
    vec_env = gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync")
    results = sc.rollout_vector(vec_env, server=pendulum_server.grpc, n_roll=2, horizon=10)
    for i, result in enumerate(results):
        alone = sc.rollout("Pendulum-v1", i, server=pendulum_server.grpc, n_roll=2, horizon=10)
        assert (result.task, result.variant, result.seed) == ("Pendulum-v1", i, alone.seed)
        assert result.rollout_returns == alone.rollout_returns


def test_vector_envs_of_other_spaces_are_refused(pendulum_server):
    with pytest.raises(TypeError, match="only Box observation and action spaces"):
        sc.rollout_vector(gym.make_vec("CartPole-v1", num_envs=2), server=pendulum_server.grpc)
    as_dict = gym.spaces.Dict({"state": gym.make("Pendulum-v1").observation_space})

    def dict_pendulum():
        return gym.wrappers.TransformObservation(gym.make("Pendulum-v1"), lambda o: {"state": o}, as_dict)

    with pytest.raises(TypeError, match="Dict.* only Box observation"):
        sc.rollout_vector(gym.vector.SyncVectorEnv([dict_pendulum] * 2), server=pendulum_server.grpc)


def short_pendulum():
    """A top-level env factory (picklable): Pendulum truncating after 12 steps."""
    return gym.make("Pendulum-v1", max_episode_steps=12)


def test_evaluate_over_gymnasium_env_factories_named_in_the_table(pendulum_server):
    grpc_addr = pendulum_server.grpc
    heavy = functools.partial(gym.make, "Pendulum-v1", g=15.0)
    tasks = [short_pendulum, ("pendulum-g15", heavy), "Pendulum-v1"]
    events = []
    kwargs = {"server": grpc_addr, "n_roll": 2, "workers": 1, "progress": events.append}
    table = sc.evaluate("gymnasium", "all", [0, 5], tasks=tasks, **kwargs)
    assert [row.task for row in table.tasks] == ["short_pendulum", "pendulum-g15", "Pendulum-v1"]
    # Trial (name, v) is the rollout of the factory with the session seed of (name, v).
    with sc.Client(grpc_addr) as client:
        benchmark_seed = client.model().benchmark_seed
    for row, factory in zip(table.tasks, [short_pendulum, heavy, "Pendulum-v1"], strict=True):
        for episode in row.episodes:
            seed = sc.session_seed(benchmark_seed, row.task, episode["variant"], 0)
            alone = sc.rollout(factory, server=grpc_addr, n_roll=2, seed=seed)
            assert episode["rollout_returns"] == alone.rollout_returns, (row.task, episode["variant"])
    short = table.task("short_pendulum").episodes[0]
    assert [len(e["final_omega"]) for e in table.tasks[0].episodes] == [5, 5] and short["steps"] == 2 * 12
    assert table.task("pendulum-g15").scores != table.task("Pendulum-v1").scores, "the factory's own env"

    # Progress: every trial is reported started, then built, then finished, by one worker in order.
    trials = [(e["task"], e["variant"]) for e in events if e["event"] == "finished"]
    assert len(trials) == 6
    for trial in trials:
        stages = [e["event"] for e in events if (e["task"], e["variant"]) == trial]
        assert stages == ["started", "built", "finished"], (trial, stages)
    # The first env is reported built before the first trial ends (the bar moves meanwhile).
    assert [e["event"] for e in events[:2]] == ["started", "built"] and events[1]["build_s"] >= 0
    assert events.index(next(e for e in events if e["event"] == "finished")) > 1


def test_evaluate_refuses_env_factories_the_worker_processes_cannot_get(pendulum_server):
    kwargs = {"server": pendulum_server.grpc, "n_roll": 1, "progress": False}
    with pytest.raises(TypeError, match="cannot be sent to the spawned worker processes"):
        sc.evaluate("gymnasium", "all", [0], tasks=[("pendulum", lambda: gym.make("Pendulum-v1"))], **kwargs)
    with pytest.raises(TypeError, match="with a name .* or \\(name, factory\\) pairs"):
        sc.evaluate("gymnasium", "all", [0], tasks=[lambda: gym.make("Pendulum-v1")], **kwargs)
    with pytest.raises(ValueError, match="two Gymnasium tasks are named 'short_pendulum'"):
        sc.evaluate("gymnasium", "all", [0], tasks=[short_pendulum, short_pendulum], **kwargs)


@pytest.fixture
def inverted_pendulum_server(start_server, tmp_path):
    """A model for Gymnasium's MuJoCo InvertedPendulum (4 observations, 1 action): it renders
    offscreen through EGL, where Pendulum would need pygame."""
    ckpt = tmp_path / "inverted-pendulum"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "4", "--action-dim", "1", "--profile", "cpu", *SMALL]
    subprocess.run([*cmd, "--out", str(ckpt)], check=True, capture_output=True)
    return start_server("--model", f"inverted-pendulum={ckpt}")


class FrameLog(gym.Wrapper):
    """Keeps every frame the env renders."""

    def __init__(self, env):
        super().__init__(env)
        self.frames = []

    def render(self):
        self.frames.append(self.env.render())
        return self.frames[-1]


def test_camera_frames_are_logged_as_foxglove_compressed_images(inverted_pendulum_server, tmp_path, monkeypatch):
    from PIL import Image

    monkeypatch.setenv("MUJOCO_GL", "egl")
    env = FrameLog(gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=64, height=48))
    path = tmp_path / "camera.mcap"
    try:
        result = sc.rollout(
            env, server=inverted_pendulum_server.grpc, n_roll=2, horizon=12, seed=1, mcap_path=path, render_every=5
        )
    finally:
        env.close()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        frames = [
            (message.sequence, message.log_time, schema.name, image)
            for schema, _, message, image in reader.iter_decoded_messages(topics=["/camera"])
        ]
    # A frame at steps 0, 5, 10, ... of the meta-episode (s_0 and one step per env step; the
    # pole may fall before H), stamped in simulation time.
    steps = sum(result.rollout_lengths)
    step_ns = round(gym.make("InvertedPendulum-v5").unwrapped.dt * 1e9)
    assert [seq for seq, *_ in frames] == list(range(0, steps + 1, 5)) and len(frames) >= 2
    assert [log for _, log, *_ in frames] == [seq * step_ns for seq, *_ in frames]
    assert {name for *_, name, _ in frames} == {"foxglove.CompressedImage"}
    with open(path, "rb") as f:
        (schema,) = [s for s in make_reader(f).get_summary().schemas.values() if s.name == "foxglove.CompressedImage"]
    assert schema.data == build_file_descriptor_set(CompressedImage).SerializeToString()
    for (seq, log, _, image), rendered in zip(frames, env.frames, strict=True):
        assert image.format == "png" and image.frame_id == "camera"
        assert image.timestamp.seconds * 10**9 + image.timestamp.nanos == log
        decoded = np.asarray(Image.open(io.BytesIO(image.data)))
        assert decoded.shape == (48, 64, 3)
        np.testing.assert_array_equal(decoded, rendered)  # lossless: the frame the env rendered
    assert len({f[3].data for f in frames}) > 1, "the scene moves"
    # The step channels are as without a camera.
    assert len(sc.read_mcap(path)) == steps + 1


def rendered_inverted_pendulum():
    """A top-level factory (for evaluate's worker processes) of an InvertedPendulum rendering
    through EGL."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    return gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=32, height=24)


def test_evaluate_logs_camera_frames_into_each_trials_file(inverted_pendulum_server, tmp_path):
    kwargs = {"server": inverted_pendulum_server.grpc, "n_roll": 1, "workers": 1, "progress": False}
    table = sc.evaluate(
        "gymnasium", "all", [0, 1], tasks=[rendered_inverted_pendulum], mcap_dir=tmp_path, render_every=4, **kwargs
    )
    for episode in table.tasks[0].episodes:
        with open(episode["mcap_path"], "rb") as f:
            logged = [m.sequence for _, _, m in make_reader(f).iter_messages(topics=["/camera"])]
        assert logged == list(range(0, episode["steps"] + 1, 4)), episode["variant"]
    with pytest.raises(ValueError, match="pass mcap_dir"):
        sc.evaluate("gymnasium", "all", [0], tasks=[rendered_inverted_pendulum], render_every=4, **kwargs)


def test_camera_frames_need_an_rgb_array_env_and_a_log(inverted_pendulum_server, tmp_path):
    server = inverted_pendulum_server.grpc
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        sc.rollout("InvertedPendulum-v5", server=server, horizon=3, mcap_path=tmp_path / "x.mcap", render_every=2)
    with pytest.raises(ValueError, match="pass mcap_path"):
        sc.rollout("InvertedPendulum-v5", server=server, horizon=3, render_every=2)


def test_a_named_metaworld_task_logs_camera_frames_of_the_same_episode(metaworld_server, tmp_path, monkeypatch):
    """`render_every` on a Meta-World task name: the env is made to render RGB arrays, its frames
    land on `/camera` as foxglove.CompressedImage, and the episode is the one played without
    frames (rendering changes nothing the agent sees)."""
    monkeypatch.setenv("MUJOCO_GL", "egl")  # MuJoCo renders offscreen
    plain = sc.rollout("reach-v3", 1, server=metaworld_server.grpc, n_roll=N_ROLL, mcap_path=tmp_path / "plain.mcap")
    path = tmp_path / "camera.mcap"
    filmed = sc.rollout("reach-v3", 1, server=metaworld_server.grpc, n_roll=N_ROLL, mcap_path=path, render_every=4)
    assert filmed.rollout_returns == plain.rollout_returns
    np.testing.assert_array_equal(filmed.omega, plain.omega)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        images = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/camera"])]
    assert len(images) == N_ROLL * H // 4 + 1 and all(i.format == "png" and len(i.data) > 1000 for i in images)


# Tiny MAML and PEARL agents really trained on Meta-World ML10 for one iteration (H = 10,
# n_roll = 2), so that their manifests record ML10 as a full run's do.
BASELINE_SETTINGS = {
    "maml": ["maml_meta_batch_size=2", "maml_episodes_per_task=2", "maml_hidden_sizes=[16]"],
    "pearl": [
        "pearl_num_train_tasks=2", "pearl_num_tasks_sample=1", "pearl_num_initial_steps=10",
        "pearl_num_steps_prior=10", "pearl_num_extra_rl_steps_posterior=10", "pearl_num_steps_per_epoch=2",
        "pearl_meta_batch_size=2", "pearl_batch_size=4", "pearl_embedding_batch_size=4", "pearl_latent_size=3",
        "pearl_encoder_hidden_sizes=[16]", "pearl_net_hidden_sizes=[16]",
    ],
}  # fmt: skip


@pytest.fixture(scope="module", params=["maml", "pearl"])
def baseline_checkpoint(request, tmp_path_factory):
    preset = request.param
    run = tmp_path_factory.mktemp(preset) / "run"
    settings = ["max_episode_steps=10", "max_rollouts_per_task=2", "num_processes=2", "eval_interval=0"]
    cmd = [str(TRAIN_BIN), "--preset", preset, "--benchmark", "metaworld:ML10", "--out", str(run)]
    cmd += ["--max-iterations", "1", "--workers", "1", "--no-progress"]
    cmd += [arg for s in settings + BASELINE_SETTINGS[preset] for arg in ("--set", s)]
    subprocess.run(cmd, check=True, capture_output=True)
    (checkpoint,) = sorted((run / "checkpoints").iterdir())
    return preset, checkpoint


def test_maml_and_pearl_are_served_and_evaluate_as_the_trainer_does(baseline_checkpoint, start_server, tmp_path):
    preset, checkpoint = baseline_checkpoint
    server = start_server("--model", f"{preset}={checkpoint}")
    table = sc.evaluate("ML10", "train", range(2), workers=2, tasks=TASKS, server=server.grpc, progress=False)
    trainer = _trainer_eval(checkpoint, tmp_path / "trainer")
    assert trainer["preset"] == preset and preset.upper() in trainer["protocol"]
    for row in table.tasks:
        (theirs,) = [t for t in trainer["tasks"] if t["task"] == row.task]
        for ours, ref in zip(row.episodes, theirs["episodes"], strict=True):
            assert ours["rollout_success"] == ref["rollout_success"]
            np.testing.assert_allclose(ours["rollout_returns"], ref["rollout_returns"], rtol=1e-5)
            assert ours["final_omega"] == []
    # One meta-episode with its MCAP log: PEARL's belief is its posterior over z, MAML's empty.
    path = tmp_path / "reach.mcap"
    result = sc.rollout("reach-v3", 0, server=server.grpc, n_roll=2, mcap_path=path)
    assert len(result.rollout_returns) == 2 and result.omega.shape == (21, 0)
    rec = sc.read_mcap(path)
    assert rec.complete and len(rec) == 21
    latent = {"maml": 0, "pearl": 3}[preset]
    with sc.Client(server.grpc) as client:
        assert (client.model().num_subtasks, client.model().latent_dim) == (0, latent)
    # Compositions need subtasks.
    with pytest.raises(sc.SdvtError) as err:
        sc.composition(path, server=server.grpc)
    assert err.value.code == "FAILED_PRECONDITION" and "no subtask composition" in err.value.message


def test_act_only_steps_move_nothing_but_the_stream_on_both_transports(
    pendulum_server, start_server, pendulum_checkpoint
):
    """`session.act(obs)` over gRPC (stream and unary) and REST gives the same bits for the same
    session seed and leaves the counters and the cached belief as they were; it is refused
    before the first step and with a reward; a snapshot taken after act-only steps continues
    identically on another server; a rollout end without s_H equals one that sends s'_0 as s_H;
    and the composition replay of records with both gives the beliefs the live session reported.
    (The core's tests check that nothing but the stream moves: core/tests/protocol.rs.)"""
    obs = [_obs(t) for t in range(8)]
    args = ("--model", f"pendulum={pendulum_checkpoint}", "--snapshot-key", "act-only test key")
    server, other = start_server(*args), start_server(*args)

    def prefix(session):
        session.first(obs[0])
        for t in (1, 2, 3):
            last = session.step(obs[t], 0.25 * t)
        return last

    with sc.Client(server.grpc) as client:
        results = {}
        for streaming in (True, False):
            with client.create_session(seed=21, streaming=streaming) as session:
                last = prefix(session)
                before = session.info()
                acted = [session.act(obs[4]), session.act(obs[5])]
                after = session.info()
                assert (after.steps, after.rollouts, after.finished) == (before.steps, before.rollouts, False)
                assert after.next_seq == before.next_seq + 2
                np.testing.assert_array_equal(after.belief.omega_y, last.belief.omega)
                results[streaming] = [(a.action_raw, a.belief.omega, a.steps) for a in acted]
                assert all(a.steps == before.steps for a in acted)
        for (a, oa, _), (b, ob, _) in zip(results[True], results[False], strict=True):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(oa, ob)

        # REST gives the same action bits for the same step.
        import requests

        sid = requests.post(f"{server.base}/v1/sessions", json={"seed": 21}, timeout=30).json()["session_id"]
        bodies = [{"obs": obs[0].tolist(), "episode_start": True}]
        bodies += [{"obs": obs[t].tolist(), "reward": 0.25 * t} for t in (1, 2, 3)]
        bodies += [{"obs": obs[4].tolist(), "act_only": True}]
        for seq, body in enumerate(bodies):
            reply = requests.post(
                f"{server.base}/v1/sessions/{sid}/steps", json={"epoch": 1, "seq": seq, **body}, timeout=30
            )
            assert reply.status_code == 200, reply.text
        np.testing.assert_array_equal(np.asarray(reply.json()["action_raw"], dtype=np.float32), results[True][0][0])
        bad = requests.post(
            f"{server.base}/v1/sessions/{sid}/steps",
            json={"epoch": 1, "seq": len(bodies), "obs": obs[5].tolist(), "reward": 1.0, "act_only": True},
            timeout=30,
        )
        assert bad.status_code == 400 and bad.json()["error"]["field"] == "reward", bad.text

        # Refused before the first step, naming the flag.
        with client.create_session(seed=3) as fresh:
            with pytest.raises(sc.SdvtError) as err:
                fresh.act(obs[0])
            assert err.value.code == "INVALID_ARGUMENT" and err.value.field == "act_only"

        # A snapshot after act-only steps continues on another server as the session would here.
        def tail(session):
            out = [session.step(obs[6], 0.5), session.act(obs[7]), session.rollout_end(obs[0], 1.0, None)]
            return [(o.action_raw, o.belief.omega) for o in out]

        whole = client.create_session(seed=9)
        prefix(whole)
        whole.act(obs[4])
        snapshot = whole.snapshot()
        expected = tail(whole)
        whole.close()
    with sc.Client(other.grpc) as client, client.restore_session(snapshot) as restored:
        for (a, oa), (b, ob) in zip(expected, tail(restored), strict=True):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(oa, ob)

    # The rollout end without s_H encodes s'_0 in its place; the composition replay of records
    # with act-only steps and such rollout ends gives the beliefs the live session reported.
    with sc.Client(server.grpc) as client:
        runs = {}
        for missing in (True, False):
            with client.create_session(seed=4) as session:
                prefix(session)
                session.act(obs[4])
                out = session.rollout_end(obs[5], 2.0, None if missing else obs[5])
                runs[missing] = (out.action_raw, out.belief.omega, session.info().rollouts)
        np.testing.assert_array_equal(runs[True][0], runs[False][0])
        np.testing.assert_array_equal(runs[True][1], runs[False][1])
        assert runs[True][2] == runs[False][2] == 1

        session = client.create_session(seed=6, deterministic=True)
        records, live = [], []
        for kind, args in [
            ("first", (obs[0],)),
            ("step", (obs[1], 0.5)),
            ("act", (obs[2],)),
            ("act", (obs[3],)),
            ("step", (obs[4], 1.5)),
            ("rollout_end", (obs[5], 2.0, None)),
            ("step", (obs[6], 0.1)),
        ]:
            out = getattr(session, kind)(*args)
            live.append(out.belief.omega)
            request = session.last_request
            record = {"obs": list(request.obs), "action": out.action_raw.tolist()}
            if request.HasField("reward"):
                record["reward"] = request.reward
            for flag in ("episode_start", "act_only", "terminal_obs_missing"):
                if getattr(request, flag):
                    record[flag] = True
            records.append(record)
        session.close()
    replayed = sc.composition(records, seed=6, server=server.grpc)
    np.testing.assert_array_equal(replayed.omega, np.stack(live))
