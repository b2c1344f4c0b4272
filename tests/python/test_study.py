"""bench/study.py: its statistics and report (Welch's comparison against its formula, the report
of the archived v1 study built from the committed run files), and its driver with the real
trainer (two drivers on one study share its runs, each finished run archived and committed)."""

from __future__ import annotations

import importlib.util
import json
import math
import re
import subprocess
import sys

import pytest
from conftest import REPO, TINY_NATIVE
from scipy import stats

spec = importlib.util.spec_from_file_location("study", REPO / "bench" / "study.py")
study = importlib.util.module_from_spec(spec)
spec.loader.exec_module(study)


def test_welch_and_the_t_interval_follow_their_formulas():
    a, b = [0.30, 0.42, 0.35], [0.10, 0.18, 0.05, 0.12]
    ma, mb = sum(a) / 3, sum(b) / 4
    va = sum((x - ma) ** 2 for x in a) / 2
    vb = sum((x - mb) ** 2 for x in b) / 3
    se = math.sqrt(va / 3 + vb / 4)
    df = (va / 3 + vb / 4) ** 2 / ((va / 3) ** 2 / 2 + (vb / 4) ** 2 / 3)  # Welch-Satterthwaite
    half = stats.t.ppf(0.975, df) * se
    diff, low, high, p = study.welch(a, b)
    assert diff == pytest.approx(ma - mb)
    assert (low, high) == pytest.approx((ma - mb - half, ma - mb + half))
    assert p == pytest.approx(2 * stats.t.sf((ma - mb) / se, df))
    mean, ci = study.mean_ci(a)
    assert (mean, ci) == pytest.approx((ma, stats.t.ppf(0.975, 2) * math.sqrt(va / 3)))
    # One seed: no interval.
    assert math.isnan(study.welch([0.1], b)[1]) and math.isnan(study.mean_ci([0.1])[1])


def test_the_archived_v1_study_reports_the_papers_comparisons(tmp_path):
    cmd = [sys.executable, str(REPO / "bench" / "study.py"), "--out", str(tmp_path), "--report-only"]
    cmd += ["--archive", str(REPO / "results" / "native" / "full" / "runs")]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    text = (tmp_path / "full" / "results.md").read_text()
    for ours, theirs in study.COMPARISONS:
        assert f"| {ours} − {theirs} |" in text
    assert "| press-push | test |" in text and "| oracle | " in text
    figures = tmp_path / "full" / "figures"
    assert (figures / "learning-curves.png").exists() and (figures / "composition-neighbours-sdvt-lw.png").exists()
    # The committed report is this one.
    committed = (REPO / "results" / "native" / "full" / "results.md").read_text()

    def body(report: str) -> str:
        return re.sub(r"wall time of this invocation: \d+ s", "", report.split("Frames per run")[1])

    assert body(committed) == body(text)


