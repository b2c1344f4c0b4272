"""schemathesis against openapi.yaml on a live server: generated requests, valid and invalid,
for every operation, with every check schemathesis has (status codes and media types the
document declares, response bodies that match their schemas, schema-valid requests accepted,
invalid ones refused, headers). Fixed seed and a bounded number of examples per operation, so
that a run is repeatable and takes seconds (docs/serving.md, "Fuzzing")."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO

TOKEN = "schemathesis-token"
SEED = 20261216
EXAMPLES_PER_OPERATION = 40


def test_the_live_server_conforms_to_openapi(start_server, checkpoint, tmp_path):
    server = start_server("--model", f"m={checkpoint}", "--token", TOKEN, "--max-sessions", "100000")
    command = [
        sys.executable,
        "-m",
        "schemathesis.cli",
        "--config-file",
        str(REPO / "tests" / "python" / "schemathesis.toml"),
        "run",
        str(REPO / "openapi.yaml"),
        "--url",
        server.base,
        "--header",
        f"Authorization: Bearer {TOKEN}",
        "--checks",
        "all",
        "--seed",
        str(SEED),
        "--max-examples",
        str(EXAMPLES_PER_OPERATION),
        "--workers",
        "1",
        "--no-color",
        "--report-dir",
        str(tmp_path / "report"),
    ]
    run = subprocess.run(command, check=False, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, f"schemathesis failed:\n{run.stdout[-20000:]}\n{run.stderr[-5000:]}"
