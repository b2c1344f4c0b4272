"""The scores and tables of `evaluate(...)`: each episode's scores under the two protocols,
per-task means with 95% intervals, and `EvalTable` (markdown, JSON, CSV and pandas)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .envs import NATIVE

PAPER = "paper"
# `evaluate("gymnasium", tasks=[env ids])`: Gymnasium envs, each variant a seed.
GYMNASIUM = "gymnasium"
METAWORLD_V3 = "metaworld-v3"
PROTOCOL_TEXT = {
    PAPER: "paper (section 5.1 of the SDVT paper: all variants, n_roll x H steps, no early termination, final-rollout success)",
    METAWORLD_V3: "metaworld-v3 (metalearning_evaluation: held-out goals, adaptation episodes, then evaluation "
    "episodes that end on success; tallied per environment instance)",
}


def mean_of(values: Iterable[float]) -> float:
    values = list(values)
    return float(sum(values) / len(values)) if values else 0.0


def episode_scores(protocol: str, e: dict[str, Any]) -> dict[str, float]:
    """One episode's (trial's) value of each score; a task's score is their mean."""
    if protocol == PAPER:
        return {
            "final_success": float(e["rollout_success"][-1]),
            "mean_success": mean_of(map(float, e["rollout_success"])),
            "mean_return": mean_of(e["rollout_returns"]),
            "final_return": e["rollout_returns"][-1],
        }
    return {
        "success_rate": e["success_rate"],
        "evaluation_return": mean_of(e["evaluation_returns"]),
        "adaptation_return": mean_of(e["adaptation_returns"]),
    }


# Scores whose per-episode values are 0 or 1: their interval is Wilson's for a proportion.
BINARY_SCORES = {"final_success"}


def mean_scores(values: Sequence[dict[str, float]]) -> dict[str, float]:
    """A task's scores: the means of its episodes' `episode_scores`."""
    return {name: mean_of(v[name] for v in values) for name in (values[0] if values else {})}


