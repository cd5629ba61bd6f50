"""`planner-service serve` as its own process: a port in use (the API's or the health listener's) is a start-up
failure, exit status 1 with a log line that names the port, as the README says (3 is a drain that timed out); the
health listener answers beside the API port and both stop on SIGTERM, exit 0."""

import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

HANG_GUARD_S = 120  # start-up imports torch; a refusal comes well before this


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def serve_process(ckpt, port: int, health_port: int) -> subprocess.Popen:
    env = {**os.environ, "PLANNER_CHECKPOINT": str(ckpt), "PLANNER_WARMUP_ITERS": "1", "PLANNER_HOST": "127.0.0.1"}
    return subprocess.Popen([sys.executable, "-m", "planner_service.cli", "serve", "--port", str(port),
                             "--health-port", str(health_port)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


@pytest.fixture()
def held_port():
    """A port some other socket listens on."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


@pytest.mark.parametrize("which", ["port", "health_port"])
def test_a_port_in_use_exits_1_naming_it(ckpt, held_port, which):
    ports = {"port": free_port(), "health_port": free_port(), which: held_port}
    proc = serve_process(ckpt, ports["port"], ports["health_port"])
    try:
        out, _ = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, out[-3000:]
    line = next((line for line in out.splitlines() if "start-up failed" in line), out[-3000:])
    assert f"cannot listen on 127.0.0.1:{held_port}" in line and f"({which})" in line, line
    assert "Traceback" not in out


def test_the_health_listener_serves_beside_the_api_and_both_stop_on_sigterm(ckpt):
    port, health_port = free_port(), free_port()
    proc = serve_process(ckpt, port, health_port)
    try:
        deadline = time.monotonic() + HANG_GUARD_S
        while True:
            assert proc.poll() is None and time.monotonic() < deadline, "server did not become ready"
            try:
                if httpx.get(f"http://127.0.0.1:{health_port}/v2/health/ready").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        assert httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200
        assert "planner_ready 1.0" in httpx.get(f"http://127.0.0.1:{health_port}/metrics").text
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=HANG_GUARD_S)
        assert proc.returncode == 0, out[-3000:]
        assert "Traceback" not in out
        for p in (port, health_port):
            with pytest.raises(httpx.ConnectError):
                httpx.get(f"http://127.0.0.1:{p}/v2/health/live")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
