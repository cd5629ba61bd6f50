"""Admission control: refuse at arrival what cannot finish by its deadline, from measured service times.

`ServiceTimes` keeps the last `window` durations per key (("model", batch size) from the worker, ("intake",
endpoint) = arrival to enqueue: body upload, parsing and decode), each with when it was measured. An estimate is
a quantile of the recent ones: those of the last `horizon_s` (without one, the last `min_samples`), so it
follows the machine within a sample when a neighbour starts or stops using its cores. Work that was stopped at
its deadline is recorded too (what it had taken by then: a lower bound), so a slowdown shows even when nothing
finishes. A recent quantile is still wrong when the machine changes speed between two runs (a shared host slows
every stage by a third for seconds at a time, unannounced), so each key also keeps how wrong it was: the ratio of
every new sample to the estimate just before it, the last `window` of them. `bound` is the estimate times the
`error_quantile` of those ratios (at least 1): a figure that the next run stays under as often as the estimate's
own recent errors say. It is off by default (`error_quantile` None: the bound is the estimate): measured under
overload on a 2-core host it lost 0.6-3.6% of the admitted at 0.95 against the plain estimate's 2.1-7.6%, but in
other runs it starved (a handful admitted of 480), so it is a setting to try, not the default
(benchmarks/results/experiments/admission-ab-cpu-avx2-demo-float32-error-bound.md).

`Admission` holds one `Ticket` per admitted plan request until it is answered, and predicts the one worker's
schedule (`schedule`): earliest deadline first among the requests whose intake is done, each taking the model's
bound (its estimate unless widened); the one computing takes what is left of it (`ServiceTimes.remaining`: given how long it has run,
never 0 while it runs); a request still in intake is ready at its arrival + the intake's bound. Where the
planner computes on the CPU (`shared_cores`), intake decodes on the same cores: the intake still to do is
counted ahead of every plan, the one computing included. A request arriving with deadline d is admitted when,
with it, it finishes by d and no admitted request that would have finished in time no longer does. It is
checked twice: at arrival, before the body is read, with the deadline of `X-Request-Timeout-Ms` (without it
the body's `timeout_ms` may still ask for more than the default, so arrival checks against `max_timeout_ms`),
and after parsing with the final deadline and its intake done. A refusal is `DeadlineUnmeetable` (503 with
Retry-After: when the work ahead will have cleared); after parsing it counts under stage `decode`, as the
request had been admitted and decoded.

Start-up measures the model (warm-up plans) and each endpoint's decode of a full-HD request (app.py), so no
first request is admitted blind; a key without samples estimates 0. Admitted work is what is
measured, so after a slow spell that refused everything the figures would never come down: when admission has
refused since the model was last measured, `remeasure_after_s` ago or more, the idle worker times a plan of
random inputs of its own (`wants_measurement`, `measuring`: scheduled like a computing request, stopped by the
first job that arrives). No client request is admitted to measure, so none is admitted against the estimates.
Clocks: `time.monotonic()`.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace

from planner_service.server.errors import DeadlineUnmeetable

MODEL = ("model", 1)


class ServiceTimes:
    def __init__(self, window: int = 50, quantile: float = 0.9, horizon_s: float = 10.0, min_samples: int = 3,
                 error_quantile: float | None = None, clock=time.monotonic):
        self.window, self.quantile, self.horizon_s, self.min_samples = window, quantile, horizon_s, min_samples
        self.error_quantile, self.clock = error_quantile, clock
        self._samples: dict[tuple, deque] = {}  # key -> deque of (measured at, seconds)
        self._errors: dict[tuple, deque] = {}  # key -> deque of sample / the estimate just before it
        self._lock = threading.Lock()

    def record(self, key: tuple, seconds: float, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        before = self.estimate(key, now=now) if self.error_quantile is not None else 0.0  # errors: for bound only
        with self._lock:
            if before > 0:
                self._errors.setdefault(key, deque(maxlen=self.window)).append(seconds / before)
            self._samples.setdefault(key, deque(maxlen=self.window)).append((now, seconds))

    def record_at_least(self, key: tuple, seconds: float, now: float | None = None) -> None:
        """Work stopped at its deadline after `seconds`: it needed at least that. Recorded when it is over the
        estimate (a lower bound under it says nothing), so a slowdown is measured even when nothing finishes."""
        if seconds > self.estimate(key, now=now):
            self.record(key, seconds, now)

    def recent(self, key: tuple, now: float | None = None) -> list[float]:
        """The samples of the last horizon_s; without one, the last min_samples (the best known until a new one
        comes), sorted. One new sample outweighs every old one: after a slow spell that refused everything, the
        first run measured sets the estimate again."""
        now = self.clock() if now is None else now
        with self._lock:
            xs = list(self._samples.get(key, ()))
        return sorted([s for t, s in xs if now - t <= self.horizon_s] or [s for _, s in xs[-self.min_samples:]])

    def estimate(self, key: tuple, quantile: float | None = None, now: float | None = None) -> float:
        """The quantile of the recent samples of `key` in seconds (0 without samples)."""
        return _quantile(self.recent(key, now), self.quantile if quantile is None else quantile)

    def bound(self, key: tuple, now: float | None = None) -> float:
        """The estimate widened by its own measured error: times the error_quantile of the recent ratios of a new
        sample to the estimate before it (never narrower than the estimate; the estimate itself when
        error_quantile is None)."""
        if self.error_quantile is None:
            return self.estimate(key, now=now)
        with self._lock:
            errors = list(self._errors.get(key, ()))
        return self.estimate(key, now=now) * max(1.0, _quantile(errors, self.error_quantile))

    def remaining(self, key: tuple, elapsed: float, now: float | None = None) -> float:
        """What is left of a run of `key` that has lasted `elapsed`: the quantile of the recent runs that lasted
        longer, less elapsed. Longer than all of them, it has shown the machine slower than measured: as long
        again (never 0 while it runs)."""
        longer = [x - elapsed for x in self.recent(key, now) if x > elapsed]
        return _quantile(longer, self.quantile) if longer else max(elapsed, 1e-3)

    def last_at(self, key: tuple) -> float:
        """When `key` was last measured (-inf: never)."""
        with self._lock:
            xs = self._samples.get(key)
            return xs[-1][0] if xs else -math.inf

    def clear(self) -> None:
        with self._lock:
            self._samples.clear()
            self._errors.clear()

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            keys = list(self._samples)
        return {"/".join(map(str, k)): self.estimate(k) for k in keys}


def _quantile(xs: list[float], q: float) -> float:
    if not xs:
        return 0.0
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, math.ceil(q * len(xs)) - 1))]


@dataclass(eq=False)
class Ticket:
    endpoint: str
    deadline: float
    seq: int
    admitted: float  # when it arrived and was admitted
    ready: float | None = None  # set after parsing: its intake is done
    started: float | None = None  # set by the worker when its batch starts
    finished: bool = False  # set by the worker when its batch is done (answered or dropped)


def schedule(tickets: list[Ticket], now: float, times: ServiceTimes,
             shared_cores: bool = False) -> dict[int, tuple[float, float]]:
    """The worker's predicted (start, finish) per ticket seq: the computing ones finish after what is left of
    them; then, whenever the worker is free, the earliest deadline among the ready ones runs (the worker's queue
    order), or the worker waits for the next to become ready; each plan takes the model's `bound`. With
    `shared_cores` (the planner computes on the CPU) intake decodes on the cores the plan computes on, so the
    intake still to do delays the computing plan and every later one, as if it ran first: work is conserved, and
    no plan is predicted early."""
    cost = times.bound(MODEL, now=now)
    out, free, pending, computing, intake_left = {}, now, [], [], 0.0
    for t in tickets:
        if t.finished:
            continue
        if t.started is not None:
            computing.append(t)
            free = max(free, now + times.remaining(MODEL, now - t.started, now=now))
            continue
        ready = t.ready if t.ready is not None else t.admitted + times.bound(("intake", t.endpoint), now=now)
        if shared_cores:
            intake_left += max(0.0, ready - now)
            ready = now
        pending.append((max(now, ready), t))
    free += intake_left
    for t in computing:
        out[t.seq] = (t.started, free)
    while pending:
        ready_now = [p for p in pending if p[0] <= free]
        if not ready_now:
            free = min(r for r, _ in pending)
            continue
        pick = min(ready_now, key=lambda p: (p[1].deadline, p[1].seq))
        pending.remove(pick)
        out[pick[1].seq] = (free, free + cost)
        free += cost
    return out


class Admission:
    def __init__(self, times: ServiceTimes, enabled: bool = True, retry_after_s: int = 1,
                 remeasure_after_s: float = 2.0, shared_cores: bool = False):
        self.times, self.enabled, self.retry_after_s = times, enabled, retry_after_s
        self.remeasure_after_s = remeasure_after_s
        self.shared_cores = shared_cores  # the runtime sets it once the planner's device is known
        self._last_refusal = -math.inf
        self._tickets: dict[int, Ticket] = {}
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def admit(self, endpoint: str, deadline: float, now: float) -> Ticket:
        """A ticket for a request arriving now, or DeadlineUnmeetable (nothing is kept)."""
        ticket = Ticket(endpoint, deadline, next(self._seq), now)
        with self._lock:  # one decision at a time: two arrivals never both take the last room
            refusal = self._refusal(ticket, now)
            if refusal is not None:
                self._last_refusal = now
                raise refusal
            self._tickets[ticket.seq] = ticket
        return ticket

    def recheck(self, ticket: Ticket, deadline: float, now: float) -> None:
        """After intake: the final deadline, the queue as it is now."""
        with self._lock:
            ticket.deadline, ticket.ready = deadline, now
            if not self.enabled:
                return
            start, finish = self._schedule(list(self._tickets.values()), now)[ticket.seq]
            if finish > deadline:
                self._last_refusal = now
                raise self._unmeetable(ticket, now, start, finish, stage="decode")

    def release(self, ticket: Ticket | None) -> None:
        if ticket is not None:
            with self._lock:
                self._tickets.pop(ticket.seq, None)

    @property
    def admitted(self) -> int:
        return len(self._tickets)

    def wants_measurement(self, now: float) -> bool:
        """Should the idle worker time a plan of its own? Yes when admission refused since the model was last
        measured, at least remeasure_after_s ago: a slow spell that refused everything would otherwise keep
        refusing on its own figures, since only admitted work is measured."""
        last = self.times.last_at(MODEL)
        return self.enabled and self._last_refusal > last and now - last >= self.remeasure_after_s

    def measuring(self, now: float) -> Ticket:
        """The worker's own timing run, computing from now: arrivals meanwhile are scheduled behind it. Release
        it when done."""
        ticket = Ticket("measure", math.inf, next(self._seq), now, ready=now, started=now)
        with self._lock:
            self._tickets[ticket.seq] = ticket
        return ticket

    def work_ahead(self, deadline: float, now: float) -> float:
        """Seconds until the worker would start a request with this deadline arriving now, ready at once."""
        probe = Ticket("", deadline, math.inf, now, ready=now)
        with self._lock:
            tickets = list(self._tickets.values())
        return self._schedule(tickets + [probe], now)[probe.seq][0] - now

    def _refusal(self, ticket: Ticket, now: float) -> DeadlineUnmeetable | None:
        if not self.enabled:
            return None
        # copies: the worker sets started/finished without this lock, and both predictions must see one state
        tickets = [replace(t) for t in self._tickets.values()]
        before, after = self._schedule(tickets, now), self._schedule(tickets + [ticket], now)
        start, finish = after[ticket.seq]
        if finish > ticket.deadline:
            return self._unmeetable(ticket, now, start, finish)
        for t in tickets:  # never push an admitted request past its deadline
            if t.seq in before and before[t.seq][1] <= t.deadline < after[t.seq][1]:
                return self._unmeetable(ticket, now, start, finish, pushed=True)
        return None

    def _schedule(self, tickets: list[Ticket], now: float) -> dict[int, tuple[float, float]]:
        return schedule(tickets, now, self.times, self.shared_cores)

    def _unmeetable(self, ticket: Ticket, now: float, start: float, finish: float, stage: str | None = None,
                    pushed: bool = False) -> DeadlineUnmeetable:
        left_ms = (ticket.deadline - now) * 1e3
        why = ("it would make an admitted request late" if pushed else
               f"estimated to finish in {(finish - now) * 1e3:.0f} ms, planning from {(start - now) * 1e3:.0f} ms")
        retry = max(self.retry_after_s, math.ceil(start - now))
        return DeadlineUnmeetable(f"the deadline cannot be met: {left_ms:.0f} ms left, {why}", stage=stage,
                                  headers={"Retry-After": str(retry)})
