"""The HTTP server's connection limits: uvicorn's settings plus a header timeout uvicorn does not have.

uvicorn bounds the size of a request head (`h11_max_incomplete_event_size`: larger closes with 400), idle
keep-alive connections (`timeout_keep_alive`) and connections plus running requests (`limit_concurrency`:
beyond it a request is answered 503), but not the time a client may take to send its request line and
headers: a slowloris client trickling one header byte at a time would hold its connection forever.
`header_timeout_protocol(seconds)` is uvicorn's h11 protocol with that timer: from the connection's start, and
from the first byte of every later request on it, the head must be complete within `seconds`, else the
connection is answered 408 and closed (and `on_timeout()` called: the metrics count it). The body's time is the
app's (bounded by the request's deadline).
"""

from __future__ import annotations

import json
from typing import Callable

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol


def header_timeout_protocol(seconds: float, on_timeout: Callable[[], None] | None = None) -> type[H11Protocol]:
    class HeaderTimeoutH11Protocol(H11Protocol):
        _header_timer = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.conn.their_state is h11.IDLE:  # the head of a request is still incomplete
                if self._header_timer is None:
                    self._arm()
            else:
                self._disarm()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _arm(self) -> None:
            self._header_timer = self.loop.call_later(seconds, self._header_timeout)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
                return
            if self.conn.our_state is h11.IDLE and self.conn.their_state is h11.IDLE and not self._partial():
                self.transport.close()  # idle between requests: uvicorn's keep-alive timer's case, just close
                return
            body = json.dumps({"error": {"code": "request_timeout", "message":
                                         f"request headers not received within {seconds:g} s"}}).encode()
            self.transport.write(b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\n"
                                 b"connection: close\r\ncontent-length: " + str(len(body)).encode() + b"\r\n\r\n"
                                 + body)
            self.transport.close()
            if on_timeout is not None:
                on_timeout()

        def _partial(self) -> bool:
            return bool(self.conn.trailing_data[0])

    return HeaderTimeoutH11Protocol


def uvicorn_config(app, settings, **overrides) -> uvicorn.Config:
    """The uvicorn config of `settings`' limits (serve() and the tests start servers through it)."""
    kw = dict(host=settings.host, port=settings.port, log_level=settings.log_level, access_log=False,
              timeout_graceful_shutdown=settings.drain_timeout_s, timeout_keep_alive=settings.keep_alive_timeout_s,
              limit_concurrency=settings.max_connections, h11_max_incomplete_event_size=settings.max_header_bytes,
              http=header_timeout_protocol(settings.header_timeout_s, _timeout_counter(app)))
    return uvicorn.Config(app, **{**kw, **overrides})


def _timeout_counter(app) -> Callable[[], None] | None:
    runtime = getattr(getattr(app, "state", None), "runtime", None)
    if runtime is None:
        return None
    return lambda: runtime.metrics.failures.labels("request_timeout").inc()
