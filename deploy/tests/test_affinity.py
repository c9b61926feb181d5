"""Three replicas behind nginx (deploy/nginx/vla-serve.conf) with session affinity, load
from vla-load, and one replica killed mid-run."""

import json
import pathlib
import re
import shutil
import socket
import subprocess
import time

import pytest

from server import Server, binary, free_port, wait_for

DEPLOY = pathlib.Path(__file__).resolve().parents[1]
SESSIONS = 12


def nginx_config(replicas: list[Server], grpc_port: int, http_port: int, tmp: pathlib.Path) -> str:
    """The documented config with this test's ports, temp paths and logs under `tmp`."""
    text = (DEPLOY / "nginx" / "vla-serve.conf").read_text()
    grpc_servers = "".join(f"        server 127.0.0.1:{r.grpc_port} max_fails=1 fail_timeout=30s;\n" for r in replicas)
    http_servers = "".join(f"        server 127.0.0.1:{r.http_port} max_fails=1 fail_timeout=30s;\n" for r in replicas)
    text = re.sub(r"(upstream vla_grpc \{\n\s+hash[^\n]*\n)(?:\s+server [^\n]*\n)+", lambda m: m.group(1) + grpc_servers, text)
    text = re.sub(r"(upstream vla_http \{\n\s+hash[^\n]*\n)(?:\s+server [^\n]*\n)+", lambda m: m.group(1) + http_servers, text)
    text = text.replace("listen 50050 http2;", f"listen 127.0.0.1:{grpc_port} http2;")
    text = text.replace("listen 8080;", f"listen 127.0.0.1:{http_port};")
    text = text.replace("worker_processes auto;", "worker_processes 1;")
    temp = "".join(f"    {k}_temp_path {tmp / k};\n" for k in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
    text = text.replace("http {\n", f"http {{\n    access_log off;\n{temp}", 1)
    assert f"127.0.0.1:{replicas[0].grpc_port}" in text, "the config's upstream block changed shape"
    return text


def closed_sessions(r: Server) -> float:
    m = re.search(r'^vla_sessions_evicted_total\{reason="closed"\} (\S+)$', r.metrics(), re.M)
    return float(m.group(1)) if m else 0.0


def grpc_ok(r: Server) -> float:
    m = re.search(r'^vla_requests_total\{transport="grpc",outcome="ok"\} (\S+)$', r.metrics(), re.M)
    return float(m.group(1)) if m else 0.0


def connects(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        return True
    except OSError:
        return False


def run_load(addr: str, prefix: str, out: pathlib.Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [binary("vla-load"), "--addr", addr, "--sessions", str(SESSIONS), "--session-prefix", prefix,
         "--quiet", "--json", str(out), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def segments(chunks: list[int]) -> list[list[int]]:
    """Chunk indices split where the session restarted cold (index back to 0)."""
    out: list[list[int]] = []
    for c in chunks:
        if c == 0 or not out:
            out.append([])
        out[-1].append(c)
    return out


def test_sessions_stick_to_replicas_and_move_once_when_one_dies(tmp_path):
    nginx = shutil.which("nginx") or ("/usr/sbin/nginx" if pathlib.Path("/usr/sbin/nginx").exists() else None)
    if nginx is None:
        pytest.fail("needs nginx (Debian: apt-get install nginx)")
    replicas = [Server() for _ in range(3)]
    grpc_port, http_port = free_port(), free_port()
    (tmp_path / "nginx.conf").write_text(nginx_config(replicas, grpc_port, http_port, tmp_path))
    proxy = subprocess.Popen(
        [nginx, "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf"),
         "-g", f"daemon off; pid {tmp_path / 'nginx.pid'}; error_log {tmp_path / 'error.log'};"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        wait_for(lambda: connects(grpc_port), 10, "nginx to listen")
        addr = f"http://127.0.0.1:{grpc_port}"

        # Find session ids that hash onto all three replicas (the ring depends on the
        # replicas' random ports): a short probe run per candidate prefix.
        prefix, spread = None, None
        for attempt in range(6):
            before = [closed_sessions(r) for r in replicas]
            probe = run_load(addr, f"p{attempt}", tmp_path / "probe.json", "--requests", "1")
            assert probe.wait(timeout=120) == 0, probe.stdout.read()
            spread = [int(closed_sessions(r) - b) for r, b in zip(replicas, before)]
            assert sum(spread) == SESSIONS, spread
            if all(n > 0 for n in spread):
                prefix = f"p{attempt}"
                break
        assert prefix, f"no prefix spread {SESSIONS} sessions over 3 replicas: {spread}"

        out = tmp_path / "load.json"
        served = [grpc_ok(r) for r in replicas]
        load = run_load(addr, prefix, out, "--duration-secs", "8")
        started = time.time()
        # Kill once every session has run a full and a reuse chunk on its replica, so the
        # sessions that move have a cache to lose.
        wait_for(
            lambda: all(grpc_ok(r) - b >= 2 * n for r, b, n in zip(replicas, served, spread)),
            60, "every session to run two chunks",
        )
        replicas[0].kill()
        killed_s = time.time() - started
        assert load.wait(timeout=120) == 0, load.stdout.read()
        report = json.loads(out.read_text())
    finally:
        proxy.terminate()
        proxy.wait(timeout=30)
        for r in replicas[1:]:
            r.stop()

    by_session: dict[int, list[dict]] = {}
    for s in report["samples"]:
        by_session.setdefault(s["session"], []).append(s)
    moved, failed, unaffected_failed = [], 0, 0
    for session, samples in sorted(by_session.items()):
        ok = [s["server"] for s in samples if s["server"]]
        errors = [s for s in samples if s["error"]]
        failed += len(errors)
        segs = segments([s["chunk_index"] for s in ok])
        for seg in segs:
            # Affinity: within a replica the chunk index runs on and full / reuse alternate.
            assert seg == list(range(len(seg))), f"session {session}: chunk indices {seg}"
        kinds = [(s["chunk_index"], s["reuse"]) for s in ok]
        assert all(reuse == (i % 2 == 1) for i, reuse in kinds), f"session {session}: {kinds}"
        assert len(segs) <= 2, f"session {session} restarted cold {len(segs) - 1} times"
        if len(segs) == 2:
            moved.append(session)
            # It moved because of the kill: its cold restart was sent after it (the load
            # tester's clock starts a little after `started`, so its times only read lower).
            cold = sorted(s["sent_s"] for s in samples if s["server"] and s["server"]["chunk_index"] == 0)
            restart = {"sent_s": cold[1]}
            assert restart["sent_s"] > killed_s - 1.0, (session, restart["sent_s"], killed_s)
        elif errors:
            unaffected_failed += len(errors)
    print(
        f"\nreplicas 3, sessions {SESSIONS}, spread {spread}, requests {report['requests']}, "
        f"ok {report['ok']}, moved sessions {len(moved)} {moved}, failed requests {failed}, "
        f"full / reuse chunks {report['full_chunks']} / {report['reuse_chunks']}, errors {report['errors']}"
    )
    assert len(moved) == spread[0], "exactly the killed replica's sessions moved, once each"
    assert unaffected_failed == 0, "no request of an unaffected session failed"
    assert failed <= len(moved), "at most the requests in flight at the kill failed"
