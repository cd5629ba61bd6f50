"""One plan request's way through the server, its deadline held at every step.

    arrival -> admission (header deadline, before the body) -> body budget -> upload -> parse + decode
            -> admission again (final deadline) -> [streaming: commit to the history] -> worker queue -> plan

`PlanIntake` is an async context manager around that way. Each step that waits is bounded by the deadline; when
it passes the request is answered 503 `deadline` at once, whatever the stage (`DeadlineExpired.stage`: upload,
decode, queue, vis_enc, prefix, step), and the work behind it is dropped: a stalled upload is abandoned and its
connection closed, a decode stops before its next image, a queued job leaves the queue, a computing one stops
at the next stage boundary. A plan that comes back after the deadline is never answered 200. A client whose
connection is gone once its body is read (a reset, a failed write) cancels its job the same way (answered 499 to
nobody); one that only half-closed is still answered (transport.py).

`BodyBudget` bounds what bodies can hold at once, server-wide: at most `max_bodies` requests and
`max_bytes` bytes (each request reserves its declared Content-Length, or `max_body_bytes` when chunked) from
before the body is read until its images are decoded, bodies over an eighth of the budget together at most
half of it; beyond it a request is refused 503 `busy` at once, before a byte of its body is read.
"""

from __future__ import annotations

import asyncio
import secrets
import threading
import time

from fastapi import Request

from planner_service.preprocess import DecodeStopped
from planner_service.server.deps import deadline
from planner_service.server.errors import Busy, ClientGone, DeadlineExpired, QueueFull
from planner_service.server.parsing import header_int, read_body
from planner_service.server.worker import Job


