"""Admission on a synthetic clock: the estimates (recent quantile, what is left of a running plan, lower bounds
from stopped work), the predicted schedule (intake on the plan's cores or beside them), refusals at arrival and
after parsing, and when the idle worker re-measures. No timing: every time is given."""

import time

import pytest

from planner_service.server.admission import MODEL, Admission, ServiceTimes, Ticket, schedule
from planner_service.server.errors import DeadlineUnmeetable

NOW = 100.0


def times(model=0.2, intake=None, n=10, at=NOW, **kw) -> ServiceTimes:
    t = ServiceTimes(clock=lambda: at, **kw)
    for _ in range(n):
        t.record(MODEL, model, at)
        for endpoint, s in (intake or {}).items():
            t.record(("intake", endpoint), s, at)
    return t


# -- estimates -------------------------------------------------------------------------------------------------

def test_the_estimate_is_a_quantile_of_the_recent_samples_and_old_ones_age_out():
    t = ServiceTimes(quantile=0.9, horizon_s=10, min_samples=3)
    assert t.estimate(MODEL, now=NOW) == 0.0  # nothing measured: admit and measure
    for i in range(10):
        t.record(MODEL, 0.1 * (i + 1), NOW)
    assert t.estimate(MODEL, now=NOW) == pytest.approx(0.9)
    for _ in range(3):
        t.record(MODEL, 0.2, NOW + 20)
    assert t.estimate(MODEL, now=NOW + 20) == pytest.approx(0.2)  # the slow spell is past the horizon
    assert t.estimate(MODEL, now=NOW + 60) == pytest.approx(0.2)  # nothing new: the last ones still count


def test_what_is_left_of_a_running_plan_is_never_0_and_grows_once_it_outlasts_every_sample():
    t = times(model=0.2, n=9)
    t.record(MODEL, 0.3, NOW)
    assert t.remaining(MODEL, 0.05, now=NOW) == pytest.approx(0.15)  # the estimate (q90: 0.2) less what it ran
    assert t.remaining(MODEL, 0.25, now=NOW) == pytest.approx(0.05)  # only the 0.3 s run lasted longer
    assert t.remaining(MODEL, 0.5, now=NOW) == pytest.approx(0.5)  # slower than all: as long again


def test_stopped_work_raises_the_estimate_as_a_lower_bound_and_never_lowers_it():
    t = times(model=0.2)
    t.record_at_least(MODEL, 0.1, NOW)  # stopped early: says nothing
    assert t.estimate(MODEL, 0.0, now=NOW) == pytest.approx(0.2)
    for _ in range(3):
        t.record_at_least(MODEL, 1.5, NOW)
    assert t.estimate(MODEL, now=NOW) == pytest.approx(1.5)


def test_the_bound_widens_the_estimate_by_its_own_recent_errors_and_never_narrows_it():
    """A shared host that slows every stage by a third between two runs: the estimate (a recent quantile) was
    wrong by 4/3 once, so the bound is 4/3 of the estimate until that error leaves the window."""
    t = ServiceTimes(quantile=0.9, error_quantile=0.95, window=10)
    for i in range(10):
        t.record(MODEL, 0.3 - 0.01 * (i % 2), NOW)  # right or pessimistic: errors <= 1
    assert t.bound(MODEL, now=NOW) == pytest.approx(t.estimate(MODEL, now=NOW)) == pytest.approx(0.3)
    t.record(MODEL, 0.4, NOW)  # the slow spell begins: 0.4 / 0.3
    assert t.estimate(MODEL, now=NOW) == pytest.approx(0.3)  # 1 of 10 samples: under the q90
    assert t.bound(MODEL, now=NOW) == pytest.approx(0.4)
    for _ in range(10):
        t.record(MODEL, 0.3, NOW)  # the error leaves the window of 10
    assert t.bound(MODEL, now=NOW) == pytest.approx(0.3)
    plain = times(model=0.3, n=9)  # the default: no widening
    plain.record(MODEL, 0.4, NOW)
    assert plain.bound(MODEL, now=NOW) == plain.estimate(MODEL, now=NOW) == pytest.approx(0.3)


def test_a_request_that_fits_the_estimate_but_not_its_bound_is_refused():
    t = times(model=0.3, n=9, error_quantile=0.9)
    t.record(MODEL, 0.4, NOW)  # one error of 4/3 in 9 ratios: the q90 of the errors
    assert t.estimate(MODEL, now=NOW) == pytest.approx(0.3) and t.bound(MODEL, now=NOW) == pytest.approx(0.4)
    adm = Admission(t)
    with pytest.raises(DeadlineUnmeetable):
        adm.admit("stream", NOW + 0.35, NOW)  # 0.3 s would make it; 0.4 s would not
    assert adm.admit("stream", NOW + 0.45, NOW).deadline == NOW + 0.45


# -- the schedule and refusals at arrival ----------------------------------------------------------------------

