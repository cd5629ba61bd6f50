# KubeRay RayService of the planner: a CPU head (GCS, Serve controller, a proxy) and GPU workers, one planner
# replica per GPU, the checkpoint from a read-only volume. `kubectl apply -f deploy/rayservice.yaml`; KubeRay
# creates the `planner-serve-svc` Service on port 8000 (the Serve proxies), which is the endpoint vehicles use.
# Image: deploy/Dockerfile.ray (the service image plus ray[serve]). The bearer token comes from the Secret
# `planner-api-token` (key `token`), Ray's own cluster token from `planner-ray-auth` (key `auth_token`; e.g.
# `kubectl create secret generic planner-ray-auth --from-literal=auth_token=$(openssl rand -hex 32)`); the
# checkpoint from the PersistentVolumeClaim `planner-checkpoint`. Ray's metrics export (8080) wants that token too:
# give the Prometheus job `authorization: {credentials_file: ...}` with it.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: planner
# Health: KubeRay (1.1 on) leaves a Serve application's health to Ray Serve, which asks each replica's
# `check_health` (the runtime's readiness), and a pod's to its probes; a slow first start (the checkpoint loads,
# verifies and warms up) keeps replicas out of traffic until ready, with nothing to tune here.
spec:
  serveConfigV2: |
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
              num_gpus: 1
              num_cpus: 4
            max_ongoing_requests: 32
            autoscaling_config:
              min_replicas: 2
              initial_replicas: 2
              max_replicas: 16
              target_ongoing_requests: 2
              upscale_delay_s: 10
              downscale_delay_s: 60
            health_check_period_s: 5
            health_check_timeout_s: 10
            graceful_shutdown_wait_loop_s: 0.5
            graceful_shutdown_timeout_s: 35
          - name: metrics_hub
            num_replicas: 1
  rayClusterConfig:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true          # Serve's replica autoscaling asks for GPU workers; the Ray autoscaler adds pods
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-gpus: "0"
        metrics-export-port: "8080"
      template:
        spec:
          securityContext: &pod-security {runAsNonRoot: true, runAsUser: 10001}   # the image's `planner` user
          containers:
            - name: ray-head
              image: planner-service:ray-cuda
              securityContext: &container-security   # Ray writes only under /tmp (its sessions, HOME) and /dev/shm
                {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
              env: &planner-env
                - name: RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH   # read when this node's proxy starts
                  value: planner_service.ray.proxy:middlewares
                - name: PLANNER_API_TOKEN
                  valueFrom:
                    secretKeyRef: {name: planner-api-token, key: token}
                - name: RAY_AUTH_MODE          # Ray's own APIs (GCS, raylets, dashboard, metrics) want its token
                  value: token
                - name: RAY_AUTH_TOKEN         # one token for every node: from the Secret `planner-ray-auth`
                  valueFrom:
                    secretKeyRef: {name: planner-ray-auth, key: auth_token}
              ports:
                - {name: gcs, containerPort: 6379}
                - {name: dashboard, containerPort: 8265}
                - {name: serve, containerPort: 8000}
                - {name: ray-metrics, containerPort: 8080}
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: scratch, mountPath: /tmp}
          volumes:
            - name: scratch
              emptyDir: {sizeLimit: 8Gi}
    workerGroupSpecs:
      - groupName: gpu
        replicas: 2
        minReplicas: 2
        maxReplicas: 16
        rayStartParams:
          metrics-export-port: "8080"
        template:
          spec:
            terminationGracePeriodSeconds: 60   # above the replicas' graceful_shutdown_timeout_s (35)
            securityContext: *pod-security
            containers:
              - name: ray-worker
                image: planner-service:ray-cuda
                securityContext: *container-security
                env: *planner-env
                ports:
                  - {name: serve, containerPort: 8000}
                  - {name: ray-metrics, containerPort: 8080}
                resources:
                  requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
                volumeMounts:
                  - {name: checkpoint, mountPath: /checkpoint, readOnly: true}
                  - {name: scratch, mountPath: /tmp}
                readinessProbe:   # this node's proxy reaches a ready planner replica (weights verified, self-check passed)
                  httpGet: {path: /v2/health/ready, port: 8000}
                  initialDelaySeconds: 10
                  periodSeconds: 5
                  timeoutSeconds: 3
                  failureThreshold: 3
                livenessProbe:    # the node's raylet (KubeRay's own check), not the model: a reload is not a restart
                  httpGet: {path: /api/local_raylet_healthz, port: 52365}
                  initialDelaySeconds: 30
                  periodSeconds: 10
                  timeoutSeconds: 3
                  failureThreshold: 6
            volumes:
              - name: checkpoint
                persistentVolumeClaim: {claimName: planner-checkpoint, readOnly: true}
              - name: scratch
                emptyDir: {sizeLimit: 8Gi}
