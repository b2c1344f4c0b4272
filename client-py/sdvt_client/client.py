"""gRPC client of sdvt-server: models, sessions and the five kinds of step.

A session is one meta-episode (one task instance): the server keeps the GRU hidden state and
the belief, the client sends what the environment returned and owns the rollout boundaries
(docs/design.md, "Step protocol"):

    with Client() as client:
        session = client.create_session(seed=7)
        out = session.first(obs)                      # s_0
        out = session.step(obs, reward)               # s_t, r_t
        out = session.rollout_end(obs, reward, s_H)   # after the env reset: s'_0, r_H, s_H
        out = session.act(obs)                        # act only: encodes nothing (no reward known)
        out = session.final(reward, s_H)              # no action; then close()
        session.close()

Steps go over one bidirectional stream per session by default (`streaming=False` uses the
unary `Step`). Every server error becomes an `SdvtError` with the server's code and message.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import grpc
import numpy as np

from ._proto import policy_pb2 as pb
from ._proto import policy_pb2_grpc as pb_grpc
from .errors import SdvtError, from_rpc_error
from .failover import (
    FAILOVER_CODES,
    REPLICATED_HEADER,
    SESSION_KEY_HEADER,
    Failover,
    Journal,
    new_session_key,
    restore_key,
)

DEFAULT_SERVER = "127.0.0.1:50051"

# Calls that change nothing on the server are retried by grpc itself when the server is
# unreachable (UNAVAILABLE), with exponential backoff; steps, creations, restores and closes
# are never retried behind the caller's back (a step's seq makes a retry by the caller safe:
# the server refuses a seq it has already taken).
READ_ONLY_METHODS = ["GetSession", "SnapshotSession", "ListModels", "GetModel", "ComputeComposition"]
RETRY_POLICY = {
    "maxAttempts": 4,
    "initialBackoff": "0.1s",
    "maxBackoff": "2s",
    "backoffMultiplier": 2,
    "retryableStatusCodes": ["UNAVAILABLE"],
}
CHANNEL_OPTIONS = [
    ("grpc.enable_retries", 1),
    (
        "grpc.service_config",
        json.dumps(
            {
                "methodConfig": [
                    {
                        "name": [{"service": "sdvt.v1.PolicyService", "method": m} for m in READ_ONLY_METHODS],
                        "retryPolicy": RETRY_POLICY,
                    }
                ]
            }
        ),
    ),
]


def server_address(server: str | None = None) -> str:
    """The gRPC address: the argument, else `SDVT_SERVER`, else 127.0.0.1:50051."""
    return server or os.environ.get("SDVT_SERVER") or DEFAULT_SERVER


PemSource = str | os.PathLike[str] | bytes


def _pem(source: PemSource) -> bytes:
    """PEM bytes as given, or read from the file a path names."""
    return source if isinstance(source, bytes) else Path(source).read_bytes()


def tls_credentials(
    tls: bool | PemSource | None = None, client_cert: tuple[PemSource, PemSource] | None = None
) -> grpc.ChannelCredentials | None:
    """The channel's TLS credentials (docs/serving.md, "Running it off loopback"), None for
    plain text. `tls`: True trusts the system's roots, a path or PEM bytes trusts that CA,
    False is plain text; None reads `SDVT_TLS_CA` (a CA file; `SDVT_TLS=1` for the system's
    roots). `client_cert` is (certificate chain, private key) for mutual TLS; None reads
    `SDVT_TLS_CLIENT_CERT` and `SDVT_TLS_CLIENT_KEY`."""
    if tls is None:
        tls = os.environ.get("SDVT_TLS_CA") or os.environ.get("SDVT_TLS") in ("1", "true")
    if client_cert is None and os.environ.get("SDVT_TLS_CLIENT_CERT"):
        client_cert = (os.environ["SDVT_TLS_CLIENT_CERT"], os.environ.get("SDVT_TLS_CLIENT_KEY", ""))
    if tls is False:
        if client_cert is not None:
            raise ValueError("a client certificate needs TLS: give tls=True or a CA")
        return None
    roots = None if tls is True else _pem(tls)
    chain, key = (None, None) if client_cert is None else (_pem(client_cert[0]), _pem(client_cert[1]))
    return grpc.ssl_channel_credentials(root_certificates=roots, private_key=key, certificate_chain=chain)


@dataclass(frozen=True)
class Belief:
    """omega (K), the subtask composition; mu and logvar (L) of the Gaussian context z."""

    omega: np.ndarray
    mu: np.ndarray
    logvar: np.ndarray

    @classmethod
    def from_proto(cls, b: pb.Belief) -> Belief:
        return cls(
            np.asarray(b.omega_y, dtype=np.float32),
            np.asarray(b.mu_z, dtype=np.float32),
            np.asarray(b.logvar_z, dtype=np.float32),
        )


@dataclass(frozen=True)
class ModelInfo:
    """What GetModel says about a served checkpoint."""

    id: str
    checkpoint_sha256: str
    checkpoint_path: str
    preset: str
    profile: str
    obs_dim: int
    action_dim: int
    num_subtasks: int
    latent_dim: int
    benchmark: str
    benchmark_seed: int
    train_tasks: list[str]
    test_tasks: list[str]
    versions: dict[str, str]
    frames: int
    max_episode_steps: int
    max_rollouts_per_task: int
    manifest: dict[str, Any] = field(repr=False)

    @classmethod
    def from_proto(cls, m: pb.ModelInfo) -> ModelInfo:
        return cls(
            id=m.id,
            checkpoint_sha256=m.checkpoint_sha256,
            checkpoint_path=m.checkpoint_path,
            preset=m.preset,
            profile=m.profile,
            obs_dim=m.obs_dim,
            action_dim=m.action_dim,
            num_subtasks=m.num_subtasks,
            latent_dim=m.latent_dim,
            benchmark=m.benchmark,
            benchmark_seed=m.benchmark_seed,
            train_tasks=list(m.train_tasks),
            test_tasks=list(m.test_tasks),
            versions=dict(m.versions),
            frames=m.frames,
            max_episode_steps=m.max_episode_steps,
            max_rollouts_per_task=m.max_rollouts_per_task,
            manifest=json.loads(m.manifest_json) if m.manifest_json else {},
        )

    def split_of(self, task: str) -> str | None:
        if task in self.train_tasks:
            return "train"
        if task in self.test_tasks:
            return "test"
        return None


@dataclass(frozen=True)
class StepResult:
    """The server's answer to one step: the clipped action to send to the env (None after the
    final step), the unclipped one the agent encodes next, the belief and the counters."""

    seq: int
    action: np.ndarray | None
    action_raw: np.ndarray | None
    belief: Belief
    steps: int
    rollouts: int
    finished: bool
    latency_s: float

    @classmethod
    def from_proto(cls, r: pb.StepResponse, latency_s: float) -> StepResult:
        has_action = len(r.action) > 0
        return cls(
            seq=r.seq,
            action=np.asarray(r.action, dtype=np.float32) if has_action else None,
            action_raw=np.asarray(r.action_raw, dtype=np.float32) if has_action else None,
            belief=Belief.from_proto(r.belief),
            steps=r.steps,
            rollouts=r.rollouts,
            finished=r.finished,
            latency_s=latency_s,
        )


def _floats(values: Any) -> list[float]:
    return [] if values is None else np.asarray(values, dtype=np.float32).ravel().tolist()


def _rollout_end_fields(obs: Any, reward: float, terminal_obs: Any | None) -> dict[str, Any]:
    if terminal_obs is None:
        return {"obs": _floats(obs), "reward": float(reward), "episode_start": True, "terminal_obs_missing": True}
    return {"obs": _floats(obs), "reward": float(reward), "terminal_obs": _floats(terminal_obs), "episode_start": True}


# The request fields of each kind of step (docs/design.md, "Step protocol"), from the arguments
# of the `SessionBase` method of that name.
_STEP_FIELDS: dict[str, Callable[..., dict[str, Any]]] = {
    "first": lambda obs: {"obs": _floats(obs), "episode_start": True},
    "step": lambda obs, reward: {"obs": _floats(obs), "reward": float(reward)},
    "rollout_end": _rollout_end_fields,
    "act": lambda obs: {"obs": _floats(obs), "act_only": True},
    "final": lambda reward, terminal_obs: {
        "reward": float(reward),
        "terminal_obs": _floats(terminal_obs),
        "final": True,
    },
}
STEP_KINDS = tuple(_STEP_FIELDS)
# A step as a call: the kind (the `SessionBase` method of that name) and that method's arguments.
StepCall = tuple[str, tuple[Any, ...]]


def step_fields(kind: str, *args: Any) -> dict[str, Any]:
    """The StepRequest fields of a step of `kind` (one of `STEP_KINDS`), given the arguments of
    the session method of that name (`first(obs)`, `step(obs, reward)`, `rollout_end(obs,
    reward, terminal_obs)`, `act(obs)`, `final(reward, terminal_obs)`)."""
    build = _STEP_FIELDS.get(kind)
    if build is None:
        raise ValueError(f"unknown step kind {kind!r}: one of {', '.join(STEP_KINDS)}")
    return build(*args)


class _StepStream:
    """One StepStream call: requests go in through a queue; a reader thread takes the responses
    off the call as they come, so that waiting for one can time out (a blocking `next` on the
    call cannot, and would hang for ever on a frozen server)."""

    _END = object()

    def __init__(self, stub: pb_grpc.PolicyServiceStub, metadata: list[tuple[str, str]]):
        self._requests: queue.Queue[Any] = queue.Queue()
        self._responses: queue.Queue[Any] = queue.Queue()
        self._call = stub.StepStream(self._iter(), metadata=metadata)
        threading.Thread(target=self._read, name="sdvt-step-stream", daemon=True).start()

    def _iter(self) -> Iterator[pb.StepRequest]:
        while (item := self._requests.get()) is not self._END:
            yield item

    def _read(self) -> None:
        try:
            for response in self._call:
                self._responses.put(response)
            self._responses.put(StopIteration())
        except grpc.RpcError as error:
            self._responses.put(error)

    def send(self, request: pb.StepRequest, timeout: float | None) -> pb.StepResponse:
        """The response to `request`; `_StepTimeout` when none comes within `timeout` seconds
        (the call is then cancelled: the server may or may not have taken the step)."""
        answered: dict[str, pb.StepResponse] = {}
        self.exchange([request], timeout, answered)
        return answered[request.session_id]

    def exchange(
        self, requests: Sequence[pb.StepRequest], timeout: float | None, answered: dict[str, pb.StepResponse]
    ) -> None:
        """Send `requests` (one per session) and put each response into `answered` under its
        session id as it comes (the server answers different sessions in any order). Raises
        `_StepTimeout` when not all have come within `timeout` seconds in all (the call is then
        cancelled), or the call's error; `answered` then holds the responses that did come."""
        for request in requests:
            self._requests.put(request)
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(answered) < len(requests):
            try:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                item = self._responses.get(timeout=left)
            except queue.Empty:
                self._call.cancel()
                raise _StepTimeout from None
            if isinstance(item, BaseException):
                raise item
            answered[item.session_id] = item

    def cancel(self) -> None:
        self._requests.put(self._END)
        self._call.cancel()

    def close(self, timeout: float | None) -> None:
        self._requests.put(self._END)
        # Wait for the server's end of the stream, so the call completes cleanly (else cancel).
        try:
            while not isinstance(self._responses.get(timeout=timeout), BaseException):
                pass
        except queue.Empty:
            self._call.cancel()


