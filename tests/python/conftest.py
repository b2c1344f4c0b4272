"""Fixtures for the server's Python tests: checkpoints written by the real `sdvt-train init`,
real `sdvt-server` processes on free loopback ports (stopped when the test ends), and gRPC
stubs generated from the proto files at test time with grpc_tools.protoc."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from sdvt_client.local_server import LocalServer

REPO = Path(__file__).resolve().parents[2]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache" / "sdvt" / "target"))
SERVER_BIN = TARGET / "release" / "sdvt-server"
TRAIN_BIN = TARGET / "release" / "sdvt-train"

# A small SDVT-LW model: quick to load and step.
SMALL = [
    "--set",
    "encoder_gru_hidden_size=16",
    "--set",
    "encoder_mixture_layers=[16]",
    "--set",
    "dispersion_layers=[16]",
    "--set",
    "policy_layers=[16]",
]
OBS_DIM = 6
ACTION_DIM = 2


def pytest_configure(config):
    # The test command runs every test; `-m "not slow"` skips the multi-minute ones while working.
    config.addinivalue_line("markers", "slow: takes over a minute (clusters, replicas, Meta-World evaluations)")


def make_checkpoint(dest: Path, seed: int = 0) -> Path:
    """Write an untrained checkpoint with `sdvt-train init` (weights depend on `seed`)."""
    if not TRAIN_BIN.exists():
        pytest.fail(f"{TRAIN_BIN} is missing: run `cargo build --release -p sdvt-trainer` first")
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", str(OBS_DIM), "--action-dim", str(ACTION_DIM), "--profile", "cpu"]
    cmd += [*SMALL, "--set", f"seed={seed}", "--out", str(dest)]
    subprocess.run(cmd, check=True, capture_output=True)
    return dest


class ServerProcess(LocalServer):
    """One `sdvt-server` process on free loopback ports (sdvt_client.LocalServer, without the
    caller's SDVT_* settings); `stop()` (called by the fixtures) ends it."""

    def __init__(self, args: list[str], log: Path):
        if not SERVER_BIN.exists():
            pytest.fail(f"{SERVER_BIN} is missing: run `cargo build --release -p sdvt-server` first")
        env = {k: v for k, v in os.environ.items() if not k.startswith("SDVT_")}
        try:
            super().__init__(args, log, binary=SERVER_BIN, env=env)
        except RuntimeError as error:
            pytest.fail(str(error))


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "m")


@pytest.fixture
def start_server(tmp_path):
    """A factory: start_server(*args) -> ServerProcess; every server stops at teardown."""
    servers: list[ServerProcess] = []

    def start(*args: str) -> ServerProcess:
        server = ServerProcess(list(args), tmp_path / f"server-{len(servers)}.log")
        servers.append(server)
        return server

    yield start
    for server in servers:
        server.stop()


def _crate_proto_dir(crate: str) -> Path:
    """The `proto/` folder shipped inside a Rust dependency (health, reflection)."""
    host = subprocess.run(["rustc", "-vV"], check=True, capture_output=True, text=True).stdout
    triple = next(line.split(": ", 1)[1] for line in host.splitlines() if line.startswith("host: "))
    cmd = ["cargo", "metadata", "--format-version", "1", "--offline", "--filter-platform", triple]
    meta = subprocess.run(
        [*cmd, "--manifest-path", str(REPO / "Cargo.toml")], check=True, capture_output=True, text=True
    )
    for package in json.loads(meta.stdout)["packages"]:
        if package["name"] == crate:
            return Path(package["manifest_path"]).parent / "proto"
    raise LookupError(f"crate {crate} is not a dependency")


@pytest.fixture(scope="session")
def stubs(tmp_path_factory):
    """Python modules generated at test time: sdvt.v1 from proto/, and the standard health and
    reflection services from the .proto files that tonic-health and tonic-reflection ship."""
    from grpc_tools import protoc

    out = tmp_path_factory.mktemp("stubs")
    jobs = [(REPO / "proto", ["sdvt/v1/policy.proto"])]
    jobs.append((_crate_proto_dir("tonic-health"), ["health.proto"]))
    jobs.append((_crate_proto_dir("tonic-reflection"), ["reflection_v1.proto", "reflection_v1alpha.proto"]))
    include = str(Path(protoc.__file__).parent / "_proto")
    for root, files in jobs:
        args = ["protoc", f"-I{root}", f"-I{include}", f"--python_out={out}", f"--grpc_python_out={out}"]
        if protoc.main([*args, *[str(root / f) for f in files]]) != 0:
            raise RuntimeError(f"protoc failed on {files}")
    sys.path.insert(0, str(out))
    names = {
        "policy": "sdvt.v1.policy_pb2",
        "policy_grpc": "sdvt.v1.policy_pb2_grpc",
        "health": "health_pb2",
        "health_grpc": "health_pb2_grpc",
        "reflection": "reflection_v1_pb2",
        "reflection_grpc": "reflection_v1_pb2_grpc",
        "reflection_alpha": "reflection_v1alpha_pb2",
        "reflection_alpha_grpc": "reflection_v1alpha_pb2_grpc",
    }
    modules = {key: importlib.import_module(name) for key, name in names.items()}
    return type("Stubs", (), modules)


# Native runs of a few seconds for bench/study.py's tests: small networks, 4 slots, a checkpoint
# after every iteration.
TINY_NATIVE = [
    "encoder_gru_hidden_size=16",
    "encoder_mixture_layers=[16]",
    "dispersion_layers=[16]",
    "policy_layers=[16]",
    "num_processes=4",
    "save_interval=1",
    "eval_interval=1000",
]

# A tiny SDVT-LW agent really trained on Meta-World ML10 for one iteration (H = 10, n_roll = 2):
# its manifest records ML10, the benchmark seed and versions, as a full run's does.
TINY_METAWORLD = [
    *SMALL,
    "--set",
    "max_episode_steps=10",
    "--set",
    "max_rollouts_per_task=2",
    "--set",
    "num_processes=2",
    "--set",
    "precollect_len=0",
    "--set",
    "tbptt_stepsize=10",
]


@pytest.fixture(scope="session")
def metaworld_checkpoint(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("mw") / "run"
    cmd = [str(TRAIN_BIN), "--preset", "sdvt-lw", "--benchmark", "metaworld:ML10", "--out", str(run)]
    cmd += ["--max-iterations", "1", "--workers", "1", "--no-progress", *TINY_METAWORLD]
    subprocess.run(cmd, check=True, capture_output=True)
    (checkpoint,) = sorted((run / "checkpoints").iterdir())
    return checkpoint


@pytest.fixture
def metaworld_server(start_server, metaworld_checkpoint):
    return start_server("--model", f"mw={metaworld_checkpoint}")


def freeze(pid: int) -> None:
    """SIGSTOP `pid` and wait until every one of its threads is stopped: the group stop takes
    effect asynchronously, and a request sent at once may still be answered."""
    import signal
    import time

    os.kill(pid, signal.SIGSTOP)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        states = [
            (task / "stat").read_text().rsplit(")", 1)[1].split()[0] for task in Path(f"/proc/{pid}/task").iterdir()
        ]
        if all(state in ("T", "t") for state in states):
            return
        time.sleep(0.001)
    raise AssertionError(f"process {pid} did not stop")
