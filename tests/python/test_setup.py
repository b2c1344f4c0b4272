"""Command-line behaviour of the build and the binaries. Warm means warm: the setup's build,
run twice in a row, compiles nothing the second time (no build script is rerun by a path it
watches that does not exist, such as `.git/packed-refs` in a checkout whose refs were never
packed; trainer/build.rs); and every binary answers `--help` with its usage and exit status 0."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from conftest import REPO

# The build of tools/setup.sh.
BUILD = ["cargo", "build", "--release", "--workspace", "--all-targets", "--locked"]


def test_a_second_build_compiles_nothing():
    subprocess.run(BUILD, cwd=REPO, check=True, capture_output=True)
    second = subprocess.run(BUILD, cwd=REPO, check=True, capture_output=True, text=True)
    compiled = [line for line in second.stderr.splitlines() if line.strip().startswith(("Compiling", "Running"))]
    assert not compiled, "\n".join(compiled)


# Every binary the workspace builds.
BINARIES = ["sdvt-train", "sdvt-server", "sdvt-loadgen", "native-bench", "metaworld-bench", "sdvt-module-graph"]


def test_every_binary_prints_its_usage_on_help():
    release = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "release"
    for name in BINARIES:
        # Bounded: a binary that ignored --help would start its work (Meta-World workers, a server).
        shown = subprocess.run([release / name, "--help"], check=False, capture_output=True, text=True, timeout=30)
        assert shown.returncode == 0, (name, shown.stderr[-2000:])
        assert "Usage:" in shown.stdout and "--help" in shown.stdout, (name, shown.stdout[:300])
