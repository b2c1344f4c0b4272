"""The client installs like any package (client-py/README.md, "Installing"): from the files a
clean clone has (nothing generated), `python -m build` makes an sdist and, from that sdist
alone, a wheel; the sdist goes into a fresh venv with the newest allowed dependencies and the
wheel into another with every dependency at its declared floor; pip installs a git URL of a
repository holding those files into a third. In each, outside the project's venv, the package
imports and plays a short Gymnasium rollout against a real sdvt-server with an MCAP log read
back."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from conftest import REPO, SERVER_BIN, TRAIN_BIN
from packaging.utils import canonicalize_name
from packaging.version import Version

SMOKE = r"""
import json, sys, tempfile
from pathlib import Path
import gymnasium as gym
import sdvt_client
from sdvt_client.local_server import LocalServer
from sdvt_client.mcap_log import read_mcap

server_bin, checkpoint = sys.argv[1], sys.argv[2]
with tempfile.TemporaryDirectory() as tmp:
    with LocalServer(["--model", f"pendulum={checkpoint}"], Path(tmp) / "server.log", binary=server_bin) as server:
        log = Path(tmp) / "rollout.mcap"
        result = sdvt_client.rollout(gym.make("Pendulum-v1"), server=server.grpc, n_roll=2, horizon=10, mcap_path=log)
        recording = read_mcap(log)
        if sys.argv[3:] == ["pandas"]:
            from sdvt_client.eval_table import EvalTable, TaskRow
            row = TaskRow("t", "train", {"final_success": 0.5}, [], [], count=2, ci95={"final_success": (0.1, 0.9)})
            table = EvalTable("paper", "", "b", 0, "m", "0" * 64, "p", 0, {}, False, 0, 1, {}, [0, 1], [row])
            frame = table.to_pandas()
            assert list(frame.columns) == ["task", "split", "n", "final_success", "final_success_ci95_low",
                                           "final_success_ci95_high"]
            assert frame.loc[0, "final_success_ci95_high"] == 0.9 and frame.loc[0, "n"] == 2
        print(json.dumps({
            "file": sdvt_client.__file__,
            "returns": len(result.rollout_returns),
            "logged_steps": len(recording.trajectory()),
            "sha256": result.checkpoint_sha256,
        }))
"""


def run(cmd: list[str], cwd: Path | None = None) -> str:
    """Run outside the project's venv: its PATH entry and VIRTUAL_ENV are dropped."""
    venv = os.environ.get("VIRTUAL_ENV", "")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if not (venv and p.startswith(venv)))
    done = subprocess.run(cmd, check=False, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def fresh_venv(path: Path) -> Path:
    """A venv of the base interpreter (not the project's venv); its python."""
    base = Path(getattr(sys, "_base_executable", sys.executable))
    run([str(base), "-m", "venv", str(path)])
    python = path / "bin" / "python"
    run([str(python), "-m", "pip", "install", "--quiet", "--upgrade", "pip"])
    return python


def clean_clone(dest: Path) -> Path:
    """The tracked files of client-py/ and proto/, as a clean clone has them (uncommitted edits
    to tracked files included, generated and ignored files not)."""
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "client-py", "proto"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for name in files:
        source = REPO / name
        if source.is_file():
            target = dest / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(source.read_bytes())
    return dest / "client-py"


def git_repository(dest: Path) -> Path:
    """A git repository whose one commit holds the files `clean_clone` copies (so the working
    tree's edits, committed or not, are what pip clones)."""
    clean_clone(dest)
    run(["git", "init", "--quiet", str(dest)])
    git = ["git", "-c", "user.name=sdvt tests", "-c", "user.email=tests@sdvt.invalid", "-C", str(dest)]
    run([*git, "add", "--all"])
    run([*git, "commit", "--quiet", "--message", "the client as the working tree has it"])
    return dest


def floors() -> list[str]:
    """Every dependency pinned at its declared floor (`name>=X` becomes `name==X`)."""
    project = tomllib.loads((REPO / "client-py" / "pyproject.toml").read_text())["project"]
    pins = []
    for requirement in project["dependencies"]:
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9][^,;]*)", requirement.replace(" ", ""))
        assert match, f"{requirement}: every dependency declares a floor, and only a floor"
        pins.append(f"{match[1]}=={match[2]}")
    return pins