class _StepTimeout(Exception):
    pass


class SessionBase:
    """What the sync `Session` and the asyncio `sdvt_client.aio.AsyncSession` share: the
    session's identity and counters, and the five kinds of step of the protocol
    (docs/design.md, "Step protocol"), each of which builds the request's fields and hands them
    to the subclass's `_send` (returning its result: a `StepResult`, or an awaitable of one).
    `last_request` is the last step request the server answered (what MCAP logs record);
    `seed` is None for a restored session (its stream position travels in the snapshot);
    `key` is the routing key sent with every call of the session."""

    def __init__(
        self,
        client: Any,
        reply: pb.CreateSessionResponse,
        *,
        key: str,
        seed: int | None,
        deterministic: bool,
        streaming: bool,
    ):
        self.client = client
        # Every call of the session carries its routing key (docs/replicas.md, "Routing").
        self.key = key
        self.metadata = [*client._metadata, (SESSION_KEY_HEADER, key)]
        self.streaming = streaming
        self.id = reply.session_id
        self.epoch = reply.epoch
        self.prior = Belief.from_proto(reply.prior)
        self.model = ModelInfo.from_proto(reply.model)
        self.seed = seed
        self.deterministic = deterministic
        self.next_seq = 0
        self.closed = False
        self.last_request: pb.StepRequest | None = None
        self._stream = self._open_stream() if streaming else None

    def _open_stream(self) -> Any:
        raise NotImplementedError

    def _closing(self) -> tuple[bool, Any]:
        """Mark the session closed on this client: (whether it was open, its stream if any)."""
        if self.closed:
            return False, None
        self.closed = True
        stream, self._stream = self._stream, None
        return True, stream

    def _send(self, **fields: Any) -> Any:
        raise NotImplementedError

    def _request(self, fields: dict[str, Any]) -> pb.StepRequest:
        """The next step's request (its seq and the current epoch) with `fields`."""
        if self.closed:
            raise SdvtError("FAILED_PRECONDITION", f"session {self.id} is closed on this client")
        return pb.StepRequest(session_id=self.id, epoch=self.epoch, seq=self.next_seq, **fields)

    def _accepted(self, request: pb.StepRequest, reply: pb.StepResponse, seconds: float) -> StepResult:
        """The server took `request` and answered `reply` after `seconds`: the session moves on."""
        self.next_seq += 1
        self.last_request = request
        return StepResult.from_proto(reply, seconds)

    def first(self, obs: Any) -> Any:
        """s_0 of the meta-episode."""
        return self._send(**step_fields("first", obs))

    def step(self, obs: Any, reward: float) -> Any:
        """(s_t, r_t) within a rollout."""
        return self._send(**step_fields("step", obs, reward))

    def rollout_end(self, obs: Any, reward: float, terminal_obs: Any | None) -> Any:
        """After the env reset: s'_0, r_H and s_H. `terminal_obs=None` says the env lost s_H
        (an autoreset that drops it): the server encodes s'_0 in its place."""
        return self._send(**step_fields("rollout_end", obs, reward, terminal_obs))

    def act(self, obs: Any) -> Any:
        """An action on `obs` from the current belief, encoding nothing (a harness that gives no
        reward while acting); only the session's random stream moves. Not before `first`."""
        return self._send(**step_fields("act", obs))

    def final(self, reward: float, terminal_obs: Any) -> Any:
        """The last transition (r_H, s_H); no action comes back."""
        return self._send(**step_fields("final", reward, terminal_obs))


