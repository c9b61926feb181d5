"""Policy servers as subprocesses, for the RobotClient tests and benchmark:

- `LeRobotServer`: LeRobot 0.6.1's own `policy_server` (through
  policy_server_launcher.py, which only patches what it loads), on a free port.
- `VlaServeServer`: `vla-serve serve --model DIR --http-addr 127.0.0.1:0
  --grpc-addr 127.0.0.1:0 [extra args]`; the addresses come from its stderr lines
  "HTTP listening on ADDR" and "gRPC listening on ADDR".

Both are context managers; `.address` is what a RobotClient's `server_address` takes.
Their output goes to a log file (`.log_path`); `.log_tail()` reads its end.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import lerobot_offline

HERE = Path(__file__).resolve().parent
LAUNCHER = HERE / "policy_server_launcher.py"
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def vla_serve_binary() -> str:
    """$VLA_SERVE_BIN, else the repository's target/debug/vla-serve; fails the test when
    neither is there."""
    import pytest

    path = os.environ.get("VLA_SERVE_BIN") or str(HERE.parents[1] / "target" / "debug" / "vla-serve")
    if not os.path.exists(path):
        pytest.fail(f"no vla-serve binary at {path}: run `cargo build` or set VLA_SERVE_BIN")
    return path


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_accepting(host: str, port: int, proc: subprocess.Popen, timeout_s: float, what: str, log) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode} before listening:\n{log()}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"{what} did not accept connections on {host}:{port} in {timeout_s}s:\n{log()}")


class _Proc:
    proc: subprocess.Popen | None = None
    log_path: Path
    name = "server"

    def log_tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


class LeRobotServer(_Proc):
    """LeRobot's policy_server on `host:port` (a free port by default)."""

    name = "LeRobot policy_server"

    def __init__(self, *, host: str = "127.0.0.1", port: int | None = None, fps: int = 30,
                 inference_latency: float = 0.0, obs_queue_timeout: float = 1.0, torch_threads: int = 0,
                 tokenizer: str | Path | None = None, python: str = sys.executable, workdir: str | Path | None = None,
                 nice: int = 0, start_timeout_s: float = 180.0, extra_env: dict | None = None):
        self.host, self.port = host, port or free_port(host)
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="lerobot-policy-server-"))
        self.log_path = self.workdir / "server.log"
        self.cmd = [python, str(LAUNCHER)]
        if tokenizer:
            self.cmd += ["--tokenizer", str(tokenizer)]
        if torch_threads:
            self.cmd += ["--torch-threads", str(torch_threads)]
        self.cmd += ["--", f"--host={host}", f"--port={self.port}", f"--fps={fps}",
                     f"--inference_latency={inference_latency}", f"--obs_queue_timeout={obs_queue_timeout}"]
        if nice:
            self.cmd = ["nice", "-n", str(nice), *self.cmd]
        self.env = lerobot_offline.set_offline_env(dict(os.environ))
        self.env["PYTHONUNBUFFERED"] = "1"
        self.env.update(extra_env or {})
        self.start_timeout_s = start_timeout_s

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def start(self) -> "LeRobotServer":
        log = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.cmd, cwd=self.workdir, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        log.close()
        wait_accepting(self.host, self.port, self.proc, self.start_timeout_s, self.name, self.log_tail)
        return self


class VlaServeServer(_Proc):
    """`BIN serve --model DIR --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 *extra_args`."""

    name = "vla-serve"
    LISTEN = re.compile(r"(HTTP|gRPC) listening on (\S+)")

    def __init__(self, binary: str | Path, model: str | Path, extra_args: list[str] | tuple = (), *,
                 nice: int = 0, start_timeout_s: float = 180.0, workdir: str | Path | None = None,
                 extra_env: dict | None = None):
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="vla-serve-"))
        self.log_path = self.workdir / "server.log"
        # It runs in a scratch directory: make local paths absolute (a preset name stays as is).
        binary = Path(binary).resolve() if Path(binary).exists() else binary
        model = Path(model).resolve() if Path(model).exists() else model
        self.cmd = [str(binary), "serve", "--model", str(model), "--http-addr", "127.0.0.1:0",
                    "--grpc-addr", "127.0.0.1:0", *map(str, extra_args)]
        if nice:
            self.cmd = ["nice", "-n", str(nice), *self.cmd]
        self.env = dict(os.environ)
        self.env.setdefault("NO_COLOR", "1")
        self.env.update(extra_env or {})
        self.start_timeout_s = start_timeout_s
        self.http_address: str | None = None
        self.grpc_address: str | None = None

    def failure_reason(self) -> str:
        """The cause anyhow printed ("Caused by:" and the line after), else the last line."""
        lines = [ANSI.sub("", x).strip() for x in self.log_tail(20000).splitlines() if x.strip()]
        for i, line in enumerate(lines):
            if line.startswith("Caused by:") and i + 1 < len(lines):
                return lines[i + 1]
        errors = [x for x in lines if x.startswith("Error")]
        return errors[-1] if errors else (lines[-1] if lines else f"exit status {self.proc.poll()}")

    @property
    def address(self) -> str:
        assert self.grpc_address, "not started"
        return self.grpc_address

    def start(self) -> "VlaServeServer":
        # Its log goes to stderr; stdout is read too, in case.
        self.proc = subprocess.Popen(self.cmd, cwd=self.workdir, env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, errors="replace")
        found: dict[str, str] = {}
        ready = threading.Event()
        log = open(self.log_path, "w")

        def pump():  # copies stderr to the log, noting the two addresses
            for line in self.proc.stdout:
                log.write(line)
                log.flush()
                m = self.LISTEN.search(ANSI.sub("", line))
                if m:
                    found[m.group(1)] = m.group(2)
                    if len(found) == 2:
                        ready.set()
            log.close()
            ready.set()

        threading.Thread(target=pump, daemon=True).start()
        if not ready.wait(self.start_timeout_s) or len(found) < 2:
            self.stop()
            time.sleep(0.2)  # let the pump finish the log
            raise RuntimeError(f"vla-serve did not start listening ({self.failure_reason()}):\n{self.log_tail()}")
        self.http_address, self.grpc_address = found["HTTP"], found["gRPC"]
        host, port = self.grpc_address.rsplit(":", 1)
        wait_accepting(host.strip("[]"), int(port), self.proc, 30, self.name, self.log_tail)
        return self
