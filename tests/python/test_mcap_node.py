"""A rollout's MCAP log read by a reader outside Python: Node with @mcap/core, @mcap/nodejs,
@mcap/support and protobufjs (the TypeScript stack Foxglove uses), installed by `npm ci` from
tools/mcap-node/package-lock.json. Every protobuf message is decoded from the descriptors the
file carries (camera frames included); the values equal what sdvt_client.read_mcap and the
official Python reader give."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess

import gymnasium as gym
import numpy as np
import pytest
import sdvt_client as sc
from conftest import REPO, TRAIN_BIN
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

NODE_DIR = REPO / "tools" / "mcap-node"


@pytest.fixture(scope="module")
def node_reader() -> list[str]:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.fail("node and npm are needed (Debian packages nodejs and npm)")
    cmd = [npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts", "--prefix", str(NODE_DIR)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    return [node, str(NODE_DIR / "read.mjs")]


def test_node_reads_a_rollout_as_the_python_reader_does(node_reader, start_server, tmp_path):
    checkpoint = tmp_path / "pendulum"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "3", "--action-dim", "1", "--profile", "cpu", "--out", str(checkpoint)]
    subprocess.run(cmd, check=True, capture_output=True)
    server = start_server("--model", f"pendulum={checkpoint}")
    path = tmp_path / "pendulum.mcap"
    sc.rollout(gym.make("Pendulum-v1"), server=server.grpc, n_roll=2, horizon=6, seed=4, mcap_path=path)
    done = subprocess.run([*node_reader, str(path)], check=True, capture_output=True, text=True, timeout=120)
    read = json.loads(done.stdout)
    rec = sc.read_mcap(path)

    assert {k: json.loads(v) for k, v in read["metadata"].items()} == rec.metadata
    responses = sorted(read["topics"]["/sdvt/step_response"], key=lambda m: m["sequence"])
    records = sorted(read["topics"]["/sdvt/step_record"], key=lambda m: m["sequence"])
    env = sorted(read["topics"]["/sdvt/env"], key=lambda m: m["sequence"])
    assert [m["sequence"] for m in responses] == rec.seq.tolist() == list(range(2 * 6 + 1))
    assert [m["logTime"] for m in responses] == rec.log_time_ns.tolist()
    np.testing.assert_array_equal([m["value"]["belief"]["omega_y"] for m in responses], rec.omega)
    np.testing.assert_array_equal([m["value"]["belief"]["mu_z"] for m in responses], rec.mu)
    np.testing.assert_array_equal([m["value"]["action"] for m in responses[:-1]], rec.action[:-1])
    assert {m["value"]["session_id"] for m in responses} == {responses[0]["value"]["session_id"]}
    np.testing.assert_array_equal([m["value"]["obs"] for m in records[:-1]], rec.obs[:-1])
    assert [m["value"]["final"] for m in records] == rec.final.tolist()
    assert [m["value"]["rollout"] for m in env] == rec.rollout.tolist()


def test_node_decodes_camera_frames_from_the_schema_the_file_carries(node_reader, start_server, tmp_path, monkeypatch):
    checkpoint = tmp_path / "inverted-pendulum"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "4", "--action-dim", "1", "--profile", "cpu", "--out", str(checkpoint)]
    subprocess.run(cmd, check=True, capture_output=True)
    server = start_server("--model", f"inverted-pendulum={checkpoint}")
    monkeypatch.setenv("MUJOCO_GL", "egl")  # MuJoCo renders offscreen
    env = gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=32, height=24)
    path = tmp_path / "camera.mcap"
    try:
        sc.rollout(env, server=server.grpc, n_roll=2, horizon=6, seed=2, mcap_path=path, render_every=3)
    finally:
        env.close()
    done = subprocess.run([*node_reader, str(path)], check=True, capture_output=True, text=True, timeout=120)
    theirs = sorted(json.loads(done.stdout)["topics"]["/camera"], key=lambda m: m["sequence"])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        ours = [(m.sequence, m.log_time, image) for _, _, m, image in reader.iter_decoded_messages(topics=["/camera"])]
    assert len(theirs) == len(ours) >= 2
    for node, (sequence, log_time, image) in zip(theirs, ours, strict=True):
        assert (node["sequence"], node["logTime"]) == (sequence, log_time)
        value = node["value"]
        assert (value["format"], value["frame_id"]) == ("png", "camera")
        assert value["timestamp"]["seconds"] * 10**9 + value["timestamp"]["nanos"] == log_time
        assert base64.b64decode(value["data"]) == image.data
