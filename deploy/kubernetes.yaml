# The planner on plain Kubernetes, without Ray: one process per GPU pod (the Dockerfile's CUDA image), a Service in
# front, a disruption budget. `kubectl apply -f deploy/kubernetes.yaml`. The bearer token comes from the Secret
# `planner-api-token` (key `token`), the checkpoint from the PersistentVolumeClaim `planner-checkpoint` (a
# `planner-service strip` output). tests/test_kubernetes.py holds it to the image, the settings and the probes.
#
# Streaming vehicles keep their 4-frame history in the pod that served them: the Service pins a client address to
# one pod (sessionAffinity ClientIP), and a vehicle that lands elsewhere (a pod replaced, an address changed) is
# answered with `history_reset: true`. Behind an ingress or a mesh, hash on the `/v1/vehicles/{id}` path segment
# there instead (the client address is the proxy's), or use deploy/rayservice.yaml.
#
# Probes and the scrape go to the health listener (PLANNER_HEALTH_PORT, container port `health`, not in the
# Service): its connection cap is its own, so a flood of the API port cannot fail them.
# Prometheus: the annotations below suit a scrape config that honours them; with the token set, /metrics needs it
# too (`authorization: {credentials_file: ...}` in that scrape job). Alerting rules: deploy/prometheus-rules.yaml.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: planner
  labels: {app.kubernetes.io/name: planner}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: planner}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}   # a new pod is ready (loaded, warmed, self-checked) first
  template:
    metadata:
      labels: {app.kubernetes.io/name: planner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8002"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: readiness 503 at once, queued and in-flight plans finish within PLANNER_DRAIN_TIMEOUT_S (30), then
      # exit 0. The preStop pause lets the endpoints drop the pod before it stops accepting connections.
      terminationGracePeriodSeconds: 45
      securityContext: {runAsNonRoot: true, runAsUser: 10001}   # the image's `planner` user
      containers:
        - name: planner
          image: planner-service:cuda
          env:
            - {name: PLANNER_DEVICE, value: cuda}
            - {name: PLANNER_DTYPE, value: bfloat16}
            - {name: PLANNER_CHECKPOINT, value: /checkpoint}
            - {name: PLANNER_HOST, value: 0.0.0.0}
            - {name: PLANNER_PORT, value: "8000"}
            - {name: PLANNER_HEALTH_PORT, value: "8002"}
            - {name: PLANNER_DRAIN_TIMEOUT_S, value: "30"}
            - {name: HOME, value: /tmp}   # torch's caches, on the writable scratch volume
            - name: PLANNER_API_TOKEN
              valueFrom:
                secretKeyRef: {name: planner-api-token, key: token}
          ports:
            - {name: http, containerPort: 8000}
            - {name: health, containerPort: 8002}
          resources:
            requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
            limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true,
                            capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: checkpoint, mountPath: /checkpoint, readOnly: true}
            - {name: scratch, mountPath: /tmp}
          readinessProbe:   # 200 once the weights are verified, warm-up done and the self-check passed; 503 draining
            httpGet: {path: /v2/health/ready, port: health}
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:    # 200 while the process works, through a long load too; 503 only if start-up failed
            httpGet: {path: /v2/health/live, port: health}
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec: {command: [sleep, "5"]}
      volumes:
        - name: checkpoint
          persistentVolumeClaim: {claimName: planner-checkpoint, readOnly: true}
        - name: scratch
          emptyDir: {sizeLimit: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: planner
  labels: {app.kubernetes.io/name: planner}
spec:
  selector: {app.kubernetes.io/name: planner}
  ports:
    - {name: http, port: 8000, targetPort: http}
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP: {timeoutSeconds: 300}   # above the sessions' 30 s idle TTL
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: planner
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: planner}
