"""Admission control: refuse at arrival what cannot finish by its deadline, from measured service times.

`ServiceTimes` keeps the last `window` durations per key (("model", batch size) from the worker, ("intake",
endpoint) = arrival to enqueue: body upload, parsing and decode) and answers a quantile of them.
`Admission` holds one `Ticket` per admitted plan request until it is answered. A request arriving with
deadline d is admitted when

    now + max(intake(endpoint), work ahead) + model(1) <= d

where the work ahead is the model time still owed to the admitted requests the earliest-deadline-first queue
will run before it (deadline <= d): a full estimate each for those not started, what is left of it for the
one computing. Requests are checked twice: at arrival, before the body is read, when the header
`X-Request-Timeout-Ms` gives the deadline (without it the body's `timeout_ms` may still ask for more than the
default, so arrival checks against `max_timeout_ms`), and after parsing with the final deadline. A refusal is
`DeadlineUnmeetable` (503 with Retry-After: when the work ahead will have cleared).

Until a key has samples its estimate is 0 (admit; the first answers measure it). The estimates are measured
on admitted work only, so a request that would be refused is admitted anyway as a probe when nothing of its
endpoint was admitted for `probe_after_s`: after a slow spell the estimate follows the machine back down
instead of refusing everything forever. Clocks: `time.monotonic()`.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass

from planner_service.server.errors import DeadlineUnmeetable


class ServiceTimes:
    def __init__(self, window: int = 50, quantile: float = 0.9):
        self.window, self.quantile = window, quantile
        self._samples: dict[tuple, deque] = {}
        self._lock = threading.Lock()

    def record(self, key: tuple, seconds: float) -> None:
        with self._lock:
            self._samples.setdefault(key, deque(maxlen=self.window)).append(seconds)

    def estimate(self, key: tuple, quantile: float | None = None) -> float:
        """The quantile of the recent samples of `key` in seconds (0 without samples)."""
        with self._lock:
            xs = sorted(self._samples.get(key, ()))
        if not xs:
            return 0.0
        q = self.quantile if quantile is None else quantile
        return xs[min(len(xs) - 1, math.ceil(q * len(xs)) - 1)]

    def clear(self) -> None:
        with self._lock:
            self._samples.clear()

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            keys = list(self._samples)
        return {"/".join(map(str, k)): self.estimate(k) for k in keys}


@dataclass(eq=False)
class Ticket:
    endpoint: str
    deadline: float
    cost: float  # model seconds this request will need (estimate at admission)
    seq: int
    started: float | None = None  # set by the worker when its batch starts
    probe: bool = False  # admitted to measure, although the estimate said it would be late


class Admission:
    def __init__(self, times: ServiceTimes, enabled: bool = True, retry_after_s: int = 1, probe_after_s: float = 2.0):
        self.times, self.enabled, self.retry_after_s, self.probe_after_s = times, enabled, retry_after_s, probe_after_s
        self._last_admitted: dict[str, float] = {}
        self._tickets: dict[int, Ticket] = {}
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def model_cost(self) -> float:
        return self.times.estimate(("model", 1))

    def work_ahead(self, deadline: float, now: float, exclude: Ticket | None = None) -> float:
        with self._lock:
            tickets = [t for t in self._tickets.values() if t is not exclude and t.deadline <= deadline]
        return sum(max(0.0, t.cost - (now - t.started)) if t.started is not None else t.cost for t in tickets)

    def admit(self, endpoint: str, deadline: float, now: float) -> Ticket:
        """A ticket for a request arriving now, or DeadlineUnmeetable (nothing is kept)."""
        ticket = Ticket(endpoint, deadline, self.model_cost(), next(self._seq))
        try:
            self._check(ticket, now, self.times.estimate(("intake", endpoint)))
        except DeadlineUnmeetable:
            if now - self._last_admitted.get(endpoint, -math.inf) < self.probe_after_s:
                raise
            ticket.probe = True
        with self._lock:
            self._tickets[ticket.seq] = ticket
            self._last_admitted[endpoint] = now
        return ticket

    def recheck(self, ticket: Ticket, deadline: float, now: float) -> None:
        """After intake: the final deadline, the queue as it is now."""
        ticket.deadline = deadline
        if not ticket.probe:
            self._check(ticket, now, 0.0)

    def release(self, ticket: Ticket | None) -> None:
        if ticket is not None:
            with self._lock:
                self._tickets.pop(ticket.seq, None)

    @property
    def admitted(self) -> int:
        return len(self._tickets)

    def _check(self, ticket: Ticket, now: float, intake: float) -> None:
        if not self.enabled:
            return
        ahead = self.work_ahead(ticket.deadline, now, exclude=ticket)
        finish = now + max(intake, ahead) + ticket.cost
        if finish > ticket.deadline:
            left_ms = (ticket.deadline - now) * 1e3
            retry = max(self.retry_after_s, math.ceil(ahead))
            raise DeadlineUnmeetable(
                f"the deadline cannot be met: {left_ms:.0f} ms left, estimated {ticket.cost * 1e3:.0f} ms of "
                f"planning after {max(intake, ahead) * 1e3:.0f} ms of intake and work ahead",
                headers={"Retry-After": str(retry)})
