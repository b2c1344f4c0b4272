"""bench/study.py's statistics and report: Welch's comparison against its formula, and the
report of the archived v1 study (every table built from the committed run files)."""

from __future__ import annotations

import importlib.util
import math
import re
import subprocess
import sys

import pytest
from conftest import REPO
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
    cmd += ["--archive", str(REPO / "docs" / "results-native" / "full" / "runs")]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    text = (tmp_path / "full" / "results.md").read_text()
    for ours, theirs in study.COMPARISONS:
        assert f"| {ours} − {theirs} |" in text
    assert "| press-push | test |" in text and "| oracle | " in text
    figures = tmp_path / "full" / "figures"
    assert (figures / "learning-curves.png").exists() and (figures / "composition-neighbours-sdvt-lw.png").exists()
    # The committed report is this one.
    committed = (REPO / "docs" / "results-native" / "full" / "results.md").read_text()

    def body(report: str) -> str:
        return re.sub(r"wall time of this invocation: \d+ s", "", report.split("Frames per run")[1])

    assert body(committed) == body(text)
