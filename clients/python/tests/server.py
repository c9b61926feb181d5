"""Starts the vla-serve binary (the `tiny` model) on free loopback ports; shared by the
Python client tests and the deploy tests."""

from __future__ import annotations

import os
import pathlib
import re
import signal
import socket
import subprocess
import threading
import time
import urllib.request

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]


def binary(name: str) -> str:
    """A workspace binary: $VLA_SERVE_BIN / $VLA_LOAD_BIN, else target/debug."""
    env = {"vla-serve": "VLA_SERVE_BIN", "vla-load": "VLA_LOAD_BIN"}[name]
    path = os.environ.get(env) or str(REPO / "target" / "debug" / name)
    if not os.path.exists(path):
        pytest.fail(f"no {name} binary at {path}: run `cargo build --workspace` or set {env}")
    return path


def free_port() -> int:
    """A loopback port nothing listens on now (for helpers that cannot take port 0)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(condition, timeout: float, what, every: float = 0.05):
    """Polls `condition` until it returns something truthy (and returns that), failing the
    test with `what` (a string, or a function giving one) after `timeout` seconds: tests
    wait on the event, never a fixed time."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")
        time.sleep(every)


def server_binary() -> str:
    return binary("vla-serve")


class Server:
    def __init__(self, *extra: str, model: str = "tiny") -> None:
        self.proc = subprocess.Popen(
            [server_binary(), "serve", "--model", model, "--http-addr", "127.0.0.1:0",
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

    def kill(self) -> None:
        """As a crash: no drain."""
        self.proc.kill()
        self.proc.wait(timeout=30)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=30)
