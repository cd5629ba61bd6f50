"""Per-vehicle streaming state: each vehicle's last `history` preprocessed mosaics and ego states.

A vehicle at 2 Hz sends only its current six frames, its current ego state and the frame's timestamp
(seconds, the vehicle's own clock). The store keeps a ring of the last `history` steps per vehicle:
- timestamps must strictly increase (a replayed or reordered frame raises `OutOfOrder`, the history is kept);
- a step more than `max_gap_s` after the previous one starts the history afresh (stale frames would lie);
- a history shorter than `history` is padded by repeating its oldest step, and the caller is told so;
- at most `max_vehicles` sessions; a session idle for `ttl_s` (server clock) is forgotten. A new vehicle
  beyond the limit is refused (`SessionLimit`) rather than evicting a live one.

Transactions: `prepare` checks a frame against the history and returns the history it would make, changing
nothing; `commit` enters it (the caller commits only once the frame is validated and accepted for planning);
`finish` records whether its plan was answered. A session exists only for a vehicle that has been served or
whose first plan is being computed: when every plan of a new session fails, the session goes (it leaves no
trace and holds no slot). A frame that was accepted but not answered with a plan (its deadline passed while
it computed) stays in the history, and a retry with the same timestamp replaces it and is planned again
instead of being refused as out of order; a frame that was answered is refused if sent again.
`ArrivalOrder` (event loop) lets the frames of one vehicle reach `prepare` in the order they arrived.
It knows nothing of HTTP or the model; `clock` is injectable for tests.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from planner_service.server.errors import OutOfOrder, SessionLimit


@dataclass(eq=False)
class _Step:
    timestamp: float
    mosaic: np.ndarray  # (view_h, mosaic_w, 3) uint8
    ego_state: np.ndarray  # (8,) float32
    reset: bool  # this step started the history
    served: bool = False  # its plan was answered


@dataclass(eq=False)
class _Session:
    steps: deque  # of _Step, oldest first
    last_seen: float
    served: bool = False  # at least one plan of this vehicle was answered
    pending: int = 0  # committed frames whose plan is not finished


@dataclass
class History:
    mosaics: list[np.ndarray]  # history frames (view_h, mosaic_w, 3) uint8, oldest first; the worker stacks them
    ego_states: np.ndarray  # (history, 8) float32
    frames: int  # real steps in the history (1..history); the rest repeat the oldest
    reset: bool = False  # this step started the history afresh (new session or a timestamp gap)

    @property
    def padded(self) -> bool:
        return self.frames < len(self.mosaics)


@dataclass
class SessionStore:
    history: int
    max_vehicles: int
    ttl_s: float
    max_gap_s: float
    clock: Callable[[], float] = time.monotonic
    _sessions: OrderedDict = field(default_factory=OrderedDict)  # vehicle_id -> _Session, least recent first
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def prepare(self, vehicle_id: str, timestamp: float, mosaic: np.ndarray, ego_state: np.ndarray) -> "Pending":
        """Check one step against the vehicle's history; the padded history ending at it, nothing changed."""
        now = self.clock()
        with self._lock:
            self._expire(now)
            s = self._sessions.get(vehicle_id)
            if s is None and len(self._sessions) >= self.max_vehicles:
                raise SessionLimit(f"{self.max_vehicles} vehicle sessions are active; end one with DELETE "
                                   f"or wait {self.ttl_s:g} s for an idle one to expire",
                                   headers={"Retry-After": str(max(1, round(self.ttl_s)))})
            before = list(s.steps) if s is not None else []
            last = before[-1] if before else None
            replace = False
            if last is not None and (timestamp < last.timestamp or timestamp == last.timestamp and last.served):
                raise OutOfOrder(f"timestamp {timestamp!r} is not after this vehicle's last frame {last.timestamp!r}",
                                 field="timestamp")
            if last is not None and timestamp == last.timestamp:  # a retry of a frame that got no plan
                replace, reset = True, last.reset
                before = before[:-1]
            else:
                reset = last is None or timestamp - last.timestamp > self.max_gap_s
                if reset:
                    before = []
            step = _Step(timestamp, mosaic, ego_state, reset)
        steps = (before + [step])[-self.history:]
        pad = [steps[0]] * (self.history - len(steps))
        hist = History(mosaics=[x.mosaic for x in pad + steps],
                       ego_states=np.stack([x.ego_state for x in pad + steps]).astype(np.float32),
                       frames=len(steps), reset=reset)
        return Pending(vehicle_id, step, s, replace, hist)

    def commit(self, p: "Pending") -> None:
        """Enter a prepared step (no await may separate it from its `prepare`)."""
        with self._lock:
            s = self._sessions.get(p.vehicle_id)
            if s is not p.session:
                raise RuntimeError("the vehicle's session changed between prepare and commit")
            if s is None:
                s = p.session = self._sessions[p.vehicle_id] = _Session(deque(maxlen=self.history), self.clock())
            if p.replace:
                s.steps[-1] = p.step
            else:
                if p.step.reset:
                    s.steps.clear()
                s.steps.append(p.step)
            s.pending += 1
            s.last_seen = self.clock()
            self._sessions.move_to_end(p.vehicle_id)
            p.committed = True

    def finish(self, p: "Pending", served: bool) -> None:
        """The committed step's plan was answered (served) or not; an unserved new vehicle's session goes."""
        with self._lock:
            s = p.session
            if not p.committed or p.finished or self._sessions.get(p.vehicle_id) is not s:
                return  # never entered, already finished, or ended/expired meanwhile
            p.finished = True
            s.pending -= 1
            if served:
                p.step.served = s.served = True
            elif not s.served and s.pending == 0:
                del self._sessions[p.vehicle_id]

    def push(self, vehicle_id: str, timestamp: float, mosaic: np.ndarray, ego_state: np.ndarray) -> History:
        """Prepare, commit and mark served one step: the padded history ending at it."""
        p = self.prepare(vehicle_id, timestamp, mosaic, ego_state)
        self.commit(p)
        self.finish(p, served=True)
        return p.history

    def end(self, vehicle_id: str) -> bool:
        with self._lock:
            return self._sessions.pop(vehicle_id, None) is not None

    def __len__(self) -> int:
        with self._lock:
            self._expire(self.clock())
            return len(self._sessions)

    def _expire(self, now: float) -> None:
        while self._sessions:
            vid, s = next(iter(self._sessions.items()))
            if now - s.last_seen <= self.ttl_s:
                break
            del self._sessions[vid]


