"""An `sdvt-server` process on free loopback ports, for demos, notebooks and tests: it binds
127.0.0.1 only, reports the ports it got, and stops with `stop()` or at the end of a `with`."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
from pathlib import Path
from typing import Self

READY_PREFIX = "sdvt-server listening "


def server_binary() -> Path:
    """`$SDVT_SERVER_BIN`, else `$CARGO_TARGET_DIR/release/sdvt-server` (the project's build
    puts it in ~/.cache/sdvt/target), else `sdvt-server` on PATH."""
    if os.environ.get("SDVT_SERVER_BIN"):
        return Path(os.environ["SDVT_SERVER_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache" / "sdvt" / "target"))
    built = target / "release" / "sdvt-server"
    if built.exists():
        return built
    found = shutil.which("sdvt-server")
    if found is None:
        raise FileNotFoundError(f"sdvt-server is not built ({built} is missing): run `bash tools/setup.sh`")
    return Path(found)


def terminate(proc: subprocess.Popen, timeout_s: float) -> int:
    """SIGTERM `proc`, SIGKILL it if it has not exited after `timeout_s`; its exit status."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class LocalServer:
    """Start `sdvt-server ARGS` (e.g. `["--model", "m=ckpt"]`) with both ports on 127.0.0.1:0.
    `grpc` and `http` are the addresses it bound; its stderr goes to `log`."""

    def __init__(
        self,
        args: list[str],
        log: str | Path,
        *,
        binary: str | Path | None = None,
        env: dict[str, str] | None = None,
        startup_timeout_s: float = 60.0,
    ):
        self.log = Path(log)
        self._log_file = open(self.log, "w")  # noqa: SIM115 (closed in stop)
        cmd = [str(binary or server_binary()), "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._log_file, text=True, env=env)
        line: list[str] = []
        assert self.proc.stdout is not None
        stdout = self.proc.stdout
        reader = threading.Thread(target=lambda: line.append(stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=startup_timeout_s)
        if not line or not line[0].startswith(READY_PREFIX):
            self.stop()
            raise RuntimeError(f"sdvt-server did not start (said {line!r}); its log:\n{self.log.read_text()[-4000:]}")
        fields = dict(part.split("=", 1) for part in line[0][len(READY_PREFIX) :].split())
        self.grpc: str = fields["grpc"]
        self.http: str = fields["http"]
        self.base = f"http://{self.http}"

    def stop(self) -> int | None:
        """Terminate (then kill after 15 s); returns the exit status."""
        status = terminate(self.proc, 15)
        self._log_file.close()
        return status

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
