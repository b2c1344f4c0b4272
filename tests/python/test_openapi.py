"""Real REST responses of every operation in openapi.yaml, error bodies included, validated
against the schemas in openapi.yaml (jsonschema). Every documented (path, method, status) is
exercised except the ones listed in NOT_EXERCISED, and no response may have a status, a media
type or a field the document does not describe."""

from __future__ import annotations

import base64
import http.client
import json
import shutil
import socket
import subprocess
from urllib.parse import urlsplit

import jsonschema
import pytest
import requests
import yaml
from conftest import OBS_DIM, REPO, TRAIN_BIN, make_checkpoint

SPEC = yaml.safe_load((REPO / "openapi.yaml").read_text())
TOKEN = "test-token"
LIMIT = 65536
BODY_TIMEOUT_MS = 300
# Snapshots are signed: the servers of a test share the key, as replicas would.
SNAPSHOT_KEY = ("--snapshot-key", "shared by the servers of this test")
# (path, method, status) pairs that a test cannot provoke, with the reason.
NOT_EXERCISED = {
    ("/readyz", "get", "503"): "only while the server is shutting down, when it no longer accepts",
    ("/v1/compositions", "post", "500"): "beliefs that are not finite: the encoder saturates on every input "
    "f32 allows (every value 3e38 still gives finite beliefs), unlike the policy, whose 500 is exercised",
}


def node_ref_parts(ref: str) -> list[str]:
    assert ref.startswith("#/"), ref
    return ref[2:].split("/")


def resolve(node: dict) -> dict:
    while "$ref" in node:
        target = SPEC
        for part in node_ref_parts(node["$ref"]):
            target = target[part]
        node = target
    return node


def validate(instance, schema: dict) -> None:
    root = {**schema, "components": SPEC["components"]}
    jsonschema.Draft202012Validator(root).validate(instance)


def test_the_document_is_valid_openapi_31_json_schema():
    assert SPEC["openapi"].startswith("3.1")
    for name, schema in SPEC["components"]["schemas"].items():
        jsonschema.Draft202012Validator.check_schema({**schema, "title": name})


class Api:
    def __init__(self, base: str):
        self.base = base
        self.seen: set[tuple[str, str, str]] = set()
        self.http = requests.Session()

    def call(self, method: str, template: str, path: str | None = None, *, expect: int, auth=True, **kwargs):
        headers = {"Authorization": f"Bearer {TOKEN}"} if auth else {}
        r = self.http.request(method, self.base + (path or template), headers=headers, timeout=30, **kwargs)
        assert r.status_code == expect, f"{method} {path or template}: {r.status_code} {r.text[:500]}"
        self.check(method, template, r.status_code, r.headers, r.text)
        return r

    def check(self, method: str, template: str, status_code: int, headers, text: str) -> None:
        """The response (status, media type, body, headers) as the document describes it."""
        assert headers.get("x-request-id"), "every response has a request id"
        operation = SPEC["paths"][template][method.lower()]
        status = str(status_code)
        assert status in operation["responses"], f"{method} {template}: undocumented status {status}"
        response = resolve(operation["responses"][status])
        media = headers["content-type"].split(";")[0].strip()
        assert media in response["content"], f"{method} {template} {status}: undocumented media type {media}"
        schema = response["content"][media]["schema"]
        validate(json.loads(text) if media == "application/json" else text, schema)
        for name, header in response.get("headers", {}).items():
            validate(headers[name], header["schema"])
        self.seen.add((template, method.lower(), status))

    def stalled_body(self, template: str, path: str) -> dict:
        """POST the first byte of a body that announces more, then nothing: the body timeout's
        answer, checked against the document (a raw socket, as no HTTP client stalls on purpose)."""
        url = urlsplit(self.base)
        head = (
            f"POST {path} HTTP/1.1\r\nHost: {url.netloc}\r\nAuthorization: Bearer {TOKEN}\r\n"
            "Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"
        )
        with socket.create_connection((url.hostname, url.port), timeout=30) as sock:
            sock.sendall(head.encode())
            response = http.client.HTTPResponse(sock)
            response.begin()
            text = response.read().decode()
        assert response.status == 408, f"POST {path}: {response.status} {text[:500]}"
        self.check("POST", template, response.status, response.headers, text)
        return json.loads(text)


