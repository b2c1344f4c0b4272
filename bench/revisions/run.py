"""Two revisions of sdvt measured in one window (docs/design.md, "Budgets"): the serving
benchmark and `native-bench`, each revision built from its own git worktree, so that a refactor
can show it did not slow anything down beyond the machine's noise.

1. Serving: the AFTER revision's `sdvt-loadgen` starts its own `sdvt-server` and measures it
   against the BEFORE revision's `sdvt-server` (`--baseline`), alternating round by round on
   the same untrained SDVT-LW `paper` checkpoint; every figure is a median over rounds and each
   ratio the median of the rounds' ratios (after / before).
2. `native-bench`: both revisions' binaries in alternating rounds (before, after; after,
   before; ...: `in_turn`);
   raw env steps/s, the SDVT trainer's, MAML's and PEARL's end-to-end frames/s and MAML's
   inner-step and TRPO-step times, medians and the ratio.
3. With `--train PRESET BENCHMARK ITERATIONS` (repeatable): `sdvt-train` itself, any method on
   any benchmark and profile, both revisions in alternating rounds; each round a fresh run of
   ITERATIONS iterations whose `metrics.jsonl` gives every iteration's wall time and its parts
   (collection, PPO, VAE); the first iteration (collection only) is left out.

Run `python bench/revisions/run.py BEFORE [--after REV] --json FILE` after `. tools/env.sh`.
Each revision is checked out under $SDVT_CACHE/revisions/<sha>/ and built into its own target
directory there (seeded from $CARGO_TARGET_DIR the first time, so libtorch's bindings are not
rebuilt). Extra arguments after `--` go to sdvt-loadgen (e.g. `-- --seconds 5 --rounds 5`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CACHE = Path(os.environ.get("SDVT_CACHE", Path.home() / ".cache" / "sdvt"))
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", CACHE / "target"))
NATIVE_FIGURES = {
    "env_steps_per_s": re.compile(r"all train tasks: ([0-9.]+) env steps/s"),
    "trainer_frames_per_s": re.compile(r"trainer end to end .*?: ([0-9.]+) frames/s"),
    "maml_frames_per_s": re.compile(r"MAML end to end .*?: ([0-9.]+) frames/s"),
    "maml_inner_steps_s": re.compile(r"inner steps\s+([0-9.]+) s"),
    "maml_trpo_step_s": re.compile(r"TRPO step\s+([0-9.]+) s"),
    "pearl_frames_per_s": re.compile(r"PEARL end to end .*?: ([0-9.]+) frames/s"),
    # The SDVT trainer's parts, seconds per iteration.
    "trainer_collect_s": re.compile(r"per iteration: collection ([0-9.]+) s"),
    "trainer_ppo_s": re.compile(r"per iteration: .*?PPO ([0-9.]+) s"),
    "trainer_vae_s": re.compile(r"per iteration: .*?VAE updates ([0-9.]+) s"),
}


def run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    print("$", " ".join(map(str, cmd)), flush=True)
    return subprocess.run(cmd, check=True, **kwargs)


def build(rev: str) -> tuple[str, Path]:
    """The revision's commit and the folder holding its release binaries."""
    sha = run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"], capture_output=True, text=True)
    sha = sha.stdout.strip()
    home = CACHE / "revisions" / sha[:12]
    src, target = home / "src", home / "target"
    if not (src / ".git").exists():
        shutil.rmtree(src, ignore_errors=True)
        run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--force", str(src), sha])
    if not target.exists() and TARGET.exists():
        run(["cp", "-a", str(TARGET), str(target)])
    env = {**os.environ, "CARGO_TARGET_DIR": str(target)}
    run(["cargo", "build", "--release", "--locked", "-p", "sdvt-server", "-p", "sdvt-trainer"], cwd=src, env=env)
    return sha, target / "release"


