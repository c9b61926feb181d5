"""A vla-serve server (the `tiny` model) on free loopback ports for each test module."""

from __future__ import annotations

import os
import pathlib
import re
import signal
import subprocess
import threading
import urllib.request

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]


def server_binary() -> str:
    path = os.environ.get("VLA_SERVE_BIN") or str(REPO / "target" / "debug" / "vla-serve")
    if not os.path.exists(path):
        pytest.fail(f"no vla-serve binary at {path}: run `cargo build` or set VLA_SERVE_BIN")
    return path


class Server:
    def __init__(self, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [server_binary(), "serve", "--model", "tiny", "--http-addr", "127.0.0.1:0",
             "--grpc-addr", "127.0.0.1:0", *extra],
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "NO_COLOR": "1", "RUST_LOG": "info"},
        )
        self.log: list[str] = []
        addrs = {}
        for line in self.proc.stderr:
            self.log.append(line)
            m = re.search(r"(HTTP|gRPC) listening on (\S+)", line)
            if m:
                addrs[m.group(1)] = m.group(2)
            if len(addrs) == 2:
                break
        if len(addrs) != 2:
            raise RuntimeError("the server did not start:\n" + "".join(self.log))
        # Keep reading the log so the server never blocks on a full pipe.
        threading.Thread(target=lambda: self.log.extend(self.proc.stderr), daemon=True).start()
        self.http_host, http_port = addrs["HTTP"].rsplit(":", 1)
        self.http_port = int(http_port)
        self.grpc_host, grpc_port = addrs["gRPC"].rsplit(":", 1)
        self.grpc_port = int(grpc_port)

    def metrics(self) -> str:
        url = f"http://{self.http_host}:{self.http_port}/metrics"
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.read().decode()

    def alive(self) -> bool:
        url = f"http://{self.http_host}:{self.http_port}/healthz"
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.read() == b"OK\n"

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    assert s.stop() == 0, "".join(s.log)


@pytest.fixture(scope="module")
def keyed_server():
    s = Server("--api-key", "s3cret")
    yield s
    assert s.stop() == 0, "".join(s.log)
