"""A client that half-closes its connection (shutdown(SHUT_WR): its FIN) after a complete request still reads its
answer, as HTTP/1.1 allows; the connection closes after that answer. A FIN before the request is complete closes
it, and a client whose connection resets still cancels its work (tests/test_server_realtime.py)."""

import json
import socket

from test_server import EGO, H, W
from test_server_realtime import raw_request, read_response

from planner_service.client import sample_images


def _send_and_half_close(served, data: bytes) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", served.port), timeout=30)
    sock.sendall(data)
    sock.shutdown(socket.SHUT_WR)  # the FIN: nothing more comes from this client
    return sock


def _closed_after(sock: socket.socket) -> bytes:
    """What the server still sends until it closes (b"" when the answer was all)."""
    rest = b""
    while chunk := sock.recv(65536):
        rest += chunk
    return rest


def test_a_complete_plan_request_then_a_half_close_is_answered_200_then_closed(served):
    head, body = raw_request("/v1/plan", {"ego_states": EGO, "seed": 5}, sample_images(W, H))
    with _send_and_half_close(served, head + body) as sock:
        status, headers, payload = read_response(sock)
        assert status == 200, payload[:500]
        plan = json.loads(payload)
        assert len(plan["trajectory"]) > 0 and plan["model"]["name"]
        assert _closed_after(sock) == b""  # then the server closes its side too


def test_a_half_closed_probe_is_answered_and_a_head_cut_short_is_closed(served):
    with _send_and_half_close(served, b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n") as sock:
        status, _, payload = read_response(sock)
        assert status == 200 and json.loads(payload) == {"live": True}
        assert _closed_after(sock) == b""
    with _send_and_half_close(served, b"POST /v1/plan HTTP/1.1\r\nHost: x\r\n") as sock:
        assert _closed_after(sock) == b""  # no request can follow: closed, nothing answered