@dataclass(eq=False)
class Pending:
    """A step checked by `prepare`, entered by `commit`, closed by `finish`."""

    vehicle_id: str
    step: _Step
    session: _Session | None  # None: the commit creates the vehicle's session
    replace: bool  # a retry replacing the last step (same timestamp, not served)
    history: History
    committed: bool = False
    finished: bool = False


class ArrivalOrder:
    """Turns per vehicle in arrival order (event loop only): `arrive` at arrival, `await turn.wait(timeout)`
    before `prepare`, `turn.release()` once the frame is committed or refused. A later frame waits for every
    earlier one of its vehicle; a frame that gives up waiting passes its place on only when those are done."""

    def __init__(self):
        self._last: dict[str, asyncio.Future] = {}

    def arrive(self, vehicle_id: str) -> "Turn":
        prev = self._last.get(vehicle_id)
        done = asyncio.get_running_loop().create_future()
        self._last[vehicle_id] = done
        return Turn(self, vehicle_id, prev if prev is not None and not prev.done() else None, done)

    def __len__(self) -> int:
        return len(self._last)


@dataclass(eq=False)
class Turn:
    order: ArrivalOrder
    vehicle_id: str
    prev: asyncio.Future | None
    done: asyncio.Future

    async def wait(self, timeout: float) -> None:
        """Until every earlier frame of the vehicle is committed or refused; TimeoutError after `timeout` s."""
        if self.prev is not None and not self.prev.done():
            await asyncio.wait_for(asyncio.shield(self.prev), max(0.0, timeout))

    def release(self) -> None:
        if self.done.done():
            return
        if self.prev is None or self.prev.done():
            self._finish()
        else:
            self.prev.add_done_callback(lambda _: self._finish())

    def _finish(self, *_) -> None:
        if not self.done.done():
            self.done.set_result(None)
        if self.order._last.get(self.vehicle_id) is self.done:
            del self.order._last[self.vehicle_id]
