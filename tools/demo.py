"""The end-to-end demo (`bash tools/demo.sh`): serve the two shipped checkpoints (ML10 and the
native benchmark's world v2) from one server and, from Python, roll out one train task and one
test task of each, logging each meta-episode to MCAP (the native ones with camera frames).

    python tools/demo.py [--checkpoint DIR] [--train-task drawer-close-v3] [--test-task door-close-v3]
                         [--native-checkpoint DIR] [--native-train-task grasp-press]
                         [--native-test-task push-press] [--variant 0] [--out runs/demo-client-<time>]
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
SHIPPED_NATIVE = REPO / "models" / "native-v2-sdvt-lw"
# A camera frame every this many steps of the native rollouts (400 steps each: 40 frames).
RENDER_EVERY = 10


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


def shipped_provenance(checkpoint: Path) -> dict:
    """The provenance of a shipped checkpoint (models/<name>/checkpoint), else nothing."""
    path = checkpoint.parent / "provenance.json"
    return json.loads(path.read_text()) if checkpoint.parent.parent == SHIPPED.parent and path.exists() else {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=SHIPPED / "checkpoint")
    parser.add_argument("--train-task", default="drawer-close-v3")
    parser.add_argument("--test-task", default="door-close-v3")
    parser.add_argument("--native-checkpoint", type=Path, default=SHIPPED_NATIVE / "checkpoint")
    parser.add_argument("--native-train-task", default="grasp-press")
    parser.add_argument("--native-test-task", default="push-press", help="a composition unseen in training")
    parser.add_argument("--variant", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / f"demo-client-{time.strftime('%Y%m%d-%H%M%S')}")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    models = {"ml10": args.checkpoint, "native-v2": args.native_checkpoint}
    server = LocalServer(
        [word for name, path in models.items() for word in ("--model", f"{name}={path}")], args.out / "server.log"
    )
    grpc_addr, http_addr = server.grpc, server.http
    plan = [
        ("ml10", [args.train_task, args.test_task], {}),
        (
            "native-v2",
            [f"native:{args.native_train_task}", f"native:{args.native_test_task}"],
            {"render_every": RENDER_EVERY},
        ),
    ]
    try:
        for model_id, tasks, options in plan:
            provenance = shipped_provenance(models[model_id])
            with sc.Client(grpc_addr) as client:
                model = client.model(model_id)
            print(f"\nserving {model.id}: {model.preset} on {model.benchmark}, {model.frames:,} frames, "
                  f"checkpoint {model.checkpoint_sha256[:12]} (grpc {grpc_addr}, http {http_addr})")  # fmt: skip
            if provenance:
                print(f"provenance: {provenance['summary']}")
            for task in tasks:
                path = args.out / f"{task.replace(':', '-')}-v{args.variant}.mcap"
                result = sc.rollout(
                    task, args.variant, server=grpc_addr, model=model_id, n_roll=model.max_rollouts_per_task,
                    mcap_path=path, **options,
                )  # fmt: skip
                measured = provenance.get("per_task", {}).get(task.removeprefix("native:"), {})
                print(describe(result, measured))
                recomputed = sc.composition(path, server=grpc_addr)
                again = ", ".join(f"y{i + 1} {w:.2f}" for i, w in recomputed.top_subtasks)
                print(f"  ComputeComposition of the log: top subtasks {again}")
            if provenance:
                print(f"At this budget: {provenance['honest_note']}")
        print(f"\nfiles: {args.out} (MCAP logs, server.log); read one with sdvt_client.read_mcap(path)")
    finally:
        server.stop()
        print("server stopped")


if __name__ == "__main__":
    main()
