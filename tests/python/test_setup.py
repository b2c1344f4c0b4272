"""Warm means warm: the setup's build, run twice in a row, compiles nothing the second time (no
build script is rerun by a path it watches that does not exist, such as `.git/packed-refs` in a
checkout whose refs were never packed; trainer/build.rs)."""

from __future__ import annotations

import subprocess

from conftest import REPO

# The build of tools/setup.sh.
BUILD = ["cargo", "build", "--release", "--workspace", "--all-targets", "--locked"]


def test_a_second_build_compiles_nothing():
    subprocess.run(BUILD, cwd=REPO, check=True, capture_output=True)
    second = subprocess.run(BUILD, cwd=REPO, check=True, capture_output=True, text=True)
    compiled = [line for line in second.stderr.splitlines() if line.strip().startswith(("Compiling", "Running"))]
    assert not compiled, "\n".join(compiled)
