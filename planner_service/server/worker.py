"""The inference worker: one thread per device, fed by a bounded earliest-deadline-first queue, running plans in
micro-batches and dropping work nobody waits for at every stage boundary.

The event loop only enqueues a `Job` and awaits its future; torch runs on this thread alone, so requests are
serialized on the device. The queue is a heap ordered by (deadline, arrival) under a condition variable: the
worker takes the job with the earliest deadline, then up to `max_batch_size - 1` more that are queued within
`max_queue_delay_ms` (0: only what is already waiting), and runs them as one batch.

A job is wanted while it is not cancelled and its deadline has not passed. A job that is not wanted when its
batch starts is dropped, never computed stale (it fails with `DeadlineExpired(stage="queue")` or `ClientGone`).
(Whether it can still finish in time is admission's call, made earlier.) While a batch computes,
`Planner.plan` asks before the VAE encode, the prefix pass and every Euler step whether any job of the batch is
still wanted; when none is, the rest of the batch's work is dropped (`planner_plans_aborted_total{stage}`). A
route whose deadline passes answers 503 at once and cancels its job (`cancel`): a queued job leaves the heap,
a computing one is dropped at the next boundary. `job.stage` says where a job is: queue, vis_enc, prefix, step.

With admission on, the idle worker also times a plan of random inputs when admission asks
(`Admission.wants_measurement`: it refused on figures older than `remeasure_after_s`); the first job to arrive
stops that run at its next stage boundary.

`stop()` drains: it refuses new jobs, finishes every queued one, then joins the thread.
Clocks: `time.monotonic()` seconds for deadlines and queue time.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from planner_service.planner import PlanAborted
from planner_service.server.errors import ClientGone, DeadlineExpired, NotReady, QueueFull

IDLE_CHECK_S = 0.25  # how often an idle worker with admission asks whether to time a plan of its own

log = logging.getLogger(__name__)


@dataclass(eq=False)
class Job:
    mosaics: np.ndarray | Sequence[np.ndarray]  # (history, view_h, mosaic_w, 3) uint8, or history such frames
    ego_states: np.ndarray  # (history, 8) float32, raw units
    seed: int
    deadline: float  # time.monotonic() after which the job is not worth computing
    future: Future = field(default_factory=Future)  # -> (Plan, queue_ms)
    enqueued: float = field(default_factory=time.monotonic)
    ticket: object | None = None  # admission.Ticket: told when the job starts and stops computing
    cancelled: bool = False
    stage: str = "queue"  # queue -> vis_enc -> prefix -> step
    request_id: str = ""  # for the log of a failed batch (the access log line carries it too)
    explain: bool | str = False  # the request's `explain` (Planner.plan)
    imagine: bool = False  # POST /v1/imagine: the imagined future too (Planner.plan)

    def wanted(self, now: float) -> bool:
        return not self.cancelled and now < self.deadline


class InferenceWorker:
    def __init__(self, planner, *, max_queue_size: int, max_batch_size: int = 1, max_queue_delay_ms: float = 0.0,
                 metrics=None, retry_after_s: int = 1, name: str = "cpu", times=None, admission=None,
                 measure_intake=None):
        self.planner = planner
        self.max_queue_size = max_queue_size
        self.max_batch_size = max_batch_size
        self.max_queue_delay_s = max_queue_delay_ms / 1e3
        self.metrics = metrics
        self.retry_after_s = retry_after_s
        self.times = times  # admission.ServiceTimes: records ("model", batch size) seconds
        self.admission = admission  # admission.Admission: asks the idle worker to time a plan of its own
        self.measure_intake = measure_intake  # with it, the intake too (the runtime's decode of a sample request)
        self._own_inputs = None  # (mosaics, ego states) of that timing run, built on its first use
        self._heap: list[tuple[float, int, Job]] = []  # (deadline, arrival, job)
        self._seq = itertools.count()
        self._cond = threading.Condition()  # guards the heap, _accepting and _stopping
        self._accepting = False
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"planner-worker-{name}", daemon=True)

    # -- event-loop side ---------------------------------------------------------------------------
    def start(self) -> None:
        self._accepting = True
        self._thread.start()

    def submit(self, job: Job) -> Future:
        with self._cond:
            if not self._accepting:
                raise NotReady("the service is shutting down", headers=self._retry_after())
            if len(self._heap) >= self.max_queue_size:
                raise QueueFull(f"the inference queue is full ({len(self._heap)} waiting)",
                                headers=self._retry_after())
            heapq.heappush(self._heap, (job.deadline, next(self._seq), job))
            self._cond.notify()
            self._observe_queue()
        return job.future

    def cancel(self, job: Job) -> None:
        """Nobody waits for `job` any more: a queued job leaves the queue, a computing one stops at the next
        stage boundary (unless another job of its batch is still wanted)."""
        job.cancelled = True
        with self._cond:
            for i, (_, _, queued) in enumerate(self._heap):
                if queued is job:
                    self._heap[i] = self._heap[-1]
                    self._heap.pop()
                    heapq.heapify(self._heap)
                    break
            self._observe_queue()
        job.future.cancel()

    def stop(self, timeout: float | None = None) -> bool:
        """Refuse new jobs, finish the queued ones, join the thread; False if it did not finish in time."""
        with self._cond:
            if not self._accepting and not self._thread.is_alive():
                return True
            self._accepting = False
            self._stopping = True
            self._cond.notify_all()
        if not self._thread.is_alive():
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def queued(self) -> int:
        return len(self._heap)

    def _retry_after(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}

    def _observe_queue(self) -> None:
        if self.metrics is not None:
            self.metrics.queue_size.set(len(self._heap))

    # -- worker thread -----------------------------------------------------------------------------
    def _next_batch(self) -> list[Job] | None:
        with self._cond:
            while not self._heap and not self._stopping:
                if self.admission is not None and self.admission.wants_measurement(time.monotonic()):
                    return []
                self._cond.wait(None if self.admission is None else IDLE_CHECK_S)
            if not self._heap:
                return None  # stopping and drained
            batch = [heapq.heappop(self._heap)[2]]
            fill_until = time.monotonic() + self.max_queue_delay_s
            while len(batch) < self.max_batch_size:
                if self._heap:
                    batch.append(heapq.heappop(self._heap)[2])
                    continue
                wait = fill_until - time.monotonic()
                if wait <= 0 or self._stopping:
                    break
                self._cond.wait(wait)
            self._observe_queue()
            return batch

    @staticmethod
    def _done(live: list[Job]) -> None:
        for job in live:  # admission stops counting it as computing
            if job.ticket is not None:
                job.ticket.finished = True

    def _run(self) -> None:
        while (batch := self._next_batch()) is not None:
            if batch:
                self._run_batch(batch)
            else:
                self._measure()

    def _measure(self) -> None:
        """Time one plan of random inputs for admission, which measures only what it admitted otherwise; the
        first job to arrive stops it at the next stage boundary (then nothing is recorded)."""
        if self._own_inputs is None:
            x = self.planner.cfg.dummy_inputs(batch=1, seed=0)
            self._own_inputs = (x["mosaics"].numpy(), x["ego_states"].numpy())
        ticket = self.admission.measuring(time.monotonic())
        start = time.monotonic()
        try:
            self.planner.plan(*self._own_inputs, [0], abort=lambda stage: bool(self._heap) or self._stopping)
        except PlanAborted:
            return
        except Exception:  # noqa: BLE001 - the worker must outlive its own timing run
            log.exception("the worker's timing run failed")
            return
        finally:
            ticket.finished = True
            self.admission.release(ticket)
        self.admission.times.record(("model", 1), time.monotonic() - start)
        if self.measure_intake is not None and not self._heap:
            try:
                self.measure_intake()
            except Exception:  # noqa: BLE001 - the worker must outlive its own timing run
                log.exception("the worker's intake timing failed")
        if self.metrics is not None:
            self.metrics.own_measurements.inc()

    def _run_batch(self, batch: list[Job]) -> None:
        start = time.monotonic()
        live = []
        for job in batch:
            if not job.future.set_running_or_notify_cancel():
                continue  # cancelled while queued: its route has answered
            if job.cancelled:
                job.future.set_exception(ClientGone())
            elif not job.wanted(start):
                job.future.set_exception(DeadlineExpired(stage="queue"))
            else:
                if job.ticket is not None:
                    job.ticket.started = start
                live.append(job)
        if not live:
            return

        def abort(stage: str) -> bool:
            if not any(j.wanted(time.monotonic()) for j in live):
                return True
            for j in live:
                j.stage = stage
            return False

        m = self.metrics
        asks = {k: [getattr(j, k) for j in live] for k in ("explain", "imagine")}  # passed on only when asked
        try:
            plans = self.planner.plan([j.mosaics for j in live], np.stack([j.ego_states for j in live]),
                                      [j.seed for j in live], abort=abort, **{k: v for k, v in asks.items() if any(v)})
        except PlanAborted as exc:
            self._done(live)
            now = time.monotonic()
            if self.times is not None and any(now >= j.deadline for j in live):  # stopped at a deadline
                self.times.record_at_least(("model", len(live)), now - start, now)
            if m is not None:
                m.plans_aborted.labels(exc.stage).inc()
            for job in live:
                job.future.set_exception(ClientGone() if job.cancelled else DeadlineExpired(stage=exc.stage))
            return
        except Exception as exc:  # noqa: BLE001 - every waiting request must get an answer
            self._done(live)
            log.exception("batch of %d plans failed (request_id=%s)", len(live), ",".join(j.request_id for j in live))
            for job in live:
                job.future.set_exception(exc)
            return
        self._done(live)
        imagined = any(j.imagine for j in live)  # a joint pass and a decode: not a plan's service time
        if self.times is not None and not imagined:
            self.times.record(("model", len(live)), time.monotonic() - start)
        if m is not None and not imagined:
            m.batch_size.observe(len(live))
            for stage in ("vis_enc", "core_gen", "other"):
                m.stage_duration.labels(stage).observe(plans[0].timing_ms[stage] / 1e3)
        for job, plan in zip(live, plans):
            queue_ms = (start - job.enqueued) * 1e3
            if m is not None:
                m.queue_duration.observe(queue_ms / 1e3)
            job.future.set_result((plan, queue_ms))