@pytest.fixture(scope="module")
def pendulum_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "pendulum"
    cmd = [str(TRAIN_BIN), "init", "--obs-dim", "3", "--action-dim", "1", "--preset", "sdvt-lw"]
    subprocess.run([*cmd, "--profile", "cpu", "--out", str(out)], check=True, capture_output=True)
    return out


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """sdist and wheel built from a clean clone by `python -m build` (the wheel from the sdist)."""
    root = tmp_path_factory.mktemp("packaging")
    source = clean_clone(root / "clone")
    assert not (source / "sdvt_client" / "_proto").exists(), "a clean clone has no generated stubs"
    python = fresh_venv(root / "build-venv")
    run([str(python), "-m", "pip", "install", "--quiet", "build"])
    out = root / "dist"
    run([str(python), "-m", "build", "--outdir", str(out), str(source)])
    return out


def smoke(python: Path, venv: Path, checkpoint: Path, *extra: str) -> dict:
    reply = json.loads(run([str(python), "-c", SMOKE, str(SERVER_BIN), str(checkpoint), *extra]).splitlines()[-1])
    assert Path(reply["file"]).is_relative_to(venv), f"imported {reply['file']}, not the package in {venv}"
    assert reply["returns"] == 2
    assert reply["logged_steps"] == 2 * 10 + 1, "every step of the meta-episode is in the MCAP log"
    return reply


def test_sdist_installs_with_the_newest_dependencies_and_the_pandas_extra(
    dist: Path, pendulum_checkpoint: Path, tmp_path: Path
) -> None:
    (sdist,) = dist.glob("*.tar.gz")
    names = run(["tar", "tzf", str(sdist)]).split()
    for carried in ["generate_stubs.py", "proto/sdvt/v1/policy.proto", "sdvt_client/_proto/policy_pb2.py"]:
        assert any(n.endswith(carried) for n in names), f"the sdist carries {carried}"
    venv = tmp_path / "venv"
    python = fresh_venv(venv)
    run([str(python), "-m", "pip", "install", "--quiet", f"sdvt-client[pandas] @ {sdist.as_uri()}"])
    smoke(python, venv, pendulum_checkpoint, "pandas")


def test_wheel_installs_with_every_dependency_at_its_floor(
    dist: Path, pendulum_checkpoint: Path, tmp_path: Path
) -> None:
    (wheel,) = dist.glob("*.whl")
    venv = tmp_path / "venv"
    python = fresh_venv(venv)
    pins = floors()
    run([str(python), "-m", "pip", "install", "--quiet", str(wheel), *pins])
    frozen = dict(line.split("==", 1) for line in run([str(python), "-m", "pip", "freeze"]).split() if "==" in line)
    installed = {canonicalize_name(name): Version(version) for name, version in frozen.items()}
    for pin in pins:
        name, version = pin.split("==")
        assert installed.get(canonicalize_name(name)) == Version(version), f"{pin} is what the floors venv runs"
    smoke(python, venv, pendulum_checkpoint)


def test_a_git_url_installs_from_a_clean_clone(pendulum_checkpoint: Path, tmp_path: Path) -> None:
    repository = git_repository(tmp_path / "repository")
    venv = tmp_path / "venv"
    python = fresh_venv(venv)
    url = f"git+{repository.as_uri()}#subdirectory=client-py"
    run([str(python), "-m", "pip", "install", "--quiet", f"sdvt-client @ {url}"])
    smoke(python, venv, pendulum_checkpoint)


def test_the_build_generates_with_the_projects_grpcio_tools() -> None:
    """The package build and the project's setup generate the same stubs."""
    build = tomllib.loads((REPO / "client-py" / "pyproject.toml").read_text())["build-system"]["requires"]
    pinned = [r for r in build if r.startswith("grpcio-tools==")]
    assert len(pinned) == 1, f"the build pins grpcio-tools exactly: {build}"
    assert pinned[0] in (REPO / "tools" / "requirements.txt").read_text().split(), "the same pin as the venv"