def _trajectory(n: int) -> list[dict]:
    records = [{"obs": [0.1] * OBS_DIM, "episode_start": True, "action": [0.0, 0.1]}]
    for t in range(1, n):
        records.append({"obs": [0.01 * t] * OBS_DIM, "reward": 0.5, "action": [0.2, -0.1]})
    return records


def _step_body(seq: int, **fields) -> dict:
    return {"epoch": 1, "seq": seq, **fields}


@pytest.fixture
def servers(start_server, checkpoint, tmp_path):
    own = tmp_path / "models"
    own.mkdir()
    shutil.copytree(checkpoint, own / "m")
    main = start_server(
        "--model",
        f"m={own / 'm'}",
        "--token",
        TOKEN,
        "--max-sessions",
        "3",
        "--max-message-bytes",
        str(LIMIT),
        "--body-timeout-ms",
        str(BODY_TIMEOUT_MS),
        *SNAPSHOT_KEY,
    )
    other_weights = make_checkpoint(tmp_path / "m-other", seed=1)
    helper = start_server("--model", f"m={other_weights}", "--model", f"other={checkpoint}", *SNAPSHOT_KEY)
    # Bounds as wide as f32 allows, so that inputs can overflow the networks (the 500s); and a
    # MAML model, which has no subtasks to compose (the 409 of compositions).
    maml = tmp_path / "maml"
    cmd = [str(TRAIN_BIN), "init", "--preset", "maml", "--obs-dim", str(OBS_DIM), "--action-dim", "2"]
    subprocess.run([*cmd, "--profile", "cpu", "--set", "maml_hidden_sizes=[16]", "--out", str(maml)], check=True)
    wide = start_server(
        "--model", f"m={checkpoint}", "--model", f"maml={maml}", "--token", TOKEN,
        "--max-abs-obs", "3e38", "--max-abs-reward", "3e38",
    )  # fmt: skip
    return main, helper, own / "m", wide


def _snapshot_on(helper, model: str) -> str:
    created = requests.post(f"{helper.base}/v1/sessions", json={"model": model}, timeout=30).json()
    sid = created["session_id"]
    r = requests.post(
        f"{helper.base}/v1/sessions/{sid}/steps", json=_step_body(0, obs=[0.0] * OBS_DIM, episode_start=True)
    )
    assert r.status_code == 200, r.text
    return requests.post(f"{helper.base}/v1/sessions/{sid}/snapshot", timeout=30).json()["snapshot"]


