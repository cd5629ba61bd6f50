"""Where `planner-service serve --ray` listens: with a loopback --host every port of the local cluster it starts is
on loopback (read from /proc/net/tcp* for the process tree), and the options that keep it there."""

import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

from planner_service.client import sample_ego_states, sample_images

pytest.importorskip("ray")  # the ray extra (in dev)
from planner_service.ray import binding, deploy  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(REPO, "tests", "fixtures")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _process_tree(root: int) -> set[int]:
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):  # gone, or a kernel thread
                continue
            children.setdefault(ppid, []).append(int(entry))
    tree, todo = set(), [root]
    while todo:
        pid = todo.pop()
        tree.add(pid)
        todo += children.get(pid, [])
    return tree


def listening_sockets(root: int) -> list[tuple[str, int, str]]:
    """(address, port, process name) of every TCP socket listening in `root`'s process tree (/proc/net/tcp*)."""
    owner = {}
    for pid in _process_tree(root):
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    owner[link[8:-1]] = pid
        except OSError:  # exited meanwhile
            continue
    found = []
    for table, width in (("/proc/net/tcp", 4), ("/proc/net/tcp6", 16)):
        with open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[3] != "0A" or fields[9] not in owner:  # 0A: LISTEN
                    continue
                hex_addr, hex_port = fields[1].split(":")
                raw = bytes.fromhex(hex_addr)  # 32-bit words in host (little-endian) order
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, width, 4))
                try:
                    name = open(f"/proc/{owner[fields[9]]}/comm").read().strip()
                except OSError:
                    name = "?"
                found.append((str(ipaddress.ip_address(raw)), int(hex_port, 16), name))
    return found


def _gcs_address(root: int) -> str:
    """host:port of the GCS of `root`'s process tree: the raylet's --gcs-address (the GCS itself takes port 0)."""
    for pid in _process_tree(root):
        try:
            args = open(f"/proc/{pid}/cmdline").read().split("\0")
        except OSError:
            continue
        for a in args:
            if a.startswith("--gcs-address="):
                return a.split("=", 1)[1]
    raise AssertionError("no raylet in the process tree")


def _loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    return ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)


@pytest.mark.slow
def test_serve_ray_on_loopback_listens_on_loopback_only(ckpt):
    """`planner-service serve --ray --host 127.0.0.1`: every port of the cluster it starts (GCS, raylet, workers,
    agents, Serve's proxy and replicas) listens on loopback, none on 0.0.0.0 or ::; its GCS refuses a client
    without the cluster's token; it plans, and drains on SIGTERM with status 0. Its proxy starts as slowly as on a
    busy host (fixtures/slow_proxy.py: 20 s, past Ray's default allowance of 15 s, which failed serve.start)."""
    port = _free_port()
    env = {**os.environ, "PLANNER_WARMUP_ITERS": "1", "PLANNER_DEFAULT_TIMEOUT_MS": "10000",
           deploy.PROXY_CALLBACK_ENV: "slow_proxy:middlewares",
           "PYTHONPATH": os.pathsep.join(filter(None, [FIXTURES, os.environ.get("PYTHONPATH")]))}
    env.pop(binding.SINGLE_NODE_ENV, None)
    proc = subprocess.Popen([sys.executable, "-m", "planner_service.cli", "serve", "--ray", "--host", "127.0.0.1",
                             "--port", str(port), "--checkpoint", str(ckpt)], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 240
        while True:
            assert proc.poll() is None, proc.stdout.read()[-4000:]
            try:
                if httpx.get(url + "/v2/health/ready", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the Ray-served planner did not become ready"
            time.sleep(1)
        body = {"ego_states": sample_ego_states(), "seed": 1}
        files = [("request", ("r.json", json.dumps(body).encode(), "application/json"))] + [
            (k, (f"{k}.jpg", v, "image/jpeg")) for k, v in sample_images(130, 74).items()]
        assert httpx.post(url + "/v1/plan", files=files, timeout=60).status_code == 200, "no plan through the proxy"
        sockets = listening_sockets(proc.pid)
        names = {name for _, _, name in sockets}
        assert {"gcs_server", "raylet"} <= names and any(p == port for _, p, _ in sockets), sockets
        exposed = [s for s in sockets if not _loopback(s[0])]
        assert not exposed, f"listening beyond loopback: {exposed}"
        gcs = _gcs_address(proc.pid)
        clients = [subprocess.Popen([sys.executable, "-c", f"import ray; ray.init(address={gcs!r})"],
                                    env={**os.environ, binding.SINGLE_NODE_ENV: "0", **client_env},
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                   for client_env in ({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": "not-the-token"},
                                      {"RAY_AUTH_MODE": "disabled", "HOME": "/nonexistent"})]  # a wrong token, none
        for client in clients:  # both at once: each is an interpreter importing Ray
            _, err = client.communicate(timeout=60)
            assert client.returncode != 0 and "AuthenticationError" in err, err[-2000:]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def test_local_cluster_options_keep_a_loopback_node_and_leave_a_given_cluster_alone(monkeypatch):
    monkeypatch.delenv(binding.SINGLE_NODE_ENV, raising=False)
    monkeypatch.delenv(binding.AUTH_MODE_ENV, raising=False)
    binding.prepare("127.0.0.1", address=None)
    assert os.environ[binding.SINGLE_NODE_ENV] == "0" and os.environ[binding.AUTH_MODE_ENV] == "token"
    monkeypatch.setenv(binding.AUTH_MODE_ENV, "disabled")
    binding.prepare("127.0.0.1", address=None)
    assert os.environ[binding.AUTH_MODE_ENV] == "disabled"  # the operator's explicit choice stands
    monkeypatch.delenv(binding.AUTH_MODE_ENV)
    binding.prepare("127.0.0.1", address="ray://head:10001")
    assert binding.AUTH_MODE_ENV not in os.environ  # a given cluster has its own mode
    monkeypatch.delenv(binding.SINGLE_NODE_ENV)
    for host in ("0.0.0.0", "10.1.2.3"):
        binding.prepare(host, address=None)
        binding.prepare("127.0.0.1", address="ray://head:10001")
    assert binding.SINGLE_NODE_ENV not in os.environ
    assert binding.init_options("localhost", None) == {"address": None, "include_dashboard": False,
                                                       "_node_ip_address": "127.0.0.1"}
    assert binding.init_options("0.0.0.0", None) == {"address": None, "include_dashboard": False}
    assert binding.init_options("10.1.2.3", None)["_node_ip_address"] == "10.1.2.3"
    assert binding.init_options("127.0.0.1", "auto") == {"address": "auto"}
