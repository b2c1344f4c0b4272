"""The native benchmark from Python (`sdvt_native`, built from native-py/ by the setup): the
trainer's own Rust environment as Gymnasium environments, checked against the trainer's
evaluation of a real (briefly trained) native checkpoint, and driven by the client against a
real server."""

from __future__ import annotations

import csv
import json
import subprocess
from collections import defaultdict

import gymnasium as gym
import numpy as np
import pytest
import sdvt_client as sc
import sdvt_native
from conftest import TRAIN_BIN
from gymnasium.utils.env_checker import check_env
from mcap.reader import make_reader

# Small networks; everything else (H = 100, n_roll = 4, the v2 world and its default split) as
# the native benchmark's preset has it.
SETTINGS = ["encoder_gru_hidden_size=16", "policy_layers=[16]", "eval_interval=0"]


@pytest.fixture(scope="module")
def native_checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("native") / "run"
    cmd = [str(TRAIN_BIN), "--preset", "sdvt-lw", "--benchmark", "native", "--out", str(run)]
    cmd += ["--max-iterations", "2", "--no-progress", *[a for s in SETTINGS for a in ("--set", s)]]
    subprocess.run(cmd, check=True, capture_output=True)
    return max((run / "checkpoints").iterdir())


def trainer_eval(checkpoint, out, *args):
    """`sdvt-train eval` on every task of the split, 2 variants; its JSON report."""
    cmd = [str(TRAIN_BIN), "eval", str(checkpoint), "--variants", "2", "--out", str(out), *args]
    subprocess.run(cmd, check=True, capture_output=True)
    (report,) = out.glob("*.json")
    return json.loads(report.read_text())


