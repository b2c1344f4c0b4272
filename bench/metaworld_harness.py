"""Meta-World's own `metalearning_evaluation` on a served agent (sdvt_client.metaworld) beside
`evaluate(protocol="metaworld-v3")` on the same (task, variant)s and session seeds: the table in
client-py/README.md, "Meta-World's own harness". Needs only the installed client and Meta-World
(run it from any venv) and a server serving a Meta-World checkpoint.

    python bench/metaworld_harness.py --server 127.0.0.1:50051 --model ml10-sdvt-lw [--split test]
        [--adaptation-episodes 10] [--evaluation-episodes 3] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import metaworld  # noqa: F401 (registers the Meta-World envs)
import numpy as np
import sdvt_client as sc
from metaworld.evaluation import metalearning_evaluation
from sdvt_client.metaworld import MetaWorldAgent


class KeepingAgent(MetaWorldAgent):
    """Remembers the instances of the (single) evaluation round."""

    def adapt(self) -> None:
        super().adapt()
        self.kept = list(self.instances)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", default=None)
    parser.add_argument("--model", default=None)
    parser.add_argument("--split", default="test", choices=["train", "test"])
    parser.add_argument("--adaptation-episodes", type=int, default=10)
    parser.add_argument("--evaluation-episodes", type=int, default=3)
    parser.add_argument("--out", default=None, help="write the figures as JSON here")
    args = parser.parse_args()
    a, e = args.adaptation_episodes, args.evaluation_episodes
    with sc.Client(args.server) as client:
        info = client.model(args.model)
        bench = info.benchmark.removeprefix("metaworld:")
        # One sub-env per task of the split, on the model's variants.
        envs = gym.make_vec(f"Meta-World/{bench}-{args.split}", seed=info.benchmark_seed, meta_batch_size=5)
        started = time.perf_counter()
        with KeepingAgent(envs, client=client, model=info.id) as agent:
            harness = metalearning_evaluation(agent, envs, num_evals=1, adaptation_episodes=a, evaluation_episodes=e)
        harness_s = time.perf_counter() - started
        envs.close()
    rows = []
    started = time.perf_counter()
    for task, variant in agent.kept:
        table = sc.evaluate(
            bench, args.split, [variant], protocol="metaworld-v3", tasks=[task], server=args.server, model=info.id,
            adaptation_episodes=a, evaluation_episodes=e, progress=False, workers=1,
        )  # fmt: skip
        (episode,) = table.tasks[0].episodes
        rows.append(
            {
                "task": task,
                "variant": variant,
                "harness_success": float(harness[2][task]),
                "evaluate_success": episode["success_rate"],
                "evaluate_evaluation_return": float(np.mean(episode["evaluation_returns"])),
            }
        )
    evaluate_s = time.perf_counter() - started
    print(f"model {info.id} ({info.benchmark}, {info.frames:,} frames), {args.split} split, A = {a}, E = {e}")
    print(f"metalearning_evaluation: {harness_s:.0f} s; evaluate: {evaluate_s:.0f} s\n")
    print("| task | variant | success, metalearning_evaluation | success, evaluate (metaworld-v3) |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['variant']} | {r['harness_success']:.2f} | {r['evaluate_success']:.2f} |")
    mean_eval = np.mean([r["evaluate_success"] for r in rows])
    print(f"| mean | | {harness[0]:.2f} | {mean_eval:.2f} |")
    print(f"\nmean evaluation return: metalearning_evaluation {harness[1]:.1f}, evaluate "
          f"{np.mean([r['evaluate_evaluation_return'] for r in rows]):.1f}")  # fmt: skip
    if args.out:
        summary = {"harness": {"success": harness[0], "return": harness[1], "seconds": harness_s}, "rows": rows}
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
