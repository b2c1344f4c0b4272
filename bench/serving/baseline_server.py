"""The Python baseline of the serving benchmark (docs/design.md, "Budgets"): a grpc.aio server
of the same sdvt.v1 proto (stubs generated from proto/ at start-up) serving the same checkpoint
(model.safetensors + manifest.json) with PyTorch, batching the steps of all sessions into one
forward pass per batch (at most --max-batch steps, waiting at most --max-wait-us after the
first), with --threads intra-op threads (default 2). The forward runs in an executor thread so
the event loop keeps serving while PyTorch computes.

It implements what the load generator uses (CreateSession, Step, StepStream, GetSession,
CloseSession) with the same step protocol as the core crate: the rollout-end flag appended to
observations, one encode per transition, the prior belief at h = 0 on the first step, the
Gumbel-softmax y and the Gaussian z, the normalised policy inputs, clipped and raw actions,
epochs and sequence numbers. Its noise comes from one numpy PCG64 stream per session (the Rust
server uses the project's ChaCha8 streams), so actions agree with the Rust server only where
no noise enters (the first step's omega, checked by run.sh).

Prints `baseline listening grpc=IP:PORT` once serving.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import concurrent.futures
import importlib
import json
import secrets
import struct
import sys
import tempfile
from pathlib import Path

import grpc
import numpy as np
import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[2]


def load_stubs():
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="sdvt-baseline-stubs-")
    include = Path(protoc.__file__).parent / "_proto"
    args = ["protoc", f"-I{REPO / 'proto'}", f"-I{include}", f"--python_out={out}", f"--grpc_python_out={out}"]
    if protoc.main([*args, str(REPO / "proto/sdvt/v1/policy.proto")]) != 0:
        raise RuntimeError("protoc failed")
    sys.path.insert(0, out)
    return importlib.import_module("sdvt.v1.policy_pb2"), importlib.import_module("sdvt.v1.policy_pb2_grpc")


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    data = path.read_bytes()
    (header_len,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + header_len])
    body = data[8 + header_len :]
    tensors = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        assert meta["dtype"] == "F32", (name, meta["dtype"])
        start, end = meta["data_offsets"]
        array = np.frombuffer(body[start:end], dtype=np.float32).reshape(meta["shape"])
        tensors[name] = torch.from_numpy(array.copy())
    return tensors


class Model:
    """The SDVT(-LW) acting path (GMVAE head) on weights read from a checkpoint."""

    def __init__(self, checkpoint: Path):
        manifest = json.loads((checkpoint / "manifest.json").read_text())
        config = manifest["config"]
        if not config["vae_mixture"]:
            raise SystemExit("the baseline serves GMVAE (SDVT/SD) checkpoints only")
        self.w = read_safetensors(checkpoint / "model.safetensors")
        self.obs_dim = manifest["dims"]["obs_dim"]
        self.action_dim = manifest["dims"]["action_dim"]
        self.k = manifest["num_subtasks"]
        self.l = manifest["latent_dim"]
        self.hidden = config["encoder_gru_hidden_size"]
        self.temperature = config["gumbel_temperature"]
        self.sees_prob = "policy.prob_features.weight" in self.w
        self.mixture_layers = len(config["encoder_mixture_layers"])
        self.policy_layers = len(config["policy_layers"])
        self.norms = []
        for group in ["state", "latent", "prob"]:
            stats = manifest["normalisers"].get(group)
            if stats is not None:
                mean = torch.tensor(stats["mean"], dtype=torch.float32)
                inv_std = torch.tensor([1.0 / (v + 1e-8) ** 0.5 for v in stats["var"]], dtype=torch.float32)
                self.norms.append((mean, inv_std))
        lo, hi = np.log(config["policy_min_std"]), np.log(config["policy_max_std"])
        c, half = (lo + hi) / 2, (hi - lo) / 2
        self.std = torch.exp(torch.tanh((self.w["policy.logstd"] - c) / half) * half + c)

    def lin(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.w[f"{name}.weight"], self.w[f"{name}.bias"])

    def mlp(self, name: str, x: torch.Tensor, layers: int, act) -> torch.Tensor:
        for i in range(layers):
            x = act(self.lin(f"{name}.{i}", x))
        return x

    @torch.no_grad()
    def step(self, h, last_action, next_state, reward, encode, gumbel, latent_noise, acted_state):
        """One protocol step for a batch; returns (h', omega, mu, logvar, action mean)."""
        w = self.w
        x = torch.cat(
            [
                F.relu(self.lin("encoder.action_embedding", last_action)),
                F.relu(self.lin("encoder.state_embedding", next_state)),
                F.relu(self.lin("encoder.reward_embedding", reward)),
            ],
            -1,
        )
        encoded = torch.gru_cell(
            x,
            h,
            w["encoder.gru.weight_ih_l0"],
            w["encoder.gru.weight_hh_l0"],
            w["encoder.gru.bias_ih_l0"],
            w["encoder.gru.bias_hh_l0"],
        )
        h = torch.where(encode, encoded, h)
        logits = self.lin("encoder.qy_logits", self.mlp("encoder.qy", h, self.mixture_layers, F.relu))
        omega = torch.softmax(logits, -1)
        y = torch.softmax((logits + gumbel) / self.temperature, -1)
        q = self.mlp("encoder.qz", torch.cat([h, y], -1), self.mixture_layers, F.relu)
        mu = self.lin("encoder.qz_mu", q)
        var = F.softplus(self.lin("encoder.qz_var", q))
        logvar = torch.log(var + 1e-20)
        norm = [(acted_state - self.norms[0][0]) * self.norms[0][1]]
        norm.append((torch.cat([mu, logvar], -1) - self.norms[1][0]) * self.norms[1][1])
        features = [
            torch.tanh(self.lin("policy.state_features", norm[0])),
            torch.tanh(self.lin("policy.latent_features", norm[1])),
        ]
        if self.sees_prob:
            features.append(torch.tanh(self.lin("policy.prob_features", (omega - self.norms[2][0]) * self.norms[2][1])))
        mean = self.lin(
            "policy.mean_head", self.mlp("policy.actor", torch.cat(features, -1), self.policy_layers, torch.tanh)
        )
        return h, omega, mu, logvar, mean


class Session:
    __slots__ = (
        "busy",
        "det",
        "epoch",
        "finished",
        "h",
        "id",
        "last_action",
        "next_seq",
        "rng",
        "rollouts",
        "started",
        "steps",
    )

    def __init__(self, model: Model, seed: int, deterministic: bool):
        self.id = secrets.token_hex(16)
        self.epoch, self.next_seq = 1, 0
        self.h = torch.zeros(model.hidden)
        self.last_action = torch.zeros(model.action_dim)
        self.started = self.finished = self.busy = False
        self.steps = self.rollouts = 0
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.det = deterministic


class Batcher:
    def __init__(self, model: Model, max_batch: int, max_wait: float):
        self.model, self.max_batch, self.max_wait = model, max_batch, max_wait
        self.queue: asyncio.Queue = asyncio.Queue()
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)

    async def run(self):
        """Gather a batch, then run it in the executor thread. Like the Rust server's adaptive
        waiting, stop waiting once the batch is as large as the recent ones. Waiting yields to
        the event loop with sleep(0) (asyncio timers have millisecond resolution)."""
        loop = asyncio.get_running_loop()
        recent = collections.deque([1] * 16, maxlen=16)
        while True:
            batch = [await self.queue.get()]
            deadline = loop.time() + self.max_wait
            expected = max(recent)
            while len(batch) < self.max_batch:
                while len(batch) < self.max_batch and not self.queue.empty():
                    batch.append(self.queue.get_nowait())
                if len(batch) >= min(expected, self.max_batch) or loop.time() >= deadline:
                    break
                await asyncio.sleep(0)
            recent.append(len(batch))
            try:
                results = await loop.run_in_executor(self.pool, self.forward, batch)
            except Exception as e:  # noqa: BLE001 (answer every waiter)
                for *_, future in batch:
                    future.set_exception(e)
                continue
            for (*_, future), result in zip(batch, results, strict=True):
                future.set_result(result)

    def forward(self, batch):
        m = self.model
        n = len(batch)
        s = m.obs_dim + 1
        next_state = np.zeros((n, s), dtype=np.float32)
        acted = np.zeros((n, s), dtype=np.float32)
        reward = np.zeros((n, 1), dtype=np.float32)
        encode = np.zeros((n, 1), dtype=bool)
        det = np.zeros((n, 1), dtype=bool)
        noise = np.empty((n, m.l + m.action_dim), dtype=np.float32)
        uniform = np.empty((n, m.k), dtype=np.float32)
        for i, (sess, kind, obs, rew, terminal, _) in enumerate(batch):
            det[i] = sess.det
            uniform[i] = sess.rng.random(m.k)
            noise[i] = sess.rng.standard_normal(m.l + m.action_dim)
            if kind != "first":
                encode[i] = True
                reward[i, 0] = rew
                if kind == "ordinary":
                    next_state[i, : m.obs_dim] = obs
                else:
                    next_state[i, : m.obs_dim] = terminal
                    next_state[i, m.obs_dim] = 1.0
            if kind != "final":
                acted[i, : m.obs_dim] = obs
        gumbel = torch.from_numpy(-np.log(-np.log(uniform + 1e-20) + 1e-20))
        noise_t = torch.from_numpy(noise)
        latent, action_noise = noise_t[:, : m.l], noise_t[:, m.l :]
        h = torch.stack([sess.h for sess, *_ in batch])
        last_action = torch.stack([sess.last_action for sess, *_ in batch])
        h, omega, mu, logvar, mean = m.step(
            h,
            last_action,
            torch.from_numpy(next_state),
            torch.from_numpy(reward),
            torch.from_numpy(encode),
            gumbel,
            latent,
            torch.from_numpy(acted),
        )
        det_t = torch.from_numpy(det)
        action = torch.where(det_t, mean, mean + m.std * action_noise)
        clipped = action.clamp(-1.0, 1.0)
        rows = zip(omega.tolist(), mu.tolist(), logvar.tolist(), action.tolist(), clipped.tolist(), strict=True)
        out = []
        for i, ((sess, kind, *_rest), row) in enumerate(zip(batch, rows, strict=True)):
            sess.h = h[i]
            if kind != "final":
                sess.last_action = action[i]
            out.append(row)
        return out


