"""The replicated-serving benchmark (docs/replicas.md, "Benchmark"): steps/s and round-trip
p50/p99 at 1, 16 and 256 streaming sessions (and unary ones)

1. through HAProxy against a direct connection to the same single replica, in one sdvt-loadgen
   run that alternates between the two round by round (the proxy's overhead as a ratio);
2. through HAProxy with 1, 2 and 3 replicas (sessions spread by their routing key).

Every replica serves the same untrained SDVT-LW `paper` checkpoint (obs 39, action 4). Run
`python bench/replicas/run.py --json FILE` after `. tools/env.sh`; extra arguments after `--`
go to every sdvt-loadgen run (e.g. `-- --seconds 5 --rounds 5`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from sdvt_client.replicas import Replicas

TARGET = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache" / "sdvt" / "target")) / "release"


def loadgen(args: list[str], out: Path) -> dict:
    cmd = [str(TARGET / "sdvt-loadgen"), "--idle-sessions", "0", "--skip-raw", "--json", str(out), *args]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replicas", default="1,2,3", help="replica counts measured through the proxy")
    parser.add_argument("--sessions", default="1,16,256")
    parser.add_argument("--mode", default="stream,unary")
    parser.add_argument("--json", type=Path, help="write every figure here")
    parser.add_argument("loadgen_args", nargs="*", help="after --: more sdvt-loadgen arguments")
    options = parser.parse_args()
    common = ["--sessions", options.sessions, "--mode", options.mode, *options.loadgen_args]
    work = Path(tempfile.mkdtemp(prefix="sdvt-replicas-bench-"))
    checkpoint = work / "paper"
    init = [str(TARGET / "sdvt-train"), "init", "--obs-dim", "39", "--action-dim", "4", "--profile", "paper"]
    subprocess.run([*init, "--out", str(checkpoint)], check=True, capture_output=True)
    serve = ["--model", f"m={checkpoint}"]
    figures: dict = {"checkpoint": "untrained sdvt-lw paper (obs 39, action 4)", "loadgen_args": common}

    with Replicas(1, serve, workdir=work / "one") as one:
        (replica,) = one.replicas.values()
        figures["proxy_vs_direct"] = loadgen(
            [
                "--target", replica.grpc, "--pid", str(replica.proc.pid), "--label", "direct",
                "--baseline", one.grpc, "--baseline-label", "haproxy", *common,
            ],
            work / "proxy-vs-direct.json",
        )  # fmt: skip
    for n in [int(k) for k in options.replicas.split(",")]:
        with Replicas(n, serve, workdir=work / f"r{n}") as replicas:
            figures[f"replicas_{n}"] = loadgen(
                ["--target", replicas.grpc, "--label", f"haproxy-{n}", *common], work / f"replicas-{n}.json"
            )

    print("\nsteps/s direct / through the proxy (median of the rounds' ratios; above 1: the proxy's cost):")
    for key, ratio in sorted(figures["proxy_vs_direct"]["ratios"].items()):
        if not key.endswith("_rounds"):
            print(f"  {key}: {ratio:.3f}")
    print("\nreplicas through the proxy: steps/s (round trip p50 / p99 ms)")
    for mode in options.mode.split(","):
        for s in options.sessions.split(","):
            row = []
            for n in options.replicas.split(","):
                f = figures[f"replicas_{n}"][f"haproxy-{n}"]
                p50, p99 = f.get(f"latency_{mode}_{s}_p50_ms"), f.get(f"latency_{mode}_{s}_p99_ms")
                row.append(f"{n}: {f[f'throughput_{mode}_{s}']:8.0f} ({p50:.2f} / {p99:.2f})")
            print(f"  {mode:6} {s:>4} sessions  " + "   ".join(row))
    if options.json:
        options.json.write_text(json.dumps(figures, indent=2) + "\n")
        print(f"wrote {options.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
