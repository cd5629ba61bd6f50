"""The inference worker: micro-batching, earliest-deadline-first order, deadlines and cancellation checked at
every stage boundary (work nobody waits for is dropped), queue bound, drain, the service times it measures
(admission's own logic: tests/test_admission.py)."""

import threading
import time

import numpy as np
import pytest

from planner_service.config import preset
from planner_service.model.seeded import seeded_model
from planner_service.planner import Planner
from planner_service.server.admission import MODEL, Admission, ServiceTimes, Ticket
from planner_service.server.errors import ClientGone, DeadlineExpired, DeadlineUnmeetable, NotReady, QueueFull
from planner_service.server.metrics import Metrics
from planner_service.server.worker import InferenceWorker, Job


class GatedPlanner:
    """The real planner behind a gate the test opens, recording what it computed."""

    def __init__(self, planner):
        self.planner, self.gate, self.waiting = planner, threading.Event(), threading.Event()
        self.cfg = planner.cfg
        self.gate.set()
        self.batches: list[list[int]] = []

    def plan(self, mosaics, ego_states, seeds, abort=None):
        self.waiting.set()
        assert self.gate.wait(20)
        self.waiting.clear()
        self.batches.append(list(seeds))
        return self.planner.plan(mosaics, ego_states, seeds, abort=abort)


@pytest.fixture(scope="module")
def planner():
    cfg = preset("tiny")
    return Planner(seeded_model(cfg, 0, branches=("action",)), cfg)


@pytest.fixture(scope="module")
def inputs(planner):
    x = planner.cfg.dummy_inputs(batch=1, seed=1)
    return x["mosaics"][0].numpy(), x["ego_states"][0].numpy()


def job(inputs, seed, deadline_s=30.0):
    return Job(mosaics=inputs[0], ego_states=inputs[1], seed=seed, deadline=time.monotonic() + deadline_s)


def worker(planner, **kw):
    args = {"max_queue_size": 8, "max_batch_size": 1, "max_queue_delay_ms": 0.0, "metrics": Metrics(), **kw}
    w = InferenceWorker(planner, **args)
    w.start()
    return w


def test_jobs_arriving_within_the_queue_delay_run_as_one_batch_equal_to_single_runs(planner, inputs):
    gated = GatedPlanner(planner)
    w = worker(gated, max_batch_size=3, max_queue_delay_ms=2000)
    futures = [w.submit(job(inputs, s)) for s in (5, 6, 7)]
    plans = [f.result(20)[0] for f in futures]
    assert gated.batches == [[5, 6, 7]]
    for s, p in zip((5, 6, 7), plans):
        single = planner.plan(inputs[0][None], inputs[1][None], [s])[0]
        np.testing.assert_allclose(p.poses, single.poses, atol=1e-4)
        assert p.seed == s
    assert w.stop(10)


def test_a_job_whose_deadline_passed_before_compute_is_dropped_never_computed(planner, inputs):
    gated = GatedPlanner(planner)
    gated.gate.clear()
    w = worker(gated)
    busy = w.submit(job(inputs, 1))
    assert gated.waiting.wait(10)
    late = w.submit(job(inputs, 2, deadline_s=0.05))
    time.sleep(0.1)
    gated.gate.set()
    assert busy.result(20)[0].seed == 1
    with pytest.raises(DeadlineExpired, match="Request timeout expired"):
        late.result(20)
    assert gated.batches == [[1]]
    assert w.stop(10)


def test_a_cancelled_job_is_skipped(planner, inputs):
    gated = GatedPlanner(planner)
    gated.gate.clear()
    w = worker(gated)
    busy = w.submit(job(inputs, 1))
    assert gated.waiting.wait(10)
    gone = w.submit(job(inputs, 2))
    assert gone.cancel()
    gated.gate.set()
    busy.result(20)
    assert w.stop(10) and gated.batches == [[1]]


def test_full_queue_refuses_with_retry_after_and_stop_drains_every_queued_job(planner, inputs):
    gated = GatedPlanner(planner)
    gated.gate.clear()
    w = worker(gated, max_queue_size=2, retry_after_s=3)
    first = w.submit(job(inputs, 1))
    assert gated.waiting.wait(10)
    queued = [w.submit(job(inputs, 2)), w.submit(job(inputs, 3))]
    with pytest.raises(QueueFull) as e:
        w.submit(job(inputs, 4))
    assert e.value.headers == {"Retry-After": "3"} and e.value.status == 503
    assert not w.stop(0)  # draining: the gated job and the queue are not done in no time
    with pytest.raises(NotReady):
        w.submit(job(inputs, 5))  # draining: no new work
    gated.gate.set()
    assert w.stop(20)
    assert [f.result(0)[0].seed for f in [first, *queued]] == [1, 2, 3]
    assert gated.batches == [[1], [2], [3]]


def test_queue_time_and_batch_metrics_are_recorded(planner, inputs):
    w = worker(planner)
    plan, queue_ms = w.submit(job(inputs, 9)).result(20)
    assert queue_ms >= 0 and plan.timing_ms["total"] > 0
    text = w.metrics.render().decode()
    assert "planner_batch_size_count 1.0" in text
    assert 'planner_stage_duration_seconds_count{stage="core_gen"} 1.0' in text
    assert w.stop(10)


class StagePlanner:
    """The real planner; `hook(stage)` runs when the planner reaches each stage boundary (before the worker's check)."""

    def __init__(self, planner, hook):
        self.planner, self.hook, self.stages, self.finished = planner, hook, [], 0

    def plan(self, mosaics, ego_states, seeds, abort=None):
        def check(stage):
            self.stages.append(stage)
            self.hook(stage)
            return abort(stage)

        plans = self.planner.plan(mosaics, ego_states, seeds, abort=check)
        self.finished += 1
        return plans


