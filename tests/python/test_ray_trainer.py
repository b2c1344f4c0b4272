"""sdvt-train with its Meta-World workers as Ray actors (`--ray-address`, docs/ray.md), on a
real multi-node Ray cluster on this machine (ray.cluster_utils.Cluster) with real Meta-World:
the run equals the local worker pool's for the same seed, also when a node with actors is
SIGKILLed mid-run (its actors are replaced and their requests replayed)."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from conftest import SMALL, TRAIN_BIN

# A short ML10 run: 4 slots in 2 workers, 2 rollouts of 30 steps, 3 iterations.
RUN = [
    "--preset", "sdvt-lw", "--benchmark", "metaworld:ML10", "--max-iterations", "3", "--no-progress", *SMALL,
    "--set", "max_episode_steps=30", "--set", "max_rollouts_per_task=2", "--set", "num_processes=4",
    "--set", "precollect_len=0", "--set", "tbptt_stepsize=10",
]  # fmt: skip
TIMINGS = ("time/", "wall_time_s")


def metrics(run: Path) -> list[dict]:
    """metrics.jsonl without the wall-clock timings."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").open()]
    return [{k: v for k, v in row.items() if not k.startswith(TIMINGS)} for row in rows]


def weights(run: Path) -> dict[str, bytes]:
    """Every file of the newest checkpoint but its manifest (which records wall time)."""
    (newest,) = sorted((run / "checkpoints").iterdir())[-1:]
    return {p.name: p.read_bytes() for p in newest.iterdir() if not p.name.startswith("manifest")}


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "run"
    subprocess.run([str(TRAIN_BIN), *RUN, "--workers", "2", "--out", str(out)], check=True, capture_output=True)
    return out


@pytest.fixture
def cluster():
    from ray.cluster_utils import Cluster

    # The head takes no actors, so that killing a worker node never takes the driver's GCS.
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    yield c
    c.shutdown()


def run_ok(cmd: list[str]) -> None:
    done = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.mark.slow
def test_ray_actors_collect_and_evaluate_as_the_local_pool(local_run, cluster, tmp_path):
    for _ in range(2):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    on_ray = ["--ray-address", cluster.address, "--env-actors", "2"]
    out = tmp_path / "ray"
    run_ok([str(TRAIN_BIN), *RUN, *on_ray, "--out", str(out)])
    assert metrics(out) == metrics(local_run)
    assert weights(out) == weights(local_run)
    # sdvt-train eval takes the same flags and gives the same report.
    (checkpoint,) = sorted((local_run / "checkpoints").iterdir())[-1:]
    evaluate = [str(TRAIN_BIN), "eval", str(checkpoint), "--split", "train", "--variants", "2"]
    run_ok([*evaluate, "--workers", "2", "--out", str(tmp_path / "eval-local")])
    run_ok([*evaluate, *on_ray, "--out", str(tmp_path / "eval-ray")])
    reports = sorted(p.name for p in (tmp_path / "eval-local").glob("*.json"))
    assert reports
    for name in reports:
        ours = json.loads((tmp_path / "eval-ray" / name).read_text())
        assert ours == json.loads((tmp_path / "eval-local" / name).read_text()), name


@pytest.mark.slow
def test_a_node_killed_mid_run_loses_nothing(local_run, cluster, tmp_path):
    nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
    cluster.wait_for_nodes()
    out = tmp_path / "ray"
    cmd = [str(TRAIN_BIN), *RUN, "--ray-address", cluster.address, "--env-actors", "2", "--out", str(out)]
    trainer = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not ((out / "metrics.jsonl").exists() and (out / "metrics.jsonl").read_text().count("\n") >= 1):
        assert trainer.poll() is None, trainer.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "no iteration finished"
        time.sleep(0.05)
    # A node for the replacement, then SIGKILL of a node that holds an actor (each node holds
    # one: an actor takes the node's only CPU).
    cluster.add_node(num_cpus=1)
    cluster.remove_node(nodes[0], allow_graceful=False)
    _, stderr = trainer.communicate(timeout=600)
    assert trainer.returncode == 0, stderr[-3000:]
    assert "lost" in stderr and "replaying" in stderr, stderr[-3000:]
    assert metrics(out) == metrics(local_run)
    assert weights(out) == weights(local_run)
