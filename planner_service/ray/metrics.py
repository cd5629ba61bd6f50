"""Every replica's Prometheus series in one scrape, each labelled `replica`.

A replica's `/metrics` is the app's own registry (server/metrics.py). Behind Ray Serve one scrape reaches one
replica, so each replica pushes its rendered text to the `MetricsHub` deployment every `push_s` seconds and gets
the others' latest texts back; its `/metrics` answer is then its own fresh text plus those, every sample with a
`replica` label (the replica's unique id). A replica that stopped pushing (died) is dropped after `stale_s`; one
that drains says goodbye. Counters restart when a replica does, which `rate()` handles. PromQL over the fleet:
`sum by (handler) (rate(planner_requests_total[1m]))`, or `... by (replica)` per replica.
"""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families
from ray import serve

from planner_service.ray import binding

HUB_TIMEOUT_S = 2.0  # a handle call waits for a hub replica; at shutdown there may be none


def stale_after_s(push_s: float) -> float:
    """How old another replica's last push may be and still be served: two missed pushes and a slow one."""
    return 2.5 * push_s + HUB_TIMEOUT_S


def merge(texts: dict[str, bytes]) -> bytes:
    """Prometheus texts by replica -> one text, each sample labelled `replica`, families merged by name."""
    families: dict[str, object] = {}
    for replica, text in sorted(texts.items()):
        for family in text_string_to_metric_families(text.decode()):
            samples = [s._replace(labels={**s.labels, "replica": replica}) for s in family.samples]
            if family.name in families:
                families[family.name].samples.extend(samples)
            else:
                family.samples = samples
                families[family.name] = family
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Families(list(families.values())))
    return generate_latest(registry)


def fresh(others: dict[str, tuple[float, bytes]], stale_s: float, now: float) -> dict[str, bytes]:
    """replica -> (when it pushed, text) -> the texts pushed within `stale_s` of `now`: a dead replica's series
    leave the very next scrape after that."""
    return {name: text for name, (pushed, text) in others.items() if now - pushed <= stale_s}


class _Families:
    def __init__(self, families):
        self.families = families

    def collect(self):
        return self.families


@serve.deployment(name="metrics_hub", num_replicas=1, max_ongoing_requests=1000, ray_actor_options={"num_cpus": 0},
                  logging_config={"enable_access_log": False})
class MetricsHub:
    """The latest metrics text of every planner replica (one small CPU-less replica per application)."""

    def __init__(self, stale_s: float = stale_after_s(5.0)):
        binding.bind_replica_grpc_to_node()  # before Serve starts this replica's gRPC server
        self.stale_s = stale_s
        self.texts: dict[str, tuple[float, bytes]] = {}  # replica -> (time.monotonic() of the push, text)

    def exchange(self, replica: str, text: bytes) -> dict[str, tuple[float, bytes]]:
        """Store `replica`'s text; the other live replicas' latest texts with their age in seconds."""
        now = time.monotonic()
        self.texts[replica] = (now, text)
        for name in [n for n, (t, _) in self.texts.items() if now - t > self.stale_s]:
            del self.texts[name]
        return {n: (now - t, text) for n, (t, text) in self.texts.items() if n != replica}

    def forget(self, replica: str) -> None:
        self.texts.pop(replica, None)
