# Prometheus alerting rules for the planning service: load with `rule_files:` (`promtool check rules` reads it);
# with the Prometheus operator, put `groups:` under a PrometheusRule's `spec:`. Thresholds suit a 2 Hz fleet on the
# 450 ms default deadline. Every expression is parsed and its series and label values checked against what the
# service exports (tests/test_alerts.py). Behind Ray Serve one scrape carries every replica's series, labelled
# `replica`: the per-instance rules then hold per replica. A planner that is down exports nothing, so its absence
# is Prometheus' own `up == 0` for the scrape job.
groups:
  - name: planner_service
    rules:
      - alert: PlannerNotReady
        expr: planner_ready == 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "A planner has not been ready for 5 minutes"
          description: >-
            /v2/health/ready answers 503: still loading or warming up, draining, or start-up failed
            (GET /v1/model's startup report and the log say which).

      - alert: PlannerDeadlinesMissed
        expr: |
          sum(rate(planner_request_failures_total{reason=~"deadline|admission"}[5m]))
            / sum(rate(planner_requests_total{handler=~"/v1/.*plan|/v2/models/.*/infer"}[5m])) > 0.05
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "Over 5% of plan requests got no plan by their deadline"
          description: >-
            Answered 503 `deadline` (passed at some stage: planner_deadline_exceeded_total{stage} says where) or
            `deadline_unmeetable` (refused at admission). The model is slower than the deadline allows, or the
            fleet sends more than the service plans: scale out, or give requests a longer X-Request-Timeout-Ms.

      - alert: PlannerSlowAnswers
        expr: |
          histogram_quantile(0.99,
            sum by (le) (rate(planner_request_duration_seconds_bucket{handler=~"/v1/.*plan|/v2/models/.*/infer"}[5m])))
            > 0.45
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "p99 of plan answers (plans and refusals) above the 450 ms default deadline"
          description: >-
            planner_stage_duration_seconds{stage} and planner_queue_duration_seconds show whether the model or the
            queue holds the time.

      - alert: PlannerOverloaded
        expr: sum(rate(planner_request_failures_total{reason=~"queue_full|busy|session_limit"}[5m])) > 0
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "Plan requests are refused for capacity (queue full, body or decode budget, vehicle sessions)"
          description: "503 with Retry-After for 10 minutes: the fleet needs more replicas or larger limits."

      - alert: PlannerInternalErrors
        expr: sum(increase(planner_request_failures_total{reason="internal"}[5m])) > 0
        labels: {severity: critical}
        annotations:
          summary: "The planner answered 500 internal"
          description: "A fault inside the service; the error log names each request id (as does its access line)."

      - alert: PlannerAccessLogDropping
        expr: sum(increase(planner_access_log_dropped_total[10m])) > 0
        labels: {severity: warning}
        annotations:
          summary: "Access log lines are being dropped"
          description: "The log stream fell behind (a stalled collector or pipe); requests are unaffected."
