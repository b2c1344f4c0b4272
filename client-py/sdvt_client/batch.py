"""Batches of sessions: N meta-episodes stepped together with arrays (client-py/README.md,
"Batches of sessions"):

    with Client() as client, SessionBatch.create(client, seeds=[1, 2, 3]) as batch:
        out = batch.first(obs)                       # obs: [N, obs_dim]
        out = batch.step(obs, rewards)               # out.action: [N, action_dim]
        out = batch.step(obs, rewards, mask=alive)   # only the rows in `mask` step
        out = batch.send(["step", "rollout_end", None], obs, rewards, terminal_obs)

Row i of every array is session i's. A batch step is one round trip: its requests go out
together on one StepStream shared by the batch, the server steps the sessions concurrently (so
they share its forward passes: docs/design.md, "Session protocol"), and the answers come back in any
order and are put back into rows. The sessions are ordinary ones (`batch.sessions[i]` can be
snapshotted, inspected or stepped on its own), all created under one routing key so that behind
a replicated endpoint they live on one replica; a batch does not fail over (docs/replicas.md).

A step that the server refuses ends the batch's stream (the next batch step opens another):
`BatchStepError` then says which rows were answered (those sessions moved on) and which were not
(their step may or may not have been taken; its seq tells on the next try, as for one session).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Self

import grpc
import numpy as np

from ._proto import policy_pb2 as pb
from .client import (
    STEP_KINDS,
    Client,
    ModelInfo,
    Session,
    SessionBase,
    StepCall,
    StepResult,
    _StepStream,
    _StepTimeout,
    step_fields,
)
from .errors import SdvtError, from_rpc_error
from .failover import SESSION_KEY_HEADER, new_session_key

# The arrays a row of each kind of step takes, in the order of that session method's
# arguments; a rollout end's `terminal_obs` may be absent (the row goes without s_H).
_COLUMNS = {
    "first": ("obs",),
    "step": ("obs", "reward"),
    "rollout_end": ("obs", "reward", "terminal_obs"),
    "act": ("obs",),
    "final": ("reward", "terminal_obs"),
}


@dataclass(frozen=True)
class BatchResult:
    """The answers of one batch step, as arrays with a row per session. Rows that did not step
    (outside the mask), and the action of a final step, are NaN; their counters are -1."""

    mask: np.ndarray  # [N] bool: the rows that stepped
    action: np.ndarray  # [N, action_dim] float32, clipped to [-1, 1]: send these to the envs
    action_raw: np.ndarray  # [N, action_dim] unclipped
    omega: np.ndarray  # [N, K] the subtask compositions
    mu: np.ndarray  # [N, L]
    logvar: np.ndarray  # [N, L]
    steps: np.ndarray  # [N] int64: transitions encoded so far
    rollouts: np.ndarray  # [N] int64: rollout ends seen so far
    finished: np.ndarray  # [N] bool
    latency_s: float  # the round trip of the whole batch
    results: tuple[StepResult | None, ...]  # the same answers, one per row (None: not stepped)

    @classmethod
    def of(cls, results: Sequence[StepResult | None], model: ModelInfo, latency_s: float) -> BatchResult:
        n, a = len(results), model.action_dim
        k = next((len(r.belief.omega) for r in results if r is not None), model.num_subtasks)
        latent = next((len(r.belief.mu) for r in results if r is not None), model.latent_dim)
        out = {
            "action": np.full((n, a), np.nan, np.float32),
            "action_raw": np.full((n, a), np.nan, np.float32),
            "omega": np.full((n, k), np.nan, np.float32),
            "mu": np.full((n, latent), np.nan, np.float32),
            "logvar": np.full((n, latent), np.nan, np.float32),
        }
        steps, rollouts = np.full(n, -1, np.int64), np.full(n, -1, np.int64)
        finished = np.zeros(n, bool)
        for i, r in enumerate(results):
            if r is None:
                continue
            if r.action is not None:
                out["action"][i], out["action_raw"][i] = r.action, r.action_raw
            out["omega"][i], out["mu"][i], out["logvar"][i] = r.belief.omega, r.belief.mu, r.belief.logvar
            steps[i], rollouts[i], finished[i] = r.steps, r.rollouts, r.finished
        mask = np.array([r is not None for r in results], bool)
        return cls(mask, steps=steps, rollouts=rollouts, finished=finished, latency_s=latency_s,
                   results=tuple(results), **out)  # fmt: skip


class BatchStepError(SdvtError):
    """A batch step the server refused (or did not answer in time): `answered` holds the rows
    that were answered (as a `BatchResult`), `unanswered` the rows that were sent and not."""

    def __init__(self, cause: SdvtError, answered: BatchResult, unanswered: list[int]):
        super().__init__(cause.code, f"{cause.message} (rows not answered: {unanswered})", field=cause.field)
        self.answered, self.unanswered = answered, unanswered


def _rows(values: Any, n: int, name: str) -> Any:
    """`values` as N rows (an array of N rows, or a sequence of N entries), checked."""
    if values is None:
        return None
    rows = values if isinstance(values, list | tuple) else np.asarray(values)
    if len(rows) != n:
        raise ValueError(f"{name} has {len(rows)} rows and the batch {n} sessions")
    return rows


class SessionBatchBase:
    """What the sync `SessionBatch` and the asyncio `AsyncSessionBatch` share: the sessions,
    the array calls, and turning rows into requests and answers back into rows. The subclass's
    `send_rows` does the round trip."""

    def __init__(self, client: Any, sessions: Sequence[SessionBase], key: str, model: ModelInfo):
        self.client, self.sessions, self.key, self.model = client, list(sessions), key, model
        self.metadata = [*client._metadata, (SESSION_KEY_HEADER, key)]
        self._stream: Any = None

    def __len__(self) -> int:
        return len(self.sessions)

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.sessions]

    # --- the array calls: each returns what `send_rows` returns (or an awaitable of it) --------

    def first(self, obs: Any, mask: Any = None) -> Any:
        """s_0 of each meta-episode in `mask` (default: all)."""
        return self.send(self._uniform("first", mask), obs)

    def step(self, obs: Any, reward: Any, mask: Any = None) -> Any:
        """(s_t, r_t) of each row in `mask`."""
        return self.send(self._uniform("step", mask), obs, reward)

    def rollout_end(self, obs: Any, reward: Any, terminal_obs: Any, mask: Any = None, missing: Any = None) -> Any:
        """After the envs' resets: s'_0, r_H and s_H per row in `mask`; rows in `missing` (or
        all, with `terminal_obs=None`) lost s_H, and the server encodes s'_0 in its place."""
        return self.send(self._uniform("rollout_end", mask), obs, reward, terminal_obs, missing=missing)

    def act(self, obs: Any, mask: Any = None) -> Any:
        """Act-only steps: an action per row from its current belief, encoding nothing."""
        return self.send(self._uniform("act", mask), obs)

    def final(self, reward: Any, terminal_obs: Any, mask: Any = None) -> Any:
        """The last transition (r_H, s_H) of each row in `mask`; no actions come back."""
        return self.send(self._uniform("final", mask), None, reward, terminal_obs)

    def send(
        self,
        kinds: Sequence[str | None],
        obs: Any = None,
        reward: Any = None,
        terminal_obs: Any = None,
        *,
        missing: Any = None,
    ) -> Any:
        """Rows of different kinds in one round trip: `kinds[i]` is row i's (one of
        `STEP_KINDS`, or None to leave it), its values row i of `obs`, `reward` and
        `terminal_obs` as that kind takes them (docs/design.md, "Step protocol"); a rollout end
        whose row is in `missing` (or whose `terminal_obs` row is None) goes without s_H."""
        n = len(self.sessions)
        if len(kinds) != n:
            raise ValueError(f"{len(kinds)} kinds for a batch of {n} sessions")
        obs, reward, terminal_obs = (
            _rows(obs, n, "obs"),
            _rows(reward, n, "reward"),
            _rows(terminal_obs, n, "terminal_obs"),
        )
        lost = np.zeros(n, bool) if missing is None else np.asarray(_rows(missing, n, "missing"), bool)
        columns = {"obs": obs, "reward": reward, "terminal_obs": terminal_obs}
        rows: dict[int, StepCall] = {}
        for i, kind in enumerate(kinds):
            if kind is None:
                continue
            names = _COLUMNS.get(kind)
            if names is None:
                raise ValueError(f"row {i}: unknown step kind {kind!r}: one of {', '.join(STEP_KINDS)}")
            args = []
            for name in names:
                values = columns[name]
                if kind == "rollout_end" and name == "terminal_obs":
                    args.append(None if lost[i] or values is None else values[i])
                elif values is None:
                    needed = [c for c in names if (kind, c) != ("rollout_end", "terminal_obs")]
                    raise ValueError(f"row {i}: a `{kind}` step needs {' and '.join(needed)}")
                else:
                    args.append(values[i])
            rows[i] = (kind, tuple(args))
        return self.send_rows(rows)

    def _uniform(self, kind: str, mask: Any) -> list[str | None]:
        n = len(self.sessions)
        if mask is None:
            return [kind] * n
        chosen = np.asarray(mask, dtype=bool)
        if chosen.shape != (n,):
            raise ValueError(f"mask of shape {chosen.shape} for a batch of {n} sessions")
        return [kind if m else None for m in chosen]

    def send_rows(self, rows: Mapping[int, StepCall]) -> Any:
        raise NotImplementedError

    # --- rows to requests and back ------------------------------------------------------------

    def _requests(self, rows: Mapping[int, StepCall]) -> list[tuple[int, pb.StepRequest]]:
        return [(i, self.sessions[i]._request(step_fields(kind, *args))) for i, (kind, args) in sorted(rows.items())]

    def _answers(
        self,
        requests: list[tuple[int, pb.StepRequest]],
        answered: dict[str, pb.StepResponse],
        seconds: float,
        error: SdvtError | None,
    ) -> BatchResult:
        """Move every answered session on and put the answers into rows; raise `BatchStepError`
        naming the rows left unanswered when `error` ended the exchange."""
        results: list[StepResult | None] = [None] * len(self.sessions)
        for i, request in requests:
            reply = answered.get(request.session_id)
            if reply is not None:
                results[i] = self.sessions[i]._accepted(request, reply, seconds)
        out = BatchResult.of(results, self.model, seconds)
        if error is not None:
            raise BatchStepError(error, out, [i for i, r in requests if r.session_id not in answered])
        return out

    def _failure(self, error: BaseException, requests: list[tuple[int, pb.StepRequest]]) -> SdvtError:
        self._stream = None  # a failed step ends the stream
        if isinstance(error, grpc.RpcError):
            return from_rpc_error(error, f"sending a batch step of {len(requests)} sessions")
        if isinstance(error, StopIteration):
            return SdvtError("UNAVAILABLE", "the batch's step stream ended early")
        return SdvtError(
            "DEADLINE_EXCEEDED",
            f"no answer to all {len(requests)} steps of the batch within {self.client.timeout} s (the stream "
            "is cancelled; the server may have taken the unanswered steps: their seq tells on the next try)",
        )