def timeout_error(session: Any, timeout: float | None) -> SdvtError:
    return SdvtError(
        "DEADLINE_EXCEEDED",
        f"no answer to step {session.next_seq} of session {session.id} within {timeout} s "
        f"(the stream is cancelled; the server may have taken the step: its seq tells on the next try)",
    )


class Session(SessionBase):
    """One server-side belief session (one meta-episode); see the module docstring and
    `SessionBase`. Under failover (`Client(failover=...)`, on by default behind a replicated
    endpoint) the session keeps a `Journal` and moves itself to a live replica when its own is
    gone (sdvt_client.failover); `failovers` counts the moves."""

    def __init__(self, *args: Any, failover: Failover | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.failover = failover
        self._journal: Journal | None = None

    @property
    def failovers(self) -> int:
        return self._journal.failovers if self._journal is not None else 0

    def _open_stream(self) -> _StepStream:
        return _StepStream(self.client._stub, self.metadata)

    def _start_journal(self, snapshot: bytes | None = None) -> None:
        if self.failover is not None:
            self._journal = Journal(snapshot if snapshot is not None else self.snapshot())

    def _exchange(self, request: pb.StepRequest) -> pb.StepResponse:
        """One step's answer from the server, on the stream or unary, at the current epoch."""
        request.epoch = self.epoch
        try:
            if self._stream is not None:
                return self._stream.send(request, self.client.timeout)
            return self.client._stub.Step(request, timeout=self.client.timeout, metadata=self.metadata)
        except _StepTimeout:
            self._stream = None
            raise timeout_error(self, self.client.timeout) from None
        except grpc.RpcError as error:
            self._stream = None  # a failed step ends the stream
            raise from_rpc_error(error, f"sending step {request.seq} of session {self.id}") from None
        except StopIteration:
            self._stream = None
            raise SdvtError("UNAVAILABLE", f"the step stream of session {self.id} ended early") from None

    def _send(self, **fields: Any) -> StepResult:
        request = self._request(fields)
        start = time.perf_counter()
        reply = self._failing_over(lambda: self._exchange(request))
        return self._accepted(request, reply, time.perf_counter() - start)

    def _accepted(self, request: pb.StepRequest, reply: pb.StepResponse, seconds: float) -> StepResult:
        result = super()._accepted(request, reply, seconds)
        if self._journal is not None:
            self._journal.steps.append((request, reply.SerializeToString(deterministic=True)))
            rollout_end = request.episode_start and request.seq > 0
            every = self.failover.snapshot_every if self.failover is not None else 0
            if rollout_end or (every and len(self._journal.steps) >= every):
                self._rebase_journal()
        return result

    def _rebase_journal(self) -> None:
        """A new snapshot replaces the journal; if the replica is gone already, the journal
        keeps growing from the old one and the next step fails over."""
        assert self._journal is not None
        try:
            self._journal.rebase(self.snapshot())
        except SdvtError as error:
            if error.code not in FAILOVER_CODES:
                raise

    def _failing_over(self, call: Any) -> Any:
        """`call()`, moving the session to a live replica and calling again while the answer
        says its replica is gone (at most `failover.attempts` moves, with backoff)."""
        try:
            return call()
        except SdvtError as error:
            if self.failover is None or self._journal is None or error.code not in FAILOVER_CODES:
                raise
            cause = error
        for attempt in range(self.failover.attempts):
            time.sleep(self.failover.backoff_s * 2**attempt)
            try:
                self._move()
                return call()
            except SdvtError as error:
                if error.code not in FAILOVER_CODES:
                    raise
                cause = error
        raise SdvtError(
            "UNAVAILABLE",
            f"session {self.id} could not move to a live replica in {self.failover.attempts} attempts; last: {cause}",
        )

    def _move(self) -> None:
        """Restore the journal's snapshot (the proxy routes it to a live replica), then replay
        the steps since and check each answer against the one received before."""
        assert self._journal is not None
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.cancel()
        restore = pb.RestoreSessionRequest(snapshot=self._journal.snapshot)
        reply = self.client._call("RestoreSession", restore, metadata=self.metadata)
        self.id, self.epoch = reply.session_id, reply.epoch
        if self.streaming:
            self._stream = self._open_stream()
        for request, received in self._journal.steps:
            replayed = self._exchange(request).SerializeToString(deterministic=True)
            if replayed != received:
                raise SdvtError(
                    "DATA_LOSS",
                    f"step {request.seq} of session {self.id}, replayed on another replica, answered "
                    "differently than before the failover: the replicas do not serve identically "
                    "(the same checkpoint on CPU with the default --dense-max-batch is required; "
                    'docs/replicas.md, "Failover")',
                )
        self._journal.failovers += 1

    def info(self) -> pb.SessionInfo:
        request = pb.GetSessionRequest(session_id=self.id)
        return self._failing_over(lambda: self.client._call("GetSession", request, metadata=self.metadata))

    def snapshot(self) -> bytes:
        request = pb.SnapshotSessionRequest(session_id=self.id)
        return self.client._call("SnapshotSession", request, metadata=self.metadata).snapshot

    def close(self, *, best_effort: bool = False) -> pb.CloseSessionResponse | None:
        """End the stream and close the session (idempotent; the trial's end, not a rollout's).
        `best_effort` swallows server errors (cleanup while another error propagates)."""
        was_open, stream = self._closing()
        if not was_open:
            return None
        try:
            if stream is not None:
                try:
                    stream.close(self.client.timeout)
                except grpc.RpcError:
                    pass  # the stream already failed; CloseSession reports the state below
            request = pb.CloseSessionRequest(session_id=self.id)
            return self.client._call("CloseSession", request, metadata=self.metadata)
        except SdvtError as error:
            # Under failover, a session whose replica is gone has nothing left to close.
            if best_effort or (self._journal is not None and error.code in FAILOVER_CODES):
                return None
            raise

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(best_effort=exc_type is not None)


class Connection:
    """What the sync `Client` and the asyncio `AsyncClient` share: the address, the deadline of
    every call, the default step transport, the token's metadata, and a channel made by the
    subclass's `channel_factory` (plain text) or `secure_channel_factory` (TLS: `tls` and
    `client_cert` as `tls_credentials` reads them)."""

    channel_factory: Any = None
    secure_channel_factory: Any = None

    def __init__(
        self,
        server: str | None = None,
        *,
        token: str | None = None,
        timeout: float = 30.0,
        streaming: bool = True,
        tls: bool | PemSource | None = None,
        client_cert: tuple[PemSource, PemSource] | None = None,
    ):
        self.address = server_address(server)
        self.timeout = timeout
        self.streaming = streaming
        token = token or os.environ.get("SDVT_TOKEN")
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        credentials = tls_credentials(tls, client_cert)
        self.tls = credentials is not None
        if credentials is None:
            self._channel = type(self).channel_factory(self.address, options=CHANNEL_OPTIONS)
        else:
            self._channel = type(self).secure_channel_factory(self.address, credentials, options=CHANNEL_OPTIONS)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)