def test_every_operation_matches_openapi(servers):
    main, helper, model_dir, wide = servers
    api = Api(main.base)
    obs = [0.1] * OBS_DIM

    api.call("GET", "/healthz", expect=200, auth=False)
    ready = api.call("GET", "/readyz", expect=200, auth=False).json()
    assert ready["status"] == "ready"
    text = api.call("GET", "/metrics", expect=200).text
    assert "sdvt_batch_size_bucket" in text
    api.call("GET", "/metrics", expect=401, auth=False)

    models = api.call("GET", "/v1/models", expect=200).json()
    assert [m["id"] for m in models["models"]] == ["m"]
    api.call("GET", "/v1/models", expect=401, auth=False)
    api.call("GET", "/v1/models/{id}", "/v1/models/m", expect=200)
    api.call("GET", "/v1/models/{id}", "/v1/models/nope", expect=404)
    api.call("GET", "/v1/models/{id}", "/v1/models/m", expect=401, auth=False)
    api.call("POST", "/v1/models/{id}:reload", "/v1/models/m:reload", expect=200)
    api.call("POST", "/v1/models/{id}:reload", "/v1/models/nope:reload", expect=404)
    api.call("POST", "/v1/models/{id}:reload", "/v1/models/m:reload", expect=401, auth=False)
    # A name outside the rule for model names is refused where it arrives.
    err = api.call("GET", "/v1/models/{id}", "/v1/models/%C3%8B", expect=400).json()
    assert err["error"]["field"] == "model"
    api.call("POST", "/v1/models/{id}:reload", "/v1/models/" + "q" * 129 + ":reload", expect=400)

    composition = api.call(
        "POST", "/v1/compositions", json={"trajectory": _trajectory(4), "seed": 2}, expect=200
    ).json()
    assert len(composition["beliefs"]) == 4 and len(composition["top_subtasks"]) == 3
    err = api.call("POST", "/v1/compositions", json={"trajectory": [], "oops": 1}, expect=400).json()
    assert err["error"]["field"] == "oops"
    api.call("POST", "/v1/compositions", json={"model": "nope", "trajectory": _trajectory(1)}, expect=404)
    api.call("POST", "/v1/compositions", json={"trajectory": _trajectory(1)}, expect=401, auth=False)
    big = {"trajectory": [{"obs": [0.5] * (LIMIT // 4)}]}
    err = api.call("POST", "/v1/compositions", json=big, expect=413).json()
    assert err["error"]["code"] == "RESOURCE_EXHAUSTED"

    # Sessions (the cap is 3).
    created = api.call("POST", "/v1/sessions", json={"model": "m", "seed": 5}, expect=200).json()
    sid = created["session_id"]
    err = api.call("POST", "/v1/sessions", json={"model": "m", "sede": 5}, expect=400).json()
    assert err["error"]["field"] == "sede"
    api.call("POST", "/v1/sessions", json={"model": "nope"}, expect=404)
    api.call("POST", "/v1/sessions", json={}, expect=401, auth=False)
    fresh = api.call("POST", "/v1/sessions", expect=200).json()["session_id"]
    spare = api.call("POST", "/v1/sessions", json={"deterministic": True}, expect=200).json()["session_id"]
    err = api.call("POST", "/v1/sessions", json={}, expect=429).json()
    assert err["error"]["code"] == "RESOURCE_EXHAUSTED"

    info = api.call("GET", "/v1/sessions/{id}", f"/v1/sessions/{fresh}", expect=200).json()
    assert info["belief"] is None and info["next_seq"] == 0
    steps = f"/v1/sessions/{sid}/steps"
    tmpl = "/v1/sessions/{id}/steps"
    first = api.call("POST", tmpl, steps, json=_step_body(0, obs=obs, episode_start=True), expect=200).json()
    for key, values in created["prior"].items():
        assert first["belief"][key] == pytest.approx(values, abs=1e-6), "the prior is the first step's belief"
    api.call("POST", tmpl, steps, json=_step_body(1, obs=obs, reward=1.0), expect=200)
    err = api.call("POST", tmpl, steps, json=_step_body(2, obs=obs[:2], reward=1.0), expect=400).json()
    assert err["error"]["field"] == "obs"
    err = api.call("POST", tmpl, steps, json=_step_body(1, obs=obs, reward=1.0), expect=409).json()
    assert err["error"]["field"] == "seq" and "expects seq 2" in err["error"]["message"]
    api.call("POST", tmpl, "/v1/sessions/0000/steps", json=_step_body(0, obs=obs, episode_start=True), expect=404)
    api.call("POST", tmpl, steps, json=_step_body(2, obs=[0.5] * (LIMIT // 4), reward=0.0), expect=413)
    api.call("POST", tmpl, steps, json=_step_body(2, obs=obs, reward=1.0), expect=401, auth=False)
    info = api.call("GET", "/v1/sessions/{id}", f"/v1/sessions/{sid}", expect=200).json()
    assert (info["next_seq"], info["steps"]) == (2, 1)
    api.call("GET", "/v1/sessions/{id}", "/v1/sessions/0000", expect=404)
    # A path segment that does not decode to UTF-8: the JSON error naming `path`.
    err = api.call("GET", "/v1/sessions/{id}", "/v1/sessions/%FF%FE", expect=400).json()
    assert err["error"]["field"] == "path"
    api.call("GET", "/v1/sessions/{id}", f"/v1/sessions/{sid}", expect=401, auth=False)

    snap_tmpl = "/v1/sessions/{id}/snapshot"
    snap = api.call("POST", snap_tmpl, f"/v1/sessions/{sid}/snapshot", expect=200).json()
    assert base64.b64decode(snap["snapshot"]).startswith(b"SDVTSNAP")
    api.call("POST", snap_tmpl, "/v1/sessions/0000/snapshot", expect=404)
    api.call("POST", snap_tmpl, "/v1/sessions/%FF/snapshot", expect=400)
    api.call("POST", snap_tmpl, f"/v1/sessions/{sid}/snapshot", expect=401, auth=False)
    spare_snap = api.call("POST", snap_tmpl, f"/v1/sessions/{spare}/snapshot", expect=200).json()["snapshot"]

    restore = "/v1/sessions:restore"
    restored = api.call("POST", restore, json={"snapshot": snap["snapshot"]}, expect=200).json()
    assert (restored["session_id"], restored["epoch"], restored["next_seq"]) == (sid, 2, 2)
    api.call("POST", restore, json={"snapshot": "not base64!"}, expect=400)
    api.call("POST", restore, json={"snapshot": _snapshot_on(helper, "other")}, expect=404)
    api.call("POST", restore, json={"snapshot": _snapshot_on(helper, "m")}, expect=409)
    api.call("POST", restore, json={"snapshot": snap["snapshot"]}, expect=401, auth=False)
    err = api.call("POST", tmpl, steps, json=_step_body(2, obs=obs, reward=1.0), expect=409).json()
    assert err["error"]["field"] == "epoch"

    close = "/v1/sessions/{id}"
    closed = api.call("DELETE", close, f"/v1/sessions/{spare}", expect=200).json()
    assert closed == {"steps": 0, "rollouts": 0}
    api.call("DELETE", close, f"/v1/sessions/{spare}", expect=409)
    api.call("DELETE", close, "/v1/sessions/0000", expect=404)
    api.call("DELETE", close, "/v1/sessions/%FF", expect=400)
    api.call("DELETE", close, f"/v1/sessions/{sid}", expect=401, auth=False)
    api.call("GET", "/v1/sessions/{id}", f"/v1/sessions/{spare}", expect=409)
    api.call("POST", snap_tmpl, f"/v1/sessions/{spare}/snapshot", expect=409)
    # The cap again: one slot is free; fill it, then restoring the closed session needs one more.
    api.call("POST", "/v1/sessions", json={}, expect=200)
    api.call("POST", restore, json={"snapshot": spare_snap}, expect=429)

    # A checkpoint that no longer verifies is refused and the model keeps serving.
    (model_dir / "model.safetensors").write_bytes(b"broken")
    err = api.call("POST", "/v1/models/{id}:reload", "/v1/models/m:reload", expect=409).json()
    assert "model.safetensors" in err["error"]["message"]
    api.call("POST", tmpl, steps, json={"epoch": 2, "seq": 2, "obs": obs, "reward": 0.0}, expect=200)

    # 500: a result that is not finite (the session keeps its state).
    overflowing = Api(wide.base)
    sid = overflowing.call("POST", "/v1/sessions", json={"model": "m", "seed": 1}, expect=200).json()["session_id"]
    steps = f"/v1/sessions/{sid}/steps"
    overflowing.call("POST", tmpl, steps, json=_step_body(0, obs=obs, episode_start=True), expect=200)
    err = overflowing.call("POST", tmpl, steps, json=_step_body(1, obs=[3e38] * OBS_DIM, reward=3e38), expect=500)
    assert err.json()["error"]["code"] == "INTERNAL"
    overflowing.call("POST", tmpl, steps, json=_step_body(1, obs=obs, reward=0.0), expect=200)
    # 409: a MAML model has no subtasks to compose a trajectory from.
    body = {"model": "maml", "trajectory": _trajectory(2)}
    err = overflowing.call("POST", "/v1/compositions", json=body, expect=409).json()
    assert err["error"]["code"] == "FAILED_PRECONDITION" and err["error"]["field"] == "model"
    api.seen |= overflowing.seen

    # 408: a body that stops arriving, on every operation that reads one.
    for template, path in [
        ("/v1/sessions", "/v1/sessions"),
        ("/v1/sessions:restore", "/v1/sessions:restore"),
        ("/v1/sessions/{id}/steps", "/v1/sessions/0000/steps"),
        ("/v1/compositions", "/v1/compositions"),
    ]:
        err = api.stalled_body(template, path)
        assert err["error"]["code"] == "DEADLINE_EXCEEDED", err

    documented = {
        (path, method, status)
        for path, item in SPEC["paths"].items()
        for method, operation in item.items()
        for status in operation["responses"]
    }
    missing = documented - api.seen - set(NOT_EXERCISED)
    assert not missing, f"documented but never exercised: {sorted(missing)}"
    assert not (api.seen - documented)