class SessionBatch(SessionBatchBase):
    """N sessions stepped together over one stream (see the module docstring); a context manager
    that closes them all."""

    @classmethod
    def create(
        cls, client: Client, seeds: Sequence[int], model: str | None = None, *, deterministic: bool = False
    ) -> SessionBatch:
        """One session of `model` per seed in `seeds`, the creations sent together on `client`'s
        channel; if any fails, the others are closed and its error raised."""
        seeds, key = check_seeds(seeds), new_session_key()
        metadata = [*client._metadata, (SESSION_KEY_HEADER, key)]
        calls = [
            client._stub.CreateSession.future(
                pb.CreateSessionRequest(model=model or "", seed=seed, deterministic=deterministic),
                timeout=client.timeout,
                metadata=metadata,
            )
            for seed in seeds
        ]
        replies = []
        for call in calls:
            try:
                replies.append(call.result())
            except grpc.RpcError as error:
                replies.append(error)
        sessions, error = batch_sessions(client, replies, seeds, key, deterministic, Session)
        if error is not None:
            if sessions:
                cls(client, sessions, key, sessions[0].model).close(best_effort=True)
            raise error
        return cls(client, sessions, key, sessions[0].model)

    def send_rows(self, rows: Mapping[int, StepCall]) -> BatchResult:
        """The steps of the rows in `rows` (row -> (kind, arguments of that session method)) in
        one round trip; the other rows are left as they are."""
        requests = self._requests(rows)
        answered: dict[str, pb.StepResponse] = {}
        start, error = time.perf_counter(), None
        if requests:
            if self._stream is None:
                self._stream = _StepStream(self.client._stub, self.metadata)
            try:
                self._stream.exchange([r for _, r in requests], self.client.timeout, answered)
            except (grpc.RpcError, StopIteration, _StepTimeout) as failed:
                error = self._failure(failed, requests)
        return self._answers(requests, answered, time.perf_counter() - start, error)

    def reopen(self, row: int, seed: int) -> Session:
        """Close row `row`'s session and put a new one, seeded `seed`, in its place (under the
        batch's routing key); the other rows are not touched."""
        old = self.sessions[row]
        old.close(best_effort=True)
        request = pb.CreateSessionRequest(model=self.model.id, seed=int(seed), deterministic=old.deterministic)
        reply = self.client._call("CreateSession", request, metadata=self.metadata)
        self.sessions[row] = Session(
            self.client, reply, key=self.key, seed=int(seed), deterministic=old.deterministic, streaming=False
        )
        return self.sessions[row]

    def close(self, *, best_effort: bool = False) -> None:
        """End the stream and close every session (their CloseSession calls go out together)."""
        stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.close(self.client.timeout)
            except grpc.RpcError:
                pass  # the stream already failed; the closes below report the sessions' state
        closing = []
        for session in self.sessions:
            was_open, _ = session._closing()
            if was_open:
                request = pb.CloseSessionRequest(session_id=session.id)
                call = self.client._stub.CloseSession.future(
                    request, timeout=self.client.timeout, metadata=self.metadata
                )
                closing.append((session, call))
        errors = []
        for session, call in closing:
            try:
                call.result()
            except grpc.RpcError as error:
                errors.append(from_rpc_error(error, f"closing session {session.id}"))
        if errors and not best_effort:
            raise errors[0]

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(best_effort=exc_type is not None)


def check_seeds(seeds: Sequence[int]) -> list[int]:
    seeds = [int(seed) for seed in seeds]
    if not seeds:
        raise ValueError("a batch needs at least one session: give one seed per session")
    return seeds


def batch_sessions(
    client: Any, replies: Sequence[Any], seeds: Sequence[int], key: str, deterministic: bool, factory: Any
) -> tuple[list[Any], SdvtError | None]:
    """Sessions of the CreateSession `replies` (an answer or the grpc error per seed), and the
    error of the first creation that failed, if any (the created ones are then the caller's to
    close)."""
    sessions, first_error = [], None
    for i, (reply, seed) in enumerate(zip(replies, seeds, strict=True)):
        if isinstance(reply, grpc.RpcError):
            first_error = first_error or from_rpc_error(reply, f"creating session {i} of a batch of {len(seeds)}")
        else:
            sessions.append(factory(client, reply, key=key, seed=seed, deterministic=deterministic, streaming=False))
    return sessions, first_error
