"""`composition(trajectory | mcap_path)`: the per-step and final subtask composition the model
infers from a recorded trajectory, via `POST /v1/compositions` (openapi.yaml)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import requests

from .client import rest_url
from .errors import SdvtError, from_http_response
from .mcap_log import read_mcap


@dataclass
class Composition:
    """One belief per step record (omega (T, K), mu and logvar (T, L)), the final omega and the
    heaviest subtasks as (index, weight)."""

    omega: np.ndarray
    mu: np.ndarray
    logvar: np.ndarray
    composition: np.ndarray
    top_subtasks: list[tuple[int, float]]


def composition(
    trajectory: list[dict[str, Any]] | str | Path,
    *,
    model: str | None = None,
    seed: int | None = None,
    top: int = 3,
    server: str | None = None,
    rest: str | None = None,
    token: str | None = None,
    timeout: float = 60.0,
) -> Composition:
    """Post step records ({obs, reward, terminal_obs, episode_start, final, action}) or the ones
    of a recorded MCAP file; the file's session seed (and model id) are used unless given, so
    the beliefs equal the recorded ones. The REST URL comes from `rest`, `SDVT_REST_URL`, or
    port 8080 on the gRPC host (`server` / `SDVT_SERVER`)."""
    if isinstance(trajectory, (str, Path)):
        recording = read_mcap(trajectory)
        steps = recording.trajectory()
        if seed is None and recording.metadata.get("seed"):
            seed = int(recording.metadata["seed"])
        model = model or recording.metadata.get("model_id") or None
    else:
        steps = list(trajectory)
    body: dict[str, Any] = {"trajectory": steps, "top": top}
    if model:
        body["model"] = model
    if seed is not None:
        body["seed"] = seed
    headers = {}
    token = token or os.environ.get("SDVT_TOKEN")
    if token:
        headers["authorization"] = f"Bearer {token}"
    url = f"{rest_url(server, rest)}/v1/compositions"
    try:
        response = requests.post(url, json=body, headers=headers, timeout=timeout)
    except requests.RequestException as error:
        raise SdvtError("UNAVAILABLE", f"POST {url} failed: {error}") from None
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
    )
