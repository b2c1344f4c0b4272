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


class TrialPlayer:
    """One trial's side of the step protocol, fed one env step at a time, so that one loop can
    drive a single env (`run_trial`) or every sub-env of a vector env (`rollout_vector`):
    `begin(s_0)`, then `observe(...)` per env step; when that says the rollout ended and another
    follows, the env is reset and `next_rollout(s'_0)` sends the boundary. `action` is what the
    env gets next; `done` once the final step is sent."""

    def __init__(
        self,
        session: Session,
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

    def _send(self, method: Callable[..., StepResult], *args: Any) -> StepResult:
        sent = time.perf_counter()
        result = method(*args)
        self.out.server_s += time.perf_counter() - sent
        self.out.latencies_s.append(result.latency_s)
        if self.recorder is not None:
            request = self.session.last_request
            self.recorder.record(request, result, rollout=self.rollout, t=self.t, success=self.success_now)
        self.out.omega.append(result.belief.omega)
        self.action = result.action
        return result

    def begin(self, obs: Any) -> None:
        """s_0 of the meta-episode."""
        self._send(self.session.first, np.asarray(obs, dtype=np.float32))

    def observe(self, next_obs: Any, reward: float, terminated: bool, truncated: bool, info: dict) -> bool:
        """What the env returned for `action`; True when the rollout ended and another follows
        (reset the env, then `next_rollout`). The meta-episode's last transition goes as `final`."""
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
            self._send(self.session.step, np.asarray(next_obs, dtype=np.float32), reward)
            return False
        self.out.rollout_returns.append(self.ret)
        self.out.rollout_success.append(self.succeeded)
        self.out.rollout_lengths.append(self.t)
        terminal = np.asarray(next_obs, dtype=np.float32)
        if self.rollout + 1 < len(self.end_on_success):
            self._reward, self._terminal = reward, terminal
            return True
        result = self._send(self.session.final, reward, terminal)
        self.out.final_omega = result.belief.omega
        self.out.wall_s = time.perf_counter() - self.started
        self.done = True
        return False

    def next_rollout(self, reset_obs: Any) -> None:
        """The rollout boundary after the env's reset: s'_0 with the ended rollout's r_H, s_H."""
        self.rollout, self.t, self.ret, self.succeeded = self.rollout + 1, 0, 0.0, False
        self._send(self.session.rollout_end, np.asarray(reset_obs, dtype=np.float32), self._reward, self._terminal)
        self.success_now = False
        if self.recorder is not None:
            self.recorder.flush()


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

    def env_call(fn: Callable[..., Any], *args: Any) -> Any:
        begun = time.perf_counter()
        value = fn(*args)
        player.out.env_s += time.perf_counter() - begun
        return value

    player.begin(env_call(env.reset)[0])
    while not player.done:
        if player.observe(*env_call(env.step, player.action)):
            player.next_rollout(env_call(env.reset)[0])
    return player.out
