"""Where the local Ray cluster of `planner-service serve --ray` listens: on the service's host when that is a
loopback address, never on every interface.

Ray turns a loopback node address into the machine's external one (a node must be reachable by others), and
its GCS, raylet, workers, agents and Serve's replicas then listen beyond loopback. A one-node cluster has no
others to reach it: Ray's own switch `RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0` (single-node clusters) keeps the node
address, and so those listeners, on 127.0.0.1. Ray reads it when it is imported, so `prepare` runs before that
(the CLI calls it before importing deploy.py), and the cluster's processes inherit it. Each Serve replica's
inter-deployment gRPC server, which Ray binds to `[::]` whatever the node, is moved onto the node's address by
`bind_replica_grpc_to_node` (the replicas call it first). Imports Ray only inside that function.

Every Ray API of the cluster (GCS, raylets, the dashboard and metrics exports) wants Ray's own bearer token:
`prepare` sets `RAY_AUTH_MODE=token` for the local cluster unless the environment says otherwise (Ray 2.61's
default too; 2.52-2.60 left it off), and Ray keeps the token in `~/.ray/auth_token`, made on first use.
A cluster that is given (`--address`) has its own mode and token, which this process must share.
"""

from __future__ import annotations

import ipaddress
import os

SINGLE_NODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # "0": single-node, the node address is never rewritten
AUTH_MODE_ENV = "RAY_AUTH_MODE"  # "token": Ray's own APIs want the cluster's token


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def prepare(host: str, address: str | None) -> None:
    """Before Ray is imported: a local cluster (`address` None) wants Ray's token, and for a loopback `host` stays
    on loopback."""
    if address is None:
        os.environ.setdefault(AUTH_MODE_ENV, "token")
    if address is None and is_loopback(host):
        os.environ[SINGLE_NODE_ENV] = "0"


def init_options(host: str, address: str | None) -> dict:
    """ray.init's options for the cluster of `serve --ray`: a local one without the dashboard, its node on
    `host` when that names one address (not 0.0.0.0 or ::, which name every interface)."""
    if address is not None:
        return {"address": address}
    opts = {"address": None, "include_dashboard": False}
    try:
        unspecified = ipaddress.ip_address(host).is_unspecified
    except ValueError:
        unspecified = False
    if not unspecified:
        opts["_node_ip_address"] = "127.0.0.1" if host == "localhost" else host
    return opts


def bind_replica_grpc_to_node() -> None:
    """In a Serve replica's process, before Serve starts its inter-deployment gRPC server: listen on the node's
    address instead of the `[::]:0` Ray 2.61 hard-codes for it (ray/serve/_private/replica.py, no option), so a
    loopback node's replicas listen on loopback too and a cluster node's on its own address only. Leaves Ray as it
    is where its code differs (another Ray version)."""
    import ray
    from ray.serve._private import replica as serve_replica

    add_port = getattr(serve_replica, "add_port_to_grpc_server", None)
    if add_port is None or getattr(add_port, "planner_bound", False):
        return
    node = ray.util.get_node_ip_address()
    host = f"[{node}]" if ":" in node else node

    def add_port_on_node(server, address: str):
        return add_port(server, f"{host}:{address[5:]}" if address.startswith("[::]:") else address)

    add_port_on_node.planner_bound = True
    serve_replica.add_port_to_grpc_server = add_port_on_node
