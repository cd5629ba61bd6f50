"""Per-vehicle streaming sessions: padding, order, gaps, expiry and the vehicle limit (server clock injected)."""

import numpy as np
import pytest

from planner_service.server.errors import OutOfOrder, SessionLimit
from planner_service.server.sessions import ArrivalOrder, SessionStore


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def frame(i):
    return np.full((2, 3, 3), i, np.uint8), np.full(8, i, np.float32)


def store(clock, **kw):
    args = {"history": 4, "max_vehicles": 2, "ttl_s": 10.0, "max_gap_s": 1.0, **kw}
    return SessionStore(clock=clock, **args)


def ids(h):
    return [int(m[0, 0, 0]) for m in h.mosaics], [int(e[0]) for e in h.ego_states]


def test_short_history_is_padded_by_repeating_the_oldest_step():
    s = store(Clock())
    h = s.push("car", 0.0, *frame(1))
    assert (h.frames, h.padded, h.reset) == (1, True, True)
    assert ids(h) == ([1, 1, 1, 1], [1, 1, 1, 1])
    h = s.push("car", 0.5, *frame(2))
    assert (h.frames, h.padded, h.reset) == (2, True, False)
    assert ids(h) == ([1, 1, 1, 2], [1, 1, 1, 2])


def test_history_keeps_the_last_steps_oldest_first():
    s = store(Clock())
    for i in range(6):
        h = s.push("car", 0.5 * i, *frame(i))
    assert (h.frames, h.padded) == (4, False)
    assert ids(h) == ([2, 3, 4, 5], [2, 3, 4, 5])


def test_non_increasing_timestamp_is_refused_and_history_kept():
    s = store(Clock())
    s.push("car", 1.0, *frame(1))
    s.push("car", 1.5, *frame(2))
    for ts in (1.5, 1.2):
        with pytest.raises(OutOfOrder) as e:
            s.push("car", ts, *frame(9))
        assert e.value.detail["field"] == "timestamp"
    h = s.push("car", 2.0, *frame(3))
    assert ids(h)[0] == [1, 1, 2, 3]


def test_timestamp_gap_restarts_the_history():
    s = store(Clock())
    s.push("car", 0.0, *frame(1))
    s.push("car", 0.5, *frame(2))
    h = s.push("car", 2.0, *frame(3))  # 1.5 s gap > max_gap_s
    assert (h.frames, h.reset) == (1, True)
    assert ids(h)[0] == [3, 3, 3, 3]


def test_idle_session_expires_after_ttl():
    clock = Clock()
    s = store(clock)
    s.push("car", 0.0, *frame(1))
    clock.now += 9.9
    assert s.push("car", 0.5, *frame(2)).frames == 2 and len(s) == 1
    clock.now += 10.1
    assert len(s) == 0
    assert s.push("car", 1.0, *frame(3)).reset


def test_vehicle_limit_refuses_a_new_vehicle_without_evicting_a_live_one():
    clock = Clock()
    s = store(clock)
    s.push("a", 0.0, *frame(1))
    s.push("b", 0.0, *frame(1))
    with pytest.raises(SessionLimit) as e:
        s.push("c", 0.0, *frame(1))
    assert "Retry-After" in e.value.headers
    assert s.push("a", 0.5, *frame(2)).frames == 2  # a kept its history
    assert s.end("b") and not s.end("b")
    assert s.push("c", 0.0, *frame(1)).frames == 1
    clock.now += 11
    s.push("d", 0.0, *frame(1))  # a and c expired: room again
    assert len(s) == 1


# -- transactions and arrival order ---------------------------------------------------------------------------

def test_a_prepared_frame_changes_nothing_until_committed():
    s = store(Clock())
    p = s.prepare("car", 0.0, *frame(1))
    assert ids(p.history) == ([1, 1, 1, 1], [1, 1, 1, 1]) and len(s) == 0
    s.prepare("car", 0.0, *frame(2))  # the same timestamp again: nothing was entered, so no 409
    s.commit(p)
    assert len(s) == 1


def test_a_new_vehicle_whose_only_plan_failed_leaves_no_session_and_holds_no_slot():
    s = store(Clock(), max_vehicles=1)
    p = s.prepare("car", 0.0, *frame(1))
    s.commit(p)
    with pytest.raises(SessionLimit):
        s.prepare("other", 0.0, *frame(1))  # while its first plan computes, the vehicle holds its slot
    s.finish(p, served=False)
    assert len(s) == 0
    s.push("other", 0.0, *frame(1))
    assert len(s) == 1


def test_a_retry_of_a_frame_that_got_no_plan_replaces_it_and_a_served_frame_is_not_planned_twice():
    s = store(Clock())
    s.push("car", 0.0, *frame(1))
    p = s.prepare("car", 0.5, *frame(2))
    s.commit(p)
    s.finish(p, served=False)  # e.g. its deadline passed while it computed: it stays in the history
    retry = s.prepare("car", 0.5, *frame(3))
    assert ids(retry.history)[0] == [1, 1, 1, 3] and retry.history.frames == 2  # replaced, not appended
    s.commit(retry)
    s.finish(retry, served=True)
    with pytest.raises(OutOfOrder):
        s.prepare("car", 0.5, *frame(4))
    assert ids(s.push("car", 1.0, *frame(5)))[0] == [1, 1, 3, 5]


def test_frames_take_their_turn_in_arrival_order_even_when_a_later_one_is_ready_first():
    import asyncio


    async def scenario():
        order, log = ArrivalOrder(), []
        first, second, third = (order.arrive("car") for _ in range(3))

        async def frame_(turn, name, delay, timeout=5.0):
            await asyncio.sleep(delay)  # the decode of this frame
            try:
                await turn.wait(timeout)
                log.append(name)
            except TimeoutError:
                log.append(f"{name} gave up")
            finally:
                turn.release()

        await asyncio.gather(frame_(first, "t=1.0", 0.2), frame_(second, "t=1.5", 0.0),
                             frame_(third, "t=2.0", 0.0, timeout=0.05))
        return log, len(order)

    log, left = asyncio.run(scenario())
    assert log == ["t=2.0 gave up", "t=1.0", "t=1.5"] and left == 0
