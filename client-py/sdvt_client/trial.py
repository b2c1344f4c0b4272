"""One trial (meta-episode) of an env through a server-side session, following the step
protocol: the first step sends s_0; each env step sends (s_t, r_t); a rollout ends after H steps
(or when the env terminates/truncates, or on success in episodes that end on success) with
`rollout_end(s'_0, r_H, s_H)` after an explicit reset, so the belief carries over; the last
transition is sent with `final`. Returns are sums of the rewards as sent (float32); a rollout
succeeds if `info["success"]` was set at any of its steps, as in the trainer's evaluation."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .client import Session, StepResult
from .mcap_log import McapRecorder


@dataclass
class TrialResult:
    """Per rollout (episode): return, success, length; per step: omega; and timings."""

    rollout_returns: list[float] = field(default_factory=list)
    rollout_success: list[bool] = field(default_factory=list)
    rollout_lengths: list[int] = field(default_factory=list)
    omega: list[np.ndarray] = field(default_factory=list)
    final_omega: np.ndarray | None = None
    steps: int = 0
    env_s: float = 0.0
    server_s: float = 0.0
    wall_s: float = 0.0
    latencies_s: list[float] = field(default_factory=list, repr=False)


def run_trial(
    session: Session,
    env: Any,
    horizon: int,
    end_on_success: Sequence[bool],
    *,
    recorder: McapRecorder | None = None,
    on_step: Callable[[int], None] | None = None,
) -> TrialResult:
    """Play one episode per entry of `end_on_success` (False: exactly `horizon` steps unless the
    env ends it; True: also stop at the first success)."""
    out = TrialResult()
    started = time.perf_counter()
    rollout, t, ret, succeeded, success_now = 0, 0, 0.0, False, False

    def send(method: Callable[..., StepResult], *args: Any) -> StepResult:
        sent = time.perf_counter()
        result = method(*args)
        out.server_s += time.perf_counter() - sent
        out.latencies_s.append(result.latency_s)
        if recorder is not None:
            request = session.last_request
            recorder.record(request, result, rollout=rollout, t=t, success=success_now)
        out.omega.append(result.belief.omega)
        return result

    def env_call(fn: Callable[..., Any], *args: Any) -> Any:
        begun = time.perf_counter()
        value = fn(*args)
        out.env_s += time.perf_counter() - begun
        return value

    obs, _ = env_call(env.reset)
    result = send(session.first, np.asarray(obs, dtype=np.float32))
    episodes = len(end_on_success)
    while True:
        assert result.action is not None
        next_obs, reward, terminated, truncated, info = env_call(env.step, result.action)
        t += 1
        out.steps += 1
        reward = float(np.float32(reward))
        ret += reward
        success_now = float(info.get("success", 0.0)) > 0.0
        succeeded |= success_now
        if on_step is not None:
            on_step(out.steps)
        ended = t >= horizon or terminated or truncated or (end_on_success[rollout] and success_now)
        if not ended:
            result = send(session.step, np.asarray(next_obs, dtype=np.float32), reward)
            continue
        out.rollout_returns.append(ret)
        out.rollout_success.append(succeeded)
        out.rollout_lengths.append(t)
        terminal = np.asarray(next_obs, dtype=np.float32)
        if rollout + 1 == episodes:
            result = send(session.final, reward, terminal)
            break
        reset_obs, _ = env_call(env.reset)
        rollout, t, ret, succeeded = rollout + 1, 0, 0.0, False
        result = send(session.rollout_end, np.asarray(reset_obs, dtype=np.float32), reward, terminal)
        success_now = False
        if recorder is not None:
            recorder.flush()
    out.final_omega = result.belief.omega
    out.wall_s = time.perf_counter() - started
    return out
