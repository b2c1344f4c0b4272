"""The end-to-end demo (`bash tools/demo.sh`): serve the shipped ML10 checkpoint and roll out
one train task and one test task from Python, logging each meta-episode to MCAP.

    python tools/demo.py [--checkpoint DIR] [--train-task reach-v3] [--test-task door-close-v3]
                         [--variant 0] [--out runs/demo-client-<time>]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import sdvt_client as sc

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "ml10-sdvt-lw"
SERVER = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/sdvt/target")) / "release" / "sdvt-server"


def start_server(checkpoint: Path, log: Path) -> tuple[subprocess.Popen, str, str]:
    """sdvt-server on free loopback ports; returns the process and its gRPC and HTTP addresses."""
    cmd = [str(SERVER), "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--model", f"ml10={checkpoint}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)  # noqa: SIM115
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout=60)
    if not line or not line[0].startswith("sdvt-server listening "):
        proc.kill()
        sys.exit(f"sdvt-server did not start; its log: {log}\n{log.read_text()[-2000:]}")
    fields = dict(part.split("=", 1) for part in line[0].split()[2:])
    return proc, fields["grpc"], fields["http"]


def describe(result: sc.RolloutResult, measured: dict) -> str:
    rollouts = " ".join("S" if s else "." for s in result.rollout_success)
    top = ", ".join(f"y{i} {w:.2f}" for i, w in result.top_subtasks(3))
    lines = [
        f"{result.task} ({result.split} task, variant {result.variant}, session seed {result.seed})",
        f"  success per rollout: {rollouts}   final-rollout success: {int(result.final_success)}",
        f"  returns per rollout: {' '.join(f'{r:.0f}' for r in result.rollout_returns)}",
        f"  final composition omega: [{' '.join(f'{w:.2f}' for w in result.final_omega)}]   top: {top}",
        (
            f"  {result.timings.steps} steps in {result.timings.wall_s:.1f} s "
            f"(server round trip p50 {result.timings.step_latency_p50_ms:.2f} ms, env {result.timings.env_s:.1f} s)"
        ),
        f"  MCAP log: {result.mcap_path}",
    ]
    if measured:
        lines.append(
            f"  measured for this checkpoint on {result.task} ({measured['protocol']} protocol, "
            f"{measured['variants']} variants): final-rollout success {measured['final_success']:.2f}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=SHIPPED / "checkpoint")
    parser.add_argument("--train-task", default="reach-v3")
    parser.add_argument("--test-task", default="door-close-v3")
    parser.add_argument("--variant", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / f"demo-client-{time.strftime('%Y%m%d-%H%M%S')}")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    shipped = args.checkpoint.parent == SHIPPED and (SHIPPED / "provenance.json").exists()
    provenance = json.loads((SHIPPED / "provenance.json").read_text()) if shipped else {}
    proc, grpc_addr, http_addr = start_server(args.checkpoint, args.out / "server.log")
    try:
        with sc.Client(grpc_addr) as client:
            model = client.model()
        print(f"serving {model.id}: {model.preset} on {model.benchmark}, {model.frames:,} frames, "
              f"checkpoint {model.checkpoint_sha256[:12]} (grpc {grpc_addr}, http {http_addr})")  # fmt: skip
        if provenance:
            print(f"provenance: {provenance['summary']}")
        results = []
        for task in [args.train_task, args.test_task]:
            path = args.out / f"{task}-v{args.variant}.mcap"
            result = sc.rollout(task, args.variant, server=grpc_addr, mcap_path=path)
            results.append(result)
            print(describe(result, provenance.get("per_task", {}).get(task, {})))
            recomputed = sc.composition(path, rest=f"http://{http_addr}")
            print(f"  POST /v1/compositions of the log: top subtasks {recomputed.top_subtasks}")
        if provenance:
            print(f"\nAt this budget: {provenance['honest_note']}")
        print(f"\nfiles: {args.out} (MCAP logs, server.log); read one with sdvt_client.read_mcap(path)")
    finally:
        proc.terminate()
        proc.wait(timeout=15)
        print("server stopped")


if __name__ == "__main__":
    main()
