"""`composition(trajectory | mcap_path)`: the per-step and final subtask composition the model
infers from a recorded trajectory: the gRPC `ComputeComposition` on the client's own server by
default, `POST /v1/compositions` (openapi.yaml) only when a REST base URL is given (`rest=` or
`SDVT_REST_URL`)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import requests

from ._proto import policy_pb2 as pb
from .client import Client
from .errors import SdvtError, from_http_response
from .mcap_log import read_mcap, step_record_json

STEP_RECORD_FIELDS = (
    "obs",
    "reward",
    "terminal_obs",
    "episode_start",
    "final",
    "act_only",
    "terminal_obs_missing",
    "action",
)


@dataclass
class Composition:
    """One belief per step record (omega (T, K), mu and logvar (T, L)), the final omega, the
    heaviest subtasks as (index, weight), and the checkpoint that computed them."""

    omega: np.ndarray
    mu: np.ndarray
    logvar: np.ndarray
    composition: np.ndarray
    top_subtasks: list[tuple[int, float]]
    checkpoint_sha256: str


def _record(step: dict[str, Any], index: int) -> pb.StepRecord:
    unknown = sorted(set(step) - set(STEP_RECORD_FIELDS))
    if unknown:
        raise SdvtError(
            "INVALID_ARGUMENT",
            f"step record {index} has fields the protocol does not know: {unknown} (known: {STEP_RECORD_FIELDS})",
            field=f"steps[{index}].{unknown[0]}",
        )
    return pb.StepRecord(**step)


def _over_grpc(client: Client, steps: list[pb.StepRecord], model: str, seed: int, top: int) -> Composition:
    request = pb.ComputeCompositionRequest(model=model, steps=steps, seed=seed, top=top)
    reply = client._call("ComputeComposition", request)
    return Composition(
        omega=np.asarray([b.omega_y for b in reply.beliefs], dtype=np.float32),
        mu=np.asarray([b.mu_z for b in reply.beliefs], dtype=np.float32),
        logvar=np.asarray([b.logvar_z for b in reply.beliefs], dtype=np.float32),
        composition=np.asarray(reply.composition, dtype=np.float32),
        top_subtasks=[(int(t.index), float(t.weight)) for t in reply.top_subtasks],
        checkpoint_sha256=reply.checkpoint_sha256,
    )


def _rest_tls() -> dict[str, Any]:
    """requests' TLS arguments for an https:// REST URL, from the variables the gRPC client
    reads (client.tls_credentials): the CA to trust and a client certificate."""
    tls: dict[str, Any] = {}
    if os.environ.get("SDVT_TLS_CA"):
        tls["verify"] = os.environ["SDVT_TLS_CA"]
    if os.environ.get("SDVT_TLS_CLIENT_CERT"):
        tls["cert"] = (os.environ["SDVT_TLS_CLIENT_CERT"], os.environ.get("SDVT_TLS_CLIENT_KEY", ""))
    return tls


def _over_rest(url: str, steps: list[dict[str, Any]], model: str, seed: int | None, top: int, token, timeout):
    body: dict[str, Any] = {"trajectory": steps, "top": top}
    if model:
        body["model"] = model
    if seed is not None:
        body["seed"] = seed
    headers = {"authorization": f"Bearer {token}"} if token else {}
    endpoint = f"{url.rstrip('/')}/v1/compositions"
    try:
        response = requests.post(endpoint, json=body, headers=headers, timeout=timeout, **_rest_tls())
    except requests.RequestException as error:
        raise SdvtError("UNAVAILABLE", f"POST {endpoint} failed: {error}") from None
    if response.status_code != 200:
        raise from_http_response(response)
    reply = response.json()
    beliefs = reply["beliefs"]
    return Composition(
        omega=np.asarray([b["omega_y"] for b in beliefs], dtype=np.float32),
        mu=np.asarray([b["mu_z"] for b in beliefs], dtype=np.float32),
        logvar=np.asarray([b["logvar_z"] for b in beliefs], dtype=np.float32),
        composition=np.asarray(reply["composition"], dtype=np.float32),
        top_subtasks=[(int(t["index"]), float(t["weight"])) for t in reply["top_subtasks"]],
        checkpoint_sha256=reply["checkpoint_sha256"],
    )


def composition(
    trajectory: list[dict[str, Any]] | str | Path,
    *,
    model: str | None = None,
    seed: int | None = None,
    top: int = 3,
    server: str | None = None,
    client: Client | None = None,
    rest: str | None = None,
    token: str | None = None,
    timeout: float = 60.0,
) -> Composition:
    """The beliefs the model infers from step records ({obs, reward, terminal_obs, episode_start,
    final, action}) or from the records of an MCAP file.

    For a file, its session seed and model id are used unless given, so that the beliefs equal
    the recorded ones, and the answer must come from the checkpoint that played it: a server
    whose checkpoint sha256 differs from the file's raises `SdvtError` FAILED_PRECONDITION.
    The call goes over gRPC to `client`, else to `server` (or `SDVT_SERVER`); over REST only
    when `rest` (or else `SDVT_REST_URL`) is a base URL (e.g. `LocalServer.base`)."""
    expected_sha256 = None
    if isinstance(trajectory, (str, Path)):
        recording = read_mcap(trajectory)
        records = list(recording.records)
        steps = [step_record_json(r) for r in records]
        if seed is None and recording.metadata.get("seed") not in (None, ""):
            seed = int(recording.metadata["seed"])
        model = model or recording.metadata.get("model_id") or None
        expected_sha256 = recording.metadata.get("checkpoint_sha256") or None
    else:
        steps = list(trajectory)
        records = None
    token = token or os.environ.get("SDVT_TOKEN")
    rest = rest or os.environ.get("SDVT_REST_URL") or None
    if rest is not None:
        # The records go as given, so that the server names any field it refuses.
        result = _over_rest(rest, steps, model or "", seed, top, token, timeout)
    else:
        records = records if records is not None else [_record(step, i) for i, step in enumerate(steps)]
        own = client is None
        client = client or Client(server, token=token, timeout=timeout)
        try:
            result = _over_grpc(client, records, model or "", seed or 0, top)
        finally:
            if own:
                client.close()
    if expected_sha256 is not None and result.checkpoint_sha256 != expected_sha256:
        raise SdvtError(
            "FAILED_PRECONDITION",
            f"{trajectory} was played by checkpoint {expected_sha256[:12]}, but the server's model "
            f"`{model}` is checkpoint {result.checkpoint_sha256[:12]}: its beliefs would not be the recorded ones",
        )
    return result
