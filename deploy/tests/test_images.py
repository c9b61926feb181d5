"""The Dockerfiles, read as text (no Docker daemon here): the CUDA image builds with
`--features cuda` and runs from the CUDA runtime image it was built against, and both
images agree with the Kubernetes manifests (user, ports, model path)."""

import pathlib
import re

import yaml

DEPLOY = pathlib.Path(__file__).resolve().parents[1]


def stages(dockerfile: pathlib.Path) -> tuple[dict, list[tuple[str, str]]]:
    """The global ARG defaults, and each stage's (FROM image with ARGs substituted, its text)."""
    text = re.sub(r"\\\n", " ", dockerfile.read_text())
    lines = [l.strip() for l in text.splitlines() if l.strip() and not l.strip().startswith("#")]
    args, out = {}, []
    for line in lines:
        word, _, rest = line.partition(" ")
        if word == "ARG" and not out:
            name, _, default = rest.partition("=")
            args[name] = default
        elif word == "FROM":
            image = re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], rest.split(" AS ")[0])
            out.append((image, ""))
        elif out:
            out[-1] = (out[-1][0], out[-1][1] + line + "\n")
    return args, out


def deployment(path: str) -> dict:
    return yaml.safe_load((DEPLOY / "k8s" / path).read_text())["spec"]["template"]["spec"]


def runtime_matches(runtime: str, spec: dict) -> None:
    server = spec["containers"][0]
    m = re.search(r"useradd --uid (\d+)", runtime)
    assert m and int(m.group(1)) == spec["securityContext"]["runAsUser"]
    assert "USER vla" in runtime
    exposed = sorted(int(p) for p in re.search(r"^EXPOSE (.+)$", runtime, re.M).group(1).split())
    assert exposed == sorted(p["containerPort"] for p in server["ports"])
    assert "/readyz" in runtime and 'ENTRYPOINT ["vla-serve"]' in runtime


def test_the_cuda_image_builds_with_cuda_and_runs_on_its_runtime():
    args, built = stages(DEPLOY / "Dockerfile.cuda")
    (devel, build), (runtime_image, runtime) = built[-2:]
    assert devel == f"nvidia/cuda:{args['CUDA_VERSION']}-devel-{args['UBUNTU']}"
    assert runtime_image == f"nvidia/cuda:{args['CUDA_VERSION']}-runtime-{args['UBUNTU']}"
    assert re.match(r"1[23]\.\d+\.\d+$", args["CUDA_VERSION"]), "docs/gpu.md names CUDA 12.x or 13.x"
    assert "cargo build --release --features cuda --bin vla-serve" in build
    # No GPU at build time: the kernels' compute capability is given.
    assert re.search(r"ARG CUDA_COMPUTE_CAP=\d+", build) and "CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP}" in build
    assert "COPY --from=build /usr/local/bin/vla-serve /usr/local/bin/vla-serve" in runtime
    spec = deployment("gpu/deployment.yaml")
    runtime_matches(runtime, spec)
    env = {e["name"]: e["value"] for e in spec["containers"][0]["env"]}
    assert f"VLA_MODEL={env['VLA_MODEL']}" in runtime and "VLA_DEVICE=cuda" in runtime
    # The Rust toolchain is the CPU image's.
    _, cpu = stages(DEPLOY / "Dockerfile")
    assert built[0][0] == cpu[0][0]


def test_the_cpu_image_matches_the_manifests():
    _, built = stages(DEPLOY / "Dockerfile")
    (_, build), (_, runtime) = built
    assert "cargo build --release --bin vla-serve" in build
    runtime_matches(runtime, deployment("deployment.yaml"))


def test_each_dockerfile_leaves_build_outputs_out_of_its_context():
    for name in ("Dockerfile", "Dockerfile.cuda"):
        ignored = (DEPLOY / f"{name}.dockerignore").read_text().split()
        assert {"target", ".git", ".venv-*"} <= set(ignored), name
