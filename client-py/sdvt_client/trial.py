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

from .client import Session, StepCall, StepResult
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


class TrialPlayer:
    """One trial's side of the step protocol, fed one env step at a time, so that one loop can
    drive a single env (`run_trial`, `aio.rollout`) or every sub-env of a vector env
    (`rollout_vector`): `begin(s_0)`, then `observe(...)` per env step; each returns the step to
    send, a `StepCall` (`send` or `send_async` sends it and records the reply; a batch sends it
    and `received` records the reply); when `observe` returns None the
    rollout ended and another follows: reset the env and send `next_rollout(s'_0)`. `action` is
    what the env gets next; `done` once the final step is sent."""

    def __init__(
        self,
        session: Any,
        horizon: int,
        end_on_success: Sequence[bool],
        *,
        recorder: McapRecorder | None = None,
        on_step: Callable[[int], None] | None = None,
    ):
        self.session, self.horizon, self.end_on_success = session, horizon, end_on_success
        self.recorder, self.on_step = recorder, on_step
        self.out = TrialResult()
        self.started = time.perf_counter()
        self.rollout, self.t, self.ret, self.succeeded, self.success_now = 0, 0, 0.0, False, False
        self.action: np.ndarray | None = None
        self.done = False
        self._reward, self._terminal = 0.0, np.zeros(0, np.float32)

    def send(self, step: StepCall) -> None:
        """Send `step` on a sync session and record its reply."""
        sent = time.perf_counter()
        result = getattr(self.session, step[0])(*step[1])
        self.received(step, result, time.perf_counter() - sent)

    async def send_async(self, step: StepCall) -> None:
        """Send `step` on an asyncio session and record its reply."""
        sent = time.perf_counter()
        result = await getattr(self.session, step[0])(*step[1])
        self.received(step, result, time.perf_counter() - sent)

    def received(self, step: StepCall, result: StepResult, seconds: float) -> None:
        """Record the reply `result` to `step`, answered after `seconds`."""
        self.out.server_s += seconds
        self.out.latencies_s.append(result.latency_s)
        if self.recorder is not None:
            request = self.session.last_request
            self.recorder.record(request, result, rollout=self.rollout, t=self.t, success=self.success_now)
        self.out.omega.append(result.belief.omega)
        self.action = result.action
        if step[0] == "final":
            self.out.final_omega = result.belief.omega
            self.out.wall_s = time.perf_counter() - self.started
            self.done = True
        elif step[0] == "rollout_end":
            self.success_now = False
            if self.recorder is not None:
                self.recorder.flush()

    def begin(self, obs: Any) -> StepCall:
        """s_0 of the meta-episode."""
        return "first", (np.asarray(obs, dtype=np.float32),)

    def observe(self, next_obs: Any, reward: float, terminated: bool, truncated: bool, info: dict) -> StepCall | None:
        """What the env returned for `action`: the step to send, or None when the rollout ended
        and another follows (reset the env, then `next_rollout`). The meta-episode's last
        transition goes as `final`."""
        self.t += 1
        self.out.steps += 1
        reward = float(np.float32(reward))
        self.ret += reward
        self.success_now = float(info.get("success", 0.0)) > 0.0
        self.succeeded |= self.success_now
        if self.on_step is not None:
            self.on_step(self.out.steps)
        ended = self.t >= self.horizon or terminated or truncated
        ended |= self.end_on_success[self.rollout] and self.success_now
        if not ended:
            return "step", (np.asarray(next_obs, dtype=np.float32), reward)
        self.out.rollout_returns.append(self.ret)
        self.out.rollout_success.append(self.succeeded)
        self.out.rollout_lengths.append(self.t)
        terminal = np.asarray(next_obs, dtype=np.float32)
        if self.rollout + 1 < len(self.end_on_success):
            self._reward, self._terminal = reward, terminal
            return None
        return "final", (reward, terminal)

    def next_rollout(self, reset_obs: Any) -> StepCall:
        """The rollout boundary after the env's reset: s'_0 with the ended rollout's r_H, s_H."""
        self.rollout, self.t, self.ret, self.succeeded = self.rollout + 1, 0, 0.0, False
        return "rollout_end", (np.asarray(reset_obs, dtype=np.float32), self._reward, self._terminal)


class TimedEnv:
    """An env whose reset and step times add up in a trial's `env_s`."""

    def __init__(self, env: Any, out: TrialResult):
        self.env, self.out = env, out

    def reset(self) -> Any:
        return self._timed(self.env.reset)[0]

    def step(self, action: np.ndarray) -> tuple:
        return self._timed(self.env.step, action)

    def _timed(self, fn: Callable[..., Any], *args: Any) -> Any:
        begun = time.perf_counter()
        value = fn(*args)
        self.out.env_s += time.perf_counter() - begun
        return value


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
    player = TrialPlayer(session, horizon, end_on_success, recorder=recorder, on_step=on_step)
    env = TimedEnv(env, player.out)
    player.send(player.begin(env.reset()))
    while not player.done:
        step = player.observe(*env.step(player.action))
        player.send(step if step is not None else player.next_rollout(env.reset()))
    return player.out


async def run_trial_async(
    session: Any,
    env: Any,
    horizon: int,
    end_on_success: Sequence[bool],
    *,
    recorder: McapRecorder | None = None,
) -> TrialResult:
    """`run_trial` on an asyncio session (`AsyncSession`); the env steps in the event loop's
    thread, between the awaited server steps."""
    player = TrialPlayer(session, horizon, end_on_success, recorder=recorder)
    env = TimedEnv(env, player.out)
    await player.send_async(player.begin(env.reset()))
    while not player.done:
        step = player.observe(*env.step(player.action))
        await player.send_async(step if step is not None else player.next_rollout(env.reset()))
    return player.out
