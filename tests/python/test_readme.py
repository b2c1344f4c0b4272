"""The Python examples of `client-py/README.md` and of the main README run as written: every
```python block of each file, in order, as a script of its own in one folder that sees the
repository's shipped checkpoints under `models/` (as a user running them from the repository
root does), against real servers the blocks start themselves."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, SERVER_BIN

BLOCK = re.compile(r"^```python\n(.*?)^```\n", re.DOTALL | re.MULTILINE)
READMES = ["README.md", str(Path("client-py") / "README.md")]


def python_blocks(readme: Path) -> list[str]:
    return BLOCK.findall(readme.read_text())


def test_every_readme_has_python_blocks_and_each_is_guarded_where_it_does_work():
    for name in READMES:
        blocks = python_blocks(REPO / name)
        assert blocks, f"{name} has no python blocks"
        for block in blocks:
            # A block that starts a server or an evaluation must keep it under the main guard:
            # evaluate's spawned workers import the script.
            if "LocalServer(" in block or "evaluate(" in block:
                assert 'if __name__ == "__main__":' in block, f"{name}: unguarded block\n{block}"


@pytest.mark.slow
@pytest.mark.parametrize("readme", READMES)
def test_the_readme_python_blocks_run_as_written(readme, tmp_path):
    (tmp_path / "models").symlink_to(REPO / "models")
    env = {**os.environ, "SDVT_SERVER_BIN": str(SERVER_BIN), "MPLBACKEND": "Agg"}
    env = {k: v for k, v in env.items() if not k.startswith("SDVT_") or k == "SDVT_SERVER_BIN"}
    for index, block in enumerate(python_blocks(REPO / readme)):
        script = tmp_path / f"block{index}.py"
        script.write_text(block)
        done = subprocess.run(
            [sys.executable, str(script)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
            check=False,
        )
        log = tmp_path / "server.log"
        assert done.returncode == 0, (
            f"{readme}, block {index}:\n{block}\nstdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-5000:]}\n"
            f"server log:\n{log.read_text()[-2000:] if log.exists() else ''}"
        )
