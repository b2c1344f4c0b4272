"""Print the serving figures of sdvt-server and the Python baseline against the budgets of
docs/design.md ("Budgets"). Usage: compare.py FIGURES.json (written by sdvt-loadgen --baseline:
each figure is a median over rounds, and each ratio the median of the rounds' ratios, the two
servers measured alternately)."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(figures_path: str) -> int:
    figures = json.loads(Path(figures_path).read_text())
    ours, baseline = figures["targets"]
    rust, py, ratios = figures[ours], figures[baseline], figures["ratios"]
    rows = []

    def budget(name: str, value: float | None, limit: float, at_most: bool, unit: str = "") -> None:
        if value is None:
            rows.append((name, "n/a", f"{'<=' if at_most else '>='} {limit}{unit}", "SKIPPED"))
            return
        ok = value <= limit if at_most else value >= limit
        rows.append(
            (name, f"{value:.3f}{unit}", f"{'<=' if at_most else '>='} {limit}{unit}", "ok" if ok else "MISSED")
        )

    for mode in ["unary", "stream"]:
        budget(f"p50 round trip, 1 session ({mode})", rust.get(f"latency_{mode}_p50_ms"), 0.5, True, " ms")
        budget(f"p99 round trip, 1 session ({mode})", rust.get(f"latency_{mode}_p99_ms"), 2.0, True, " ms")
    for mode in ["stream", "mux"]:
        budget(
            f"steps/s at 256 sessions ({mode}) / raw batched forward",
            ratios.get(f"ratio_{mode}_256_to_raw"),
            0.6,
            False,
        )
    for n, limit in [(1, 3.0), (16, 3.0), (256, 1.0)]:
        for mode in ["unary", "stream", "mux"]:
            ratio = ratios.get(f"throughput_{mode}_{n}_vs_baseline")
            budget(f"steps/s vs Python baseline, {n} sessions ({mode})", ratio, limit, False, "x")
    budget(f"RSS of {rust.get('idle_sessions', 0)} idle sessions", rust.get("idle_rss_mb"), 100.0, True, " MB")

    width = max(len(r[0]) for r in rows)
    print(f"{'figure':{width}}  {'measured':>12}  {'budget':>10}")
    for name, value, limit, verdict in rows:
        print(f"{name:{width}}  {value:>12}  {limit:>10}  {verdict}")
    print(f"(medians over {figures['rounds']} rounds; ratios are medians of the rounds' ratios)")
    print()
    print(f"{'steps/s':>8} {'sessions':>8} {'sdvt-server':>12} {'python':>10}")
    for mode in ["unary", "stream", "mux"]:
        for key in sorted(
            (k for k in rust if k.startswith(f"throughput_{mode}_") and k[-1].isdigit()),
            key=lambda k: int(k.rsplit("_", 1)[1]),
        ):
            n = key.rsplit("_", 1)[1]
            print(f"{mode:>8} {n:>8} {rust[key]:>12.0f} {py.get(key, float('nan')):>10.0f}")
    for mode in ["stream", "mux"]:
        if f"raw_forward_256_{mode}" in rust:
            print(
                f"raw batched forward (256 agents), beside the {mode} rounds: {rust[f'raw_forward_256_{mode}']:.0f} steps/s"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:2]))
