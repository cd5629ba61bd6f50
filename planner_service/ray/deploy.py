"""The planner application on Ray Serve: build it (`build`, or `app_builder` for `serve run deploy/serve.yaml`) and
run it from the command line (`planner-service serve --ray`).

The application is two deployments: `planner` (replica.py: the service's app, one per GPU, or one per
`cpus_per_replica` CPU share where there is none) and `metrics_hub` (metrics.py: one CPU-less replica). The HTTP
entry is Ray Serve's proxy on `settings.host:port`, route prefix `/`, with the service's proxy middleware
(proxy.py; Ray reads it from `RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH` when its proxy starts, so it must be in the
environment where the cluster starts: `run` sets it, with the proxy's start-up allowance, for the local cluster it
starts, `local_cluster_env`). Replica counts are fixed (`replicas`) or autoscaled on ongoing requests per replica
(`autoscale=(min, max)`, `target_ongoing_requests`); a config file's deployment options override the code's. A
local cluster listens on the service's host when that is loopback, never on every interface (binding.py); one that
cannot is refused.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

from ray import serve
from ray.serve.config import RequestRouterConfig

from planner_service.ray import binding
from planner_service.ray.metrics import MetricsHub, stale_after_s
from planner_service.ray.replica import PlannerReplica
from planner_service.ray.router import VehicleAffinityRouter
from planner_service.server.settings import Settings

PROXY_CALLBACK_ENV = "RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH"
PROXY_CALLBACK = "planner_service.ray.proxy:middlewares"
PROXY_READY_ENV = "RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S"
# Ray gives a new proxy three readiness checks of 5 s, then kills it, and serve.start fails with it: on a busy 2-core
# host a proxy took longer than that to start (it is a fresh interpreter importing Ray). 30 s a check.
PROXY_READY_TIMEOUT_S = 30
APP_NAME = "planner"
TARGET_ONGOING_REQUESTS = 2  # per replica: one computing, one queued (about a GPU's worth at 2 Hz vehicles)

log = logging.getLogger(__name__)


def local_cluster_env() -> dict[str, str]:
    """What a local cluster's processes must find in the environment they inherit from ray.init's: the proxy's
    middleware and its start-up allowance."""
    return {PROXY_CALLBACK_ENV: PROXY_CALLBACK, PROXY_READY_ENV: str(PROXY_READY_TIMEOUT_S)}


def parse_autoscale(text: str) -> tuple[int, int]:
    """'MIN:MAX' -> (min, max) with 0 <= min <= max and max >= 1."""
    lo, sep, hi = text.partition(":")
    if not sep or not lo.isdigit() or not hi.isdigit() or int(lo) > int(hi) or int(hi) < 1:
        raise ValueError(f"--autoscale wants MIN:MAX replicas with MIN <= MAX and MAX >= 1, got {text!r}")
    return int(lo), int(hi)


def router_config(settings: Settings) -> RequestRouterConfig:
    """The vehicle-affinity router, remembering a vehicle's replica as long as the replicas keep its session."""
    return RequestRouterConfig(request_router_class=VehicleAffinityRouter,
                               request_router_kwargs={"session_ttl_s": settings.session_ttl_s})


def replica_options(settings: Settings, *, replicas: int | None = None, autoscale: tuple[int, int] | None = None,
                    cpus_per_replica: float = 1.0) -> dict:
    """Deployment options of the planner: resources by device, replica count or autoscaling, drain time."""
    actor = {"num_cpus": cpus_per_replica}
    if settings.device.startswith("cuda"):
        actor["num_gpus"] = 1
    opts = {"ray_actor_options": actor, "graceful_shutdown_timeout_s": settings.drain_timeout_s + 5,
            "request_router_config": router_config(settings)}
    if autoscale is not None:
        lo, hi = autoscale
        opts["autoscaling_config"] = {"min_replicas": lo, "initial_replicas": max(lo, 1), "max_replicas": hi,
                                      "target_ongoing_requests": TARGET_ONGOING_REQUESTS,
                                      "upscale_delay_s": 10, "downscale_delay_s": 60}
    else:
        opts["num_replicas"] = replicas or 1
    return opts


def build(settings: Settings, *, replicas: int | None = None, autoscale: tuple[int, int] | None = None,
          cpus_per_replica: float = 1.0, metrics_push_s: float = 5.0, **options):
    """The bound application. The replicas get the settings given here (flags and PLANNER_* as resolved now);
    `options` override the planner deployment's options (`autoscaling_config`, `max_ongoing_requests`, ...)."""
    hub = MetricsHub.bind(stale_s=stale_after_s(metrics_push_s))
    planner = PlannerReplica.options(**{**replica_options(settings, replicas=replicas, autoscale=autoscale,
                                                          cpus_per_replica=cpus_per_replica), **options})
    return planner.bind(settings.model_dump(exclude_unset=True), hub, metrics_push_s)


def app_builder(args: dict):
    """`import_path` of deploy/serve.yaml: `args` are Settings fields (each replica's PLANNER_* environment fills
    the rest) and optionally `metrics_push_s`; replica counts and resources come from the config's deployments."""
    args = dict(args)
    push_s = float(args.pop("metrics_push_s", 5.0))
    settings = Settings(**args)  # refuse a bad field here, at deploy time, not in every replica
    planner = PlannerReplica.options(request_router_config=router_config(settings))
    return planner.bind(args, MetricsHub.bind(stale_s=stale_after_s(push_s)), push_s)


def run(settings: Settings, *, replicas: int | None = None, autoscale: tuple[int, int] | None = None,
        address: str | None = None, cpus_per_replica: float = 1.0) -> int:
    """`planner-service serve --ray`: deploy on a cluster (`address`, or a local one started here), serve until
    SIGTERM/SIGINT, then drain. A local cluster is shut down; on a given cluster only this application goes."""
    import ray

    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if address is None:
        for name, value in local_cluster_env().items():  # read by the proxy and controller this cluster starts
            os.environ.setdefault(name, value)
        binding.prepare(settings.host, address)  # for the cluster's processes (this one read it at import)
    ray.init(**binding.init_options(settings.host, address))
    node = ray.util.get_node_ip_address()
    if address is None and binding.is_loopback(settings.host) and not binding.is_loopback(node):
        log.error("start-up failed: Ray's node address is %s, so its ports would listen beyond loopback although "
                  "--host is %s; run with %s=0 in the environment (planner-service serve --ray sets it)",
                  node, settings.host, binding.SINGLE_NODE_ENV)
        ray.shutdown()
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):  # after ray.init, which installs its own
        signal.signal(sig, lambda *_: stop.set())
    try:
        serve.start(http_options={"host": settings.host, "port": settings.port})
        serve.run(build(settings, replicas=replicas, autoscale=autoscale, cpus_per_replica=cpus_per_replica),
                  name=APP_NAME, route_prefix="/")
        log.info("serving on http://%s:%d through Ray Serve (%s)", settings.host, settings.port,
                 f"autoscale {autoscale[0]}..{autoscale[1]}" if autoscale else f"{replicas or 1} replicas")
        stop.wait()
        log.info("draining: the replicas finish their in-flight and queued plans")
        serve.delete(APP_NAME)
        if address is None:
            serve.shutdown()
    finally:
        ray.shutdown()
    return 0
