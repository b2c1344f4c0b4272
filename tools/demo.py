"""The end-to-end demo (`bash tools/demo.sh`): serve the shipped ML10 checkpoint and roll out
one train task and one test task from Python, logging each meta-episode to MCAP.

    python tools/demo.py [--checkpoint DIR] [--train-task drawer-close-v3] [--test-task door-close-v3]
                         [--variant 0] [--out runs/demo-client-<time>]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import sdvt_client as sc
from sdvt_client.local_server import LocalServer

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "ml10-sdvt-lw"


def describe(result: sc.RolloutResult, measured: dict) -> str:
    rollouts = " ".join("S" if s else "." for s in result.rollout_success)
    top = ", ".join(f"y{i + 1} {w:.2f}" for i, w in result.top_subtasks(3))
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
    parser.add_argument("--train-task", default="drawer-close-v3")
    parser.add_argument("--test-task", default="door-close-v3")
    parser.add_argument("--variant", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / f"demo-client-{time.strftime('%Y%m%d-%H%M%S')}")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    shipped = args.checkpoint.parent == SHIPPED and (SHIPPED / "provenance.json").exists()
    provenance = json.loads((SHIPPED / "provenance.json").read_text()) if shipped else {}
    server = LocalServer(["--model", f"ml10={args.checkpoint}"], args.out / "server.log")
    grpc_addr, http_addr = server.grpc, server.http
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
            recomputed = sc.composition(path, server=grpc_addr)
            again = ", ".join(f"y{i + 1} {w:.2f}" for i, w in recomputed.top_subtasks)
            print(f"  ComputeComposition of the log: top subtasks {again}")
        if provenance:
            print(f"\nAt this budget: {provenance['honest_note']}")
        print(f"\nfiles: {args.out} (MCAP logs, server.log); read one with sdvt_client.read_mcap(path)")
    finally:
        server.stop()
        print("server stopped")


if __name__ == "__main__":
    main()
