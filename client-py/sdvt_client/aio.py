"""The asyncio client (grpc.aio): `AsyncClient` and `AsyncSession`, the same surface as
`Client` and `Session`, for many sessions from one event loop:

    async with AsyncClient(server) as client:
        session = await client.create_session(seed=7)
        out = await session.first(obs)
        out = await session.step(obs, reward)
        ...
        await session.close()

`await rollout(task, ...)` plays one meta-episode as `sdvt_client.rollout` does.

Steps go over one StepStream per session by default (`streaming=False`: unary calls); every
call, each streamed step included, is bounded by `timeout` (DEADLINE_EXCEEDED naming the step),
and read-only calls are retried on UNAVAILABLE as in the sync client (client-py/README.md,
"Deadlines and retries")."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Self

import grpc

from ._proto import policy_pb2 as pb
from .batch import BatchResult, SessionBatchBase, batch_sessions, check_seeds
from .client import Connection, ModelInfo, SessionBase, StepCall, StepResult, _StepTimeout, timeout_error
from .envs import EnvLike
from .errors import SdvtError, from_rpc_error
from .failover import SESSION_KEY_HEADER, new_session_key, restore_key
from .rollout import RolloutResult, check_camera, open_recorder, prepare, rollout_result
from .trial import run_trial_async


async def end_stream(stream: Any, timeout: float | None) -> None:
    """Half-close a StepStream and wait for the server's end of it, so the call completes
    cleanly; cancel it if that fails or takes longer than `timeout`."""
    try:
        await asyncio.wait_for(stream.done_writing(), timeout)
        while await asyncio.wait_for(stream.read(), timeout) is not grpc.aio.EOF:
            pass
    except (grpc.RpcError, TimeoutError):
        stream.cancel()


class AsyncSession(SessionBase):
    """One server-side belief session driven from asyncio; `await` its steps."""

    def _open_stream(self) -> Any:
        return self.client._stub.StepStream(metadata=self.metadata)

    async def _send(self, **fields: Any) -> StepResult:
        request = self._request(fields)
        timeout, start = self.client.timeout, time.perf_counter()
        try:
            if self._stream is not None:
                await asyncio.wait_for(self._stream.write(request), timeout)
                reply = await asyncio.wait_for(self._stream.read(), timeout)
                if reply is grpc.aio.EOF:
                    self._stream = None
                    raise SdvtError("UNAVAILABLE", f"the step stream of session {self.id} ended early")
            else:
                reply = await self.client._stub.Step(request, timeout=timeout, metadata=self.metadata)
        except TimeoutError:
            self._cancel_stream()
            raise timeout_error(self, timeout) from None
        except grpc.RpcError as error:
            self._stream = None  # a failed step ends the stream
            raise from_rpc_error(error, f"sending step {self.next_seq} of session {self.id}") from None
        return self._accepted(request, reply, time.perf_counter() - start)

    def _cancel_stream(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.cancel()

    async def info(self) -> pb.SessionInfo:
        return await self.client._call("GetSession", pb.GetSessionRequest(session_id=self.id), metadata=self.metadata)

    async def snapshot(self) -> bytes:
        request = pb.SnapshotSessionRequest(session_id=self.id)
        return (await self.client._call("SnapshotSession", request, metadata=self.metadata)).snapshot

    async def close(self, *, best_effort: bool = False) -> pb.CloseSessionResponse | None:
        """End the stream and close the session (idempotent)."""
        was_open, stream = self._closing()
        if not was_open:
            return None
        try:
            if stream is not None:
                await end_stream(stream, self.client.timeout)
            request = pb.CloseSessionRequest(session_id=self.id)
            return await self.client._call("CloseSession", request, metadata=self.metadata)
        except SdvtError:
            if best_effort:
                return None
            raise

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, exc_type: object, *exc: object) -> None:
        await self.close(best_effort=exc_type is not None)


class AsyncSessionBatch(SessionBatchBase):
    """`sdvt_client.batch.SessionBatch` from asyncio: the same array calls, each awaited (one
    round trip on the batch's StepStream); an async context manager that closes every session."""

    @classmethod
    async def create(
        cls, client: AsyncClient, seeds: Sequence[int], model: str | None = None, *, deterministic: bool = False
    ) -> AsyncSessionBatch:
        """As `SessionBatch.create`: one session per seed, the creations awaited together."""
        seeds, key = check_seeds(seeds), new_session_key()
        metadata = [*client._metadata, (SESSION_KEY_HEADER, key)]
        replies = await asyncio.gather(
            *(
                client._stub.CreateSession(
                    pb.CreateSessionRequest(model=model or "", seed=seed, deterministic=deterministic),
                    timeout=client.timeout,
                    metadata=metadata,
                )
                for seed in seeds
            ),
            return_exceptions=True,
        )
        for reply in replies:
            if isinstance(reply, BaseException) and not isinstance(reply, grpc.RpcError):
                raise reply
        sessions, error = batch_sessions(client, replies, seeds, key, deterministic, AsyncSession)
        if error is not None:
            if sessions:
                await cls(client, sessions, key, sessions[0].model).close(best_effort=True)
            raise error
        return cls(client, sessions, key, sessions[0].model)

    async def send_rows(self, rows: Mapping[int, StepCall]) -> BatchResult:
        """As `SessionBatch.send_rows`, awaited."""
        requests = self._requests(rows)
        answered: dict[str, pb.StepResponse] = {}
        start, error = time.perf_counter(), None
        if requests:
            if self._stream is None:
                self._stream = self.client._stub.StepStream(metadata=self.metadata)
            stream = self._stream
            try:
                ended = await asyncio.wait_for(self._exchange(stream, requests, answered), self.client.timeout)
                if ended:
                    error = self._failure(StopIteration(), requests)
            except TimeoutError:
                stream.cancel()
                error = self._failure(_StepTimeout(), requests)
            except grpc.RpcError as failed:
                error = self._failure(failed, requests)
        return self._answers(requests, answered, time.perf_counter() - start, error)

    @staticmethod
    async def _exchange(stream: Any, requests: list, answered: dict[str, pb.StepResponse]) -> bool:
        """Write every request, then read the answers into `answered`; True if the stream ended
        before all came."""
        for _, request in requests:
            await stream.write(request)
        while len(answered) < len(requests):
            reply = await stream.read()
            if reply is grpc.aio.EOF:
                return True
            answered[reply.session_id] = reply
        return False

    async def close(self, *, best_effort: bool = False) -> None:
        """End the stream and close every session (their closes awaited together)."""
        stream, self._stream = self._stream, None
        if stream is not None:
            await end_stream(stream, self.client.timeout)
        closing = [s for s in self.sessions if s._closing()[0]]
        outcomes = await asyncio.gather(
            *(
                self.client._call("CloseSession", pb.CloseSessionRequest(session_id=s.id), metadata=self.metadata)
                for s in closing
            ),
            return_exceptions=True,
        )
        errors = [o for o in outcomes if isinstance(o, BaseException)]
        if errors and not best_effort:
            raise errors[0]

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, exc_type: object, *exc: object) -> None:
        await self.close(best_effort=exc_type is not None)


