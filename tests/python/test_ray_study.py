"""bench/study.py on a real multi-node Ray cluster on this machine (ray.cluster_utils.Cluster,
docs/ray.md): a sweep task whose node is SIGKILLed mid-run is retried on another node and
resumes the run from its newest checkpoint, giving the same final evaluation as the run
undisturbed."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, TINY_NATIVE

FRAMES = 16_000
RUN = "sdvt-lw-seed0"


def study(out: Path, *extra: str) -> list[str]:
    cmd = [sys.executable, str(REPO / "bench" / "study.py"), "--out", str(out), "--methods", "sdvt-lw"]
    cmd += ["--seeds", "0", "--frames", str(FRAMES), *[w for kv in TINY_NATIVE for w in ("--set", kv)], *extra]
    return cmd


@pytest.mark.slow
def test_a_sweep_task_lost_with_its_node_resumes_on_another_node(tmp_path):
    from ray.cluster_utils import Cluster

    local = study(tmp_path / "local", "--jobs", "1")
    reference = subprocess.run(local, check=False, capture_output=True, text=True, timeout=600)
    assert reference.returncode == 0, reference.stdout + reference.stderr
    # The head takes no tasks, so the run lands on node A; B joins only once A is busy.
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    try:
        node_a = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        out = tmp_path / "ray"
        driver = subprocess.Popen(
            study(out, "--ray-address", cluster.address), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        resume = out / "full" / "runs" / RUN / "resume"
        deadline = time.monotonic() + 300
        while not (resume.exists() and len(list(resume.iterdir())) >= 3):
            assert driver.poll() is None, driver.stdout.read()
            assert time.monotonic() < deadline, "the run made no checkpoints"
            time.sleep(0.1)
        cluster.add_node(num_cpus=1)
        cluster.remove_node(node_a, allow_graceful=False)  # SIGKILL of its raylet and workers
        output, _ = driver.communicate(timeout=600)
    finally:
        cluster.shutdown()
    assert driver.returncode == 0, output
    assert "sdvt-lw seed 0: trained" in output, output
    log = (out / "full" / "runs" / f"{RUN}.log").read_text()
    assert "resuming" in log and "at iteration" in log, log[-2000:]
    iterations = [json.loads(line)["iteration"] for line in (out / "full" / "runs" / RUN / "metrics.jsonl").open()]
    assert iterations == list(range(1, len(iterations) + 1))
    ours = json.loads((out / "full" / "runs" / RUN / "eval" / "final.json").read_text())
    theirs = json.loads((tmp_path / "local" / "full" / "runs" / RUN / "eval" / "final.json").read_text())
    assert ours == theirs
