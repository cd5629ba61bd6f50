"""The access log: one line per API request (logger `planner_service.access`, level INFO), written off the event loop.

A line is logfmt, in the metrics' vocabulary (`reason` as `planner_request_failures_total` counts it, `stage` as
`planner_deadline_exceeded_total` does):

    request_id=demo-1 client=127.0.0.1:50412 method=POST path=/v1/plan status=503 ms=451.3 reason=deadline stage=vis_enc

`trace_id` (after `request_id`) is the W3C `traceparent` header's trace id where the request carries a valid one,
so a vehicle's trace finds its answer here. `path` is the raw path as sent (percent-encoded, no query). A value
with a space, quote, `=`, backslash or a byte outside printable ASCII is written as a JSON string, so one request
is always one line that parses. Health probes are not logged (nor counted); neither is a connection whose request
head never completed (408: no request exists yet; `planner_request_failures_total{reason="request_timeout"}`
counts it).

Why a queue: a handler writes to a stream, and a stream can block (a pipe to a log collector that stalls). The
event loop only formats the line and puts it on a bounded queue; one thread hands it to `logging`. When the queue
is full the line is dropped and counted (`planner_access_log_dropped_total`), so a stalled log costs neither a
deadline nor unbounded memory.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading

log = logging.getLogger("planner_service.access")

MAX_QUEUED_LINES = 10_000  # ~2 MB of lines waiting for a stalled stream; beyond it lines are dropped
_NEEDS_QUOTES = re.compile(r'[^\x21-\x7e]|["=\\]')  # outside printable ASCII, a space, or a logfmt delimiter


def logfmt_value(value) -> str:
    text = value if isinstance(value, str) else format(value, ".1f") if isinstance(value, float) else str(value)
    return text if text and not _NEEDS_QUOTES.search(text) else json.dumps(text)


class AccessLog:
    """`record(**fields)` from the event loop (None values left out); a daemon thread writes the lines."""

    def __init__(self, enabled: bool = True, max_lines: int = MAX_QUEUED_LINES, dropped=None):
        self.enabled = enabled
        self.dropped = dropped  # a prometheus Counter, or None
        self._queue: queue.Queue[str | None] = queue.Queue(max_lines)
        self._thread = threading.Thread(target=self._write, name="planner-access-log", daemon=True)
        if enabled:
            self._thread.start()

    @property
    def on(self) -> bool:
        """Whether a line would be written (callers skip building its fields otherwise)."""
        return self.enabled and log.isEnabledFor(logging.INFO)

    def record(self, **fields) -> None:
        if not self.on:
            return
        line = " ".join(f"{k}={logfmt_value(v)}" for k, v in fields.items() if v is not None)
        try:
            self._queue.put_nowait(line)
        except queue.Full:
            if self.dropped is not None:
                self.dropped.inc()

    def flush(self) -> None:
        """Until every line queued so far is written."""
        if self._thread.is_alive():
            self._queue.join()

    def close(self, timeout: float = 1.0) -> None:
        """Write what is queued (for at most `timeout` s: the stream may be the one that stalls), then stop."""
        if not self._thread.is_alive():
            return
        try:
            self._queue.put(None, timeout=timeout)
        except queue.Full:
            return  # the writer is stuck: a daemon thread, it ends with the process
        self._thread.join(timeout)

    def _write(self) -> None:
        while True:
            line = self._queue.get()
            try:
                if line is None:
                    return
                log.info("%s", line)
            finally:
                self._queue.task_done()