class AsyncClient(Connection):
    """A grpc.aio connection to sdvt-server's gRPC port (async context manager); arguments as
    for `Client` but `failover`: asyncio sessions carry their routing key, so they work behind a
    replicated endpoint, but do not fail over (docs/replicas.md)."""

    channel_factory = staticmethod(grpc.aio.insecure_channel)
    secure_channel_factory = staticmethod(grpc.aio.secure_channel)

    async def _call(self, method: str, request: Any, *, metadata: list[tuple[str, str]] | None = None) -> Any:
        metadata = self._metadata if metadata is None else metadata
        try:
            return await getattr(self._stub, method)(request, timeout=self.timeout, metadata=metadata)
        except grpc.RpcError as error:
            raise from_rpc_error(error, f"calling {method} on {self.address}") from None

    async def list_models(self) -> list[ModelInfo]:
        return [ModelInfo.from_proto(m) for m in (await self._call("ListModels", pb.ListModelsRequest())).models]

    async def model(self, model: str | None = None) -> ModelInfo:
        return ModelInfo.from_proto(await self._call("GetModel", pb.GetModelRequest(model=model or "")))

    async def create_session(
        self, model: str | None = None, *, seed: int = 0, deterministic: bool = False, streaming: bool | None = None
    ) -> AsyncSession:
        request = pb.CreateSessionRequest(model=model or "", seed=seed, deterministic=deterministic)
        key = new_session_key()
        reply = await self._call("CreateSession", request, metadata=[*self._metadata, (SESSION_KEY_HEADER, key)])
        streaming = self.streaming if streaming is None else streaming
        return AsyncSession(self, reply, key=key, seed=seed, deterministic=deterministic, streaming=streaming)

    async def restore_session(self, snapshot: bytes, *, streaming: bool | None = None) -> AsyncSession:
        """As `Client.restore_session`."""
        key = restore_key(snapshot)
        metadata = [*self._metadata, (SESSION_KEY_HEADER, key)]
        reply = await self._call("RestoreSession", pb.RestoreSessionRequest(snapshot=snapshot), metadata=metadata)
        state = await self._call("GetSession", pb.GetSessionRequest(session_id=reply.session_id), metadata=metadata)
        model = await self._call("GetModel", pb.GetModelRequest(model=state.model))
        created = pb.CreateSessionResponse(
            session_id=reply.session_id, epoch=reply.epoch, prior=state.belief, model=model
        )
        streaming = self.streaming if streaming is None else streaming
        session = AsyncSession(
            self, created, key=key, seed=None, deterministic=state.deterministic, streaming=streaming
        )
        session.next_seq = reply.next_seq
        return session

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


