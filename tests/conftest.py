import socket
import threading
import time

import pytest
import torch

from planner_service.checkpoint import make_demo_checkpoint
from planner_service.server.app import create_app
from planner_service.server.listeners import HealthServer, ServiceServer, bind, create_health_app, health_config
from planner_service.server.settings import Settings
from planner_service.server.transport import uvicorn_config

# The longest files first (seconds each on a 2-core CPU, `pytest --durations=0`, summed per file): `make test`'s
# `--dist loadfile` hands whole files to the workers in collection order, so a long file collected late runs
# alone at the end while the other worker idles.
LONGEST_FIRST = ("test_ray_serve.py", "test_bench.py", "test_fuzz.py", "test_readme.py", "test_demo.py",
                 "test_ray_binding.py", "test_openapi.py", "test_server_execution.py", "test_server_startup.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its own order


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory):
    """A seeded tiny-preset checkpoint holding both branches, shared by the planner and server tests."""
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    make_demo_checkpoint(path, preset="tiny", seed=0)
    return path


class Served:
    """An app served by uvicorn (the service's own config) on a free loopback port, in a thread; with `health`,
    the health listener too, on another free port (`health_url`)."""

    def __init__(self, app, health=False):
        self.app, self.rt = app, app.state.runtime
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.health = health_sock = None
        if health:
            health_sock = bind("127.0.0.1", 0, "health listener")
            self.health_url = f"http://127.0.0.1:{health_sock.getsockname()[1]}"
            self.health = HealthServer(health_config(create_health_app(self.rt), self.rt.settings, log_level="warning"))
        self.server = ServiceServer(uvicorn_config(app, self.rt.settings, log_level="warning"), self.health, health_sock)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 30
        while not (self.server.started and (self.health is None or self.health.started)):
            assert time.monotonic() < deadline and self.thread.is_alive(), "server did not start"
            time.sleep(0.01)

    def wait_ready(self, timeout=60):
        deadline = time.monotonic() + timeout
        while self.rt.status != "ready":
            assert time.monotonic() < deadline and self.rt.status != "failed", self.rt.status
            time.sleep(0.02)

    def wait_failed(self, timeout=30):
        deadline = time.monotonic() + timeout
        while self.rt.status != "failed":
            assert time.monotonic() < deadline, self.rt.status
            time.sleep(0.02)

    def stop(self):
        self.server.should_exit = True
        self.thread.join(30)


@pytest.fixture(scope="module")
def serve(ckpt):
    """serve(**settings) -> a running server, by default on the tiny checkpoint with one warm-up plan and a 10 s
    default deadline (a loaded test machine must not turn plans into 503s); ready unless `ready=False`; with the
    health listener when `health=True`. Every server is stopped when the module's tests are done; a test may stop
    its own earlier."""
    started = []

    def start(*, planner_factory=None, ready=True, health=False, **settings) -> Served:
        settings = {"checkpoint": ckpt, "warmup_iters": 1, "default_timeout_ms": 10_000, **settings}
        s = Served(create_app(Settings(**settings), planner_factory), health)
        started.append(s)
        if ready:
            s.wait_ready()
        return s

    yield start
    for s in started:
        s.stop()


@pytest.fixture(scope="module")
def served(serve):
    """The module's server with serve()'s defaults; a module that needs other limits overrides this fixture."""
    return serve()