def serving(before: Path, after: Path, work: Path, before_args: list[str], loadgen_args: list[str]) -> dict:
    checkpoint = work / "paper"
    # Made by the older revision: a newer server reads older checkpoints, not the reverse.
    init = [str(before / "sdvt-train"), "init", "--obs-dim", "39", "--action-dim", "4", "--profile", "paper"]
    run([*init, "--out", str(checkpoint)], capture_output=True)
    server = subprocess.Popen(
        [str(before / "sdvt-server"), "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--log", "warn",
         "--model", f"paper={checkpoint}", *before_args],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        first = server.stdout.readline() if server.stdout else ""
        addr = re.search(r"grpc=(\S+)", first)
        if not addr:
            raise RuntimeError(f"the before server's first line has no grpc address: {first!r}")
        out = work / "serving.json"
        run(
            [str(after / "sdvt-loadgen"), "--checkpoint", str(checkpoint), "--label", "after",
             "--baseline", addr.group(1), "--baseline-pid", str(server.pid), "--baseline-label", "before",
             "--json", str(out), *loadgen_args],
        )  # fmt: skip
        return json.loads(out.read_text())
    finally:
        server.terminate()
        server.wait(timeout=30)


def in_turn(round_index: int, before: Path, after: Path) -> list[tuple[str, Path]]:
    """Both revisions in the order of round `round_index`: before first in even rounds, after
    first in odd ones. On this machine the first of back-to-back runs measures faster than the
    next (whichever binary it is: docs/design.md, "Budgets"), so a fixed order would
    favour one side; alternating it cancels that over an even number of rounds."""
    pair = [("before", before), ("after", after)]
    return pair if round_index % 2 == 0 else pair[::-1]


def native(before: Path, after: Path, rounds: int, seconds: float, iterations: int, cpu: int | None) -> dict:
    samples: dict[str, dict[str, list[float]]] = {"before": {}, "after": {}}
    pin = ["taskset", "-c", str(cpu)] if cpu is not None else []
    for round_index in range(rounds):
        for label, binaries in in_turn(round_index, before, after):
            cmd = [*pin, str(binaries / "native-bench"), "--seconds", str(seconds), "--iterations", str(iterations)]
            text = run(cmd, capture_output=True, text=True).stdout
            for name, pattern in NATIVE_FIGURES.items():
                found = pattern.search(text)
                if not found:
                    raise RuntimeError(f"native-bench printed no {name}:\n{text}")
                samples[label].setdefault(name, []).append(float(found.group(1)))
    return {name: compared(samples["before"][name], samples["after"][name]) for name in NATIVE_FIGURES}


def compared(before: list[float], after: list[float]) -> dict:
    """One figure's rounds on both revisions, their medians and the median of the rounds' ratios."""
    return {
        "before": before,
        "after": after,
        "median_before": statistics.median(before),
        "median_after": statistics.median(after),
        "median_ratio": statistics.median(a / b for a, b in zip(after, before)),
    }


TRAIN_PARTS = {"collect_s": "time/collect_s", "ppo_s": "time/ppo_s", "vae_s": "time/vae_s"}


def train_once(binaries: Path, preset: str, benchmark: str, iterations: int, pin: list[str], sets: list[str]) -> dict:
    """One fresh `sdvt-train` run: per-iteration medians of its wall time and parts."""
    with tempfile.TemporaryDirectory(prefix="sdvt-revisions-train-") as work:
        out = Path(work) / "run"
        never = str(10**9)  # no interim evaluation or checkpoint inside the measured iterations
        cmd = [*pin, str(binaries / "sdvt-train"), "--preset", preset, "--benchmark", benchmark, "--out", str(out)]
        cmd += ["--max-iterations", str(iterations), "--no-progress"]
        for key_value in ["precollect_len=0", f"eval_interval={never}", f"save_interval={never}", *sets]:
            cmd += ["--set", key_value]
        run(cmd, capture_output=True, text=True)
        records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    walls = [b["wall_time_s"] - a["wall_time_s"] for a, b in itertools.pairwise(records)]
    frames = records[1]["frames"] - records[0]["frames"]
    timed = records[1:]
    figures = {name: statistics.median(r[key] for r in timed) for name, key in TRAIN_PARTS.items()}
    figures["iteration_s"] = statistics.median(walls)
    figures["frames_per_s"] = frames / figures["iteration_s"]
    return figures


def train(before: Path, after: Path, specs: list[list[str]], rounds: int, cpu: int | None, sets: list[str]) -> dict:
    pin = ["taskset", "-c", str(cpu)] if cpu is not None else []
    results = {}
    for preset, benchmark, iterations in specs:
        # Meta-World's worker processes need every core; only the native benchmark is pinned.
        spec_pin = pin if benchmark == "native" else []
        samples: dict[str, list[dict]] = {"before": [], "after": []}
        for round_index in range(rounds):
            for label, binaries in in_turn(round_index, before, after):
                samples[label].append(train_once(binaries, preset, benchmark, int(iterations), spec_pin, sets))
        results[f"{preset}@{benchmark}"] = {
            name: compared([f[name] for f in samples["before"]], [f[name] for f in samples["after"]])
            for name in [*TRAIN_PARTS, "iteration_s", "frames_per_s"]
        }
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", help="the revision measured as the baseline")
    parser.add_argument("--after", default="HEAD", help="the revision compared with it [default: HEAD]")
    parser.add_argument("--native-rounds", type=int, default=3)
    parser.add_argument("--native-seconds", type=float, default=5.0, help="native-bench --seconds")
    parser.add_argument("--native-iterations", type=int, default=3, help="native-bench --iterations")
    parser.add_argument(
        "--before-arg",
        action="append",
        default=[],
        help="an argument for the BEFORE revision's sdvt-server (repeatable), e.g. to give it a default the "
        "AFTER revision changed: --before-arg=--dense-max-batch=1000000",
    )
    parser.add_argument(
        "--native-cpu", type=int, default=None, help="pin native-bench to this CPU (taskset), e.g. a quiet core"
    )
    parser.add_argument(
        "--build-only", action="store_true", help="build both revisions and stop (measure later, on quiet cores)"
    )
    parser.add_argument(
        "--train",
        nargs=3,
        action="append",
        default=[],
        metavar=("PRESET", "BENCHMARK", "ITERATIONS"),
        help="also time sdvt-train on both revisions (repeatable), e.g. --train varibad native 8 "
        "--train sdvt-lw metaworld:ML10 2",
    )
    parser.add_argument("--train-rounds", type=int, default=3)
    parser.add_argument("--train-set", action="append", default=[], help="a --set for every --train run (repeatable)")
    parser.add_argument("--skip-serving", action="store_true")
    parser.add_argument("--skip-native", action="store_true")
    parser.add_argument("--json", type=Path, help="write every figure here")
    parser.add_argument("loadgen_args", nargs="*", help="after --: more sdvt-loadgen arguments")
    options = parser.parse_args()
    (before_sha, before), (after_sha, after) = build(options.before), build(options.after)
    if options.build_only:
        return
    figures: dict = {"before": before_sha, "after": after_sha, "loadgen_args": options.loadgen_args}
    figures["before_args"] = options.before_arg
    if not options.skip_native:
        figures["native_bench"] = native(
            before, after, options.native_rounds, options.native_seconds, options.native_iterations, options.native_cpu
        )
    if options.train:
        figures["train"] = train(
            before, after, options.train, options.train_rounds, options.native_cpu, options.train_set
        )
    if not options.skip_serving:
        with tempfile.TemporaryDirectory(prefix="sdvt-revisions-") as work:
            figures["serving"] = serving(before, after, Path(work), options.before_arg, options.loadgen_args)
    for name, f in figures.get("native_bench", {}).items():
        print(f"native-bench {name}: before {f['median_before']:.4g}, after {f['median_after']:.4g}, "
              f"after/before {f['median_ratio']:.3f}")  # fmt: skip
    for spec, parts in figures.get("train", {}).items():
        for name, f in parts.items():
            print(f"sdvt-train {spec} {name}: before {f['median_before']:.4g}, after {f['median_after']:.4g}, "
                  f"after/before {f['median_ratio']:.3f}")  # fmt: skip
    if options.json:
        options.json.write_text(json.dumps(figures, indent=2))
        print(f"figures: {options.json}")


if __name__ == "__main__":
    main()
