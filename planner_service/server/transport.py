"""The HTTP server's connection limits: uvicorn's settings plus what its h11 protocol does not bound.

uvicorn bounds the size of a request head (`h11_max_incomplete_event_size`: larger closes with 400), idle
keep-alive connections (`timeout_keep_alive`) and connections plus running requests (`limit_concurrency`:
beyond it a request is answered 503). `http_protocol(...)` is uvicorn's h11 protocol with three more bounds:

- Header time. From the connection's start, and from the first byte of every later request on it, the head
  must be complete within `header_timeout_s`, else the connection is answered 408 and closed (and
  `on_timeout()` called: the metrics count it). A slowloris client trickling one header byte at a time cannot
  hold its connection. An idle connection between requests is uvicorn's keep-alive timer's, never this one's.
- Answered before the body. A request answered before its body has arrived (a refusal from its headers: 401,
  404, admission's 503) keeps its connection: uvicorn discards the rest of the body as it arrives, without
  buffering it, for at most `linger_s` in all, `linger_idle_s` without a byte and `linger_bytes`; a body that
  takes longer, stalls or is larger has its connection closed.
- Closing while the client still sends. Closing a socket whose peer is still sending makes the kernel answer
  with a reset, and a reset can destroy the answer before the client has read it (the client then sees
  ECONNRESET or EPIPE instead of its 413 or 503). So when a connection is closed while a request's body or head
  is still arriving (413 for a declared length over the limit, an upload past its deadline, a malformed head;
  not a 408, whose client had its time), the server sends its answer and a FIN, then reads and discards what
  still arrives until the client closes its side or the same bounds are reached (a lingering close, as nginx
  and Apache do). Nothing discarded is buffered or parsed. The body's own time is the app's (bounded by the
  request's deadline).
- Half-close. A client that closes its sending side (its FIN) once a request has fully arrived still gets the
  answer, then the connection closes; a FIN earlier (idle, a head or body cut short) closes it at once. At the
  TCP level a plain close() is the same FIN, so only a reset, or a write that fails, tells the app that the
  client is gone (its work is then cancelled); after a FIN nothing is read, and a reset shows at the write.

A request that is not valid HTTP/1.1 gets the service's JSON 400 (uvicorn's own is text/plain), counted as
`malformed_request` (`on_malformed()`).
"""

from __future__ import annotations

import json
from typing import Callable

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from planner_service.server.errors import error_body


class _ClosingTransport:
    """The connection's transport as uvicorn's request cycle sees it: its `close()` asks the protocol, which
    lingers while the client is still sending; everything else is the transport's own."""

    def __init__(self, transport, protocol):
        self._transport, self._protocol = transport, protocol

    def close(self) -> None:
        self._protocol.close_connection()

    def is_closing(self) -> bool:
        return self._protocol.lingering or self._transport.is_closing()

    def __getattr__(self, name):
        return getattr(self._transport, name)


