"""The Kubernetes manifests: schema-valid, lint-clean YAML, and consistent with each other
(labels, ports, the session-affinity routing)."""

import pathlib
import shutil
import subprocess
import sys

import yaml

DEPLOY = pathlib.Path(__file__).resolve().parents[1]
K8S = sorted((DEPLOY / "k8s").glob("*.yaml"))


def tool(name: str) -> str:
    path = shutil.which(name) or str(pathlib.Path(sys.executable).parent / name)
    assert pathlib.Path(path).exists(), f"{name} is not installed (pip install {name})"
    return path


def docs() -> dict:
    out = {}
    for f in K8S:
        for d in yaml.safe_load_all(f.read_text()):
            out[(d["kind"], d["metadata"]["name"])] = d
    return out


def test_manifests_match_the_kubernetes_schemas():
    r = subprocess.run([tool("kubernetes-validate"), "--strict", *map(str, K8S)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("passed") >= 7, r.stdout


def test_yaml_is_lint_clean():
    r = subprocess.run([tool("yamllint"), "-c", str(DEPLOY / ".yamllint"), str(DEPLOY)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_probes_drain_and_routing_fit_together():
    d = docs()
    dep = d[("Deployment", "vla-serve")]
    pod = dep["spec"]["template"]
    c = pod["spec"]["containers"][0]
    env = {e["name"]: e["value"] for e in c["env"]}
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["grpc"]["port"] == ports["grpc"]
    pre_stop = int(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert pod["spec"]["terminationGracePeriodSeconds"] > pre_stop + int(env["VLA_DRAIN_SECS"])
    assert c["resources"]["requests"]["cpu"] and c["resources"]["requests"]["memory"]

    labels = pod["metadata"]["labels"]
    headless = d[("Service", "vla-serve-pods")]
    assert headless["spec"]["clusterIP"] == "None" and headless["spec"]["selector"].items() <= labels.items()
    monitor = d[("PodMonitor", "vla-serve")]
    assert monitor["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert monitor["spec"]["podMetricsEndpoints"][0]["port"] in ports
    hpa = d[("HorizontalPodAutoscaler", "vla-serve")]
    assert hpa["spec"]["scaleTargetRef"]["name"] == "vla-serve"
    assert hpa["spec"]["metrics"][0]["pods"]["metric"]["name"] == "vla_inflight_requests"

    envoy = yaml.safe_load(d[("ConfigMap", "vla-serve-router")]["data"]["envoy.yaml"])
    clusters = {c["name"]: c for c in envoy["static_resources"]["clusters"]}
    for name, port in (("vla_grpc", ports["grpc"]), ("vla_http", ports["http"])):
        cl = clusters[name]
        assert cl["lb_policy"] == "RING_HASH"
        addr = cl["load_assignment"]["endpoints"][0]["lb_endpoints"][0]["endpoint"]["address"]["socket_address"]
        assert (addr["address"], addr["port_value"]) == ("vla-serve-pods", port)
    for listener in envoy["static_resources"]["listeners"]:
        hcm = listener["filter_chains"][0]["filters"][0]["typed_config"]
        route = hcm["route_config"]["virtual_hosts"][0]["routes"][0]["route"]
        assert route["hash_policy"] == [{"header": {"header_name": "x-session-id"}}]
    assert "http2_protocol_options" in str(clusters["vla_grpc"])
