"""The cost of one step per sub-env: a batch of N sessions (`sdvt_client.batch.SessionBatch`, one
round trip per step of all N) against N single sessions, each on its own stream, stepped one after
another and from one thread each (how `rollout_vector` stepped before batches). The table in
client-py/README.md, "Batches of sessions".

    python bench/session_batch.py [--server HOST:PORT | --model-path models/ml10-sdvt-lw/checkpoint]
        [--sizes 1 5 20] [--steps 200] [--repeats 6] [--out results.json]

Without --server it starts a LocalServer on the model. Only the server's side of a step is
measured (random observations of the model's size; no env), in rounds of `--steps` steps per
sub-env; the three ways take turns within each repeat (each repeat starting with another), so a
noisy machine slows them alike. The
figure is the median over repeats of (wall time of a round) / (N x steps).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import sdvt_client as sc
from sdvt_client.batch import SessionBatch


def batched(client: sc.Client, seeds: list[int], obs: np.ndarray, steps: int) -> float:
    with SessionBatch.create(client, seeds) as batch:
        batch.first(obs[0])
        rewards = np.zeros(len(seeds), np.float32)
        begun = time.perf_counter()
        for t in range(steps):
            batch.step(obs[t % len(obs)], rewards)
        return time.perf_counter() - begun


def one_by_one(client: sc.Client, seeds: list[int], obs: np.ndarray, steps: int) -> float:
    sessions = [client.create_session(seed=s) for s in seeds]
    try:
        for i, session in enumerate(sessions):
            session.first(obs[0][i])
        begun = time.perf_counter()
        for t in range(steps):
            for i, session in enumerate(sessions):
                session.step(obs[t % len(obs)][i], 0.0)
        return time.perf_counter() - begun
    finally:
        for session in sessions:
            session.close()


def threaded(client: sc.Client, seeds: list[int], obs: np.ndarray, steps: int, pool: ThreadPoolExecutor) -> float:
    sessions = [client.create_session(seed=s) for s in seeds]
    try:
        list(pool.map(lambda i: sessions[i].first(obs[0][i]), range(len(seeds))))
        begun = time.perf_counter()
        for t in range(steps):
            row = obs[t % len(obs)]
            list(pool.map(lambda i, row=row: sessions[i].step(row[i], 0.0), range(len(seeds))))
        return time.perf_counter() - begun
    finally:
        for session in sessions:
            session.close()


def one_round(
    way: str, client: sc.Client, seeds: list[int], obs: np.ndarray, steps: int, pool: ThreadPoolExecutor
) -> float:
    if way == "batch":
        return batched(client, seeds, obs, steps)
    if way == "one by one":
        return one_by_one(client, seeds, obs, steps)
    return threaded(client, seeds, obs, steps, pool)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", default=None, help="a running server (default: start one on --model-path)")
    parser.add_argument("--model-path", default="models/ml10-sdvt-lw/checkpoint")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 5, 20])
    parser.add_argument("--steps", type=int, default=200, help="steps per sub-env in one round")
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--out", default=None, help="write the figures as JSON here")
    args = parser.parse_args()

    server = None
    if args.server is None:
        log = Path(tempfile.mkdtemp(prefix="sdvt-bench-batch-")) / "server.log"
        server = sc.LocalServer(["--model", f"m={args.model_path}"], log)
    address = args.server or server.grpc
    rows = []
    try:
        with sc.Client(address) as client:
            info = client.model()
            rng = np.random.default_rng(0)
            for n in args.sizes:
                seeds = list(range(n))
                obs = rng.normal(size=(16, n, info.obs_dim)).astype(np.float32)
                times: dict[str, list[float]] = {"batch": [], "one by one": [], "one thread each": []}
                with ThreadPoolExecutor(max_workers=n) as pool:
                    batched(client, seeds, obs, 10)  # warm the server's batch sizes
                    order = list(times)
                    for repeat in range(args.repeats):
                        # Each repeat starts with another way, so none always runs first.
                        for way in order[repeat % 3 :] + order[: repeat % 3]:
                            times[way].append(one_round(way, client, seeds, obs, args.steps, pool))
                per = {way: statistics.median(ts) / (n * args.steps) * 1e3 for way, ts in times.items()}
                rows.append({"n": n, **{f"{way} ms": round(ms, 4) for way, ms in per.items()}})
                print(
                    f"N={n:3d}: per sub-env step  batch {per['batch']:.3f} ms   one by one {per['one by one']:.3f} ms"
                    f" ({per['one by one'] / per['batch']:.1f}x)   one thread each {per['one thread each']:.3f} ms"
                    f" ({per['one thread each'] / per['batch']:.1f}x)",
                    flush=True,
                )
    finally:
        if server is not None:
            server.stop()
    if args.out:
        record = {"model": info.id, "checkpoint_sha256": info.checkpoint_sha256, "steps": args.steps,
                  "repeats": args.repeats, "machine": platform.platform(), "rows": rows}  # fmt: skip
        Path(args.out).write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