def http_protocol(header_timeout_s: float, linger_s: float, linger_idle_s: float, linger_bytes: int,
                  on_timeout: Callable[[], None] | None = None,
                  on_malformed: Callable[[], None] | None = None) -> type[H11Protocol]:
    class ServiceH11Protocol(H11Protocol):
        _header_timer = None
        _linger_timer = None  # the time bound on discarding a body after its answer, or on a lingering close
        _discarding = None  # the request cycle whose body is discarded after its answer
        _discard_left = 0
        _linger_end = _last_data = 0.0
        _head = b""  # the first bytes of the request being received (its request line, for a 400's body)
        _half_closed = False  # the client sent its FIN after a complete request: closed once that is answered
        lingering = False

        def connection_made(self, transport) -> None:
            self._raw = transport
            super().connection_made(_ClosingTransport(transport, self))
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self.lingering:  # closing: what still arrives is dropped unparsed
                self._last_data = self.loop.time()
                self._discard_left -= len(data)
                if self._discard_left < 0:
                    self._close_now()
                return
            if self.conn.their_state is h11.IDLE and not self._partial():
                self._head = data[:256]
            discarding = self._discarding
            super().data_received(data)
            if discarding is not None:
                self._last_data = self.loop.time()
                self._discard_left -= len(data)
                if self.cycle is not discarding or self.conn.their_state is not h11.SEND_BODY:
                    self._cancel_linger()  # the body ended: the connection carries the next request
                elif self._discard_left < 0:
                    self._close_now()
                    return
            if self.conn.their_state is h11.IDLE:
                if self._partial():  # a request's head has begun and is still incomplete
                    if self._header_timer is None:
                        self._arm()
                elif self.conn.our_state is h11.IDLE and self.timeout_keep_alive_task is None:
                    # Idle between requests (a discarded body just ended; uvicorn cancelled its keep-alive
                    # timer when the data came): the keep-alive timer bounds the wait for the next request.
                    self.timeout_keep_alive_task = self.loop.call_later(self.timeout_keep_alive,
                                                                        self.timeout_keep_alive_handler)
            else:
                self._disarm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if self.transport.is_closing():  # closed, or lingering (its own bounds)
                return
            if self._half_closed and self.cycle.response_complete:  # answered, and no pipelined request started
                self._close_now()
                return
            self._cancel_linger()
            if self.conn.their_state is h11.SEND_BODY:
                # Answered before its body arrived: uvicorn discards the rest as it comes, within bounds.
                self._discarding = self.cycle
                self._bound_linger()

        def close_connection(self) -> None:
            """uvicorn's close: a lingering close while the client may still be sending, else at once."""
            still_sending = self.conn.their_state in (h11.SEND_BODY, h11.ERROR) or self._partial()
            if self.lingering or not still_sending or self._raw.is_closing() or not self._raw.can_write_eof():
                self._close_now()
                return
            self.lingering = True
            self._disarm()
            self._cancel_linger()
            if self.timeout_keep_alive_task is not None:
                self.timeout_keep_alive_task.cancel()
                self.timeout_keep_alive_task = None
            self._bound_linger()
            self._raw.write_eof()  # the FIN follows the answer; reading goes on
            self.flow.resume_reading()

        def shutdown(self) -> None:
            if self._linger_timer is not None:  # discarding or lingering when the server stops: closed at once
                self._close_now()
                return
            super().shutdown()

        def eof_received(self) -> bool | None:
            """The client closed its sending side. A request that has fully arrived is still answered (HTTP/1.1
            lets a client half-close after its request): the write side stays open and the connection closes
            after the answer. Otherwise (idle, a head or body cut short, lingering) the transport closes."""
            answering = self.cycle is not None and not self.cycle.response_complete
            if self.lingering or not answering or self.conn.their_state is not h11.DONE:
                return None
            self._half_closed = True
            return True  # asyncio stops reading; a reset now shows when the answer is written

        def connection_lost(self, exc) -> None:
            self._disarm()
            self._cancel_linger()
            super().connection_lost(exc)

        def _bound_linger(self) -> None:
            """What still arrives may take `linger_s` in all, `linger_idle_s` without a byte, `linger_bytes`."""
            now = self.loop.time()
            self._discard_left, self._linger_end, self._last_data = linger_bytes, now + linger_s, now
            self._linger_timer = self.loop.call_at(now + min(linger_s, linger_idle_s), self._linger_check)

        def _linger_check(self) -> None:
            end = min(self._linger_end, self._last_data + linger_idle_s)
            if self.loop.time() >= end:
                self._close_now()
            else:
                self._linger_timer = self.loop.call_at(end, self._linger_check)

        def _close_now(self) -> None:
            self._cancel_linger()
            self._raw.close()

        def _cancel_linger(self) -> None:
            self._discarding = None
            if self._linger_timer is not None:
                self._linger_timer.cancel()
                self._linger_timer = None

        def _arm(self) -> None:
            self._header_timer = self.loop.call_later(header_timeout_s, self._header_timeout)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def send_400_response(self, msg: str) -> None:
            """A request h11 cannot parse (a header byte HTTP forbids, a bad Content-Length): a JSON 400 as every
            other refusal, then the connection closes (lingering: the client may still be sending)."""
            target = (self._head.split(b" ", 2)[1:2] or [b""])[0]
            path = target.partition(b"?")[0].decode("latin-1")  # the error body's form (/v2: the protocol's)
            body = error_body("malformed_request", "the request line or headers are not valid HTTP/1.1", path)
            self._reply_and_close(b"400 Bad Request", json.dumps(body).encode())
            if on_malformed is not None:
                on_malformed()

        def _reply_and_close(self, status: bytes, body: bytes, linger: bool = True) -> None:
            self.transport.write(b"HTTP/1.1 " + status + b"\r\ncontent-type: application/json\r\nconnection: close"
                                 b"\r\ncontent-length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
            if linger:
                self.transport.close()
            else:
                self._close_now()

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
                return
            if self.conn.our_state is h11.IDLE and not self._partial():
                self.transport.close()  # a connection that never sent a byte
                return
            body = json.dumps({"error": {"code": "request_timeout", "message":
                                         f"request headers not received within {header_timeout_s:g} s"}}).encode()
            self._reply_and_close(b"408 Request Timeout", body, linger=False)  # slowloris: no more time
            if on_timeout is not None:
                on_timeout()

        def _partial(self) -> bool:
            return bool(self.conn.trailing_data[0])

    return ServiceH11Protocol


def uvicorn_config(app, settings, **overrides) -> uvicorn.Config:
    """The uvicorn config of `settings`' limits (serve() and the tests start servers through it). What arrives
    after an answer is discarded for at most 2 x `header_timeout_s` in all, `header_timeout_s` without a byte
    and 2 x `max_body_bytes` (a client whose body is over the limit can still send it and read its 413)."""
    s = settings
    protocol = http_protocol(s.header_timeout_s, linger_s=2 * s.header_timeout_s, linger_idle_s=s.header_timeout_s,
                             linger_bytes=2 * s.max_body_bytes, on_timeout=_failure_counter(app, "request_timeout"),
                             on_malformed=_failure_counter(app, "malformed_request"))
    kw = dict(host=settings.host, port=settings.port, log_level=settings.log_level, access_log=False,
              timeout_graceful_shutdown=settings.drain_timeout_s, timeout_keep_alive=settings.keep_alive_timeout_s,
              limit_concurrency=settings.max_connections, h11_max_incomplete_event_size=settings.max_header_bytes,
              http=protocol)
    return uvicorn.Config(app, **{**kw, **overrides})


def _failure_counter(app, reason: str) -> Callable[[], None] | None:
    runtime = getattr(getattr(app, "state", None), "runtime", None)
    if runtime is None:
        return None
    return lambda: runtime.metrics.failures.labels(reason).inc()