def task_scores(protocol: str, episodes: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Per-task scores from its episodes (one per variant), as the trainer computes them."""
    return mean_scores([episode_scores(protocol, e) for e in episodes])


def interval95(name: str, values: Sequence[float]) -> tuple[float, float] | None:
    """The 95% confidence interval of a task's score from its per-episode values: Wilson's for
    a success that is 0 or 1 per episode, Student's t for the others (None below 2 episodes)."""
    from scipy import stats

    n = len(values)
    if name in BINARY_SCORES and n >= 1:
        ci = stats.binomtest(round(sum(values)), n).proportion_ci(0.95, method="wilson")
        return float(ci.low), float(ci.high)
    if n < 2:
        return None
    mean, sem = float(np.mean(values)), float(stats.sem(values))
    if sem == 0.0:
        return mean, mean
    low, high = stats.t.interval(0.95, n - 1, loc=mean, scale=sem)
    return float(low), float(high)


@dataclass
class TaskRow:
    """One task: its scores (means over `count` episodes, one per variant), their 95%
    intervals (see `interval95`), the mean terminal omega and the episodes themselves."""

    task: str
    split: str
    scores: dict[str, float]
    composition: list[float]
    episodes: list[dict[str, Any]]
    count: int = 0
    ci95: dict[str, tuple[float, float] | None] = field(default_factory=dict)


@dataclass
class EvalTable:
    """A table like the paper's Table 6 with its provenance: protocol, Meta-World version, the
    model's frame budget, the benchmark seed that fixed the variants."""

    protocol: str
    protocol_description: str
    benchmark: str
    benchmark_seed: int
    model: str
    checkpoint_sha256: str
    preset: str
    frames: int
    versions: dict[str, str]
    deterministic: bool
    seed: int
    max_episode_steps: int
    episodes_per_trial: dict[str, int]
    variants: list[int]
    tasks: list[TaskRow]
    split_means: dict[str, dict[str, float]] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def score_names(self) -> list[str]:
        return list(self.tasks[0].scores) if self.tasks else []

    def task(self, name: str) -> TaskRow:
        return next(t for t in self.tasks if t.task == name)

    def markdown(self) -> str:
        label = {
            "final_success": "SF",
            "mean_success": "S",
            "mean_return": "R",
            "final_return": "RF",
            "success_rate": "success",
            "evaluation_return": "eval return",
            "adaptation_return": "adapt return",
        }
        mw = self.versions.get("metaworld", "?")
        count = f"{len(self.variants)} variant{'s' if len(self.variants) != 1 else ''} per task"
        if self.benchmark == GYMNASIUM:
            where = f"Benchmark: Gymnasium {self.versions.get('gymnasium', '?')} envs, {count} (a variant is a seed)"
        elif self.benchmark == NATIVE:
            where = (
                f"Benchmark: native world {self.versions.get('native_world', 'v1')} (seed {self.benchmark_seed}, split "
                f"{self.versions.get('native_split', '?')}), {count}"
            )
        else:
            where = (
                f"Benchmark: Meta-World {mw} {self.benchmark} (seed {self.benchmark_seed}, reward "
                f"{self.versions.get('metaworld_reward_version', '?')}, MuJoCo {self.versions.get('mujoco', '?')}), "
                f"{count}"
            )
        lines = [
            f"Protocol: {self.protocol_description}",
            where,
            (
                f"Model: {self.model} ({self.preset}, {self.frames:,} frames, checkpoint {self.checkpoint_sha256[:12]}), "
                f"{'deterministic' if self.deterministic else 'stochastic'} actions, seed {self.seed}, "
                f"H = {self.max_episode_steps}, episodes per trial: "
                + ", ".join(f"{count} {kind}" for kind, count in self.episodes_per_trial.items())
            ),
            "",
            "| task | split | n | " + " | ".join(label[s] for s in self.score_names) + " |",
            "|---|---|---:|" + "---:|" * len(self.score_names),
        ]
        for row in self.tasks:
            lines.append(
                f"| {row.task} | {row.split} | {row.count} | "
                + " | ".join(_fmt(row.scores[s]) for s in self.score_names)
                + " |"
            )
        for split, means in self.split_means.items():
            n = sum(r.count for r in self.tasks if r.split == split)
            lines.append(
                f"| **{split} mean** | {split} | {n} | " + " | ".join(_fmt(means[s]) for s in self.score_names) + " |"
            )
        first = self.score_names[0] if self.score_names else None
        if first is not None:
            lines.append("")
            lines.append(f"95% intervals of {label[first]} per task (eval.csv has every score's):")
            lines.extend(f"- {row.task}: {_interval(row.ci95.get(first))}" for row in self.tasks)
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def rows(self) -> list[dict[str, Any]]:
        """One flat record per task: task, split, n, then each score with its 95% bounds."""
        out = []
        for row in self.tasks:
            record: dict[str, Any] = {"task": row.task, "split": row.split, "n": row.count}
            for name in self.score_names:
                ci = row.ci95.get(name)
                record[name] = row.scores[name]
                record[f"{name}_ci95_low"] = None if ci is None else ci[0]
                record[f"{name}_ci95_high"] = None if ci is None else ci[1]
            out.append(record)
        return out

    def to_csv(self, path: str | Path) -> Path:
        """`rows()` as CSV (empty cells where an interval is undefined)."""
        import csv

        path = Path(path)
        records = self.rows()
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(records[0]) if records else ["task", "split", "n"])
            writer.writeheader()
            writer.writerows(records)
        return path

    def to_pandas(self) -> Any:
        """`rows()` as a pandas DataFrame (`pip install sdvt-client[pandas]`)."""
        try:
            import pandas as pd
        except ImportError as error:
            raise ImportError("to_pandas needs pandas: `pip install sdvt-client[pandas]`") from error
        return pd.DataFrame(self.rows())

    def save(self, out: str | Path) -> dict[str, Path]:
        """Write eval.json, eval.md and composition.png into `out`; returns the paths."""
        from .plots import composition_heatmap

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = {
            "json": out / "eval.json",
            "csv": out / "eval.csv",
            "markdown": out / "eval.md",
            "heatmap": out / "composition.png",
        }
        paths["json"].write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        self.to_csv(paths["csv"])
        paths["markdown"].write_text(self.markdown())
        title = f"{self.model}: terminal omega per task ({self.protocol}, mean over variants)"
        composition_heatmap([t.task for t in self.tasks], [t.composition for t in self.tasks], title, paths["heatmap"])
        return paths


def _fmt(value: float) -> str:
    return f"{value:.2f}" if abs(value) < 1e4 else f"{value:.3g}"


def _interval(ci: tuple[float, float] | None) -> str:
    return "undefined (one episode)" if ci is None else f"[{_fmt(ci[0])}, {_fmt(ci[1])}]"
