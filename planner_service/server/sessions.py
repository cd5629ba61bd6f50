"""Per-vehicle streaming state: each vehicle's last `history` preprocessed mosaics and ego states.

A vehicle at 2 Hz sends only its current six frames, its current ego state and the frame's timestamp
(seconds, the vehicle's own clock). The store keeps a ring of the last `history` steps per vehicle:
- timestamps must strictly increase (a replayed or reordered frame raises `OutOfOrder`, the history is kept);
- a step more than `max_gap_s` after the previous one starts the history afresh (stale frames would lie);
- a history shorter than `history` is padded by repeating its oldest step, and the caller is told so;
- at most `max_vehicles` sessions; a session idle for `ttl_s` (server clock) is forgotten. A new vehicle
  beyond the limit is refused (`SessionLimit`) rather than evicting a live one.
It knows nothing of HTTP or the model; `clock` is injectable for tests.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from planner_service.server.errors import OutOfOrder, SessionLimit


@dataclass
class _Session:
    steps: deque  # of (timestamp, mosaic (view_h, mosaic_w, 3) uint8, ego_state (8,) float32)
    last_seen: float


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

    def push(self, vehicle_id: str, timestamp: float, mosaic: np.ndarray, ego_state: np.ndarray) -> History:
        """Append one step to a vehicle's history and return the padded history ending at it."""
        now = self.clock()
        with self._lock:
            self._expire(now)
            s = self._sessions.get(vehicle_id)
            if s is None:
                if len(self._sessions) >= self.max_vehicles:
                    raise SessionLimit(f"{self.max_vehicles} vehicle sessions are active; end one with DELETE "
                                       f"or wait {self.ttl_s:g} s for an idle one to expire",
                                       headers={"Retry-After": str(max(1, round(self.ttl_s)))})
                s = self._sessions[vehicle_id] = _Session(deque(maxlen=self.history), now)
            last_ts = s.steps[-1][0] if s.steps else None
            if last_ts is not None and timestamp <= last_ts:
                raise OutOfOrder(f"timestamp {timestamp!r} is not after this vehicle's last frame {last_ts!r}",
                                 field="timestamp")
            reset = last_ts is None or timestamp - last_ts > self.max_gap_s
            if reset:
                s.steps.clear()
            s.steps.append((timestamp, mosaic, ego_state))
            s.last_seen = now
            self._sessions.move_to_end(vehicle_id)
            steps = list(s.steps)
        pad = [steps[0]] * (self.history - len(steps))
        return History(mosaics=[m for _, m, _ in pad + steps],
                       ego_states=np.stack([e for _, _, e in pad + steps]).astype(np.float32),
                       frames=len(steps), reset=reset)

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
