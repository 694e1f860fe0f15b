"""The executor's requests: when to ask for a chunk, the delay estimate T_d, and the
bookkeeping of the requests made (the one in flight, answered, lost, abandoned).

- :class:`DelayEstimate`: T_d from the measured δ (a percentile over a window).
- :func:`observation_window`: the T_o observations a request carries.
- :class:`RequestSchedule`: eq. 4 (``t = t⁻ + (T_a − T_d)``), one request in flight, a retry
  after a request that ended without a usable chunk, the answer's id checks.

Not thread-safe by itself: the executor calls it with its lock held.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from common.exec_config import ExecutorConfig
from common.exec_types import EPS, Request
from common.robot import Observation

#: steps beyond T_d that a budget leaves the next cycle: T_d is a percentile (p90) of recent δ,
#: and a load spike outruns it. In the busy-core realtime logs, 5-7 % of answers took more steps
#: than the T_d before them, 2 % more than T_d + 1 (scripts/realtime_breakdown.py)
NEXT_CYCLE_MARGIN = 1


class DelayEstimate:
    """T_d = ceil(percentile of the last ``window`` δ), within [0, T_a - 1]; a δ histogram."""

    def __init__(self, cfg: ExecutorConfig) -> None:
        self._percentile = cfg.td_percentile
        self._top = cfg.T_a - 1
        self.deltas: collections.deque = collections.deque(maxlen=cfg.td_window)
        self.t_d = cfg.td_initial
        self.last = -1  # the last δ, -1 before the first
        self.hist = [0] * (cfg.usable + 2)  # hist[k]: chunks with δ = k; last bin: δ > usable

    def add(self, delta: int) -> int:
        """Count one measured δ (stale ones too: they are latency as well); returns T_d."""
        self.deltas.append(delta)
        self.last = delta
        self.hist[min(max(delta, 0), len(self.hist) - 1)] += 1
        q = float(np.percentile(np.asarray(self.deltas, dtype=np.float64), self._percentile))
        self.t_d = int(min(max(math.ceil(q - EPS), 0), self._top))
        return self.t_d


def observation_window(history, step: int, T_o: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The observations for steps ``step - T_o + 1 .. step`` from ``history`` ((step, Observation)
    pairs, oldest first): the newest at or before each step, the first one before the first.
    Returns the (T_o, D) float32 low-dimensional stack and the images of the cameras all have."""
    hist = list(history)
    picked: list[Observation] = []
    for j in range(T_o):
        want = step - T_o + 1 + j
        cand = [o for (k, o) in hist if k <= want]
        picked.append(cand[-1] if cand else hist[0][1])
    lows = np.stack([np.asarray(o.lowdim, dtype=np.float32).reshape(-1) for o in picked])
    cams = set(picked[0].images)
    for o in picked[1:]:
        cams &= set(o.images)
    images = {c: np.stack([np.asarray(o.images[c], dtype=np.uint8) for o in picked]) for c in sorted(cams)}
    return lows, images


@dataclass
class Pending:
    """A request made this episode and what the plan was when it left."""

    request: Request
    condition: np.ndarray | None
    aligned: np.ndarray | None  # committed plan for steps t..t+T_f-1 when the request was made
    answered: bool = False
    abandoned: bool = False


