"""Replicated serving on loopback: N `sdvt-server` replicas behind HAProxy, routed by session
(docs/replicas.md). For tests, benchmarks and trying the failover; `python -m
sdvt_client.replicas N --model m=PATH` (or `tools/serve-replicas.sh`) serves until interrupted.

HAProxy's gRPC frontend speaks HTTP/2 (h2c) and its REST frontend HTTP/1.1. Both route by the
header `x-sdvt-session-key`, which the client sets on every call of a session: consistent
hashing picks a replica for a new key, and a stick table shared by both backends keeps a key on
the replica that first served it, so adding a replica moves no open session. A replica is
routed to while its `/readyz` answers 200 (checked every 250 ms, out after two failures); a dead or draining one gets
no new sessions, and a key stuck to it moves to a live replica on its next call. Every replica
shares one snapshot key, so a session snapshotted on one restores on any other.

With `tls_cert` and `tls_key` the proxy terminates TLS on both frontends (ALPN h2 on gRPC,
HTTP/1.1 on REST; with `tls_client_ca` it also asks every client for a certificate of that CA)
and reaches the replicas on loopback in plain text: it has to read the session key to route
(docs/serving.md, "Running it off loopback").
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Self

from .failover import REPLICATED_HEADER, SESSION_KEY_HEADER
from .local_server import LocalServer, terminate

# Server slots declared in the config: replicas beyond the first ones are added at run time
# through HAProxy's admin socket, into a disabled slot (no reload, so the stick table stays).
DEFAULT_SLOTS = 8
# Health checks of /readyz: every 250 ms; two failures in a row mark a replica down (a refused
# connection fails at once, so a dead replica is out within about 0.5 s), and a check may take
# up to 2 s before it counts as failed, since a replica busy with hundreds of streams can be
# slow to answer it and must not be taken out for that.
CHECK_INTERVAL_MS = 250


def haproxy_binary() -> str:
    found = shutil.which("haproxy") or ("/usr/sbin/haproxy" if Path("/usr/sbin/haproxy").exists() else None)
    if found is None:
        raise FileNotFoundError("haproxy is not installed: `apt-get install haproxy` (bash tools/setup.sh does)")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class ProxyTls:
    """TLS at the proxy's frontends: `pem` holds the certificate chain and its private key (as
    HAProxy's `crt` takes them); `client_ca`, if given, is the CA every client must present a
    certificate of."""

    pem: Path
    client_ca: Path | None = None

    def bind_options(self, alpn: str) -> str:
        verify = "" if self.client_ca is None else f" ca-file {self.client_ca} verify required"
        return f" ssl crt {self.pem} alpn {alpn}{verify}"


def haproxy_config(grpc_port: int, http_port: int, admin_socket: Path, slots: int, tls: ProxyTls | None = None) -> str:
    """The proxy's configuration: `slots` disabled servers per backend (`r1`..), placeholders
    until `Replicas` points one at a replica and enables it; with `tls`, both frontends
    terminate TLS. Timeouts: a session's step stream lasts a whole meta-episode, so client and
    server timeouts are an hour; connecting to a replica must succeed in 1 s, else the request
    is retried and finally redispatched."""

    def servers(kind: str) -> str:
        if kind == "grpc":  # follows the state of the REST server of the same replica
            return "".join(f"  server r{i} 127.0.0.1:1 id {i} proto h2 track rest/r{i}\n" for i in range(1, slots + 1))
        check = f"check inter {CHECK_INTERVAL_MS}ms fall 2 rise 1 disabled"
        return "".join(f"  server r{i} 127.0.0.1:1 id {i} {check}\n" for i in range(1, slots + 1))

    routing = f"  balance hdr({SESSION_KEY_HEADER})\n  hash-type consistent\n"
    return (
        "global\n"
        f"  stats socket {admin_socket} mode 600 level admin\n"
        "  maxconn 8000\n"
        "defaults\n"
        "  mode http\n"
        "  timeout connect 1s\n"
        "  timeout check 2s\n"
        "  timeout client 1h\n"
        "  timeout server 1h\n"
        "  timeout http-request 10s\n"
        "  retries 2\n"
        "  option redispatch\n"
        "frontend grpc_in\n"
        f"  bind 127.0.0.1:{grpc_port} proto h2{tls.bind_options('h2') if tls else ''}\n"
        f"  http-response set-header {REPLICATED_HEADER} 1\n"
        "  default_backend grpc\n"
        "frontend rest_in\n"
        f"  bind 127.0.0.1:{http_port}{tls.bind_options('http/1.1') if tls else ''}\n"
        f"  http-response set-header {REPLICATED_HEADER} 1\n"
        "  default_backend rest\n"
        "backend grpc\n"
        f"{routing}"
        "  stick-table type string len 128 size 1m expire 24h\n"
        f"  stick on hdr({SESSION_KEY_HEADER})\n"
        f"{servers('grpc')}"
        "backend rest\n"
        f"{routing}"
        f"  stick on hdr({SESSION_KEY_HEADER}) table grpc\n"
        "  option httpchk GET /readyz\n"
        "  http-check expect status 200\n"
        f"{servers('rest')}"
    )


class Replicas:
    """`n` replicas of `sdvt-server ARGS` (each a `LocalServer`, sharing a snapshot key) behind
    one HAProxy on free loopback ports. `grpc` and `http` are the proxy's addresses; `replicas`
    the live `LocalServer`s by slot (1-based, as HAProxy names them `r1`, `r2`, ...).
    `add()` starts one more, `kill(slot)` SIGKILLs one, `drain(slot)` SIGTERMs one, `stop()`
    ends everything (also at the end of a `with`). `tls_cert` and `tls_key` (PEM files) put
    TLS on the proxy's frontends, `tls_client_ca` mutual TLS (see the module docstring); `base`
    is then an https URL."""

    def __init__(
        self,
        n: int,
        args: list[str],
        *,
        workdir: str | Path | None = None,
        slots: int = DEFAULT_SLOTS,
        binary: str | Path | None = None,
        env: dict[str, str] | None = None,
        ready_timeout_s: float = 30.0,
        tls_cert: str | Path | None = None,
        tls_key: str | Path | None = None,
        tls_client_ca: str | Path | None = None,
    ):
        if not 1 <= n <= slots:
            raise ValueError(f"n must be within 1..{slots} (slots), got {n}")
        if (tls_cert is None) != (tls_key is None) or (tls_client_ca is not None and tls_cert is None):
            raise ValueError("TLS at the proxy takes tls_cert and tls_key together (and tls_client_ca only with them)")
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="sdvt-replicas-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.args = list(args)
        self.slots = slots
        self.binary = binary
        self.ready_timeout_s = ready_timeout_s
        self.env = dict(os.environ if env is None else env)
        self.env["SDVT_SNAPSHOT_KEY"] = secrets.token_hex(32)
        self.replicas: dict[int, LocalServer] = {}
        # Slots ever given to a replica: a killed replica's slot is not reused, since its
        # stick-table entries would route old sessions to the newcomer.
        self._used: set[int] = set()
        self.admin_socket = self.workdir / "haproxy.sock"
        grpc_port, http_port = free_port(), free_port()
        self.grpc = f"127.0.0.1:{grpc_port}"
        self.http = f"127.0.0.1:{http_port}"
        tls = None
        if tls_cert is not None and tls_key is not None:
            # HAProxy takes the chain and the key from one file, readable by this user only.
            pem = self.workdir / "proxy.pem"
            pem.touch(mode=0o600)
            pem.write_bytes(Path(tls_cert).read_bytes().rstrip(b"\n") + b"\n" + Path(tls_key).read_bytes())
            tls = ProxyTls(pem, None if tls_client_ca is None else Path(tls_client_ca).resolve())
        self.tls = tls is not None
        self.base = f"{'https' if self.tls else 'http'}://{self.http}"
        config = self.workdir / "haproxy.cfg"
        config.write_text(haproxy_config(grpc_port, http_port, self.admin_socket, slots, tls))
        self._proxy_log = open(self.workdir / "haproxy.log", "w")  # noqa: SIM115 (closed in stop)
        self.proxy = subprocess.Popen(
            [haproxy_binary(), "-db", "-f", str(config)], stdout=self._proxy_log, stderr=subprocess.STDOUT
        )
        try:
            self._wait(lambda: self.admin_socket.exists(), "HAProxy's admin socket")
            for _ in range(n):
                self.add()
        except BaseException:
            self.stop()
            raise

    def admin(self, command: str) -> str:
        """One command on HAProxy's admin socket (the runtime API); its answer."""
        with socket.socket(socket.AF_UNIX) as s:
            s.connect(str(self.admin_socket))
            s.sendall(command.encode() + b"\n")
            chunks = []
            while chunk := s.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks).decode()

    def server_states(self) -> dict[int, str]:
        """Slot -> "up", "down" or "maint", as HAProxy's REST backend (which the gRPC one
        tracks) sees each replica slot."""
        lines = self.admin("show servers state rest").splitlines()
        header = next(line for line in lines if line.startswith("# be_id")).lstrip("# ").split()
        states = {}
        for line in lines:
            values = line.split()
            if len(values) != len(header) or line.startswith("#"):
                continue
            row = dict(zip(header, values, strict=True))
            admin_maint = int(row["srv_admin_state"]) & 0x01  # forced maintenance (disabled)
            up = row["srv_op_state"] == "2"
            states[int(row["srv_id"])] = "maint" if admin_maint else "up" if up else "down"
        return states

    def sticky_slot(self, key: str) -> int | None:
        """The slot the stick table holds for a session key, if any."""
        for line in self.admin(f"show table grpc key {key}").splitlines():
            if "server_id=" in line:
                return int(line.split("server_id=")[1].split()[0])
        return None

    def add(self, extra_args: list[str] | None = None) -> int:
        """Start a replica (with `extra_args` after the common ones) in the first free slot and
        route to it once HAProxy sees it ready; returns the slot."""
        free = [s for s in range(1, self.slots + 1) if s not in self._used]
        if not free:
            raise RuntimeError(f"all {self.slots} replica slots are used")
        slot = free[0]
        args = [*self.args, *(extra_args or [])]
        server = LocalServer(args, self.workdir / f"replica-{slot}.log", binary=self.binary, env=self.env)
        self.replicas[slot] = server
        self._used.add(slot)
        for backend, address in (("rest", server.http), ("grpc", server.grpc)):
            host, port = address.rsplit(":", 1)
            self.admin(f"set server {backend}/r{slot} addr {host} port {port}")
        self.admin(f"enable server rest/r{slot}")
        self._wait(lambda: self.server_states().get(slot) == "up", f"replica r{slot} to be routed to")
        return slot

    def kill(self, slot: int) -> None:
        """SIGKILL a replica (its sessions are lost with it) and wait until HAProxy routes
        around it."""
        server = self.replicas.pop(slot)
        server.proc.kill()
        server.stop()
        self._wait(lambda: self.server_states().get(slot) == "down", f"HAProxy to see r{slot} down")

    def drain(self, slot: int) -> LocalServer:
        """SIGTERM a replica: it reports not-ready and stops taking connections while open
        streams finish (at most 10 s); returns its `LocalServer` (still in `replicas` until it
        exits)."""
        server = self.replicas[slot]
        server.proc.send_signal(signal.SIGTERM)
        return server

    def _wait(self, condition, what: str) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        while not condition():
            if self.proxy.poll() is not None:
                raise RuntimeError(f"HAProxy exited ({self.proxy.returncode}): {self._proxy_log_text()}")
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"waited {self.ready_timeout_s} s for {what}; HAProxy said: {self._proxy_log_text()}"
                )
            time.sleep(0.05)

    def _proxy_log_text(self) -> str:
        self._proxy_log.flush()
        return (self.workdir / "haproxy.log").read_text()[-2000:]

    def stop(self) -> None:
        for server in self.replicas.values():
            server.stop()
        self.replicas.clear()
        terminate(self.proxy, 10)
        self._proxy_log.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sdvt_client.replicas",
        description="Serve N sdvt-server replicas behind HAProxy on loopback until interrupted.",
    )
    parser.add_argument("n", type=int, help="replicas to start")
    parser.add_argument(
        "server_args", nargs=argparse.REMAINDER, help="arguments of every sdvt-server, e.g. --model m=PATH"
    )
    parser.add_argument("--workdir", help="where the config, admin socket and logs go (default: a new temp dir)")
    parser.add_argument("--tls-cert", help="TLS on the proxy's ports: its certificate chain (PEM); with --tls-key")
    parser.add_argument("--tls-key", help="the private key of --tls-cert (PEM)")
    parser.add_argument("--tls-client-ca", help="mutual TLS: clients must present a certificate of this CA")
    options = parser.parse_args(argv)
    tls = {"tls_cert": options.tls_cert, "tls_key": options.tls_key, "tls_client_ca": options.tls_client_ca}
    with Replicas(options.n, options.server_args, workdir=options.workdir, **tls) as replicas:
        print(
            f"sdvt-replicas grpc={replicas.grpc} http={replicas.http} tls={'on' if replicas.tls else 'off'} "
            f"workdir={replicas.workdir}",
            flush=True,
        )
        for slot, server in sorted(replicas.replicas.items()):
            print(f"  r{slot}: grpc={server.grpc} http={server.http} pid={server.proc.pid}", flush=True)
        stopped = []
        signal.signal(signal.SIGTERM, lambda *_: stopped.append(True))
        try:
            while not stopped:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
