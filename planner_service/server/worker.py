"""The inference worker: one thread per device, fed by a bounded queue, running plans in micro-batches.

The event loop only enqueues a `Job` and awaits its future; torch runs on this thread alone, so requests are
serialized on the device. The worker takes the first queued job, then up to `max_batch_size - 1` more that
arrive within `max_queue_delay_ms` (0: only what is already waiting), and runs them as one batch. A job whose
deadline has passed when its batch starts is dropped, never computed stale, and fails with
`DeadlineExpired`. A job whose future was cancelled is skipped: the route cancels a job still queued when its
deadline passes, so the client hears 503 at its deadline rather than when the job reaches the front. `stop()` drains: it refuses new
jobs, finishes every queued one, then joins the thread.

Clocks: `time.monotonic()` seconds for deadlines and queue time.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from planner_service.server.errors import DeadlineExpired, NotReady, QueueFull

log = logging.getLogger(__name__)

_STOP = object()


@dataclass
class Job:
    mosaics: np.ndarray | Sequence[np.ndarray]  # (history, view_h, mosaic_w, 3) uint8, or history such frames
    ego_states: np.ndarray  # (history, 8) float32, raw units
    seed: int
    deadline: float  # time.monotonic() after which the job is not worth computing
    future: Future = field(default_factory=Future)  # -> (Plan, queue_ms)
    enqueued: float = field(default_factory=time.monotonic)


class InferenceWorker:
    def __init__(self, planner, *, max_queue_size: int, max_batch_size: int = 1, max_queue_delay_ms: float = 0.0,
                 metrics=None, retry_after_s: int = 1, name: str = "cpu"):
        self.planner = planner
        self.max_batch_size = max_batch_size
        self.max_queue_delay_s = max_queue_delay_ms / 1e3
        self.metrics = metrics
        self.retry_after_s = retry_after_s
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue_size)
        self._accepting = False
        self._lock = threading.Lock()  # orders submit() against stop()
        self._thread = threading.Thread(target=self._run, name=f"planner-worker-{name}", daemon=True)

    # -- event-loop side ---------------------------------------------------------------------------
    def start(self) -> None:
        self._accepting = True
        self._thread.start()

    def submit(self, job: Job) -> Future:
        with self._lock:
            if not self._accepting:
                raise NotReady("the service is shutting down", headers=self._retry_after())
            try:
                self._queue.put_nowait(job)
            except queue.Full:
                raise QueueFull(f"the inference queue is full ({self._queue.maxsize} waiting)",
                                headers=self._retry_after()) from None
        self._observe_queue()
        return job.future

    def stop(self, timeout: float | None = None) -> bool:
        """Refuse new jobs, finish the queued ones, join the thread; False if it did not finish in time."""
        with self._lock:
            if not self._accepting:
                return not self._thread.is_alive()
            self._accepting = False
        if not self._thread.is_alive():
            return True
        self._queue.put(_STOP)  # after every accepted job; the worker frees room as it drains
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    def _retry_after(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}

    def _observe_queue(self) -> None:
        if self.metrics is not None:
            self.metrics.queue_size.set(self._queue.qsize())

    # -- worker thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        stopping = False
        while not stopping:
            first = self._queue.get()
            if first is _STOP:
                break
            batch = [first]
            fill_until = time.monotonic() + self.max_queue_delay_s
            while len(batch) < self.max_batch_size:
                wait = fill_until - time.monotonic()
                try:
                    job = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if job is _STOP:
                    stopping = True
                    break
                batch.append(job)
            self._observe_queue()
            self._run_batch(batch)

    def _run_batch(self, batch: list[Job]) -> None:
        start = time.monotonic()
        live = []
        for job in batch:
            if not job.future.set_running_or_notify_cancel():
                continue  # the client went away
            if start >= job.deadline:
                job.future.set_exception(DeadlineExpired())
                continue
            live.append(job)
        if not live:
            return
        try:
            plans = self.planner.plan([j.mosaics for j in live], np.stack([j.ego_states for j in live]),
                                      [j.seed for j in live])
        except Exception as exc:  # noqa: BLE001 - every waiting request must get an answer
            log.exception("batch of %d plans failed", len(live))
            for job in live:
                job.future.set_exception(exc)
            return
        m = self.metrics
        if m is not None:
            m.batch_size.observe(len(live))
            for stage in ("vis_enc", "core_gen", "other"):
                m.stage_duration.labels(stage).observe(plans[0].timing_ms[stage] / 1e3)
        for job, plan in zip(live, plans):
            queue_ms = (start - job.enqueued) * 1e3
            if m is not None:
                m.queue_duration.observe(queue_ms / 1e3)
            job.future.set_result((plan, queue_ms))