class BodyBudget:
    def __init__(self, max_bytes: int, max_bodies: int, retry_after_s: int = 1, metrics=None):
        self.max_bytes, self.max_bodies, self.retry_after_s, self.metrics = max_bytes, max_bodies, retry_after_s, metrics
        self.large_bytes = max_bytes // 8  # a body over this is large (a 24-frame JPEG request is ~7 MB)
        self.bytes = self.bodies = self.large = 0
        self._lock = threading.Lock()

    def reserve(self, n: int) -> int:
        """Reserve n bytes for one body, or Busy. Large bodies share half the budget, so stalled large uploads
        can never crowd out ordinary requests."""
        large = n > self.large_bytes
        with self._lock:
            if (self.bodies + 1 > self.max_bodies or self.bytes + n > self.max_bytes
                    or large and self.large + n > self.max_bytes // 2):
                raise Busy(f"the server is reading {self.bodies} request bodies ({self.bytes:,d} bytes); a body of "
                           f"{n:,d} bytes does not fit its {self.max_bodies}-body, {self.max_bytes:,d}-byte budget",
                           headers={"Retry-After": str(self.retry_after_s)})
            self.bodies += 1
            self.bytes += n
            self.large += n if large else 0
            self._observe()
        return n

    def release(self, n: int) -> None:
        with self._lock:
            self.bodies -= 1
            self.bytes -= n
            self.large -= n if n > self.large_bytes else 0
            self._observe()

    def _observe(self) -> None:
        if self.metrics is not None:
            self.metrics.bodies_inflight.set(self.bodies)
            self.metrics.body_bytes_inflight.set(self.bytes)


class PlanIntake:
    def __init__(self, request: Request, rt, endpoint: str, header_timeout_ms: float | None):
        self.request, self.rt, self.endpoint = request, rt, endpoint
        self.t_arrival = request.scope["state"]["t_arrival"]
        self.header_timeout_ms = header_timeout_ms
        # Before the body is parsed only the header is known: it bounds the upload (else the default deadline
        # does) and admission (else nothing does yet: the body's timeout_ms may be longer than the default).
        self.due = deadline(request, header_timeout_ms, None)
        self.admit_due = self.due if header_timeout_ms is not None else \
            self.t_arrival + rt.settings.max_timeout_ms / 1e3
        self.ticket = None
        self._reserved: int | None = None
        self._watcher: asyncio.Task | None = None
        self.gone = False

    async def __aenter__(self) -> "PlanIntake":
        rt = self.rt
        # A refusal here leaves the body unread: uvicorn discards it as it arrives (nothing is buffered, within
        # transport.py's bounds) and the connection stays usable, so the client reads its 503 instead of a reset
        # while it is still sending.
        if rt.worker.queued >= rt.worker.max_queue_size:  # full now: known before the upload and the decode
            raise QueueFull(f"the inference queue is full ({rt.worker.queued} waiting)",
                            headers={"Retry-After": str(rt.settings.retry_after_s)})
        self.ticket = rt.admission.admit(self.endpoint, self.admit_due, time.monotonic())
        declared = header_int(self.request.headers.get("content-length"))  # malformed: the middleware's 400
        size = rt.settings.max_body_bytes if declared is None else declared
        try:
            self._reserved = rt.bodies.reserve(size)
        except BaseException:
            rt.admission.release(self.ticket)
            raise
        return self

    async def __aexit__(self, *exc) -> None:
        if self._watcher is not None:
            self._watcher.cancel()
        self.rt.admission.release(self.ticket)
        self._release_body()

    def _release_body(self) -> None:
        if self._reserved is not None:
            self.rt.bodies.release(self._reserved)
            self._reserved = None

    def stop(self) -> bool:
        """For the decode threads: is this request still wanted?"""
        return self.gone or time.monotonic() >= self.due

    async def read(self) -> bytes:
        body = await read_body(self.request, self.rt.settings.max_body_bytes, self.due)
        self._watcher = asyncio.create_task(self._watch_disconnect())
        return body

    async def _watch_disconnect(self) -> None:
        while (await self.request.receive())["type"] != "http.disconnect":
            pass  # nothing else can arrive once the body is read
        self.gone = True

    async def parse(self, fn, body: bytes, body_timeout_ms=lambda req: req.timeout_ms):
        """fn(rt, content_type, body, stop) on the parse threads, bounded by the deadline; then the final deadline
        and the second admission check. The body's budget is released when the thread is done with it."""
        loop = asyncio.get_running_loop()
        ctype = self.request.headers.get("content-type", "")
        t0 = time.monotonic()
        work = loop.run_in_executor(self.rt.parse_pool, fn, self.rt, ctype, body, self.stop)
        del body
        reserved, self._reserved = self._reserved, None

        def release(_):  # the thread holds the body until it is done, even past the deadline
            if reserved is not None:
                self.rt.bodies.release(reserved)

        work.add_done_callback(release)
        try:
            req, out = await asyncio.wait_for(asyncio.shield(work), self.due - time.monotonic())
        except TimeoutError:
            work.add_done_callback(_retrieve)
            self.rt.times.record_at_least(("intake", self.endpoint), time.monotonic() - self.t_arrival)
            raise DeadlineExpired(stage="decode") from None
        except DecodeStopped:
            if self.gone:
                raise ClientGone() from None
            self.rt.times.record_at_least(("intake", self.endpoint), time.monotonic() - self.t_arrival)
            raise DeadlineExpired(stage="decode") from None
        now = time.monotonic()
        self.decode_ms = (now - t0) * 1e3
        self.due = deadline(self.request, self.header_timeout_ms, body_timeout_ms(req))  # the stricter, or default
        if self.gone:
            raise ClientGone()
        if now >= self.due:
            raise DeadlineExpired(stage="decode")
        self.rt.times.record(("intake", self.endpoint), now - self.t_arrival)
        self.rt.admission.recheck(self.ticket, self.due, now)
        return req, out

    def elapsed_ms(self) -> float:
        return (time.monotonic() - self.t_arrival) * 1e3

    async def run(self, req, mosaics, ego, on_submit=None, imagine: bool = False):
        """Queue the plan and await it until the deadline (or the client's disconnect) -> (Plan, queue_ms)."""
        rt = self.rt
        seed = req.seed if req.seed is not None else secrets.randbits(31)
        rt.metrics.decode_duration.observe(self.decode_ms / 1e3)
        job = Job(mosaics=mosaics, ego_states=ego, seed=seed, deadline=self.due, ticket=self.ticket,
                  request_id=self.request.scope["state"]["request_id"], explain=getattr(req, "explain", False), imagine=imagine)
        rt.worker.submit(job)  # QueueFull / NotReady: refused, nothing entered anywhere
        if on_submit is not None:
            on_submit()
        result = asyncio.wrap_future(job.future)
        waiting = {result} | ({self._watcher} if self._watcher is not None else set())
        done, _ = await asyncio.wait(waiting, timeout=max(0.0, self.due - time.monotonic()),
                                     return_when=asyncio.FIRST_COMPLETED)
        if result not in done:
            rt.worker.cancel(job)
            result.add_done_callback(_retrieve)
            if self.gone:
                raise ClientGone()
            raise DeadlineExpired(stage=job.stage)
        plan, queue_ms = result.result()  # DeadlineExpired / ClientGone from the worker are raised here
        if time.monotonic() >= self.due:
            raise DeadlineExpired(stage=job.stage)  # computed, but too late: never a 200 after the deadline
        return plan, queue_ms


def _retrieve(fut) -> None:
    """Read a dropped future's outcome so asyncio does not log it as never retrieved."""
    if not fut.cancelled():
        fut.exception()
