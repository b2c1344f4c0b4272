"""TLS on both ports (docs/serving.md, "Running it off loopback"), with certificates made by
openssl at test time: a TLS client succeeds on gRPC (sync and asyncio) and REST, a plain-text
client is refused, a client trusting another CA is refused, and under mutual TLS a client
without a certificate (or with one from another CA) is refused."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import ssl
import subprocess
from pathlib import Path

import numpy as np
import pytest
import requests
import sdvt_client
from conftest import OBS_DIM, SERVER_BIN
from sdvt_client import SdvtError
from sdvt_client.aio import AsyncClient
from sdvt_client.failover import REPLICATED_HEADER
from sdvt_client.replicas import Replicas


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def new_ca(directory: Path, name: str) -> tuple[Path, Path]:
    cert, key = directory / f"{name}.pem", directory / f"{name}.key"
    openssl(
        *("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"),
        *("-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", f"/CN={name}"),
    )
    return cert, key


def issue(directory: Path, name: str, ca: tuple[Path, Path], extensions: str) -> tuple[Path, Path]:
    """A certificate for `name` signed by `ca`, with these X.509v3 extensions."""
    cert, key, request, ext = (directory / f"{name}{suffix}" for suffix in (".pem", ".key", ".csr", ".ext"))
    ext.write_text(extensions + "\n")
    openssl(
        *("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"),
        *("-keyout", str(key), "-out", str(request), "-subj", f"/CN={name}"),
    )
    openssl(
        *("x509", "-req", "-in", str(request), "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-CAcreateserial"),
        *("-out", str(cert), "-days", "2", "-extfile", str(ext)),
    )
    return cert, key


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, tuple[Path, Path]]:
    directory = tmp_path_factory.mktemp("pki")
    ca, other_ca = new_ca(directory, "sdvt-test-ca"), new_ca(directory, "another-ca")
    return {
        "ca": ca,
        "other_ca": other_ca,
        "server": issue(directory, "server", ca, "subjectAltName=IP:127.0.0.1,DNS:localhost"),
        "client": issue(directory, "client", ca, "extendedKeyUsage=clientAuth"),
        "stranger": issue(directory, "stranger", other_ca, "extendedKeyUsage=clientAuth"),
    }


def tls_args(pki, *extra: str) -> list[str]:
    cert, key = pki["server"]
    return ["--tls-cert", str(cert), "--tls-key", str(key), *extra]


def one_step(client: sdvt_client.Client) -> np.ndarray:
    with client.create_session(seed=1) as session:
        return session.first(np.zeros(OBS_DIM)).action


def test_tls_serves_grpc_and_rest_and_refuses_plain_text_and_other_cas(start_server, checkpoint, pki):
    server = start_server("--model", f"m={checkpoint}", *tls_args(pki))
    ca = pki["ca"][0]
    with sdvt_client.Client(server.grpc, tls=ca) as client:
        assert [m.id for m in client.list_models()] == ["m"]
        assert one_step(client).shape == (2,)

    async def over_asyncio():
        async with AsyncClient(server.grpc, tls=ca.read_bytes()) as client:
            return [m.id for m in await client.list_models()]

    assert asyncio.run(over_asyncio()) == ["m"]
    health = requests.get(f"https://{server.http}/healthz", verify=ca, timeout=10)
    assert health.status_code == 200
    # ALPN offers HTTP/1.1 as well as h2 on the REST port: a TLS socket sees it.
    context = ssl.create_default_context(cafile=ca)
    context.set_alpn_protocols(["http/1.1"])
    host, port = server.http.rsplit(":", 1)
    with (
        socket.create_connection((host, int(port)), timeout=10) as raw,
        context.wrap_socket(raw, server_hostname=host) as tls,
    ):
        assert tls.selected_alpn_protocol() == "http/1.1"

    for refused in ({"tls": False}, {"tls": pki["other_ca"][0]}):
        with (
            sdvt_client.Client(server.grpc, timeout=5, **refused) as client,
            pytest.raises(SdvtError) as error,
        ):
            client.list_models()
        assert error.value.code == "UNAVAILABLE", refused
    with pytest.raises(requests.ConnectionError):
        requests.get(f"http://{server.http}/healthz", timeout=10)
    with pytest.raises(requests.exceptions.SSLError):
        requests.get(f"https://{server.http}/healthz", verify=pki["other_ca"][0], timeout=10)
    metrics = requests.get(f"https://{server.http}/metrics", verify=ca, timeout=10).text
    failures = {
        line.split("{")[1].split("}")[0]: float(line.split()[-1])
        for line in metrics.splitlines()
        if line.startswith("sdvt_tls_failures_total{")
    }
    assert failures['port="grpc"'] >= 1 and failures['port="http"'] >= 1, metrics


def test_mutual_tls_refuses_clients_without_a_certificate_of_its_ca(start_server, checkpoint, pki, monkeypatch):
    ca = pki["ca"][0]
    server = start_server("--model", f"m={checkpoint}", *tls_args(pki, "--tls-client-ca", str(ca)))
    with sdvt_client.Client(server.grpc, tls=ca, client_cert=pki["client"]) as client:
        assert one_step(client).shape == (2,)
    for refused in (None, pki["stranger"]):
        with (
            sdvt_client.Client(server.grpc, tls=ca, client_cert=refused, timeout=5) as client,
            pytest.raises(SdvtError) as error,
        ):
            client.list_models()
        assert error.value.code == "UNAVAILABLE", refused
    assert requests.get(f"https://{server.http}/healthz", verify=ca, cert=pki["client"], timeout=10).ok
    with pytest.raises(requests.exceptions.SSLError):
        requests.get(f"https://{server.http}/healthz", verify=ca, timeout=10)
    # What sdvt-eval and every worker's client read: the environment.
    monkeypatch.setenv("SDVT_TLS_CA", str(ca))
    monkeypatch.setenv("SDVT_TLS_CLIENT_CERT", str(pki["client"][0]))
    monkeypatch.setenv("SDVT_TLS_CLIENT_KEY", str(pki["client"][1]))
    with sdvt_client.Client(server.grpc) as client:
        assert client.tls and [m.id for m in client.list_models()] == ["m"]


def test_the_server_refuses_to_start_on_a_missing_certificate_naming_the_flag(tmp_path, checkpoint, pki):
    cert, key = pki["server"]
    for args, flag in [
        (["--tls-cert", str(tmp_path / "none.pem"), "--tls-key", str(key)], "--tls-cert"),
        (["--tls-cert", str(cert), "--tls-key", str(cert)], "--tls-key"),
    ]:
        done = subprocess.run(
            [str(SERVER_BIN), "--model", f"m={checkpoint}", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"]
            + args,
            check=False,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode != 0 and flag in done.stderr, done.stderr


def test_the_replica_proxy_terminates_tls_and_routes_as_in_plain_text(checkpoint, pki, tmp_path):
    """Replicas behind HAProxy with TLS on its frontends (and mutual TLS): TLS clients are served
    on both ports with the proxy's mark, the session's steps go through, plain text and a client
    trusting another CA are refused; under mutual TLS a client without a certificate is refused."""
    cert, key = pki["server"]
    ca = pki["ca"][0]
    env = {k: v for k, v in os.environ.items() if not k.startswith("SDVT_")}
    args = ["--model", f"m={checkpoint}"]
    with Replicas(2, args, workdir=tmp_path / "tls", binary=SERVER_BIN, env=env, tls_cert=cert, tls_key=key) as r:
        assert r.base.startswith("https://")
        with sdvt_client.Client(r.grpc, tls=ca) as client:
            assert one_step(client).shape == (2,)
        answer = requests.get(f"{r.base}/v1/models", verify=str(ca), timeout=10)
        assert answer.status_code == 200 and answer.headers.get(REPLICATED_HEADER) == "1"
        with pytest.raises(SdvtError) as err, sdvt_client.Client(r.grpc, tls=False, timeout=2) as plain:
            plain.list_models()
        assert err.value.code == "UNAVAILABLE"
        with pytest.raises(SdvtError), sdvt_client.Client(r.grpc, tls=pki["other_ca"][0], timeout=2) as stranger:
            stranger.list_models()
        with pytest.raises(requests.exceptions.ConnectionError):
            requests.get(f"http://{r.http}/v1/models", timeout=5)
    client_cert, client_key = pki["client"]
    mutual = {"tls_cert": cert, "tls_key": key, "tls_client_ca": ca}
    with Replicas(1, args, workdir=tmp_path / "mtls", binary=SERVER_BIN, env=env, **mutual) as r:
        with sdvt_client.Client(r.grpc, tls=ca, client_cert=(client_cert, client_key)) as client:
            assert one_step(client).shape == (2,)
        with pytest.raises(SdvtError), sdvt_client.Client(r.grpc, tls=ca, timeout=2) as anonymous:
            anonymous.list_models()
    with pytest.raises(ValueError, match="tls_cert and tls_key together"):
        Replicas(1, args, workdir=tmp_path / "half", tls_cert=cert)


def test_the_load_generator_measures_a_tls_server_against_a_plain_one(pki, tmp_path):
    """`sdvt-loadgen --tls-cert/--tls-key/--tls-ca` (bench/serving/tls.sh): a second server with
    TLS, reached over TLS, agrees with the plain one and is measured beside it; half the flags
    are refused."""
    loadgen = SERVER_BIN.with_name("sdvt-loadgen")
    cert, key = pki["server"]
    figures = tmp_path / "tls.json"
    tls = ["--tls-cert", str(cert), "--tls-key", str(key), "--tls-ca", str(pki["ca"][0])]
    quick = ["--sessions", "2", "--mode", "stream", "--rounds", "1", "--seconds", "0.3", "--latency-steps", "20"]
    done = subprocess.run(
        [str(loadgen), *tls, *quick, "--skip-raw", "--idle-sessions", "0", "--json", str(figures)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "sdvt-server-tls at 127.0.0.1:" in done.stdout and "over TLS" in done.stdout
    assert "agreement: the first omega_y of sdvt-server and sdvt-server-tls" in done.stdout
    measured = json.loads(figures.read_text())
    assert measured["targets"] == ["sdvt-server", "sdvt-server-tls"]
    assert measured["sdvt-server-tls"]["throughput_stream_2"] > 0
    assert "throughput_stream_2_vs_baseline" in measured["ratios"]
    half = subprocess.run(
        [str(loadgen), "--tls-cert", str(cert)], check=False, capture_output=True, text=True, timeout=30
    )
    assert half.returncode == 2 and "--tls-key" in half.stderr