class Client(Connection):
    """A connection to sdvt-server's gRPC port (context manager).

    `server` defaults to `SDVT_SERVER` (else 127.0.0.1:50051), `token` to `SDVT_TOKEN`; `tls`
    and `client_cert` (TLS, mutual TLS) to `SDVT_TLS_CA` and `SDVT_TLS_CLIENT_CERT`/`_KEY`, as
    `tls_credentials` says.
    `timeout` (seconds) bounds every call, each step on a stream included: a server that does
    not answer in time gives `SdvtError` DEADLINE_EXCEEDED naming the step. Read-only calls are
    retried on UNAVAILABLE with backoff (`READ_ONLY_METHODS`); steps never are.

    `failover` (docs/replicas.md, "Failover"): `None` turns it on when the endpoint is a
    replicated one (its proxy marks every answer), `True` or a `Failover` turns it on with
    those settings, `False` off. Sessions under failover survive the loss of their replica."""

    channel_factory = staticmethod(grpc.insecure_channel)
    secure_channel_factory = staticmethod(grpc.secure_channel)

    def __init__(self, server: str | None = None, *, failover: bool | Failover | None = None, **kwargs: Any):
        super().__init__(server, **kwargs)
        self._failover = Failover() if failover is True else failover

    def _call(self, method: str, request: Any, *, metadata: list[tuple[str, str]] | None = None) -> Any:
        return self._call_with_metadata(method, request, metadata=metadata)[0]

    def _call_with_metadata(
        self, method: str, request: Any, *, metadata: list[tuple[str, str]] | None = None
    ) -> tuple[Any, Any]:
        """(answer, the call's initial metadata)."""
        try:
            answer, call = getattr(self._stub, method).with_call(
                request, timeout=self.timeout, metadata=self._metadata if metadata is None else metadata
            )
        except grpc.RpcError as error:
            raise from_rpc_error(error, f"calling {method} on {self.address}") from None
        return answer, call.initial_metadata()

    def _failover_for(self, initial_metadata: Any) -> Failover | None:
        if self._failover is None:
            replicated = any(k == REPLICATED_HEADER for k, _ in initial_metadata or ())
            return Failover() if replicated else None
        return self._failover or None

    def list_models(self) -> list[ModelInfo]:
        return [ModelInfo.from_proto(m) for m in self._call("ListModels", pb.ListModelsRequest()).models]

    def model(self, model: str | None = None) -> ModelInfo:
        """GetModel; `None` means the server's only model."""
        return ModelInfo.from_proto(self._call("GetModel", pb.GetModelRequest(model=model or "")))

    def create_session(
        self, model: str | None = None, *, seed: int = 0, deterministic: bool = False, streaming: bool | None = None
    ) -> Session:
        request = pb.CreateSessionRequest(model=model or "", seed=seed, deterministic=deterministic)
        key = new_session_key()
        reply, initial = self._call_with_metadata(
            "CreateSession", request, metadata=[*self._metadata, (SESSION_KEY_HEADER, key)]
        )
        session = Session(
            self,
            reply,
            key=key,
            seed=seed,
            deterministic=deterministic,
            streaming=self.streaming if streaming is None else streaming,
            failover=self._failover_for(initial),
        )
        session._start_journal()
        return session

    def restore_session(self, snapshot: bytes, *, streaming: bool | None = None) -> Session:
        """Recreate a session from `Session.snapshot()` bytes (on this or another server with the
        same checkpoint); it continues at the snapshot's step, one epoch higher."""
        key = restore_key(snapshot)
        metadata = [*self._metadata, (SESSION_KEY_HEADER, key)]
        request = pb.RestoreSessionRequest(snapshot=snapshot)
        reply, initial = self._call_with_metadata("RestoreSession", request, metadata=metadata)
        state = self._call("GetSession", pb.GetSessionRequest(session_id=reply.session_id), metadata=metadata)
        model = self._call("GetModel", pb.GetModelRequest(model=state.model))
        created = pb.CreateSessionResponse(
            session_id=reply.session_id, epoch=reply.epoch, prior=state.belief, model=model
        )
        session = Session(
            self,
            created,
            key=key,
            seed=None,
            deterministic=state.deterministic,
            streaming=self.streaming if streaming is None else streaming,
            failover=self._failover_for(initial),
        )
        session.next_seq = reply.next_seq
        session._start_journal(snapshot)
        return session

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
