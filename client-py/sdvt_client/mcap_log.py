"""MCAP logs of meta-episodes: one file per meta-episode (one session), written in small chunks so
that a crash loses at most the last one, and finished in `finally` by the rollout.

Timestamps: `log_time` is simulation time, seq x the env's step duration (`env.unwrapped.dt`
where the env has one, Meta-World's 12.5 ms and Pendulum's 50 ms; else 1 ms), so that Foxglove
plays a meta-episode at the simulator's pace; `publish_time` is the client's wall clock when
the answer came (ns). `sequence` is the step's seq. Metadata values are JSON (numbers, booleans
and strings as such); `read_mcap` decodes them (and takes older files' plain strings as they are).

Channels:
- `/sdvt/step_record` (protobuf `sdvt.v1.StepRecord`): the step records of docs/design.md ("Step protocol"),
  exactly what `POST /v1/compositions` takes (the raw action taken after the step included);
- `/sdvt/step_response` (protobuf `sdvt.v1.StepResponse`): the clipped action sent to the env,
  the raw action, the belief (omega, mu, logvar) and the server's counters;
- `/sdvt/env` (JSON, with a JSON schema): rollout index, step in the rollout, reward, success;
- `/camera` (protobuf `foxglove.CompressedImage`, PNG), with `render_every=N`: the env's
  rendered frame at every Nth step (the state whose observation that step sent), so Foxglove
  shows the scene beside the plots.
A metadata record `sdvt` holds the model id, checkpoint sha256, task, variant, session seed and
more. Foxglove plots every field; `read_mcap` loads a file back into numpy arrays.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from . import foxglove
from ._proto import policy_pb2 as pb
from .client import StepResult

STEP_RECORD_TOPIC = "/sdvt/step_record"
STEP_RESPONSE_TOPIC = "/sdvt/step_response"
ENV_TOPIC = "/sdvt/env"
CAMERA_TOPIC = "/camera"
METADATA_NAME = "sdvt"
CHUNK_BYTES = 16 * 1024
DEFAULT_STEP_NS = 1_000_000


def step_ns_of(env: Any) -> int:
    """The simulated duration of one env step, in ns: the `dt` of the env (or of the env it
    wraps, following `.env`), else 1 ms."""
    for _ in range(8):
        dt = getattr(getattr(env, "unwrapped", env), "dt", None)
        if isinstance(dt, (int, float)) and dt > 0:
            return round(float(dt) * 1e9)
        env = getattr(env, "env", None)
        if env is None:
            break
    return DEFAULT_STEP_NS


def _decoded(metadata: dict[str, str]) -> dict[str, Any]:
    """Metadata values as written (JSON), or as they are for files written before that."""
    out: dict[str, Any] = {}
    for key, value in metadata.items():
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


ENV_SCHEMA = {
    "title": "sdvt.EnvStep",
    "description": "What the environment returned for the step with this sequence number.",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "description": "the step's sequence number"},
        "rollout": {"type": "integer", "description": "rollout (episode) index in the meta-episode"},
        "t": {"type": "integer", "description": "env steps taken in this rollout before this step's obs"},
        "reward": {"type": ["number", "null"], "description": "r_t, as sent (null on the first step)"},
        "success": {"type": "boolean", "description": "info['success'] of the env step that led here"},
        "latency_ms": {"type": "number", "description": "round trip of this step to the server"},
    },
}


class McapRecorder:
    """Writes one meta-episode; use as a context manager or call `close()` in `finally`. With
    `camera` (a function returning the env's current RGB frame) and `render_every`, every
    `render_every`-th step also logs a frame on `/camera`."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, Any],
        *,
        step_ns: int = DEFAULT_STEP_NS,
        camera: Callable[[], Any] | None = None,
        render_every: int | None = None,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="sdvt_client")
        channels = {}
        for topic, message in [(STEP_RECORD_TOPIC, pb.StepRecord), (STEP_RESPONSE_TOPIC, pb.StepResponse)]:
            # The schema as mcap-protobuf-support builds it (its writer does the same).
            descriptors = build_file_descriptor_set(message).SerializeToString()
            name = message.DESCRIPTOR.full_name
            schema = self._writer.register_schema(name=name, encoding="protobuf", data=descriptors)
            channels[topic] = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema)
        schema = self._writer.register_schema(
            name="sdvt.EnvStep", encoding="jsonschema", data=json.dumps(ENV_SCHEMA).encode()
        )
        channels[ENV_TOPIC] = self._writer.register_channel(topic=ENV_TOPIC, message_encoding="json", schema_id=schema)
        self._camera, self._render_every = (camera, render_every) if camera is not None and render_every else (None, 0)
        if self._camera is not None:
            schema = self._writer.register_schema(
                name=foxglove.COMPRESSED_IMAGE, encoding="protobuf", data=foxglove.schema()
            )
            channels[CAMERA_TOPIC] = self._writer.register_channel(
                topic=CAMERA_TOPIC, message_encoding="protobuf", schema_id=schema
            )
        self._channels = channels
        self._writer.add_metadata(METADATA_NAME, {k: json.dumps(v) for k, v in metadata.items()})
        self.step_ns = step_ns
        self.closed = False

    def record(self, request: pb.StepRequest, result: StepResult, *, rollout: int, t: int, success: bool) -> None:
        """One step: its record (with the raw action taken after it), the answer, the env's side."""
        now = time.time_ns()
        seq = request.seq
        sim_time = seq * self.step_ns
        record = pb.StepRecord(
            obs=request.obs,
            terminal_obs=request.terminal_obs,
            episode_start=request.episode_start,
            final=request.final,
            act_only=request.act_only,
            terminal_obs_missing=request.terminal_obs_missing,
            action=[] if result.action_raw is None else result.action_raw.tolist(),
        )
        if request.HasField("reward"):
            record.reward = request.reward
        response = pb.StepResponse(
            session_id=request.session_id,
            seq=result.seq,
            action=[] if result.action is None else result.action.tolist(),
            action_raw=record.action,
            belief=pb.Belief(
                omega_y=result.belief.omega.tolist(),
                mu_z=result.belief.mu.tolist(),
                logvar_z=result.belief.logvar.tolist(),
            ),
            steps=result.steps,
            rollouts=result.rollouts,
            finished=result.finished,
        )
        env = {
            "seq": seq,
            "rollout": rollout,
            "t": t,
            "reward": request.reward if request.HasField("reward") else None,
            "success": bool(success),
            "latency_ms": result.latency_s * 1e3,
        }
        add = self._writer.add_message
        add(self._channels[STEP_RECORD_TOPIC], sim_time, record.SerializeToString(), now, seq)
        add(self._channels[STEP_RESPONSE_TOPIC], sim_time, response.SerializeToString(), now, seq)
        add(self._channels[ENV_TOPIC], sim_time, json.dumps(env).encode(), now, seq)
        if self._camera is not None and seq % self._render_every == 0:
            frame = foxglove.compressed_image(self._camera(), sim_time)
            add(self._channels[CAMERA_TOPIC], sim_time, frame, time.time_ns(), seq)

    def flush(self) -> None:
        """Push what the writer has emitted (whole chunks) to the OS (called at rollout ends)."""
        self._file.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Recording:
    """A meta-episode read back from MCAP; arrays have one row per step record (NaN where a
    field is absent: no obs on the final step, no reward on the first, terminal_obs only at
    rollout ends, no action after the final step)."""

    path: Path
    metadata: dict[str, Any]
    seq: np.ndarray
    obs: np.ndarray
    reward: np.ndarray
    terminal_obs: np.ndarray
    episode_start: np.ndarray
    final: np.ndarray
    action_raw: np.ndarray
    action: np.ndarray
    omega: np.ndarray
    mu: np.ndarray
    logvar: np.ndarray
    rollout: np.ndarray
    t: np.ndarray
    success: np.ndarray
    log_time_ns: np.ndarray
    complete: bool
    records: list[pb.StepRecord] = field(repr=False, default_factory=list)

    def __len__(self) -> int:
        return len(self.seq)

    def trajectory(self) -> list[dict[str, Any]]:
        """The step records as JSON objects for `POST /v1/compositions`."""
        return [step_record_json(r) for r in self.records]


