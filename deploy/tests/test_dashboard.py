"""The Grafana dashboard against a real Prometheus scraping a real vla-serve."""

import json
import pathlib
import re
import shutil
import subprocess
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest

from server import Server, free_port, wait_for
from vla_serve import PolicyClient

DEPLOY = pathlib.Path(__file__).resolve().parents[1]
DASHBOARD = DEPLOY / "grafana" / "vla-serve.json"


def dashboard_exprs() -> list[tuple[str, str]]:
    dash = json.loads(DASHBOARD.read_text())
    return [(p["title"], t["expr"]) for p in dash["panels"] for t in p["targets"]]


def test_dashboard_shape():
    dash = json.loads(DASHBOARD.read_text())
    assert any(v["type"] == "datasource" for v in dash["templating"]["list"])
    for p in dash["panels"]:
        assert p["datasource"]["uid"] == "${datasource}", p["title"]
    exprs = " ".join(e for _, e in dashboard_exprs())
    assert "rate(" in exprs and "$__rate_interval" in exprs
    for stage_panel in ("p50 per stage", "p90 per stage", "p99 per stage"):
        assert any(t == stage_panel for t, _ in dashboard_exprs())


def query(port: int, expr: str) -> dict:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.load(r)


def test_every_dashboard_query_returns_data(tmp_path):
    prometheus = shutil.which("prometheus")
    if prometheus is None:
        pytest.fail("needs the `prometheus` server on PATH (Debian: apt-get install prometheus)")
    server = Server()
    prom = None
    try:
        target = f"{server.http_host}:{server.http_port}"
        text = (DEPLOY / "prometheus" / "prometheus.yml").read_text()
        text = text.replace("scrape_interval: 5s", "scrape_interval: 1s").replace("localhost:8000", target)
        (tmp_path / "prometheus.yml").write_text(text)
        port = free_port()
        prom = subprocess.Popen(
            [prometheus, f"--config.file={tmp_path / 'prometheus.yml'}", f"--storage.tsdb.path={tmp_path / 'data'}",
             f"--web.listen-address=127.0.0.1:{port}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        # Load over gRPC with two sessions, and an openpi-style websocket-free HTTP check.
        rng = np.random.default_rng(0)
        with PolicyClient(server.grpc_host, server.grpc_port) as c:
            deadline = time.time() + 8
            # Both robots ask for real-time chunking (estimated at 20 Hz); one measures the
            # boundary jump without guidance, so both statuses have series.
            rtc = {"dash-a": {"hz": 20.0}, "dash-b": {"hz": 20.0, "guidance": False}}
            while time.time() < deadline:
                for session in ("dash-a", "dash-b"):
                    img = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
                    c.act({"base_0_rgb": img}, [0.0], "go", session=session, rtc=rtc[session])
                time.sleep(0.05)
            c.close_session("dash-a")
        metrics = server.metrics()
        # Every metric the dashboard names exists in /metrics.
        names = set(re.findall(r"\b(vla_[a-z_]+)", " ".join(e for _, e in dashboard_exprs())))
        for name in names:
            assert re.search(rf"^{name}(\{{| )", metrics, re.M), f"{name} missing from /metrics"
        # Once Prometheus has scraped the load, every panel query returns data.
        def empty_panels() -> list[str]:
            empty = []
            for title, expr in dashboard_exprs():
                e = expr.replace("$__rate_interval", "15s")
                r = query(port, e)
                assert r["status"] == "success", (title, e, r)
                if not r["data"]["result"]:
                    empty.append(f"{title!r}: {e}")
            return empty

        last: list[str] = []

        def all_panels_have_data() -> bool:
            last[:] = empty_panels()
            return not last

        wait_for(all_panels_have_data, 30, lambda: f"data in every panel; still empty: {last}", every=0.5)
        print(f"{len(dashboard_exprs())} dashboard queries returned data")
    finally:
        if prom is not None:
            prom.terminate()
            prom.wait(timeout=30)
        server.stop()
