"""The native-benchmark study: do subtask decomposition and virtual training generalise to
unseen compositions? `--world v1` (the default for now) reproduces the archived v1 results;
`--world v2` is the study on world v2, to be run once v2's calibration gates pass and its world
is frozen (docs/native-benchmark.md).

Trains every method preset, the oracles (SDVT-LW told the goal and the task, or the goal and the
subtask due now) as calibration rows and, on v2, SDVT-LW's ablations (ABLATIONS below), on the
native benchmark's default split with equal frames per run, several seeds each, two runs at a
time (one libtorch thread each); resumable: finished runs are skipped and unfinished ones
resumed with `sdvt-train resume`. Then writes a results table like the paper's Table 1
(final-rollout success on train and test, mean and 95% CI over seeds; returns), the paper's
comparisons on test SF as Welch differences with 95% intervals and p-values, the ablation table
with the same statistics against SDVT-LW, SF per task, train and test learning curves, a
composition heatmap per method and, per test task, its composition beside the train tasks that
share its subtasks.

Usage (after `. tools/env.sh`):
    python bench/study.py [--quick] [--out runs/study] [--jobs 2] [--seeds 0 1 2]
    python bench/study.py --ray-address ADDR|local [--cpus-per-run 1] [--device cuda] ...

On Ray (`--ray-address`), every (method, seed) run is one Ray task with declared resources
(`--cpus-per-run` CPUs, and one GPU with `--device cuda`), placed by Ray's scheduler on any node.
A task lost with its node or worker is retried (`--max-retries`) and resumes that run from its
newest complete checkpoint, not from zero. The run directories must be on storage every node
sees at the same path (the resume state lives there), and every node needs the same
`sdvt-train` binary at the driver's path (docs/ray.md).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

METHODS = ["sdvt", "sdvt-lw", "sd", "sd-lw", "ldm", "varibad", "rl2", "maml", "pearl"]
# Upper bounds and calibration rows rather than methods: SDVT-LW told the hidden goal and the
# task's subtasks (`oracle`), or the goal and only the subtask due now (`oracle-current`).
ORACLES = ["oracle", "oracle-current"]
# SDVT-LW's ablations in the manner of the paper's Table 10, each one change to SDVT-LW's
# preset (core/presets/methods/sdvt-lw.toml). SDVT-LW has no occupancy regularisation
# (alpha_o = 0), so its "without occupancy" row would be SDVT-LW itself: the row here turns it
# on instead (alpha_o = 1, SDVT's value).
ABLATIONS = {
    "sdvt-lw-no-dropout": ["dropout_rate=0.0"],  # p_drop = 0 on the decoders' inputs
    "sdvt-lw-with-occupancy": ["occ_loss_coeff=1.0"],  # alpha_o = 1
    "sdvt-lw-no-dispersion": ["ext_loss_coeff=0.0"],  # alpha_d = 0: no dispersion loss
    "sdvt-lw-k-ntrain": ["vae_mixture_num=num_train_tasks"],  # K = N_train instead of 5
    "sdvt-lw-fixed-virtual": ["virtual_ratio=0.1", "virtual_ratio_increment=0.0"],  # p_v = 0.1 throughout
}
ROWS = [*METHODS, *ORACLES, *ABLATIONS]
# The trainer arguments of each row: its preset, or SDVT-LW's with the row's change.
METHOD_ARGS = {
    "oracle": ["--preset", "sdvt-lw", "--oracle", "full"],
    "oracle-current": ["--preset", "sdvt-lw", "--oracle", "current"],
    **{name: ["--preset", "sdvt-lw", *[w for kv in sets for w in ("--set", kv)]] for name, sets in ABLATIONS.items()},
}
# The comparisons the paper makes, on test SF (method, against).
COMPARISONS = [
    (ours, theirs) for ours, own in [("sdvt-lw", "sd-lw"), ("sdvt", "sd")] for theirs in ["varibad", "ldm", "rl2", own]
]


def trainer_binary() -> Path:
    target = os.environ.get("CARGO_TARGET_DIR")
    if not target:
        sys.exit("run `. tools/env.sh` first (CARGO_TARGET_DIR is not set)")
    return Path(target) / "release" / "sdvt-train"


# What a finished run keeps in the archive (small, committed): enough for the table, the curves
# and the heatmaps, so that a study can span working sessions whose run folders are gone.
# `study.json` is the driver's own record of each run: every trainer invocation (segment) with
# the trainer's commit, the frames it took the run from and to, its wall time and its core; a
# segment whose driver was killed is closed when the run resumes (`interrupted`, ending at the
# checkpoint the run resumes from).
ARCHIVED = {
    "run.json": "run.json",
    "metrics.jsonl": "metrics.jsonl",
    "eval/final.json": "final.json",
    "study.json": "study.json",
}
# Kept when the run wrote them: the final evaluation's table, its composition heatmap (the SD
# family only), and the final checkpoint's manifest (its normalisers hold the composition mean
# y_bar that virtual training draws imagined compositions from; no weights).
ARCHIVED_IF_PRESENT = {
    "eval/final.md": "final.md",
    "eval/final-composition.png": "final-composition.png",
    "final-manifest.json": "final-manifest.json",
}


def restore_from_archive(run_dir: Path, archive: Path, refresh: bool = False) -> bool:
    """Put an archived finished run back in place (over a finished one too with `refresh`: a
    report reads the archive as it is now); True if there was one."""
    if not (archive / "final.json").exists() or ((run_dir / "eval" / "final.json").exists() and not refresh):
        return False
    for inside, name in {**ARCHIVED, **ARCHIVED_IF_PRESENT}.items():
        if (archive / name).exists():
            (run_dir / inside).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(archive / name, run_dir / inside)
    return True


def archive_run(run_dir: Path, archive: Path) -> None:
    archive.mkdir(parents=True, exist_ok=True)
    manifests = sorted((run_dir / "checkpoints").glob("iter-*/manifest.json"))
    if manifests:
        shutil.copy(manifests[-1], run_dir / "final-manifest.json")
    for inside, name in ARCHIVED.items():
        shutil.copy(run_dir / inside, archive / name)
    for inside, name in ARCHIVED_IF_PRESENT.items():
        if (run_dir / inside).exists():
            shutil.copy(run_dir / inside, archive / name)


def commit_archive(archive: Path, message: str, lock: threading.Lock) -> None:
    """Commit one archived run, and only its files (`git commit -- PATH`), in the repository
    that holds the archive, so that work in progress elsewhere in the checkout stays out of it.
    `lock` keeps one commit at a time (a driver's run threads may finish together); retried
    while another git command holds the index lock."""

    def git(*words: str) -> bool:
        return subprocess.run(["git", "-C", str(archive), *words], check=False, capture_output=True).returncode == 0

    with lock:
        for attempt in range(30):
            if git("add", "--", ".") and git("commit", "-q", "-m", message, "--", "."):
                return
            time.sleep(2 + attempt)
        print(f"could not commit {archive}; commit it by hand", file=sys.stderr, flush=True)


def newest_checkpoint(run_dir: Path) -> dict | None:
    """The manifest of the run's newest checkpoint (its frames and the trainer commit that wrote it)."""
    manifests = sorted((run_dir / "checkpoints").glob("iter-*/manifest.json"))
    return json.loads(manifests[-1].read_text()) if manifests else None


def _find(record: dict, key: str):
    """`key` in a manifest, at the top or one level down (its info block)."""
    if key in record:
        return record[key]
    return next((v[key] for v in record.values() if isinstance(v, dict) and key in v), None)


def run_progress(run_dir: Path) -> tuple[int, float]:
    """Frames trained and cumulative trainer wall seconds, from the run's metrics."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return 0, 0.0
    frames, wall = 0, 0.0
    for line in path.read_text().splitlines():
        if '"wall_time_s"' in line:
            record = json.loads(line)
            frames, wall = record.get("frames", frames), record.get("wall_time_s", wall)
    return frames, wall


# Per world, what the study passes beyond the cpu profile. v1: the values the archived v1 study
# ran with (before v2 became the default; the profile has since moved to 64 slots and 2 PPO
# epochs), so that resuming or extending it stays comparable. v2: the profile as it is.
STUDY_PROFILE = {
    "v1": ["--native-world", "v1", "--set", "num_processes=32", "--set", "ppo_num_epochs=4"],
    "v2": ["--native-world", "v2"],
}
# Each world's study budget B, in frames per run: v2's is read where the full-oracle row has
# learned the train tasks (docs/native-benchmark.md, "Calibration of v2").
STUDY_BUDGET = {"v1": 5_000_000, "v2": 20_000_000}


def dying_with_parent(args: list[str]) -> list[str]:
    """`args` run so that the trainer gets SIGKILL when its parent dies (util-linux's setpriv,
    where there is one): a Ray worker lost with its node then takes its trainer along, and the
    retried task is the only writer of the run directory."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "KILL", *args] if setpriv else args


def run_one(
    run_dir: Path,
    method: str,
    seed: int,
    frames: int,
    archive: Path | None,
    trainer: Path,
    extra: list[str],
    threads: int = 1,
    device: str = "cpu",
    world: str = "v1",
    core: int | None = None,
    commit_lock: threading.Lock | None = None,
) -> tuple[str, float]:
    """Train (or resume) one run; returns its status and wall seconds. `extra` goes after the
    study's own trainer arguments (e.g. `--set key=value` for a smoke run). With `core`, the
    trainer is pinned to that CPU (`taskset`); with `commit_lock` (local drivers only: Ray
    ships this function to its workers, and a lock does not travel), the archived run is
    committed under it."""
    if archive is not None and restore_from_archive(run_dir, archive):
        return "done (archived)", 0.0
    if (run_dir / "eval" / "final.json").exists():
        return "done", 0.0
    # One writer per run directory: a second driver on the same study (another core, another
    # sitting) skips the runs the first one holds.
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(run_dir.parent / f"{run_dir.name}.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return SKIPPED, 0.0
        return _train(run_dir, method, seed, frames, archive, trainer, extra, threads, device, world, core, commit_lock)


# The status of a run that another driver holds.
SKIPPED = "skipped (another driver holds it)"


def _train(run_dir, method, seed, frames, archive, trainer, extra, threads, device, world, core, commit_lock):
    if (run_dir / "eval" / "final.json").exists():  # finished by the driver that held it before
        return "done", 0.0
    common = ["--no-progress", "--threads", str(threads)]
    if (run_dir / "run.json").exists():
        args = [str(trainer), "resume", str(run_dir), *common]
    else:
        method_args = METHOD_ARGS.get(method, ["--preset", method])
        args = [str(trainer), *method_args, "--benchmark", "native", "--profile", "cpu", "--out", str(run_dir)]
        args += ["--set", f"seed={seed}", "--set", f"num_frames={frames}", *STUDY_PROFILE[world], *extra, *common]
        args += ["--device", device]
    if core is not None:
        args = ["taskset", "-c", str(core), *args]
    start = time.time()
    log = run_dir.parent / f"{run_dir.name}.log"
    run_dir.mkdir(parents=True, exist_ok=True)
    begin_segment(run_dir, trainer, core)
    with open(log, "a") as out:
        result = subprocess.run(dying_with_parent(args), check=False, stdout=out, stderr=subprocess.STDOUT)
    seconds = time.time() - start
    end_segment(run_dir, seconds, result.returncode)
    status = "trained" if result.returncode == 0 else f"failed (see {log})"
    if result.returncode == 0:
        # A finished run never resumes: its resume states (the VAE buffer and optimiser
        # moments every save_interval iterations, about 1.8 GB per 20M-frame run) go; its
        # checkpoints stay.
        shutil.rmtree(run_dir / "resume", ignore_errors=True)
    if result.returncode == 0 and archive is not None:
        archive_run(run_dir, archive)
        if commit_lock is not None:
            to_frames, wall = run_progress(run_dir)
            report = json.loads((run_dir / "eval" / "final.json").read_text())
            commit_archive(
                archive,
                f"study {world}: {method} seed {seed} archived ({to_frames:,} frames, {wall / 60:.0f} min of "
                f"trainer time, {to_frames / max(wall, 1e-9):,.0f} frames/s; final SF train "
                f"{_sf(report, 'train'):.3f}, test {_sf(report, 'test'):.3f})",
                commit_lock,
            )
    return status, seconds


def begin_segment(run_dir: Path, trainer: Path, core) -> None:
    """Open this trainer invocation's segment in the run's study.json (see ARCHIVED) before it
    starts, so that a driver killed mid-run still leaves the segment's trainer and start."""
    path = run_dir / "study.json"
    record = json.loads(path.read_text()) if path.exists() else {"segments": []}
    manifest = newest_checkpoint(run_dir)
    if record["segments"] and record["segments"][-1]["ended"] is None:
        close_interrupted(record["segments"][-1], manifest)
    record["segments"].append(
        {
            "trainer": str(trainer),
            "trainer_commit": None,
            "from_frames": (_find(manifest, "frames") or 0) if manifest else 0,
            "to_frames": None,
            "wall_s": None,
            "core": core,
            "exit_code": None,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "ended": None,
        }
    )
    path.write_text(json.dumps(record, indent=2) + "\n")


def close_interrupted(segment: dict, manifest: dict | None) -> None:
    """A segment whose driver was killed never closed: it ends where the run resumes from,
    the newest checkpoint, which that segment's trainer wrote (and says which commit it was)."""
    frames = (_find(manifest, "frames") or 0) if manifest else 0
    wrote = manifest is not None and frames > segment["from_frames"]
    segment.update(
        trainer_commit=_find(manifest, "git_commit") if wrote else None,
        to_frames=frames if wrote else segment["from_frames"],
        interrupted=True,
    )


def end_segment(run_dir: Path, seconds: float, returncode: int) -> None:
    """Close the open segment: the frames reached, the commit that wrote the newest checkpoint,
    the wall time and the exit code; and the run's totals."""
    path = run_dir / "study.json"
    record = json.loads(path.read_text())
    to_frames, wall = run_progress(run_dir)
    manifest = newest_checkpoint(run_dir) or {}
    record["segments"][-1].update(
        trainer_commit=_find(manifest, "git_commit"),
        to_frames=to_frames,
        wall_s=round(seconds, 1),
        exit_code=returncode,
        ended=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    record["frames"], record["trainer_wall_s"] = to_frames, round(wall, 1)
    record["frames_per_s"] = round(to_frames / wall, 1) if wall > 0 else None
    path.write_text(json.dumps(record, indent=2) + "\n")


def print_status(runs: dict[tuple[str, int], Path], archive: Path | None, frames: int) -> None:
    """What is done, what is under way (frames of its newest checkpoint) and what is left."""
    counts = {"done": 0, "partial": 0, "left": 0}
    for (method, seed), path in runs.items():
        archived = archive is not None and (archive / path.name / "final.json").exists()
        if archived or (path / "eval" / "final.json").exists():
            counts["done"] += 1
            source = archive / path.name if archived else path
            study = json.loads((source / "study.json").read_text()) if (source / "study.json").exists() else {}
            state = f"done ({study.get('frames', '?'):,} frames, {study.get('frames_per_s') or '?'} frames/s)"
        elif (path / "run.json").exists():
            counts["partial"] += 1
            manifest = newest_checkpoint(path)
            done = _find(manifest, "frames") if manifest else 0
            state = f"partial: newest checkpoint at {done or 0:,} of {frames:,} frames"
        else:
            counts["left"] += 1
            state = "not started"
        print(f"{method:24} seed {seed}: {state}")
    print(", ".join(f"{n} {k}" for k, n in counts.items()))


def mean_ci(values: list[float]) -> tuple[float, float]:
    """The mean and the half-width of its 95% Student's t interval (NaN below two values)."""
    from scipy import stats

    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)


def split_mean(report: dict, split: str, key: str) -> float:
    for name, scores in report["split_means"]:
        if name == split:
            return scores[key]
    raise KeyError(split)


def learning_curve(run_dir: Path) -> list[tuple[int, float, float]]:
    rows = []
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if "eval/train_final_success" in record:
            rows.append((record["frames"], record["eval/train_final_success"], record["eval/test_final_success"]))
    return sorted(set(rows))


def welch(ours: list[float], theirs: list[float]) -> tuple[float, float, float, float]:
    """Mean difference ours - theirs, its 95% Welch interval and the two-sided p-value (NaN
    where either side has under two values or neither varies)."""
    from scipy import stats

    diff = sum(ours) / len(ours) - sum(theirs) / len(theirs)
    if min(len(ours), len(theirs)) < 2:
        return diff, float("nan"), float("nan"), float("nan")
    result = stats.ttest_ind(ours, theirs, equal_var=False)
    interval = result.confidence_interval(0.95)
    return diff, float(interval.low), float(interval.high), float(result.pvalue)


def _cell(mean: float, ci: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {ci:.{digits}f}" if not math.isnan(ci) else f"{mean:.{digits}f}"


def _sf(report: dict, split: str) -> float:
    return split_mean(report, split, "final_success")


def summary_table(rows: list[str], finished: dict[str, list[dict]]) -> list[str]:
    """Table 1's layout: train and test SF and mean return R, mean ± 95% CI over seeds."""
    lines = ["| row | train SF | test SF | train R | test R | seeds |", "|---|---|---|---|---|---|"]
    for row in rows:
        reports = finished.get(row)
        if not reports:
            continue
        cells = []
        for split, key, digits in [
            ("train", "final_success", 2),
            ("test", "final_success", 2),
            ("train", "mean_return", 1),
            ("test", "mean_return", 1),
        ]:
            cells.append(_cell(*mean_ci([split_mean(r, split, key) for r in reports]), digits))
        lines.append(f"| {row} | " + " | ".join(cells) + f" | {len(reports)} |")
    return lines


def comparison_table(pairs: list[tuple[str, str]], finished: dict[str, list[dict]]) -> list[str]:
    """Test SF differences with their Welch 95% intervals and p-values."""
    lines = [
        "| comparison (test SF) | difference | 95% CI (Welch) | p | seeds |",
        "|---|---|---|---|---|",
    ]
    for ours, theirs in pairs:
        if not finished.get(ours) or not finished.get(theirs):
            continue
        a, b = ([_sf(r, "test") for r in finished[name]] for name in (ours, theirs))
        diff, low, high, p = welch(a, b)
        interval, p_cell = ("n/a", "n/a") if math.isnan(p) else (f"[{low:+.3f}, {high:+.3f}]", f"{p:.3f}")
        lines.append(f"| {ours} − {theirs} | {diff:+.3f} | {interval} | {p_cell} | {len(a)} vs {len(b)} |")
    return lines


def per_task_table(rows: list[str], finished: dict[str, list[dict]]) -> list[str]:
    """SF per task (mean ± 95% CI over seeds), train tasks first."""
    present = [r for r in rows if finished.get(r)]
    if not present:
        return []
    tasks = [(t["task"], t["split"]) for t in finished[present[0]][0]["tasks"]]
    lines = ["| task | split | " + " | ".join(present) + " |", "|---|---|" + "---|" * len(present)]
    for i, (task, split) in enumerate(tasks):
        cells = [
            _cell(*mean_ci([r["tasks"][i]["scores"]["final_success"] for r in finished[row]]), 2) for row in present
        ]
        lines.append(f"| {task} | {split} | " + " | ".join(cells) + " |")
    return lines


def _curves(plt, rows: list[str], curves: dict[str, list], path: Path, dashed: set[str]) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for row in rows:
        runs = [c for c in curves.get(row, []) if c]
        if not runs:
            continue
        common = min(len(c) for c in runs)
        xs = [runs[0][i][0] for i in range(common)]
        for ax, column in zip(axes, [1, 2]):
            # Mean over seeds and, from two seeds on, its 95% t interval as a band.
            points = [mean_ci([c[i][column] for c in runs]) for i in range(common)]
            means = [m for m, _ in points]
            (line,) = ax.plot(xs, means, label=f"{row} ({len(runs)} seeds)", linestyle="--" if row in dashed else "-")
            if len(runs) > 1:
                low, high = [max(m - h, 0.0) for m, h in points], [min(m + h, 1.0) for m, h in points]
                ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.15, linewidth=0)
    for ax, title in zip(axes, ["train tasks", "test tasks (unseen compositions)"]):
        ax.set_title(title)
        ax.set_ylim(0.0, 1.0)
        ax.set_xlabel("frames")
        ax.set_ylabel("final-rollout success (interim eval, mean and 95% CI)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_results(out: Path, runs: dict[tuple[str, int], Path], frames: int, command: str, wall: dict) -> Path:
    """results.md and figures/ in `out` from the finished runs among `runs`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    finished: dict[str, list[dict]] = {}
    curves: dict[str, list] = {}
    for (row, _seed), run_dir in sorted(runs.items()):
        final = run_dir / "eval" / "final.json"
        if final.exists():
            finished.setdefault(row, []).append(json.loads(final.read_text()))
            curves.setdefault(row, []).append(learning_curve(run_dir))
    methods = [r for r in [*METHODS, *ORACLES] if r in finished]
    ablations = [r for r in ["sdvt-lw", *ABLATIONS] if r in finished] if set(ABLATIONS) & set(finished) else []
    _curves(plt, methods, curves, figures / "learning-curves.png", set(ORACLES))
    if ablations:
        _curves(plt, ablations, curves, figures / "learning-curves-ablations.png", set())
    for row, reports in finished.items():
        _heatmap(plt, reports, figures / f"composition-{row}.png", row)
        _composition_neighbours(plt, reports, figures / f"composition-neighbours-{row}.png", row)
    sections = [
        (
            "Final-rollout success (SF) and mean return per rollout (R) of the final evaluation "
            "(all 50 variants per task, stochastic actions), mean ± 95% CI over seeds (Student t)."
        ),
        "\n".join(summary_table(methods, finished)),
        (
            "Test SF, the paper's comparisons: difference of means, its 95% interval and the p-value "
            "of Welch's t-test over seeds."
        ),
        "\n".join(comparison_table(COMPARISONS, finished)),
    ]
    if ablations:
        sections += [
            "Ablations of SDVT-LW (one change each; see bench/study.py's ABLATIONS):",
            "\n".join(summary_table(ablations, finished)),
            "\n".join(comparison_table([(a, "sdvt-lw") for a in ablations if a != "sdvt-lw"], finished)),
        ]
    sections += ["SF per task:", "\n".join(per_task_table([*methods, *ablations[1:]], finished))]
    imagined = imagined_table(runs)
    if imagined:
        sections += [
            (
                f"Imagined compositions of virtual training: {IMAGINED_DRAWS:,} draws of y~ ~ Dirichlet(y_bar) per "
                "run, y_bar the composition mean at the run's end (final-manifest.json); a draw is near a task when "
                f"its total-variation distance to the task's terminal composition (final evaluation) is at most "
                f"{NEAR_TV}. Columns: the share of draws near each task, averaged over a split's tasks, then per "
                "test task."
            ),
            "\n".join(imagined),
        ]
    per_run = [
        "| run | frames | wall s | frames/s | trainer | final virtual ratio | virtual iterations | train SF | test SF |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rank = {row: i for i, row in enumerate(ROWS)}
    for (method, seed), run_dir in sorted(runs.items(), key=lambda kv: (rank.get(kv[0][0], len(rank)), kv[0][1])):
        final = run_dir / "eval" / "final.json"
        if not final.exists():
            continue
        report = json.loads(final.read_text())
        last = [
            json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if '"wall_time_s"' in line
        ]
        end = last[-1] if last else {}
        wall_s = end.get("wall_time_s", 0.0)
        per_run.append(
            f"| {method} seed {seed} | {end.get('frames', 0):,} | {wall_s:.0f} | "
            f"{end.get('frames', 0) / max(wall_s, 1e-9):,.0f} | {trainer_revisions(run_dir)} | "
            f"{end.get('train/virtual_ratio', 0.0):.3f} | {sum(r.get('train/virtual', 0.0) > 0 for r in last)} of "
            f"{len(last)} | {_sf(report, 'train'):.3f} | {_sf(report, 'test'):.3f} |"
        )
    first = json.loads((next(iter(runs.values())) / "run.json").read_text())
    versions = ", ".join(f"{k} {v}" for k, v in sorted(first["benchmark"]["versions"].items()))
    (out / "results.md").write_text(
        f"# Native study results\n\nCommand: `{command}`\n\nFrames per run: {frames}; "
        f"wall time of this invocation: {wall['total']:.0f} s. Benchmark: {versions}.\n\n"
        + "\n\n".join(sections)
        + "\n\nPer run (from each run's metrics.jsonl and eval/final.json):\n\n"
        + "\n".join(per_run)
        + "\n"
    )
    return out / "results.md"


# Imagined compositions (docs/method.md, "Virtual training"): y~ ~ Dirichlet(y_bar), y_bar the
# policy's running mean of omega at the end of the run. Draws per run, and the distance under
# which a draw counts as near a task's terminal composition (total variation, half the L1).
IMAGINED_DRAWS = 20_000
NEAR_TV = 0.25


def imagined_table(runs: dict[tuple[str, int], Path]) -> list[str]:
    """Per SDVT-family run with virtual training: y_bar at the end, the mean largest weight of an
    imagined composition, and the share of imagined compositions near each split's tasks'
    terminal compositions (mean over the split's tasks), the test tasks one by one."""
    import numpy as np

    lines = []
    for (method, seed), run_dir in sorted(runs.items()):
        manifest_path, final = run_dir / "final-manifest.json", run_dir / "eval" / "final.json"
        if method not in ("sdvt", "sdvt-lw") or not manifest_path.exists() or not final.exists():
            continue
        y_bar = np.asarray(json.loads(manifest_path.read_text())["normalisers"]["prob"]["mean"])
        draws = np.random.default_rng(seed).dirichlet(np.maximum(y_bar, 1e-12), IMAGINED_DRAWS)
        tasks = json.loads(final.read_text())["tasks"]
        near = {
            t["task"]: float(np.mean(0.5 * np.abs(draws - np.asarray(t["composition"])).sum(1) <= NEAR_TV))
            for t in tasks
        }
        split = {t["task"]: t["split"] for t in tasks}
        if not lines:
            tests = [t["task"] for t in tasks if t["split"] == "test"]
            lines = [
                "| run | y_bar | mean largest weight of y~ | near a train task | near a test task | "
                + " | ".join(tests)
                + " |",
                "|---|---|---|---|---|" + "---|" * len(tests),
            ]
        mean_near = {sp: np.mean([v for t, v in near.items() if split[t] == sp]) for sp in ("train", "test")}
        lines.append(
            f"| {method} seed {seed} | [{' '.join(f'{v:.2f}' for v in y_bar)}] | {draws.max(1).mean():.2f} | "
            f"{mean_near['train']:.3f} | {mean_near['test']:.3f} | "
            + " | ".join(f"{near[t]:.3f}" for t in tests)
            + " |"
        )
    return lines


def trainer_revisions(run_dir: Path) -> str:
    """The trainer commits that trained the run (its study.json's segments), short."""
    path = run_dir / "study.json"
    if not path.exists():
        return "?"
    record = json.loads(path.read_text())
    commits = dict.fromkeys((seg.get("trainer_commit") or "?")[:7] for seg in record.get("segments", []))
    return ", ".join(commits) or record.get("origin", "?").split(" ")[0].split("/")[-1]


def _composition_neighbours(plt, reports: list[dict], path: Path, method: str) -> None:
    """For each test task, its terminal omega beside those of the train tasks that share a
    subtask with it (the paper's Figure 4 reading: is an unseen composition inferred as a
    mixture of the trained ones it is made of?)."""
    rows = reports[0]["tasks"]
    k = len(rows[0]["composition"])
    tests = [i for i, t in enumerate(rows) if t["split"] == "test"]
    if k == 0 or not tests:
        return

    def omega(i: int) -> list[float]:
        return [sum(r["tasks"][i]["composition"][j] for r in reports) / len(reports) for j in range(k)]

    fig, axes = plt.subplots(1, len(tests), figsize=(3.4 * len(tests), 3.2), squeeze=False, layout="constrained")
    image = None
    for ax, i in zip(axes[0], tests):
        parts = set(rows[i]["task"].split("-"))
        shared = [j for j, t in enumerate(rows) if t["split"] == "train" and parts & set(t["task"].split("-"))]
        block = [i, *shared]
        image = ax.imshow([omega(j) for j in block], cmap="viridis", vmin=0, vmax=1, aspect="auto")
        ax.set_yticks(range(len(block)), [rows[j]["task"] + (" (test)" if j == i else "") for j in block], fontsize=7)
        ax.set_xticks(range(k), [f"y{j + 1}" for j in range(k)], fontsize=7)
    fig.suptitle(f"{method}: each test task's terminal omega beside the train tasks sharing its subtasks")
    fig.colorbar(image, ax=axes[0].tolist())
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _heatmap(plt, reports: list[dict], path: Path, method: str) -> None:
    tasks = [f"{t['task']} ({t['split']})" for t in reports[0]["tasks"]]
    k = len(reports[0]["tasks"][0]["composition"])
    if k == 0:  # MAML and PEARL have no subtasks
        return
    values = [
        [sum(r["tasks"][i]["composition"][j] for r in reports) / len(reports) for j in range(k)]
        for i in range(len(tasks))
    ]
    fig, ax = plt.subplots(figsize=(1.2 + 0.6 * k, 0.45 * len(tasks) + 1.2))
    image = ax.imshow(values, cmap="viridis", vmin=0, vmax=1, aspect="auto")
    ax.set_yticks(range(len(tasks)), tasks)
    ax.set_xticks(range(k), [f"y{j + 1}" for j in range(k)])
    ax.set_title(f"{method}: terminal omega per task")
    fig.colorbar(image, ax=ax)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def run_on_ray(args: argparse.Namespace, jobs: dict[tuple[str, int], tuple]):
    """Each run as one Ray task; yields ((method, seed), (status, seconds)) in submission order.
    Ray retries a task whose worker or node died (system failures); the retry finds the run's
    run.json and resumes it."""
    import ray

    ray.init(address=None if args.ray_address == "local" else args.ray_address, log_to_driver=False)
    gpus = 1 if args.device.startswith("cuda") else 0
    task = ray.remote(num_cpus=args.cpus_per_run, num_gpus=gpus, max_retries=args.max_retries)(run_one)
    refs = {key: task.remote(*job) for key, job in jobs.items()}
    for key, ref in refs.items():
        yield key, ray.get(ref)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="one seed and a quarter of the frames")
    parser.add_argument("--out", type=Path, default=Path("runs/study"))
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--frames", type=int, default=None,
        help="frames per run [default: the study's budget B of its world: v1 5M, v2 20M]",
    )  # fmt: skip
    parser.add_argument(
        "--world", choices=sorted(STUDY_PROFILE), default="v1",
        help="native world: v1 (the archived study) or v2 (its own study, once v2's calibration gates pass)",
    )  # fmt: skip
    parser.add_argument(
        "--methods", nargs="+", choices=ROWS, default=None,
        help="rows to run [default: v1 the methods and the full oracle; v2 the methods, both oracles and the ablations]",
    )  # fmt: skip
    parser.add_argument(
        "--archive",
        type=Path,
        default=None,
        help="keep each finished run's run.json, metrics.jsonl and final eval here (e.g. under docs/) and take "
        "finished runs from it, so the study can continue in a fresh checkout",
    )
    parser.add_argument("--report-only", action="store_true", help="train nothing: tabulate the finished runs")
    parser.add_argument(
        "--report-dir", type=Path, default=None,
        help="write results.md and figures/ here [default: the study's folder under --out], e.g. beside the archive",
    )  # fmt: skip
    parser.add_argument("--status", action="store_true", help="train nothing: show what is done and what is left")
    parser.add_argument(
        "--cores", type=int, nargs="+", default=None,
        help="pin runs to these CPUs, one run per CPU at a time (taskset); sets --jobs to their number",
    )  # fmt: skip
    parser.add_argument(
        "--commit", action="store_true", help="git-commit each run's archive as soon as it is written (with --archive)"
    )
    parser.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
        help="one more preset value for every new run (after the study's own), e.g. for a smoke run",
    )  # fmt: skip
    parser.add_argument(
        "--ray-address", help="run each (method, seed) as a Ray task on this cluster ('local': a new one)"
    )
    parser.add_argument(
        "--cpus-per-run", type=int, default=1, help="Ray: CPUs each run asks for (its libtorch threads)"
    )
    parser.add_argument(
        "--trainer",
        type=Path,
        default=None,
        help="the sdvt-train binary [default: $CARGO_TARGET_DIR/release/sdvt-train]; give a copy so that "
        "rebuilding the workspace does not change the trainer under a running study",
    )
    parser.add_argument("--device", default="cpu", help="cpu, or cuda (on Ray, each run then asks for one GPU)")
    parser.add_argument("--max-retries", type=int, default=3, help="Ray: retries of a run lost with its node or worker")
    args = parser.parse_args()
    seeds = args.seeds[:1] if args.quick else args.seeds
    budget = args.frames or STUDY_BUDGET[args.world]
    frames = budget // 4 if args.quick else budget
    kind = "quick" if args.quick else "full"
    out = args.out / (kind if args.world == "v1" else f"{args.world}-{kind}")
    rows = args.methods or ([*METHODS, "oracle"] if args.world == "v1" else ROWS)
    # Seed-major order: a study cut short still has every method at the first seeds.
    runs = {(m, s): out / "runs" / f"{m}-seed{s}" for s in seeds for m in rows}
    start = time.time()
    if args.status:
        print_status(runs, args.archive, frames)
        return
    if args.report_only:
        for path in runs.values():
            if args.archive is not None:
                restore_from_archive(path, args.archive / path.name, refresh=True)
        runs = {key: path for key, path in runs.items() if (path / "eval" / "final.json").exists()}
    else:
        extra = [word for kv in args.sets for word in ("--set", kv)]

        trainer = args.trainer or trainer_binary()

        def arguments(key: tuple[str, int], path: Path) -> tuple:
            archive = args.archive and args.archive / path.name
            threads = args.cpus_per_run if args.ray_address else 1
            return (
                path.resolve(), key[0], key[1], frames, archive, trainer, extra, threads, args.device,
                args.world,
            )  # fmt: skip

        if args.ray_address:
            finished = run_on_ray(args, {key: arguments(key, path) for key, path in runs.items()})
        else:
            cores: queue.Queue = queue.Queue()
            for core in args.cores or [None] * args.jobs:
                cores.put(core)
            commit_lock = threading.Lock() if args.commit and args.archive is not None else None

            def pinned(*job):
                core = cores.get()
                try:
                    return run_one(*job, core=core, commit_lock=commit_lock)
                finally:
                    cores.put(core)

            finished, pending = {}, dict(runs)
            # Passes until nothing is left that another driver held while this one trained.
            while pending:
                with ThreadPoolExecutor(max_workers=cores.qsize()) as pool:
                    jobs = {key: pool.submit(pinned, *arguments(key, path)) for key, path in pending.items()}
                    passed = {key: job.result() for key, job in jobs.items()}
                finished.update(passed)
                trained = any(status != SKIPPED and not status.startswith("done") for status, _ in passed.values())
                pending = {key: runs[key] for key, (status, _) in passed.items() if status == SKIPPED}
                if not trained:
                    break
            finished = finished.items()
        for (method, seed), (status, seconds) in finished:
            print(f"{method} seed {seed}: {status} ({seconds:.0f} s)", flush=True)
    command = "python bench/study.py " + " ".join(sys.argv[1:])
    report = args.report_dir or out
    results = write_results(report, runs, frames, command, {"total": time.time() - start})
    print(results.read_text())
    print(f"wrote {results} and {report / 'figures'}")


if __name__ == "__main__":
    main()