def step_record_json(record: pb.StepRecord) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if record.obs:
        out["obs"] = list(record.obs)
    if record.HasField("reward"):
        out["reward"] = record.reward
    if record.terminal_obs:
        out["terminal_obs"] = list(record.terminal_obs)
    if record.episode_start:
        out["episode_start"] = True
    if record.final:
        out["final"] = True
    if record.act_only:
        out["act_only"] = True
    if record.terminal_obs_missing:
        out["terminal_obs_missing"] = True
    if record.action:
        out["action"] = list(record.action)
    return out


def _rows(values: list[Any], width: int) -> np.ndarray:
    out = np.full((len(values), width), np.nan, dtype=np.float32)
    for i, v in enumerate(values):
        if len(v):
            out[i, : len(v)] = v
    return out


def read_mcap(path: str | Path) -> Recording:
    """Load a meta-episode file (also one cut short by a crash: `complete` is False then and the
    arrays hold every step up to the last whole chunk)."""
    path = Path(path)
    records: dict[int, pb.StepRecord] = {}
    responses: dict[int, pb.StepResponse] = {}
    env: dict[int, dict[str, Any]] = {}
    times: dict[int, int] = {}
    metadata: dict[str, str] = {}
    complete = True
    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic == STEP_RECORD_TOPIC:
                    records[message.sequence] = pb.StepRecord.FromString(message.data)
                    times[message.sequence] = message.log_time
                elif channel.topic == STEP_RESPONSE_TOPIC:
                    responses[message.sequence] = pb.StepResponse.FromString(message.data)
                elif channel.topic == ENV_TOPIC:
                    env[message.sequence] = json.loads(message.data)
        except (McapError, EOFError, ValueError):
            complete = False
        try:
            f.seek(0)
            for record in make_reader(f).iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = dict(record.metadata)
        except (McapError, EOFError, ValueError):
            complete = False
    if not metadata:
        metadata = _metadata_by_scan(path)
    metadata = _decoded(metadata)
    seqs = sorted(s for s in records if s in responses and s in env)
    rec = [records[s] for s in seqs]
    res = [responses[s] for s in seqs]
    ev = [env[s] for s in seqs]
    obs_dim = max((len(r.obs) for r in rec), default=0)
    act_dim = max((len(r.action) for r in rec), default=0)
    k = max((len(r.belief.omega_y) for r in res), default=0)
    latent = max((len(r.belief.mu_z) for r in res), default=0)
    return Recording(
        path=path,
        metadata=metadata,
        seq=np.asarray(seqs, dtype=np.int64),
        obs=_rows([r.obs for r in rec], obs_dim),
        reward=np.asarray([r.reward if r.HasField("reward") else np.nan for r in rec], dtype=np.float32),
        terminal_obs=_rows([r.terminal_obs for r in rec], obs_dim),
        episode_start=np.asarray([r.episode_start for r in rec], dtype=bool),
        final=np.asarray([r.final for r in rec], dtype=bool),
        action_raw=_rows([r.action for r in rec], act_dim),
        action=_rows([r.action for r in res], act_dim),
        omega=_rows([r.belief.omega_y for r in res], k),
        mu=_rows([r.belief.mu_z for r in res], latent),
        logvar=_rows([r.belief.logvar_z for r in res], latent),
        rollout=np.asarray([e["rollout"] for e in ev], dtype=np.int64),
        t=np.asarray([e["t"] for e in ev], dtype=np.int64),
        success=np.asarray([e["success"] for e in ev], dtype=bool),
        log_time_ns=np.asarray([times[s] for s in seqs], dtype=np.int64),
        complete=complete and bool(rec) and bool(rec[-1].final),
        records=rec,
    )


def _metadata_by_scan(path: Path) -> dict[str, str]:
    """Metadata of a file without a summary section (a crash before `finish`): scan linearly."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    found: dict[str, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Metadata) and record.name == METADATA_NAME:
                    found = dict(record.metadata)
        except (McapError, EOFError, ValueError):
            pass
    return found