async def rollout(
    task: str | EnvLike | Callable[[], EnvLike],
    variant: int | None = None,
    *,
    server: str | None = None,
    model: str | None = None,
    n_roll: int = 10,
    seed: int | None = None,
    deterministic: bool = False,
    mcap_path: str | Path | None = None,
    horizon: int | None = None,
    client: AsyncClient | None = None,
    rescale_actions: bool = True,
    render_every: int | None = None,
) -> RolloutResult:
    """`sdvt_client.rollout` from asyncio: the same meta-episode (same defaults, seeds, MCAP log
    and result) on an `AsyncSession`, so that many rollouts can share one event loop and one
    channel. The env is built in a worker thread (Meta-World takes seconds); its steps run in
    the loop's thread between the awaited server steps."""
    if n_roll < 1:
        raise ValueError(f"n_roll must be at least 1, got {n_roll}")
    own = client is None
    client = client or AsyncClient(server)
    try:
        info = await client.model(model)
        ready = await asyncio.to_thread(
            prepare, info, task, variant, seed, horizon, rescale_actions, render_every is not None
        )
        check_camera(ready.env, ready.name, mcap_path, render_every)
        session = await client.create_session(info.id, seed=ready.seed, deterministic=deterministic)
        recorder = None
        try:
            recorder = open_recorder(
                info, ready.env, task=ready.name, variant=ready.variant, seed=ready.seed,
                deterministic=deterministic, mcap_path=mcap_path, episodes=n_roll, render_every=render_every,
            )  # fmt: skip
            trial = await run_trial_async(session, ready.env, ready.horizon, [False] * n_roll, recorder=recorder)
        except BaseException:
            await session.close(best_effort=True)
            raise
        finally:
            if recorder is not None:
                recorder.close()
        await session.close()
        path = None if mcap_path is None else Path(mcap_path)
        return rollout_result(trial, info, ready.name, ready.variant, ready.seed, deterministic, path)
    finally:
        if own:
            await client.close()
