"""The README's examples, run as written against a real server with the demo policy (the
README's first command serves it): every ```python block, and the `curl` lines of its
shell blocks.

The examples talk to the ports the README's first command listens on (8000 for HTTP and
the openpi websocket, 50051 for gRPC). The test server listens on free ports instead, so
each example gets a plain textual replace before it runs: `port=8000` and `port=50051` in
the Python blocks, `localhost:8000` in the curl lines. Nothing else is changed. A Python
block's `print(...)  # EXPECTED...` lines say what they print: each printed line must be
the start of its comment."""

from __future__ import annotations

import json
import pathlib
import re
import shutil
import subprocess
import sys

import pytest

from server import REPO, Server

README = REPO / "README.md"


def fenced_blocks(language: str) -> list[str]:
    """The README's fenced code blocks of `language`, in order, dedented to the fence."""
    blocks = []
    for m in re.finditer(rf"^( *)```{language}\n(.*?)^\1```$", README.read_text(), re.M | re.S):
        indent = len(m.group(1))
        blocks.append("".join(line[indent:] for line in m.group(2).splitlines(keepends=True)))
    return blocks


PYTHON_BLOCKS = fenced_blocks("python")


@pytest.fixture(scope="module")
def demo_server():
    s = Server(model="demo")
    yield s
    assert s.stop() == 0, "".join(s.log)


def expected_prints(block: str) -> list[str]:
    """The comments of a block's `print(...)  # ...` lines: what each print starts with."""
    return [m.group(1).strip() for m in re.finditer(r"^\s*print\(.*\)\s+#\s*(.+)$", block, re.M)]


def with_test_ports(block: str, server: Server) -> str:
    # A plain textual replace of the README's ports by the test server's (see above).
    return block.replace("port=8000", f"port={server.http_port}").replace(
        "port=50051", f"port={server.grpc_port}"
    )


def test_the_readme_has_its_python_examples():
    assert len(PYTHON_BLOCKS) >= 2, "the README lost its Python examples"
    for block in PYTHON_BLOCKS:
        assert "port=8000" in block or "port=50051" in block, block
        assert expected_prints(block), f"no `print(...)  # expected` line in:\n{block}"
    assert any("openpi_client" in b for b in PYTHON_BLOCKS), "the README lost its openpi snippet"


def block_id(block: str) -> str:
    """A block's name in the test ids: the module it imports from (`openpi_client`, `vla_serve`)."""
    m = re.search(r"^from (\S+) import", block, re.M)
    return m.group(1) if m else "python"


@pytest.mark.parametrize("index", range(len(PYTHON_BLOCKS)), ids=[block_id(b) for b in PYTHON_BLOCKS])
def test_a_readme_python_block_runs_and_prints_what_it_says(index, demo_server, tmp_path):
    block = PYTHON_BLOCKS[index]
    run = subprocess.run(
        [sys.executable, "-c", with_test_ports(block, demo_server)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, f"{block}\nstdout:\n{run.stdout}\nstderr:\n{run.stderr}"
    printed = run.stdout.splitlines()
    expected = expected_prints(block)
    assert len(printed) == len(expected), (printed, expected)
    for got, comment in zip(printed, expected):
        assert got.strip() and comment.startswith(got.strip()), f"printed {got!r}, the README says {comment!r}"


def curl_lines() -> list[str]:
    """The shell blocks' lines that start with `curl` against localhost:8000, and the
    `python3 -c` lines that write the files they send (in README order)."""
    lines = []
    for block in fenced_blocks("sh"):
        block_lines = block.splitlines()
        if not any(l.startswith("curl ") and "localhost:8000" in l for l in block_lines):
            continue
        lines += [l for l in block_lines if (l.startswith("curl ") and "localhost:8000" in l) or l.startswith("python3 -c ")]
    return lines


@pytest.mark.skipif(shutil.which("curl") is None, reason="no curl on PATH")
def test_the_readme_curl_lines_answer(demo_server, tmp_path):
    lines = curl_lines()
    assert sum(l.startswith("curl ") for l in lines) >= 3, lines
    answers = {}
    for line in lines:
        # The README's HTTP port, textually replaced by the test server's.
        line = line.replace("localhost:8000", f"localhost:{demo_server.http_port}")
        if line.startswith("python3 -c "):
            line = sys.executable + line[len("python3"):]
        run = subprocess.run(["bash", "-c", line], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, f"{line}\nstdout:\n{run.stdout}\nstderr:\n{run.stderr}"
        answers[line] = run.stdout
    by_route = {re.search(r"localhost:\d+(\S*)", l).group(1): out for l, out in answers.items() if l.startswith("curl ")}
    assert by_route["/healthz"] == "OK\n"
    assert json.loads(by_route["/v1/metadata"])["model"]["name"] == "demo"
    act = json.loads(by_route["/v1/sessions/robot-1/act"])
    assert "error" not in act, act
    assert len(act["actions"]) == 10 and all(len(a) == 4 for a in act["actions"]), act["actions"]


def grpc_call_lines() -> list[str]:
    """The shell blocks' `vla-serve-call` lines (the README's gRPC calls without grpcurl)."""
    return [l for block in fenced_blocks("sh") for l in block.splitlines() if l.startswith(".venv/bin/vla-serve-call ")]


def test_the_readme_grpc_calls_without_grpcurl_answer(demo_server, tmp_path):
    lines = grpc_call_lines()
    assert len(lines) >= 4, lines
    answers = {}
    for line in lines:
        # The installed script, run as its module from this interpreter, with the test
        # server's gRPC port in place of the README's default 50051.
        line = line.replace(".venv/bin/vla-serve-call",
                            f"{sys.executable} -m vla_serve.grpc_call --port {demo_server.grpc_port}", 1)
        run = subprocess.run(["bash", "-c", line], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, f"{line}\nstdout:\n{run.stdout}\nstderr:\n{run.stderr}"
        answers[line.split()[-1]] = run.stdout
    assert "vla.v1.PolicyService/Act\n" in answers["list"]
    meta = json.loads(answers["GetMetadata"])
    assert meta["model"] == "demo" and meta["cameras"][0] == "observation.images.scene"
    act = json.loads(answers["Act"])
    assert act["session_id"] == "robot-1" and len(act["actions"]) == 10 and all(len(a) == 4 for a in act["actions"])
    assert json.loads(answers["grpc.health.v1.Health/Check"]) == {"status": "SERVING"}
