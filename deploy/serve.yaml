# Ray Serve config of the planner: the service's HTTP API through Ray Serve's proxy, one replica per GPU.
#
#   RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH=planner_service.ray.proxy:middlewares serve run deploy/serve.yaml
#   serve deploy deploy/serve.yaml            # onto a running cluster (its dashboard address: --address)
#
# The proxy middleware (a replica lost mid-request answers 503 + Retry-After in the service's error format) is read
# when the cluster's proxies start: set the variable where the cluster starts (`ray start`, the KubeRay pods).
# `args` are planner_service Settings fields; each replica's PLANNER_* environment fills the rest (the bearer token:
# PLANNER_API_TOKEN from a secret, never in this file). Deployment options here override the code's.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: planner
    route_prefix: /
    import_path: planner_service.ray.deploy:app_builder
    args:
      checkpoint: /checkpoint
      device: cuda
      dtype: bfloat16
      metrics_push_s: 5
    deployments:
      - name: planner
        ray_actor_options:
          num_gpus: 1         # one planner replica per GPU; without GPUs drop this and size num_cpus per replica
          num_cpus: 4         # decode threads and the event loop
        max_ongoing_requests: 32
        autoscaling_config:   # on ongoing requests per replica (in-flight + queued plans)
          min_replicas: 1
          initial_replicas: 1
          max_replicas: 8
          target_ongoing_requests: 2
          upscale_delay_s: 10
          downscale_delay_s: 60
        health_check_period_s: 5
        health_check_timeout_s: 10
        graceful_shutdown_wait_loop_s: 0.5
        graceful_shutdown_timeout_s: 35   # above drain_timeout_s (30): a removed replica finishes its queue
      - name: metrics_hub
        num_replicas: 1