def test_the_schedule_runs_the_computing_plan_then_ready_requests_earliest_deadline_first():
    t = times(model=0.2, intake={"plan": 0.1})
    running = Ticket("stream", NOW + 0.3, 0, NOW - 0.15, ready=NOW - 0.14, started=NOW - 0.1)
    decoding = Ticket("plan", NOW + 0.4, 1, NOW)  # ready at NOW + 0.1
    queued = Ticket("stream", NOW + 0.5, 2, NOW - 0.05, ready=NOW)
    done = Ticket("plan", NOW + 0.1, 3, NOW - 0.4, ready=NOW - 0.3, started=NOW - 0.3, finished=True)
    s = schedule([running, decoding, queued, done], NOW, t)
    assert s[0][1] == pytest.approx(NOW + 0.1)
    assert s[1] == pytest.approx((NOW + 0.1, NOW + 0.3))  # earlier deadline, ready when the worker is free
    assert s[2] == pytest.approx((NOW + 0.3, NOW + 0.5))
    assert 3 not in s  # finished: not work ahead


def test_a_request_is_refused_at_arrival_when_the_work_ahead_and_its_own_intake_and_plan_cannot_finish():
    a = Admission(times(model=0.2, intake={"plan": 0.05, "stream": 0.02}), retry_after_s=1)
    first = a.admit("plan", NOW + 0.435, NOW)  # 0.05 intake + 0.2 plan
    second = a.admit("stream", NOW + 0.435, NOW)  # ready first: 0.02..0.22, the plan then 0.22..0.42, in time
    with pytest.raises(DeadlineUnmeetable) as e:
        a.admit("plan", NOW + 0.435, NOW)  # a third 0.2 s plan cannot fit
    assert e.value.status == 503 and e.value.stage == "admission" and e.value.headers["Retry-After"] == "1"
    assert a.admitted == 2
    a.release(first)
    a.release(second)
    with pytest.raises(DeadlineUnmeetable):
        a.admit("plan", NOW + 0.2, NOW)  # shorter than intake + one plan, even alone


def test_an_arrival_that_would_make_an_admitted_request_late_is_refused():
    a = Admission(times(model=0.2, intake={"plan": 0.15, "stream": 0.01}))
    a.admit("plan", NOW + 0.36, NOW)  # ready at 0.15, done at 0.35
    # A stream with a later deadline would be ready first and take the worker 0.01..0.21: the plan would then
    # finish at 0.41, past its deadline, although the stream itself would be in time.
    with pytest.raises(DeadlineUnmeetable, match="make an admitted request late"):
        a.admit("stream", NOW + 0.5, NOW)


def test_a_plan_computing_past_its_estimate_still_counts_as_work_ahead():
    a = Admission(times(model=0.2, intake={"stream": 0.02}))
    running = a.admit("stream", NOW + 0.435, NOW - 0.4)
    running.ready, running.started = NOW - 0.39, NOW - 0.38  # has run 0.38 s of an estimated 0.2
    with pytest.raises(DeadlineUnmeetable):
        a.admit("stream", NOW + 0.435, NOW)  # as long again ahead (0.38) + 0.2 > 0.435
    running.finished = True  # the worker is done with it (its route has not released it yet)
    assert a.admit("stream", NOW + 0.435, NOW)


def test_a_plan_finishing_while_an_arrival_is_decided_is_not_an_error(monkeypatch):
    """The worker marks a ticket finished without the admission lock: the two predictions of one decision (without
    and with the arrival) must still see the same tickets (it once answered 500: KeyError in the second)."""
    a = Admission(times(model=0.2, intake={"stream": 0.02}))
    running = a.admit("stream", NOW + 0.435, NOW - 0.1)
    running.ready, running.started = NOW - 0.09, NOW - 0.08
    first_schedule = Admission._schedule

    def worker_finishes_meanwhile(self, tickets, now):
        out = first_schedule(self, tickets, now)
        running.finished = True  # between the prediction without the arrival and the one with it
        return out

    monkeypatch.setattr(Admission, "_schedule", worker_finishes_meanwhile)
    assert a.admit("stream", NOW + 0.435, NOW)


def test_without_samples_or_switched_off_admission_admits():
    assert Admission(ServiceTimes()).admit("plan", NOW + 0.01, NOW)
    assert Admission(times(model=5.0), enabled=False).admit("plan", NOW + 0.01, NOW)


# -- after parsing ---------------------------------------------------------------------------------------------

def test_the_check_after_parsing_uses_the_final_deadline_and_counts_under_decode():
    a = Admission(times(model=0.2, intake={"plan": 0.05}))
    ticket = a.admit("plan", NOW + 0.435, NOW)
    a.recheck(ticket, NOW + 0.435, NOW + 0.2)  # decoded at 0.2: done at 0.4
    assert ticket.ready == NOW + 0.2
    with pytest.raises(DeadlineUnmeetable) as e:
        a.recheck(ticket, NOW + 0.3, NOW + 0.2)  # the body asked for less
    assert e.value.stage == "decode"


# -- the worker's own measurements ------------------------------------------------------------------------------

def test_the_estimate_follows_the_first_new_sample_after_a_spell_without_any():
    t = times(model=0.6)  # a slow spell: every plan 0.6 s
    assert t.estimate(MODEL, now=NOW + 30) == pytest.approx(0.6)  # nothing new: the old figures stand
    t.record(MODEL, 0.2, NOW + 30)
    assert t.estimate(MODEL, now=NOW + 30) == pytest.approx(0.2)  # one new sample outweighs them


