"""deploy/kubernetes.yaml held to what it deploys: the image's user, volume and ports, the service's settings, its
probe routes on the health listener and their meaning, a grace period that covers the drain, and selectors that
reach the pods."""

import re
from pathlib import Path

import yaml

from planner_service.server.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
DOCS = {d["kind"]: d for d in yaml.safe_load_all((ROOT / "deploy" / "kubernetes.yaml").read_text())}
DOCKERFILE = (ROOT / "Dockerfile").read_text()


def pod() -> dict:
    return DOCS["Deployment"]["spec"]["template"]


def container() -> dict:
    (c,) = pod()["spec"]["containers"]
    return c


def env() -> dict:
    return {e["name"]: e.get("value") for e in container()["env"]}


def test_the_manifest_holds_a_deployment_its_service_and_a_disruption_budget():
    assert set(DOCS) == {"Deployment", "Service", "PodDisruptionBudget"}
    labels = pod()["metadata"]["labels"]
    for selector in (DOCS["Deployment"]["spec"]["selector"]["matchLabels"], DOCS["Service"]["spec"]["selector"],
                     DOCS["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"]):
        assert selector.items() <= labels.items()
    assert DOCS["PodDisruptionBudget"]["spec"]["minAvailable"] < DOCS["Deployment"]["spec"]["replicas"]


def test_every_planner_variable_is_a_setting_and_the_values_validate():
    planner = {k: v for k, v in env().items() if k.startswith("PLANNER_")}
    fields = {f"PLANNER_{name.upper()}" for name in Settings.model_fields}
    assert planner.keys() <= fields, planner.keys() - fields
    literal = {k.removeprefix("PLANNER_").lower(): v for k, v in planner.items() if v is not None}
    settings = Settings(**literal)  # raises on a value the service would refuse at start-up
    assert (settings.device, settings.dtype, settings.host) == ("cuda", "bfloat16", "0.0.0.0")
    assert "PLANNER_API_TOKEN" in planner and planner["PLANNER_API_TOKEN"] is None  # from the Secret, never inline


def ports() -> dict:
    return {p["name"]: p["containerPort"] for p in container()["ports"]}


def test_ports_user_and_checkpoint_volume_are_the_images():
    port, health_port = int(env()["PLANNER_PORT"]), int(env()["PLANNER_HEALTH_PORT"])
    for p in (port, health_port):
        assert re.search(rf"EXPOSE .*\b{p}\b", DOCKERFILE)
    assert f"PLANNER_HEALTH_PORT={health_port}" in DOCKERFILE and "os.environ['PLANNER_HEALTH_PORT']" in DOCKERFILE
    assert ports() == {"http": port, "health": health_port}
    assert (port, health_port) == (Settings.model_fields["port"].default, Settings.model_fields["health_port"].default)
    assert [p["targetPort"] for p in DOCS["Service"]["spec"]["ports"]] == ["http"]  # probes and scrapes reach pods
    assert pod()["metadata"]["annotations"]["prometheus.io/port"] == str(health_port)
    uid = int(re.search(r"useradd .*--uid (\d+)", DOCKERFILE).group(1))
    assert pod()["spec"]["securityContext"]["runAsUser"] == uid
    checkpoint = re.search(r"PLANNER_CHECKPOINT=(\S+)", DOCKERFILE).group(1)
    mounts = {m["mountPath"]: m for m in container()["volumeMounts"]}
    assert env()["PLANNER_CHECKPOINT"] == checkpoint and mounts[checkpoint]["readOnly"]
    if container()["securityContext"]["readOnlyRootFilesystem"]:
        assert env()["HOME"] in mounts  # torch's caches need somewhere to write


def test_probes_use_the_health_routes_on_the_health_listener_for_what_they_mean(serve):
    import httpx

    ready, live = container()["readinessProbe"]["httpGet"], container()["livenessProbe"]["httpGet"]
    assert (ready["path"], live["path"]) == ("/v2/health/ready", "/v2/health/live")
    assert ready["port"] == live["port"] == "health"
    served = serve(health=True)
    for path in (ready["path"], live["path"]):  # open routes: a probe carries no token
        assert httpx.get(served.health_url + path).status_code == 200


def test_the_grace_period_covers_the_pre_stop_pause_and_the_drain():
    pause = int(container()["lifecycle"]["preStop"]["exec"]["command"][1])
    drain = float(env().get("PLANNER_DRAIN_TIMEOUT_S") or Settings.model_fields["drain_timeout_s"].default)
    assert pod()["spec"]["terminationGracePeriodSeconds"] >= pause + drain + 5
    affinity = DOCS["Service"]["spec"]
    assert affinity["sessionAffinity"] == "ClientIP"
    assert affinity["sessionAffinityConfig"]["clientIP"]["timeoutSeconds"] > Settings.model_fields["session_ttl_s"].default


def test_rayservice_pods_run_as_the_images_user_without_privileges_and_write_only_scratch():
    """deploy/rayservice.yaml's head and worker pods: kubernetes.yaml's pod and container securityContext, and a
    writable /tmp (Ray's session directory, HOME of deploy/Dockerfile.ray) on a read-only root filesystem."""
    manifest = yaml.safe_load((ROOT / "deploy" / "rayservice.yaml").read_text())
    cluster = manifest["spec"]["rayClusterConfig"]
    templates = [cluster["headGroupSpec"]["template"], *(g["template"] for g in cluster["workerGroupSpecs"])]
    assert "HOME=/tmp" in (ROOT / "deploy" / "Dockerfile.ray").read_text()
    for template in templates:
        spec = template["spec"]
        assert spec["securityContext"] == pod()["spec"]["securityContext"]
        scratch = {v["name"] for v in spec["volumes"] if "emptyDir" in v}
        for c in spec["containers"]:
            assert c["securityContext"] == container()["securityContext"], c["name"]
            assert c["securityContext"]["readOnlyRootFilesystem"]
            assert any(m["mountPath"] == "/tmp" and m["name"] in scratch for m in c["volumeMounts"]), c["name"]


def test_rayservice_sets_no_field_kuberay_no_longer_reads():
    """serviceUnhealthySecondThreshold and deploymentUnhealthySecondThreshold are deprecated and ignored since
    KubeRay 1.1: a manifest setting them promises an effect that does not happen."""
    spec = yaml.safe_load((ROOT / "deploy" / "rayservice.yaml").read_text())["spec"]
    assert not {"serviceUnhealthySecondThreshold", "deploymentUnhealthySecondThreshold"} & set(spec)


def test_rayservice_nodes_share_rays_own_token_from_a_secret():
    """Every Ray container runs with RAY_AUTH_MODE=token and the one RAY_AUTH_TOKEN of a Secret, so the GCS,
    raylets, dashboard and metrics export refuse clients without it, and every node can join."""
    cluster = yaml.safe_load((ROOT / "deploy" / "rayservice.yaml").read_text())["spec"]["rayClusterConfig"]
    templates = [cluster["headGroupSpec"]["template"], *(g["template"] for g in cluster["workerGroupSpecs"])]
    for template in templates:
        for c in template["spec"]["containers"]:
            env = {e["name"]: e for e in c["env"]}
            assert env["RAY_AUTH_MODE"]["value"] == "token", c["name"]
            assert env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"] == {"name": "planner-ray-auth",
                                                                          "key": "auth_token"}, c["name"]