class StepError(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def build_servicer(pb, pb_grpc, model: Model, batcher: Batcher):
    sessions: dict[str, Session] = {}

    def check(ok: bool, code: grpc.StatusCode, message: str) -> None:
        if not ok:
            raise StepError(code, message)

    async def step(request):
        session = sessions.get(request.session_id)
        check(session is not None, grpc.StatusCode.NOT_FOUND, f"unknown session_id `{request.session_id}`")
        check(request.epoch == session.epoch, grpc.StatusCode.FAILED_PRECONDITION, "stale epoch")
        check(not session.busy, grpc.StatusCode.FAILED_PRECONDITION, "another step is in flight")
        check(request.seq == session.next_seq, grpc.StatusCode.FAILED_PRECONDITION, f"expects seq {session.next_seq}")
        check(not session.finished, grpc.StatusCode.FAILED_PRECONDITION, "the meta-episode ended")
        if not session.started:
            kind = "first"
        elif request.final:
            kind = "final"
        elif request.episode_start:
            kind = "rollout_end"
        else:
            kind = "ordinary"
        obs, terminal = list(request.obs), list(request.terminal_obs)
        vectors = ([] if kind == "final" else [obs]) + ([] if kind in ("first", "ordinary") else [terminal])
        valid = all(len(v) == model.obs_dim and np.all(np.isfinite(v)) for v in vectors)
        check(valid, grpc.StatusCode.INVALID_ARGUMENT, "bad obs or terminal_obs")
        if kind != "first":
            check(
                request.HasField("reward") and np.isfinite(request.reward), grpc.StatusCode.INVALID_ARGUMENT, "reward"
            )
        session.busy = True
        future = asyncio.get_running_loop().create_future()
        await batcher.queue.put((session, kind, obs, request.reward, terminal, future))
        try:
            omega, mu, logvar, action, clipped = await future
        finally:
            session.busy = False
        session.started = True
        session.next_seq += 1
        session.steps += kind != "first"
        session.rollouts += kind in ("rollout_end", "final")
        session.finished = kind == "final"
        acts = kind != "final"
        return pb.StepResponse(
            session_id=session.id,
            seq=request.seq,
            action=clipped if acts else [],
            action_raw=action if acts else [],
            belief=pb.Belief(omega_y=omega, mu_z=mu, logvar_z=logvar),
            steps=session.steps,
            rollouts=session.rollouts,
            finished=session.finished,
        )

    class Servicer(pb_grpc.PolicyServiceServicer):
        async def CreateSession(self, request, context):
            session = Session(model, request.seed, request.deterministic)
            sessions[session.id] = session
            return pb.CreateSessionResponse(session_id=session.id, epoch=1)

        async def Step(self, request, context):
            try:
                return await step(request)
            except StepError as e:
                await context.abort(e.code, e.message)

        async def StepStream(self, request_iterator, context):
            """Steps of any sessions: each runs as its own task (so steps of different sessions
            share batches); a session's steps run in request order; the first error ends it."""
            await context.send_initial_metadata(())
            done: asyncio.Queue = asyncio.Queue()
            last: dict[str, asyncio.Task] = {}
            launched = 0

            async def run(request, previous):
                if previous is not None:
                    await asyncio.wait([previous])
                return await step(request)

            async def read():
                nonlocal launched
                async for request in request_iterator:
                    previous = last.get(request.session_id)
                    task = asyncio.create_task(run(request, previous), name=request.session_id)
                    last[request.session_id] = task
                    launched += 1
                    task.add_done_callback(done.put_nowait)
                done.put_nowait(None)

            reader = asyncio.create_task(read())
            yielded, reading = 0, True
            try:
                while reading or yielded < launched:
                    task = await done.get()
                    if task is None:
                        reading = False
                        continue
                    yielded += 1
                    if last.get(task.get_name()) is task:
                        del last[task.get_name()]
                    try:
                        yield task.result()
                    except StepError as e:
                        await context.abort(e.code, e.message)
            finally:
                reader.cancel()

        async def GetSession(self, request, context):
            session = sessions.get(request.session_id)
            if session is None:
                await context.abort(grpc.StatusCode.NOT_FOUND, "unknown session")
            return pb.SessionInfo(session_id=session.id, epoch=session.epoch, next_seq=session.next_seq)

        async def CloseSession(self, request, context):
            session = sessions.pop(request.session_id, None)
            if session is None:
                await context.abort(grpc.StatusCode.NOT_FOUND, "unknown session")
            return pb.CloseSessionResponse(steps=session.steps, rollouts=session.rollouts)

    return Servicer()


async def serve(args):
    torch.set_num_threads(args.threads)
    pb, pb_grpc = load_stubs()
    model = Model(Path(args.checkpoint))
    batcher = Batcher(model, args.max_batch, args.max_wait_us / 1e6)
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", 4 << 20)])
    pb_grpc.add_PolicyServiceServicer_to_server(build_servicer(pb, pb_grpc, model, batcher), server)
    port = server.add_insecure_port(f"127.0.0.1:{args.port}")
    await server.start()
    worker = asyncio.create_task(batcher.run())
    print(f"baseline listening grpc=127.0.0.1:{port}", flush=True)
    try:
        await server.wait_for_termination()
    finally:
        worker.cancel()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-batch", type=int, default=256)
    parser.add_argument("--max-wait-us", type=float, default=200)
    asyncio.run(serve(parser.parse_args()))


if __name__ == "__main__":
    main()