class RequestSchedule:
    """Which request to make when, and the state of those made.

    Request ids grow across episodes; everything else starts afresh with each episode.
    ``counters`` is the executor's counter dict (``requests``, ``requests_lost``, ``rejected_*``).
    """

    def __init__(self, cfg: ExecutorConfig, counters: dict[str, int]) -> None:
        self.cfg = cfg
        self._counters = counters
        self.next_id = 0
        self.start_episode(0)

    def start_episode(self, episode: int) -> None:
        cfg = self.cfg
        self.episode = episode
        self.first_id = self.next_id  # an answer to an older id is old
        self.pending: dict[int, Pending] = {}  # request id -> bookkeeping (bounded)
        self.in_flight = -1
        self.last_step: int | None = None  # the step of the last request
        self.retry = False  # the last request failed (invalid, lost, stale): ask again now
        self.delay = DelayEstimate(cfg)
        self.observations: collections.deque = collections.deque(maxlen=cfg.T_o)
        self.outbox: collections.deque = collections.deque(maxlen=cfg.keep_requests)

    @property
    def last_id(self) -> int:
        """The newest request id issued (-1: none)."""
        return self.next_id - 1

    def observe(self, step: int, obs: Observation) -> None:
        self.observations.append((step, obs))

    # ------------------------------------------------------------------ making requests
    def maybe_request(
        self,
        step: int,
        committed_slice: Callable[[int, int], np.ndarray | None],
        pva_at: Callable[[int], np.ndarray],
        steps_ahead: Callable[[int], int] | None = None,
    ) -> Request | None:
        """The request of this step start, if one is due (eq. 4, or a retry, with none in flight).

        ``committed_slice(start, n)``: the committed plan for n steps from start, or None;
        ``pva_at(step)``: the plan's (3, 10) state there (stepped clock: the effect step);
        ``steps_ahead(step)``: how many steps from ``step`` on are committed (the request's
        ``budget_ms`` on the realtime clock)."""
        if self.in_flight >= 0:
            return None
        cfg = self.cfg
        if self.last_step is not None and not self.retry:
            if step < self.last_step + (cfg.T_a - self.delay.t_d):
                return None
        rid = self.next_id
        self.next_id += 1
        obs, images = observation_window(self.observations, step, cfg.T_o)
        s = cfg.forced_shift
        cond = committed_slice(step + s, cfg.T_f)
        req = Request(
            request_id=rid,
            episode=self.episode,
            obs_step=step,
            observations=obs,
            images=images,
            future_actions=None if cond is None else cond.astype(np.float32),
            deadline_step=step + cfg.usable,
            effect_step=self._effect_step(step),
            budget_ms=self._budget_ms(step, steps_ahead),
        )
        if req.effect_step is not None:
            req = dataclasses.replace(req, effect_pva=pva_at(req.effect_step))
        aligned = cond if s == 0 else committed_slice(step, cfg.T_f)
        self.pending[rid] = Pending(req, cond, aligned)
        while len(self.pending) > cfg.keep_requests:
            oldest = min(self.pending)
            if oldest == rid:
                break
            del self.pending[oldest]
        self.in_flight = rid
        self.last_step = step
        self.retry = False
        self._counters["requests"] += 1
        self.outbox.append(req)
        return req

    def _effect_step(self, step: int) -> int | None:
        """The effect step a request made at ``step`` announces (see ``Request.effect_step``)."""
        cfg = self.cfg
        if cfg.mode == "stepped":
            return step + cfg.stepped_delay
        if cfg.predict_effect:
            # an answer cannot drive the step it was asked in, nor wait into staleness
            return step + min(max(self.delay.t_d, 1), cfg.usable)
        return None

    def _budget_ms(self, step: int, steps_ahead: Callable[[int], int] | None) -> float | None:
        """Realtime clock: the wall time (ms) by which the answer must arrive so that neither it
        nor the next answer starves; with nothing committed (the robot holds), the time until
        it would be stale. None on the stepped clock.

        Two deadlines, in steps from ``step``: the committed plan's last step (``n - 1``, n
        steps committed), and the last arrival from which the next cycle, asked on arrival and
        as slow as T_d (plus :data:`NEXT_CYCLE_MARGIN`), still lands within this answer's chunk
        (``T_p - 1 - T_d - margin``). A slow plan that only met the first left the next answer
        too few steps under load: the second keeps the next cycle's time
        (reports/reliability.md)."""
        if self.cfg.mode == "stepped" or steps_ahead is None:
            return None
        n = int(steps_ahead(step))
        if n <= 0:
            return self.cfg.usable * self.cfg.dt * 1e3
        steps = min(n - 1, self.cfg.T_p - 1 - self.delay.t_d - NEXT_CYCLE_MARGIN)
        return max(steps, 0) * self.cfg.dt * 1e3

    def pop(self) -> list[Request]:
        """The requests made since the last call (oldest first)."""
        out = list(self.outbox)
        self.outbox.clear()
        return out

    # ------------------------------------------------------------------ their fate
    def finish(self, rid: int) -> None:
        """The request ended without a usable chunk: ask again at the next step start."""
        if self.in_flight == rid:
            self.in_flight = -1
        self.retry = True

    def fail(self, rid: int) -> None:
        """An answer that cannot be used: the request is answered, and a new one will be made."""
        self.pending[rid].answered = True
        self.finish(rid)

    def check_lost(self, step: int) -> None:
        """The request in flight is lost once ``step`` is past its deadline unanswered."""
        rid = self.in_flight
        if rid >= 0:
            p = self.pending[rid]
            if not p.answered and step > p.request.deadline_step:
                p.abandoned = True
                self.finish(rid)
                self._counters["requests_lost"] += 1

    def abandon(self) -> int:
        """Give up on the request in flight; returns its id or -1."""
        rid = self.in_flight
        if rid >= 0:
            self.pending[rid].abandoned = True
            self.finish(rid)
            self._counters["requests_lost"] += 1
        return rid

    def drop(self) -> None:
        """After a fault: nothing to publish, nothing in flight (its answer is never used)."""
        self.outbox.clear()
        if self.in_flight >= 0:
            self.pending[self.in_flight].abandoned = True
            self.in_flight = -1

    def delivered(self, rid: int, pending: Pending | None, delta: int) -> None:
        """An answer was taken in: it is no longer in flight. ``delta``: the steps from its
        observation to the first it could drive on arrival (not to an announced effect step it
        waited for: T_d would then never fall below itself)."""
        if pending is not None and self.in_flight == rid:
            self.in_flight = -1
        self.delay.add(delta)

    def shift_schedule(self, steps: int) -> None:
        """The answer to the last request took effect ``steps`` later than its own steps (the
        episode's first answer, ``first_answer_waits``): the next request (eq. 4) follows it."""
        if self.last_step is not None:
            self.last_step += int(steps)

    def waiting(self, step: int) -> bool:
        """Stepped clock: ``step`` cannot run before the answer in flight (due at t + d) is in."""
        if self.cfg.mode != "stepped":
            return False
        rid = self.in_flight
        if rid < 0:
            # the start-of-step work may still make a request that must be waited for at once
            return False
        p = self.pending[rid]
        if p.answered:
            return False
        return p.request.obs_step + self.cfg.stepped_delay <= step

    # ------------------------------------------------------------------ answers
    def admit(self, request_id, obs_step, newest_committed: int) -> Pending | str:
        """The id checks on an answer: its request's bookkeeping, or the rejection (``"invalid"``,
        ``"old"``, ``"unknown"``, ``"duplicate"``, counted). ``newest_committed``: the newest
        request id whose chunk was committed (an older answer would go back to an older plan)."""
        c = self._counters
        try:
            rid = int(request_id)
            t = int(obs_step)
        except (TypeError, ValueError, OverflowError):
            c["rejected_invalid"] += 1
            return "invalid"
        if rid < self.first_id:
            c["rejected_old"] += 1
            return "old"
        p = self.pending.get(rid)
        if p is None:
            # an id we issued but have forgotten is old; anything else was never issued
            key = "rejected_old" if rid < self.next_id else "rejected_unknown"
            c[key] += 1
            return key.split("_")[1]
        if p.answered:
            c["rejected_duplicate"] += 1
            return "duplicate"
        if rid < newest_committed:
            p.answered = True
            c["rejected_old"] += 1
            return "old"
        if t != p.request.obs_step:
            self.fail(rid)
            c["rejected_invalid"] += 1
            return "invalid"
        return p
