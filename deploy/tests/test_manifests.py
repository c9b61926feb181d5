"""The Kubernetes manifests: schema-valid, lint-clean YAML, and consistent with each other
(labels, ports, the session-affinity routing, the GPU Deployment against the CPU one, the
model volume, the autoscaler's metric)."""

import copy
import os
import pathlib
import re
import shutil
import subprocess
import sys

import yaml

DEPLOY = pathlib.Path(__file__).resolve().parents[1]
# `kubectl apply -f deploy/k8s/`: the CPU setup. gpu/ and model/ are applied apart.
K8S = sorted((DEPLOY / "k8s").glob("*.yaml"))
ALL_K8S = sorted((DEPLOY / "k8s").rglob("*.yaml"))


def tool(name: str) -> str:
    path = shutil.which(name) or str(pathlib.Path(sys.executable).parent / name)
    assert pathlib.Path(path).exists(), f"{name} is not installed (pip install {name})"
    return path


def docs(files=K8S) -> dict:
    out = {}
    for f in files:
        for d in yaml.safe_load_all(f.read_text()):
            out[(d["kind"], d["metadata"]["name"])] = d
    return out


def test_manifests_match_the_kubernetes_schemas():
    r = subprocess.run([tool("kubernetes-validate"), "--strict", *map(str, ALL_K8S)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    documents = sum(1 for f in ALL_K8S for _ in yaml.safe_load_all(f.read_text()))
    # The PodMonitor has no published schema (it is checked against the Deployment below).
    assert r.stdout.count("passed") >= documents - 1, r.stdout
    for sub in ("gpu", "model"):
        assert f"k8s/{sub}/" in r.stdout, r.stdout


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


def containers(pod_spec: dict) -> list[dict]:
    return pod_spec.get("initContainers", []) + pod_spec["containers"]


def test_the_gpu_deployment_is_the_cpu_one_on_a_gpu():
    cpu = docs()[("Deployment", "vla-serve")]
    gpu = docs([DEPLOY / "k8s" / "gpu" / "deployment.yaml"])[("Deployment", "vla-serve")]
    g = gpu["spec"]["template"]["spec"]
    c = g["containers"][0]
    assert c["image"].endswith("-cuda"), c["image"]
    assert c["args"] == ["serve", "--device", "cuda"]
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"} in g["tolerations"]
    # The init container asks for no GPU and sees none.
    init = g["initContainers"][0]
    assert "resources" not in init
    assert {"name": "NVIDIA_VISIBLE_DEVICES", "value": "void"} in init["env"]

    # Everything else (name, labels, ports, probes, drain, model volume) is the CPU
    # Deployment's, so the Services, Envoy, the PodMonitor and the HPA serve it as they are.
    def common(d: dict) -> dict:
        d = copy.deepcopy(d)
        spec = d["spec"]["template"]["spec"]
        spec.pop("tolerations", None)
        for k in containers(spec):
            for key in ("image", "args", "resources", "env"):
                if k["name"] == "wait-for-model" or key != "env":
                    k.pop(key, None)
        return d

    assert common(gpu) == common(cpu)


def test_every_image_is_the_one_the_build_script_pushes():
    def built(*flags: str) -> str:
        r = subprocess.run([str(DEPLOY / "build-image.sh"), "--dry-run", *flags], capture_output=True, text=True,
                           env={**os.environ, "REGISTRY": "registry.example.com/robotics"})
        assert r.returncode == 0, r.stdout + r.stderr
        image = r.stdout.strip().splitlines()[-1].removeprefix("image: ")
        assert f"docker build -f {DEPLOY}/Dockerfile{'.cuda' if flags else ''} -t {image} " in r.stdout, r.stdout
        push = subprocess.run([str(DEPLOY / "build-image.sh"), "--dry-run", "--push", *flags], capture_output=True,
                              text=True, env={**os.environ, "REGISTRY": "registry.example.com/robotics"})
        assert f"docker push {image}" in push.stdout, push.stdout
        return image

    cpu, cuda = built(), built("--cuda")
    version = re.search(r'^version = "(.+)"$', (DEPLOY.parent / "Cargo.toml").read_text(), re.M).group(1)
    assert (cpu, cuda) == (f"registry.example.com/robotics/vla-serve:{version}",
                           f"registry.example.com/robotics/vla-serve:{version}-cuda")
    seen = set()
    for f in ALL_K8S:
        for d in yaml.safe_load_all(f.read_text()):
            if d["kind"] not in ("Deployment", "Job", "Pod") or d["metadata"]["name"] == "vla-serve-router":
                continue
            template = d if d["kind"] == "Pod" else d["spec"]["template"]
            for k in containers(template["spec"]):
                want = cuda if f.parent.name == "gpu" else cpu
                assert k["image"] == want, f"{f.name}: {k['name']} runs {k['image']}, the build script pushes {want}"
                seen.add(f.relative_to(DEPLOY).as_posix())
    assert {"k8s/deployment.yaml", "k8s/gpu/deployment.yaml", "k8s/model/loader.yaml", "k8s/model/export-job.yaml"} <= seen


def test_the_model_volume_is_filled_before_the_server_starts():
    d = docs()
    assert d[("PersistentVolumeClaim", "vla-models")]["spec"]["accessModes"] == ["ReadWriteMany"]
    for dep in (d[("Deployment", "vla-serve")], docs([DEPLOY / "k8s" / "gpu" / "deployment.yaml"])[("Deployment", "vla-serve")]):
        spec = dep["spec"]["template"]["spec"]
        server = spec["containers"][0]
        model = next(e["value"] for e in server["env"] if e["name"] == "VLA_MODEL")
        init = spec["initContainers"][0]
        assert init["name"] == "wait-for-model"
        script = init["command"][-1]
        assert f"[ -f {model}/config.json ]" in script and "load-model.sh" in script, script
        for k in (server, init):
            mount = k["volumeMounts"][0]
            assert mount["readOnly"] and model.startswith(mount["mountPath"] + "/")
        assert spec["securityContext"]["fsGroup"] == spec["securityContext"]["runAsUser"]
    # The loader and the export Job mount the same claim writable.
    model = docs(sorted((DEPLOY / "k8s" / "model").glob("*.yaml")))
    for kind, name in (("Pod", "vla-models-loader"), ("Job", "vla-models-export")):
        obj = model[(kind, name)]
        spec = obj["spec"] if kind == "Pod" else obj["spec"]["template"]["spec"]
        assert spec["volumes"][0]["persistentVolumeClaim"]["claimName"] == "vla-models"
        assert not spec["containers"][0]["volumeMounts"][0].get("readOnly")
    job = model[("Job", "vla-models-export")]["spec"]["template"]["spec"]["containers"][0]["command"][-1]
    assert "vla-serve export --model small --out /models/model.new" in job and "mv /models/model.new /models/model" in job


def test_the_autoscaler_metric_has_its_adapter_rule():
    hpa = docs()[("HorizontalPodAutoscaler", "vla-serve")]["spec"]["metrics"][0]["pods"]["metric"]["name"]
    values = yaml.safe_load((DEPLOY / "prometheus" / "adapter-values.yaml").read_text())
    (rule,) = values["rules"]["custom"]
    assert rule["name"]["as"] == hpa and re.fullmatch(rule["name"]["matches"], hpa)
    assert rule["seriesQuery"].startswith(hpa + "{")
    assert rule["resources"]["overrides"] == {"namespace": {"resource": "namespace"}, "pod": {"resource": "pod"}}
    # The server exports that gauge (tests/test_dashboard.py scrapes the live names).
    assert f'"{hpa}"' in (DEPLOY.parent / "src" / "transport" / "metrics" / "mod.rs").read_text()
    monitor = docs()[("PodMonitor", "vla-serve")]
    assert monitor["apiVersion"] == "monitoring.coreos.com/v1"


FAKE_KUBECTL = """#!/bin/sh
echo "$*" >> "$KUBECTL_LOG"
"""


def run_loader(tmp_path: pathlib.Path, model: pathlib.Path) -> tuple[subprocess.CompletedProcess, list[str]]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "kubectl").write_text(FAKE_KUBECTL)
    (bin_dir / "kubectl").chmod(0o755)
    log = tmp_path / "kubectl.log"
    log.write_text("")
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "KUBECTL_LOG": str(log)}
    r = subprocess.run([str(DEPLOY / "load-model.sh"), str(model), "-n", "robots"], capture_output=True, text=True, env=env)
    return r, log.read_text().splitlines()


def test_load_model_copies_a_model_directory_through_the_loader_pod(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    r, calls = run_loader(tmp_path, empty)
    assert r.returncode == 1 and calls == []
    assert "has no config.json: not a model directory" in r.stderr
    r, calls = run_loader(tmp_path, tmp_path / "missing")
    assert r.returncode == 1 and "no directory" in r.stderr and calls == []

    model = tmp_path / "model"
    model.mkdir()
    for f in ("config.json", "model.safetensors"):
        (model / f).write_text("{}")
    r, calls = run_loader(tmp_path, model)
    assert r.returncode == 0, r.stdout + r.stderr
    assert all(c.startswith("-n robots ") for c in calls), calls
    verbs = [c.split()[2] for c in calls]
    assert verbs == ["apply", "wait", "exec", "cp", "exec", "delete"], calls
    assert calls[0].endswith("deploy/k8s/model/loader.yaml")
    assert calls[3] == f"-n robots cp {model} vla-models-loader:/models/model.new"
    assert "mv /models/model.new /models/model" in calls[4]
    assert calls[5].startswith("-n robots delete pod vla-models-loader")