def test_queue_is_earliest_deadline_first_not_arrival_order(planner, inputs):
    gated = GatedPlanner(planner)
    gated.gate.clear()
    w = worker(gated)
    busy = w.submit(job(inputs, 1))
    assert gated.waiting.wait(10)
    late, soon = w.submit(job(inputs, 2, deadline_s=20)), w.submit(job(inputs, 3, deadline_s=10))
    gated.gate.set()
    for f in (busy, late, soon):
        f.result(20)
    assert gated.batches == [[1], [3], [2]]
    assert w.stop(10)


def test_a_job_cancelled_while_computing_stops_at_the_next_stage_boundary(planner, inputs):
    box = {}
    staged = StagePlanner(planner, lambda stage: stage == "prefix" and box["worker"].cancel(box["job"]))
    w = box["worker"] = worker(staged)
    box["job"] = j = job(inputs, 4)
    w.submit(j)
    with pytest.raises(ClientGone):
        j.future.result(20)
    assert staged.stages == ["vis_enc", "prefix"] and staged.finished == 0  # no Euler step ran
    assert 'planner_plans_aborted_total{stage="prefix"} 1.0' in w.metrics.render().decode()
    assert w.stop(10)


def test_a_job_whose_deadline_passes_while_computing_is_dropped_at_the_next_step(planner, inputs):
    j = job(inputs, 5, deadline_s=30)
    staged = StagePlanner(planner, lambda stage: stage == "step" and setattr(j, "deadline", time.monotonic()))
    w = worker(staged)
    w.submit(j)
    with pytest.raises(DeadlineExpired) as e:
        j.future.result(20)
    assert e.value.stage == "step" and staged.stages == ["vis_enc", "prefix", "step"] and staged.finished == 0
    assert w.stop(10)


def test_a_batch_keeps_computing_while_one_of_its_jobs_is_still_wanted(planner, inputs):
    box = {}
    staged = StagePlanner(planner, lambda stage: stage == "prefix" and box["worker"].cancel(box["gone"]))
    w = box["worker"] = worker(staged, max_batch_size=2, max_queue_delay_ms=2000)
    box["gone"], kept = job(inputs, 6), job(inputs, 7)
    w.submit(box["gone"])
    w.submit(kept)
    assert kept.future.result(20)[0].seed == 7 and staged.finished == 1
    assert w.stop(10)


def test_measured_plan_times_feed_the_service_time_estimate(planner, inputs):
    times = ServiceTimes()
    w = worker(planner, times=times)
    j = job(inputs, 8)
    j.ticket = Ticket("plan", j.deadline, 0, time.monotonic())
    w.submit(j).result(20)
    assert times.estimate(("model", 1)) > 0
    assert j.ticket.started is not None and j.ticket.finished  # admission no longer counts it as work ahead
    assert w.stop(10)


def test_a_plan_stopped_at_its_deadline_is_measured_as_a_lower_bound(planner, inputs):
    times = ServiceTimes()
    j = job(inputs, 5, deadline_s=30)
    j.ticket = Ticket("plan", j.deadline, 0, time.monotonic())
    staged = StagePlanner(planner, lambda stage: stage == "step" and setattr(j, "deadline", time.monotonic()))
    w = worker(staged, times=times)
    w.submit(j)
    with pytest.raises(DeadlineExpired):
        j.future.result(20)
    assert times.estimate(("model", 1)) > 0 and j.ticket.finished  # nothing finished, yet the time is measured
    assert w.stop(10)


def refusing_admission() -> Admission:
    """Admission whose figures (plans of 60 s) refused a request 5 s ago."""
    times = ServiceTimes()
    times.record(MODEL, 60.0, time.monotonic() - 5)
    admission = Admission(times, remeasure_after_s=2.0)
    with pytest.raises(DeadlineUnmeetable):
        admission.admit("plan", time.monotonic() + 1, time.monotonic())
    return admission


def test_the_idle_worker_times_a_plan_of_its_own_when_admission_refused_on_old_figures(planner):
    admission, metrics, intake_runs = refusing_admission(), Metrics(), []
    w = worker(planner, admission=admission, times=admission.times, metrics=metrics,
               measure_intake=lambda: intake_runs.append(admission.times.last_at(MODEL)))
    deadline = time.monotonic() + 20
    while admission.times.estimate(MODEL) > 30 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert admission.times.estimate(MODEL) < 30  # a real plan's time, not the old 60 s
    assert metrics.own_measurements._value.get() == 1  # once: nothing refused since
    assert intake_runs == [admission.times.last_at(MODEL)]  # the intake timed too, right after the model
    assert admission.admitted == 0  # its run is released
    assert w.stop(10)


def test_a_job_arriving_stops_the_workers_own_timing_run(planner, inputs):
    admission, gated = refusing_admission(), GatedPlanner(planner)
    gated.gate.clear()
    w = worker(gated, admission=admission, times=admission.times)
    assert gated.waiting.wait(20)  # the timing run is about to plan
    j = job(inputs, 3)
    w.submit(j)
    gated.gate.set()
    assert j.future.result(20)[0].seed == 3
    assert gated.batches == [[0], [3]]  # the timing run started first, then stopped for the job
    assert len(admission.times.recent(MODEL)) == 2  # the old 60 s and the job's time: the stopped run recorded nothing
    assert w.stop(10)