def test_a_refusal_on_old_figures_asks_the_idle_worker_to_measure_once():
    a = Admission(times(model=0.6, intake={"plan": 0.05}), remeasure_after_s=2.0)
    assert not a.wants_measurement(NOW + 5)  # nothing refused: nothing to re-measure
    with pytest.raises(DeadlineUnmeetable):
        a.admit("plan", NOW + 1 + 0.435, NOW + 1)
    assert not a.wants_measurement(NOW + 1.5)  # the figures are 1.5 s old: fresh enough
    assert a.wants_measurement(NOW + 2)
    run = a.measuring(NOW + 2)
    with pytest.raises(DeadlineUnmeetable):  # the measuring run computes: an arrival waits behind it
        a.admit("plan", NOW + 2.1 + 0.9, NOW + 2.1)
    run.finished = True
    a.release(run)
    a.times.record(MODEL, 0.2, NOW + 2.4)
    assert not a.wants_measurement(NOW + 11)  # measured since the last refusal
    assert a.admit("plan", NOW + 11 + 0.435, NOW + 11)  # the slow spell past the horizon: 0.05 + 0.2


def test_no_request_is_admitted_against_the_estimates():
    a = Admission(times(model=0.6, intake={"plan": 0.05}))
    for now in (NOW, NOW + 5, NOW + 60):  # however long nothing was admitted
        with pytest.raises(DeadlineUnmeetable):
            a.admit("plan", now + 0.435, now)
    assert a.admitted == 0


def test_switched_off_admission_never_asks_for_a_measurement():
    a = Admission(times(model=0.6), enabled=False)
    a.admit("plan", NOW + 0.1, NOW)
    assert not a.wants_measurement(NOW + 60)


# -- intake and plans on the same cores (the planner computes on the CPU) ----------------------------------------

def test_on_shared_cores_the_intake_still_to_do_delays_the_computing_plan_and_every_later_one():
    t = times(model=0.2, intake={"plan": 0.1})
    running = Ticket("stream", NOW + 0.3, 0, NOW - 0.15, ready=NOW - 0.14, started=NOW - 0.1)
    decoding = Ticket("plan", NOW + 0.6, 1, NOW - 0.04)  # 0.06 s of intake left
    overlapped = schedule([running, decoding], NOW, t)
    assert overlapped[0][1] == pytest.approx(NOW + 0.1)  # own cores: intake runs beside the plan
    assert overlapped[1] == pytest.approx((NOW + 0.1, NOW + 0.3))
    shared = schedule([running, decoding], NOW, t, shared_cores=True)
    assert shared[0][1] == pytest.approx(NOW + 0.16)  # the decode takes its cores first
    assert shared[1] == pytest.approx((NOW + 0.16, NOW + 0.36))


def test_on_shared_cores_an_arrival_whose_decode_would_make_the_computing_plan_late_is_refused():
    a = Admission(times(model=0.2, intake={"plan": 0.1, "stream": 0.02}), shared_cores=True)
    running = a.admit("stream", NOW + 0.2, NOW - 0.1)
    running.ready, running.started = NOW - 0.08, NOW - 0.08  # done at NOW + 0.12 alone, 0.08 s before its deadline
    with pytest.raises(DeadlineUnmeetable, match="make an admitted request late"):
        a.admit("plan", NOW + 10, NOW)  # in time itself, but its 0.1 s decode would end the running plan at 0.22
    running.deadline = NOW + 0.3
    assert a.admit("plan", NOW + 10, NOW)  # with room for the decode: admitted


# -- at start-up ---------------------------------------------------------------------------------------------------

def test_a_started_server_has_timed_each_endpoints_decode_before_any_request(serve):
    """The first request of each endpoint is not admitted blind: start-up decoded a full-HD request of each."""
    rt = serve().rt
    est = rt.times.snapshot()
    assert est["intake/plan"] > est["intake/stream"] > 0  # 24 images against 6
    assert rt.startup["intake_ms"] == {k: round(v * 1e3, 1) for k, v in est.items() if k.startswith("intake")}


def test_after_a_refusing_spell_on_a_stale_intake_figure_the_idle_worker_times_the_intake_again(serve):
    """Only admitted requests measure their intake: a pessimistic figure that refuses everything would stand for
    ever, so the worker's own timing run re-times the decode of each endpoint too."""
    rt = serve().rt
    old = time.monotonic() - 60
    rt.times.clear()  # the only figures: a slow spell's, a minute old
    rt.times.record(("intake", "stream"), 30.0, now=old)
    rt.times.record(MODEL, 30.0, now=old)
    with pytest.raises(DeadlineUnmeetable):
        rt.admission.admit("stream", time.monotonic() + 0.5, time.monotonic())
    deadline = time.monotonic() + 30
    while rt.times.estimate(("intake", "stream")) >= 30.0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert rt.times.estimate(("intake", "stream")) < 30.0 and rt.times.estimate(MODEL) < 30.0