def test_two_drivers_share_a_study_and_commit_each_run_as_it_finishes(tmp_path):
    repo = tmp_path / "repo"
    archive = repo / "runs"
    archive.mkdir(parents=True)
    for words in (["init", "-q"], ["config", "user.email", "t@example.org"], ["config", "user.name", "t"]):
        subprocess.run(["git", "-C", str(repo), *words], check=True)
    cmd = [sys.executable, str(REPO / "bench" / "study.py"), "--world", "v2", "--methods", "varibad", "rl2"]
    cmd += ["--seeds", "0", "--frames", "10000", "--out", str(tmp_path / "out"), "--archive", str(archive)]
    cmd += [w for kv in TINY_NATIVE for w in ("--set", kv)]
    drivers = [
        subprocess.Popen(
            [*cmd, "--cores", "0", "--commit"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for _ in range(2)
    ]
    outputs = [d.communicate(timeout=600)[0] for d in drivers]
    assert all(d.returncode == 0 for d in drivers), outputs
    # Each run trained by exactly one driver, in one segment that records its trainer.
    for run in ("varibad-seed0", "rl2-seed0"):
        assert sum(f"{run.split('-seed')[0]} seed 0: trained" in out for out in outputs) == 1, outputs
        for name in ("run.json", "metrics.jsonl", "final.json", "final.md", "study.json"):
            assert (archive / run / name).exists(), f"{run}/{name} not archived"
        record = json.loads((archive / run / "study.json").read_text())
        (segment,) = record["segments"]
        assert segment["exit_code"] == 0 and segment["core"] == 0 and segment["from_frames"] == 0
        assert segment["to_frames"] == record["frames"] > 0 and record["frames_per_s"] > 0
        # Finished: its checkpoints stay, its resume states are gone.
        run_dir = tmp_path / "out" / "v2-full" / "runs" / run
        assert list((run_dir / "checkpoints").iterdir()) and not (run_dir / "resume").exists()
    log = subprocess.run(["git", "-C", str(repo), "log", "--format=%s"], check=True, capture_output=True, text=True)
    subjects = log.stdout.splitlines()
    assert len(subjects) == 2 and all("archived" in s and "final SF train" in s for s in subjects), subjects
    # A fresh checkout of the archive: --status sees both done, and a rerun trains nothing.
    status = subprocess.run([*cmd[: -len(TINY_NATIVE) * 2], "--status"], check=True, capture_output=True, text=True)
    assert "2 done, 0 partial, 0 left" in status.stdout, status.stdout
    again = subprocess.run(
        [*cmd, "--out", str(tmp_path / "fresh")], check=True, capture_output=True, text=True, timeout=300
    )
    assert again.stdout.count("done (archived)") == 2, again.stdout


def test_a_killed_drivers_segment_is_closed_at_the_checkpoint_the_run_resumes_from(tmp_path):
    # Two segments killed before they ended, then a third: each killed one ends at the newest
    # checkpoint when the next begins, with the commit that checkpoint records.
    run_dir = tmp_path / "run"
    trainer = tmp_path / "sdvt-train-abc"

    def checkpoint(iteration: int, frames: int, commit: str) -> None:
        folder = run_dir / "checkpoints" / f"iter-{iteration:06d}"
        folder.mkdir(parents=True)
        (folder / "manifest.json").write_text(json.dumps({"frames": frames, "git_commit": commit}))

    run_dir.mkdir()
    study.begin_segment(run_dir, trainer, 0)
    checkpoint(10, 256_000, "a" * 40)
    study.begin_segment(run_dir, trainer, 1)
    study.begin_segment(run_dir, trainer, 0)  # killed again before its first checkpoint
    checkpoint(20, 512_000, "b" * 40)
    study.begin_segment(run_dir, trainer, 1)
    segments = json.loads((run_dir / "study.json").read_text())["segments"]
    closed = [(s["from_frames"], s["to_frames"], s["trainer_commit"], s.get("interrupted")) for s in segments]
    assert closed == [
        (0, 256_000, "a" * 40, True),
        (256_000, 256_000, None, True),
        (256_000, 512_000, "b" * 40, True),
        (512_000, None, None, None),
    ]


def test_imagined_compositions_are_counted_near_the_tasks_they_resemble(tmp_path):
    # y_bar = (100, 100): imagined compositions close to (0.5, 0.5), so every draw is near the
    # task whose terminal composition is (0.5, 0.5) and none near (1, 0).
    run_dir = tmp_path / "sdvt-lw-seed0"
    (run_dir / "eval").mkdir(parents=True)
    (run_dir / "final-manifest.json").write_text(json.dumps({"normalisers": {"prob": {"mean": [100.0, 100.0]}}}))
    tasks = [
        {"task": "mixed", "split": "train", "composition": [0.5, 0.5]},
        {"task": "pure", "split": "test", "composition": [1.0, 0.0]},
    ]
    (run_dir / "eval" / "final.json").write_text(json.dumps({"tasks": tasks}))
    header, rule, row = study.imagined_table({("sdvt-lw", 0): run_dir})
    assert header.split("|")[-2].strip() == "pure" and rule.count("---") == 6
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[0] == "sdvt-lw seed 0" and cells[1] == "[100.00 100.00]"
    assert float(cells[2]) < 0.6 and cells[3:] == ["1.000", "0.000", "0.000"]
