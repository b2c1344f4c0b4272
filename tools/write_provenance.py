"""Write `provenance.json` and `PROVENANCE.md` beside a shipped checkpoint, from the files the
trainer wrote: the run's metrics.jsonl and manifest, `sdvt-train eval` reports (the paper's
protocol; for Meta-World also Meta-World v3's) and, for a study run, its study.json (the trainer
segments). Every number in the output comes from those files.

    python tools/write_provenance.py --run runs/ml10-sdvt-lw --checkpoint models/ml10-sdvt-lw/checkpoint \\
        --paper runs/ml10-sdvt-lw/eval-paper --v3 runs/ml10-sdvt-lw/eval-v3 --command "..." --out models/ml10-sdvt-lw
    python tools/write_provenance.py --run runs/study/v2-full/runs/sdvt-lw-seed1 \\
        --checkpoint models/native-v2-sdvt-lw/checkpoint --paper runs/study/v2-full/runs/sdvt-lw-seed1/eval \\
        --command "..." --out models/native-v2-sdvt-lw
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
    for name in ["run", "checkpoint", "paper", "out"]:
        parser.add_argument(f"--{name}", type=Path, required=True)
    parser.add_argument("--v3", type=Path, help="the Meta-World v3 protocol's report (Meta-World models)")
    parser.add_argument("--command", required=True, help="the training command, as run")
    args = parser.parse_args()
    manifest_bytes = (args.checkpoint / "manifest.json").read_bytes()
    manifest = json.loads(manifest_bytes)
    metrics = [json.loads(line) for line in (args.run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train_curve = [round(m.get("train/final_success", 0.0), 3) for m in metrics if "train/final_success" in m]
    paper = json.loads(only_json(args.paper).read_text())
    v3 = json.loads(only_json(args.v3).read_text()) if args.v3 else None
    frames, wall = manifest["frames"], manifest["wall_time_s"]
    means = {split: scores for split, scores in paper["split_means"]}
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
    benchmark = manifest["benchmark"]["name"]
    native = benchmark == "native"
    test_sf = means["test"]["final_success"]
    train_name, test_name = (
        ("native train tasks", "the unseen test compositions") if native else ("ML10 train tasks", "test tasks")
    )
    # The native study's budget B (docs/results-native.md, "Protocol"): 781 iterations of 25,600 frames.
    native_budget = 19_993_600
    if native:
        times = frames / native_budget
        budget = "the native study's budget B" if times < 1.5 else f"{times:.0f} times the native study's budget B"
    else:
        budget = "the paper trains for 250,000,000"
    v3_test = {split: rate for split, rate, _return in v3["split_means"]}.get("test", 0.0) if v3 else None
    honest = (
        f"final-rollout success (paper protocol, {variants} variants per task) is {means['train']['final_success']:.2f} "
        f"on {train_name} and {test_sf:.2f} on {test_name} after {frames:,} frames ({budget})"
        + (f"; Meta-World v3's protocol gives {v3_test:.2f} on the test tasks. " if v3 else ". ")
        + ("Success on test tasks is near zero at this budget. " if test_sf < 0.1 else "")
        + "Tasks with any final-rollout success: "
        + (
            ", ".join(f"{t} ({v['final_success']:.2f})" for t, v in per_task.items() if v["final_success"] > 0)
            or "none"
        )
        + ("; every other task is at 0. " if any(v["final_success"] == 0 for v in per_task.values()) else ". ")
        + (
            f"The composition has collapsed: every task's terminal omega peaks on subtask y{dominant[0]}."
            if collapsed
            else "The terminal compositions differ between tasks."
        )
    )
    study = json.loads((args.run / "study.json").read_text()) if (args.run / "study.json").exists() else None
    trained_by = (
        ", ".join(dict.fromkeys((seg["trainer_commit"] or "?")[:7] for seg in study["segments"]))
        if study
        else (manifest.get("git_commit") or "?")[:7]
    )
    provenance = {
        "summary": (
            f"{manifest['source']['preset']} ({manifest['source']['profile']} profile) trained by sdvt-train "
            f"({trained_by}) on {benchmark} (seed {manifest['benchmark']['seed']}) for {frames:,} frames in "
            f"{wall:,.0f} s of trainer time ({frames / wall:,.0f} frames/s)"
            + (" on one core (taskset), one libtorch thread" if study else " on 2 CPU cores")
        ),
        "command": args.command,
        "run": str(args.run),
        "checkpoint_sha256": hashlib.sha256(manifest_bytes).hexdigest(),
        "git_commit_recorded": manifest.get("git_commit"),
        "frames": frames,
        "wall_time_s": wall,
        "versions": manifest["benchmark"]["versions"],
        "train_final_success_per_iteration": train_curve,
        "eval": {"paper": {"variants": variants, "split_means": paper["split_means"], "report": "eval/paper.json"}},
        "per_task": per_task,
        "honest_note": honest,
    }
    if v3:
        provenance["eval"]["metaworld-v3"] = {
            "variants": len(v3["tasks"][0]["instances"]),
            "split_means": v3["split_means"],
            "report": "eval/metaworld-v3.json",
        }
    if study:
        provenance["trainer_segments"] = study["segments"]
    out = args.out
    (out / "eval").mkdir(parents=True, exist_ok=True)
    reports = [("paper", args.paper)] + ([("metaworld-v3", args.v3)] if v3 else [])
    for name, folder in reports:
        shutil.copy(only_json(folder), out / "eval" / f"{name}.json")
        shutil.copy(only_json(folder).with_suffix(".md"), out / "eval" / f"{name}.md")
        (png,) = folder.glob("*.png")
        shutil.copy(png, out / "eval" / f"{name}-composition.png")
    for name in ["run.json", "metrics.jsonl"]:
        shutil.copy(args.run / name, out / name)
    (out / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")
    versions = ", ".join(f"{k} {v}" for k, v in manifest["benchmark"]["versions"].items())
    md = [
        f"# Shipped checkpoint: {benchmark} {manifest['source']['preset']}",
        "",
        provenance["summary"] + ".",
        "",
        f"Command: `{args.command}`",
        "",
        f"Checkpoint sha256 (of manifest.json): `{provenance['checkpoint_sha256']}`",
        "",
        f"Benchmark versions: {versions}.",
        "",
        f"At this budget: {honest}",
        "",
    ]
    if study:
        md += ["Trainer segments (study.json):", ""]
        md += [
            f"- {seg['from_frames']:,} to {seg['to_frames']:,} frames by {(seg['trainer_commit'] or '?')[:7]}"
            f" on core {seg['core']}"
            for seg in study["segments"]
        ]
        md.append("")
    for name, _folder in reports:
        md += [
            f"## {'Paper' if name == 'paper' else 'Meta-World v3'} protocol",
            "",
            (out / "eval" / f"{name}.md").read_text(),
        ]
    md += ["Composition heatmaps: " + ", ".join(f"`eval/{name}-composition.png`" for name, _ in reports) + ".", ""]
    (out / "PROVENANCE.md").write_text("\n".join(md))
    print(f"wrote {out / 'provenance.json'} and {out / 'PROVENANCE.md'}")


if __name__ == "__main__":
    main()
