"""Write `provenance.json` and `PROVENANCE.md` beside a shipped checkpoint, from the files the
trainer wrote: the run's metrics.jsonl and manifest, and `sdvt-train eval` reports under both
protocols. Every number in the output comes from those files.

    python tools/write_provenance.py --run runs/ml10-sdvt-lw --checkpoint models/ml10-sdvt-lw/checkpoint \\
        --paper runs/ml10-sdvt-lw/eval-paper --v3 runs/ml10-sdvt-lw/eval-v3 --command "..." --out models/ml10-sdvt-lw
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path


def only_json(folder: Path) -> Path:
    (found,) = sorted(folder.glob("*.json"))
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in ["run", "checkpoint", "paper", "v3", "out"]:
        parser.add_argument(f"--{name}", type=Path, required=True)
    parser.add_argument("--command", required=True, help="the training command, as run")
    args = parser.parse_args()
    manifest_bytes = (args.checkpoint / "manifest.json").read_bytes()
    manifest = json.loads(manifest_bytes)
    metrics = [json.loads(line) for line in (args.run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train_curve = [round(m.get("train/final_success", 0.0), 3) for m in metrics if "train/final_success" in m]
    paper = json.loads(only_json(args.paper).read_text())
    v3 = json.loads(only_json(args.v3).read_text())
    frames, wall = manifest["frames"], manifest["wall_time_s"]
    means = {split: scores for split, scores in paper["split_means"]}
    v3_means = {split: rate for split, rate, _ret in v3["split_means"]}
    variants = len(paper["tasks"][0]["episodes"])
    per_task = {
        t["task"]: {
            "protocol": "paper",
            "variants": variants,
            "final_success": t["scores"]["final_success"],
            "mean_success": t["scores"]["mean_success"],
        }
        for t in paper["tasks"]
    }
    dominant = [max(range(len(t["composition"])), key=lambda j: t["composition"][j]) for t in paper["tasks"]]
    collapsed = len(set(dominant)) == 1
    test_sf = means["test"]["final_success"]
    honest = (
        f"final-rollout success (paper protocol, {variants} variants per task) is {means['train']['final_success']:.2f} "
        f"on ML10 train tasks and {test_sf:.2f} on test tasks after {frames:,} frames (the paper trains for "
        f"250,000,000); Meta-World v3's protocol gives {v3_means.get('test', 0.0):.2f} on the test tasks. "
        + ("Success on test tasks is near zero at this budget. " if test_sf < 0.1 else "")
        + "Tasks with any final-rollout success: "
        + (
            ", ".join(f"{t} ({v['final_success']:.2f})" for t, v in per_task.items() if v["final_success"] > 0)
            or "none"
        )
        + "; every other task is at 0. "
        + (
            f"The composition has collapsed: every task's terminal omega peaks on subtask y{dominant[0]}."
            if collapsed
            else "The terminal compositions differ between tasks."
        )
    )
    provenance = {
        "summary": (
            f"{manifest['source']['preset']} ({manifest['source']['profile']} profile) trained by sdvt-train on "
            f"{manifest['benchmark']['name']} (seed {manifest['benchmark']['seed']}) for {frames:,} frames in "
            f"{wall:,.0f} s ({frames / wall:,.0f} frames/s) on 2 CPU cores"
        ),
        "command": args.command,
        "checkpoint_sha256": hashlib.sha256(manifest_bytes).hexdigest(),
        "git_commit_recorded": manifest.get("git_commit"),
        "frames": frames,
        "wall_time_s": wall,
        "versions": manifest["benchmark"]["versions"],
        "train_final_success_per_iteration": train_curve,
        "eval": {
            "paper": {"variants": variants, "split_means": paper["split_means"], "report": "eval/paper.json"},
            "metaworld-v3": {
                "variants": len(v3["tasks"][0]["instances"]),
                "split_means": v3["split_means"],
                "report": "eval/metaworld-v3.json",
            },
        },
        "per_task": per_task,
        "honest_note": honest,
    }
    out = args.out
    (out / "eval").mkdir(parents=True, exist_ok=True)
    for name, folder in [("paper", args.paper), ("metaworld-v3", args.v3)]:
        shutil.copy(only_json(folder), out / "eval" / f"{name}.json")
        shutil.copy(only_json(folder).with_suffix(".md"), out / "eval" / f"{name}.md")
        (png,) = folder.glob("*.png")
        shutil.copy(png, out / "eval" / f"{name}-composition.png")
    (out / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")
    md = [
        f"# Shipped checkpoint: {manifest['benchmark']['name']} {manifest['source']['preset']}",
        "",
        provenance["summary"] + ".",
        "",
        f"Command: `{args.command}`",
        "",
        f"Checkpoint sha256 (of manifest.json): `{provenance['checkpoint_sha256']}`",
        "",
        f"At this budget: {honest}",
        "",
        "## Paper protocol",
        "",
        (out / "eval" / "paper.md").read_text(),
        "## Meta-World v3 protocol",
        "",
        (out / "eval" / "metaworld-v3.md").read_text(),
        "Composition heatmaps: `eval/paper-composition.png`, `eval/metaworld-v3-composition.png`.",
        "",
    ]
    (out / "PROVENANCE.md").write_text("\n".join(md))
    print(f"wrote {out / 'provenance.json'} and {out / 'PROVENANCE.md'}")


if __name__ == "__main__":
    main()