def test_the_python_env_gives_the_trainers_observations_rewards_and_success(native_checkpoint, tmp_path):
    """Every step of the trainer's evaluation (`eval --trace`: observation acted on, action as
    sampled, reward, success), replayed through the Python env built from the same record."""
    trainer_eval(native_checkpoint, tmp_path, "--trace")
    (trace,) = tmp_path.glob("*-trace.csv")
    manifest = json.loads((native_checkpoint / "manifest.json").read_text())
    record = manifest["benchmark"]
    rollouts = defaultdict(list)
    with trace.open() as f:
        for row in csv.DictReader(f):
            rollouts[(row["task"], int(row["variant"]), int(row["rollout"]))].append(row)
    tasks = {task for task, _, _ in rollouts}
    assert tasks == set(record["train_tasks"]) | set(record["test_tasks"]) and len(tasks) == 13
    for (task, variant, _), steps in rollouts.items():
        env, same_world = sdvt_native.for_record(
            task, variant, record["seed"], record["train_tasks"], record["test_tasks"], record["versions"]
        )
        assert same_world
        obs, _ = env.reset()
        for step in steps:
            obs_dim = env.observation_space.shape[0]
            expected = np.array([np.float32(step[f"obs_{j}"]) for j in range(obs_dim)], dtype=np.float32)
            np.testing.assert_array_equal(obs, expected, err_msg=f"{task} v{variant} step {step['step']}")
            action = np.array([np.float32(step[f"action_{j}"]) for j in range(3)], dtype=np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            assert np.float32(reward) == np.float32(step["reward"]), (task, variant, step["step"])
            assert info["success"] == (step["success"] == "1") and not terminated and not truncated


def test_client_evaluation_and_rollouts_on_native_tasks(native_checkpoint, start_server, tmp_path):
    server = start_server("--model", f"native={native_checkpoint}")
    table = sc.evaluate(None, "all", range(2), workers=2, server=server.grpc, progress=False)
    assert table.benchmark == "native" and "native world v2" in table.markdown()
    trainer = trainer_eval(native_checkpoint, tmp_path / "trainer")
    assert [r.task for r in table.tasks] == [t["task"] for t in trainer["tasks"]]
    for row, theirs in zip(table.tasks, trainer["tasks"], strict=True):
        assert row.split == theirs["split"]
        for ours, ref in zip(row.episodes, theirs["episodes"], strict=True):
            assert ours["rollout_success"] == ref["rollout_success"]
            np.testing.assert_allclose(ours["rollout_returns"], ref["rollout_returns"], rtol=1e-5)
            np.testing.assert_allclose(ours["final_omega"], ref["final_omega"], rtol=1e-4, atol=1e-6)
    # A test composition and one in neither split, logged to MCAP, with their compositions.
    for task in ["press-push", "press-grasp-place"]:
        path = tmp_path / f"{task}.mcap"
        result = sc.rollout(f"native:{task}", 1, server=server.grpc, n_roll=2, mcap_path=path, render_every=50)
        assert result.task == task and len(result.rollout_returns) == 2
        rec = sc.read_mcap(path)
        assert rec.complete and len(rec) == 2 * 100 + 1
        with path.open("rb") as f:
            frames = [m for _, _, m in make_reader(f).iter_messages(topics=["/camera"])]
        assert len(frames) == 5  # steps 0, 50, ..., 200
        composition = sc.composition(path, server=server.grpc)
        assert composition.omega.shape[0] == len(rec) and np.isclose(composition.composition.sum(), 1.0, atol=1e-4)
    # Refusals: a model of another benchmark, a misspelt subtask, a variant out of range.
    with pytest.raises(ValueError, match="unknown subtask `fly`"):
        sc.rollout("native:press-fly", server=server.grpc)
    with pytest.raises(ValueError, match="variant must be in 0..49"):
        sc.rollout("native:push", 50, server=server.grpc)


def test_native_envs_are_gymnasium_envs():
    env = gym.make("sdvt/Native-v2", task="grasp-place", variant=4)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec.max_episode_steps == 100 and env.observation_space.shape == (15,)
    # The scripted calibration policy solves it; every reset returns the variant's same state.
    first, _ = env.reset()
    for _ in range(100):
        _, _, terminated, _, info = env.step(env.unwrapped.scripted_action())
        if info["success"]:
            break
    assert info["success"] and info["stage"] == 2 and not terminated
    np.testing.assert_array_equal(env.reset()[0], first)
    # Pictures for people: the arena from above, changing as the gripper moves.
    drawn = sdvt_native.NativeTaskEnv("grasp-place", 4, render_mode="rgb_array")
    drawn.reset()
    picture = drawn.render()
    assert picture.shape == (160, 160, 3) and picture.dtype == np.uint8
    drawn.step(np.array([1.0, 1.0, 0.0]))
    assert not np.array_equal(drawn.render(), picture)
    assert sdvt_native.NativeTaskEnv("push").render() is None  # no render_mode
    # Variants, seeds and worlds differ; the oracle observation appends the goal and the code.
    other = sdvt_native.NativeTaskEnv("grasp-place", 5)
    assert not np.array_equal(other.reset()[0], first)
    assert not np.array_equal(sdvt_native.NativeTaskEnv("grasp-place", 4, seed=1).reset()[0], first)
    assert sdvt_native.NativeTaskEnv("grasp-place", 4, world="v1").observation_space.shape == (10,)
    oracle = sdvt_native.NativeTaskEnv("grasp-place", 4, oracle="full")
    obs, _ = oracle.reset()
    np.testing.assert_array_equal(obs[:15], first)
    np.testing.assert_array_equal(obs[15:17], oracle.native.goal)
    assert sdvt_native.subtask_names() == ["reach", "grasp", "place", "push", "press", "home"]
    # Bad input: clear errors, never a crash.
    for kwargs, message in [
        ({"task": "grasp-fly"}, "unknown subtask `fly`"),
        ({"task": "push", "variant": 50}, "variant must be in 0..49"),
        ({"task": "push", "world": "v9"}, "unknown native world `v9`"),
        ({"task": "push", "oracle": "psychic"}, "unknown native oracle `psychic`"),
    ]:
        with pytest.raises(ValueError, match=message):
            sdvt_native.NativeTaskEnv(**kwargs)
    with pytest.raises(ValueError, match="action must have 3 floats"):
        other.step(np.zeros(2))
