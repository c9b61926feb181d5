"""The status page in headless Chromium against a `tiny` server under load from vla-load
(gRPC) and an openpi websocket client: it asks for the API key, then draws every chart
and lists the sessions, reads on a phone, and follows the colour scheme. Then the page
given the numbers of a CPU serving a big model (one Act every few seconds, p99 spikes,
failed requests, anonymous sessions): what it draws and says of them.

Set VLA_STATUS_SCREENSHOTS=DIR to keep the screenshots, taken once half a minute is on
the charts, and one of the CPU minute (docs/operations.md shows the ones made so)."""

from __future__ import annotations

import copy
import json
import math
import os
import pathlib
import re
import shutil
import struct
import subprocess
import threading
import urllib.request

import numpy as np
import pytest

from cdp import Browser, find_chromium
from server import Server, binary, wait_for

KEY = "status-page-key"
ROBOTS = 3
RATE_HZ = 10
STAGES = ("queue", "decode", "vit", "llm", "action", "total")

# What the page shows, read from its DOM: the charts' drawn points (`data-points` on each
# chart's svg) and the session table's cells.
PAGE_STATE = """(() => {
  if (!document.body || !document.getElementById("dash")) return null;  // still loading
  const points = (box) => Number(box.querySelector("svg")?.dataset.points || 0);
  const bg = getComputedStyle(document.body).backgroundColor.match(/\\d+/g).map(Number);
  return {
    state: document.body.dataset.state,
    updates: Number(document.body.dataset.updates || 0),
    dashHidden: document.getElementById("dash").hidden,
    keyFormHidden: document.getElementById("key-form").hidden,
    title: document.getElementById("title").textContent,
    fps: parseFloat(document.getElementById("fps").textContent),
    fpsPoints: points(document.getElementById("chart-fps")),
    reusePoints: points(document.getElementById("chart-reuse")),
    stages: Object.fromEntries([...document.querySelectorAll("#stages > section")]
      .map((s) => [s.id.replace("stage-", ""), points(s)])),
    model: document.getElementById("model").textContent,
    sessions: [...document.querySelectorAll("#sessions tbody tr")]
      .map((tr) => [...tr.cells].map((td) => td.textContent)),
    overflow: document.documentElement.scrollWidth - window.innerWidth,
    luminance: (0.2126 * bg[0] + 0.7152 * bg[1] + 0.0722 * bg[2]) / 255,
  };
})()"""


@pytest.fixture(scope="module")
def chromium() -> str:
    path = find_chromium()
    if not path:
        pytest.fail("no Chromium found: ./run-tests installs Debian's `chromium` package; elsewhere "
                    "install Chromium or Chrome and set CHROMIUM=/path/to/it")
    return path


def openpi_loop(port: int, stop: threading.Event, errors: list) -> None:
    """One robot on the openpi websocket, LIBERO keys, until `stop`."""
    from openpi_client import websocket_client_policy

    try:
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=KEY)
        rng = np.random.default_rng(0)
        while not stop.is_set():
            policy.infer({
                "observation/image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                "observation/wrist_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
                "observation/state": rng.standard_normal(8),
                "prompt": "put the bowl on the plate",
            })
            stop.wait(1 / RATE_HZ)
    except Exception as e:  # reported by the test, which cannot see this thread's raise
        errors.append(e)


def session_rows(s: dict) -> list[list[str]]:
    return [r for r in s["sessions"] if len(r) == 7]


def has_data(s: dict, seconds: int) -> bool:
    """Every chart has `seconds` drawn and every client is in the table."""
    rows = session_rows(s)
    return (s["state"] == "live" and s["fpsPoints"] >= seconds and s["reusePoints"] >= seconds
            and all(s["stages"].get(k, 0) >= 2 * seconds for k in STAGES)  # p50 and p99 lines
            and sum(1 for r in rows if r[1] == "grpc" and int(r[2]) > 0) >= ROBOTS
            and any(r[1] == "ws" and int(r[2]) > 0 for r in rows))


def png_size(png: bytes) -> tuple[int, int]:
    assert png[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", png[16:24])


def test_the_status_page_draws_live_charts_and_sessions_under_load(chromium, tmp_path):
    server = Server("--api-key", KEY)
    base = f"http://127.0.0.1:{server.http_port}"
    load = subprocess.Popen(
        [binary("vla-load"), "--addr", f"http://127.0.0.1:{server.grpc_port}", "--api-key", KEY,
         "--sessions", str(ROBOTS), "--rate-hz", str(RATE_HZ), "--session-prefix", "robot",
         "--duration-secs", "180", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    stop, ws_errors = threading.Event(), []
    robot = threading.Thread(target=openpi_loop, args=(server.http_port, stop, ws_errors), daemon=True)
    robot.start()
    keep = os.environ.get("VLA_STATUS_SCREENSHOTS")
    seconds = 30 if keep else 3
    try:
        with Browser(chromium, tmp_path / "profile") as browser:
            laptop = browser.page(1200, 900)
            laptop.goto(base + "/")
            # Without the key the page asks for it and shows nothing.
            asked = wait_for(lambda: (s := laptop.eval(PAGE_STATE)) and s["state"] == "key" and s, 30,
                             "the page to ask for the API key")
            assert asked["dashHidden"] and not asked["keyFormHidden"]

            def live(page):
                def check():
                    if load.poll() is not None:
                        pytest.fail("vla-load ended early:\n" + load.stdout.read())
                    if ws_errors:
                        pytest.fail(f"the openpi client failed: {ws_errors[0]!r}")
                    s = page.eval(PAGE_STATE)
                    return s and has_data(s, seconds) and s
                return wait_for(check, 30 + 2 * seconds, lambda: f"charts and sessions on the page: {page.eval(PAGE_STATE)}",
                                every=0.25)

            # The key in the fragment (it never reaches the server's logs), given to the
            # open page as a user pasting it into the address bar would.
            laptop.goto(base + "/#key=" + KEY)
            s = live(laptop)
            assert s["keyFormHidden"] and not s["dashHidden"]
            assert s["title"].startswith("tiny") and "base_0_rgb" in s["model"]
            assert "cpu, f32" in s["model"]
            assert s["fps"] > 0
            rows = session_rows(s)
            # With the key given, the table names the sessions: vla-load's robot-0, …
            ids = " ".join(r[0] for r in rows)
            for i in range(ROBOTS):
                assert f"robot-{i}" in ids, rows
            ws_row = next(r for r in rows if r[1] == "ws")
            assert ws_row[6] == "open", "the websocket's session shows its open connection"
            assert all(r[5].endswith("B") for r in rows), "cache sizes in bytes"
            assert s["luminance"] > 0.8, "light by default"
            # The page keeps polling by itself.
            before = s["updates"]
            wait_for(lambda: laptop.eval("Number(document.body.dataset.updates)") >= before + 2, 10,
                     "two more updates")
            shot = laptop.screenshot(tmp_path / "status-page.png")
            width, height = png_size(shot)
            assert width == 1200 and height > 600 and len(shot) > 20_000

            phone = browser.page(390, 844, mobile=True, scale=2, dark=True)
            phone.goto(base + "/#key=" + KEY)
            s = live(phone)
            assert s["luminance"] < 0.2, "dark under prefers-color-scheme: dark"
            assert s["overflow"] <= 0, "nothing wider than a phone's screen (the table scrolls in its box)"
            phone_shot = phone.screenshot(tmp_path / "status-page-phone-dark.png", full_page=False)
            assert png_size(phone_shot) == (780, 1688)
            if keep:
                for name in ("status-page.png", "status-page-phone-dark.png"):
                    shutil.copy(tmp_path / name, pathlib.Path(keep) / name)
    finally:
        stop.set()
        load.kill()
        load.wait(timeout=30)
        robot.join(timeout=30)
        assert server.stop() == 0, "".join(server.log)


def spiky(real: dict) -> dict:
    """`real` (a /v1/stats answer) with a minute as a CPU serves a big model: an Act every
    3 s, p50 about 2 s, p99 twice that but one second 100 times it, and the last second
    unlike the minute; 3 failed requests; three anonymous sessions listed by recency."""
    s = copy.deepcopy(real)
    w, n = s["window"], 60
    w["span_secs"] = w["covered_secs"] = n
    p50 = [2000.0 + i if i % 3 == 0 else None for i in range(n)]
    p99 = [None if v is None else 2 * v for v in p50]
    p99[30] = 200_000.0
    p50[-1], p99[-1] = 2059.0, 2059.0
    for k in STAGES:
        w["series"]["stages_ms"][k] = {"p50": p50, "p99": p99}
        w["stages_ms"][k] = {"p50": 2100.0, "p99": 2900.0, "mean": 2300.0, "max": 200_000.0}
    acts = [0 if v is None else 1 for v in p50]
    w["series"]["fps"] = {"total": acts, "grpc": acts, "http": [0] * n, "ws": [0] * n, "lerobot": [0] * n}
    w["acts"] = sum(acts)
    w["fps"] = {"total": sum(acts) / n, "grpc": sum(acts) / n, "http": 0.0, "ws": 0.0, "lerobot": 0.0}
    w["series"]["errors"] = [2 if i == 10 else 1 if i == 40 else 0 for i in range(n)]
    w["requests"] = {"ok": 20, "invalid": 2, "overloaded": 1, "error": 0, "unauthenticated": 0}
    zero = {"ok": 0, "invalid": 0, "overloaded": 0, "error": 0, "unauthenticated": 0}
    s["totals"]["requests"] = {"grpc": {**zero, "ok": 50, "invalid": 2, "overloaded": 1},
                               "http": {**zero, "invalid": 4}, "ws": dict(zero)}
    row = {"transport": "grpc", "chunks": 3, "age_secs": 60.0, "idle_secs": 1.0, "cache_bytes": 1 << 20,
           "connected": False}
    s["sessions"].update(active=3, listed=3, ids_shown=False, list=[
        {**row, "serial": serial, "label": f"session {serial}"} for serial in (7, 3, 5)])
    return s


READINGS = """(() => {
  const total = document.getElementById("stage-total");
  const svg = total.querySelector("svg");
  const ys = (cls) => [...svg.querySelectorAll("path." + cls)].flatMap((p) =>
    [...p.getAttribute("d").matchAll(/[ML]([-\\d.]+) ([-\\d.]+)/g)].map((m) => [Number(m[1]), Number(m[2])]));
  return {
    scale: svg.dataset.scale, range: svg.dataset.range.split(" ").map(Number),
    p50: ys("s-p50"), p99: ys("s-p99"),
    ticks: [...total.querySelectorAll(".tick")].map((t) => t.textContent),
    legend: total.querySelector(".legend").textContent,
    note: total.querySelector(".axis-note").textContent,
    fpsLegend: document.getElementById("fps-legend").textContent,
    outcomes: [...document.querySelectorAll("#outcomes tr")].map((tr) => [...tr.cells].map((c) => c.textContent)),
    text: document.getElementById("dash").textContent,
    sessions: [...document.querySelectorAll("#sessions tbody tr")].map((tr) => tr.cells[0].textContent),
  };
})()"""


def test_the_page_reads_a_cpu_minute_of_spikes_failures_and_anonymous_sessions(chromium, tmp_path):
    # A keyed server: the page asks for the key and polls no more, so what it shows is
    # what this test renders.
    server = Server("--api-key", KEY)
    base = f"http://127.0.0.1:{server.http_port}"
    try:
        req = urllib.request.Request(base + "/v1/stats", headers={"authorization": "Bearer " + KEY})
        with urllib.request.urlopen(req, timeout=10) as r:
            stats = spiky(json.load(r))
        with Browser(chromium, tmp_path / "profile") as browser:
            page = browser.page(1200, 900)
            page.goto(base + "/")
            wait_for(lambda: (s := page.eval(PAGE_STATE)) and s["state"] == "key", 30, "the page to ask for the key")
            page.eval(f"render({json.dumps(stats)})")
            r = page.eval(READINGS)
            if os.environ.get("VLA_STATUS_SCREENSHOTS"):
                # As a page polling a server it has the key of would show it.
                page.eval('document.getElementById("dash").hidden = false; document.getElementById("key-form").hidden = true;'
                          ' setState("live", "live")')
                page.screenshot(pathlib.Path(os.environ["VLA_STATUS_SCREENSHOTS"]) / "status-page-cpu-minute.png")
    finally:
        assert server.stop() == 0, "".join(server.log)

    # Stage charts on a log axis: the 100x spike leaves p50 and p99 where they are, apart.
    assert r["scale"] == "log", r
    lo, hi = r["range"]
    assert (lo, hi) == (1000, 1_000_000), r["range"]
    assert r["ticks"] == ["1000 s", "100 s", "10 s", "1 s"], r["ticks"]
    height = lambda y: 1 - y / 100  # noqa: E731 (the chart's viewBox is 100 high)
    want = lambda v: (math.log10(v) - math.log10(lo)) / (math.log10(hi) - math.log10(lo))  # noqa: E731
    p50 = [v for v in stats["window"]["series"]["stages_ms"]["total"]["p50"] if v is not None]
    p99 = [v for v in stats["window"]["series"]["stages_ms"]["total"]["p99"] if v is not None]
    assert len(r["p50"]) == len(p50) and len(r["p99"]) == len(p99)
    for (_, y), v in zip(r["p50"], p50):
        assert abs(height(y) - want(v)) < 0.01, (y, v)
    gaps = [height(y99) - height(y50) for (_, y50), (_, y99), v50, v99 in zip(r["p50"], r["p99"], p50, p99) if v99 == 2 * v50]
    assert gaps and min(gaps) > 0.08, f"p99 at twice p50 is {min(gaps):.3f} of the chart above it"
    assert min(height(y) for _, y in r["p50"]) > 0.08, "p50 lies on the floor"

    # The headline numbers are the window's, and say so; the last second is in the note.
    assert "p50 2100 ms" in r["legend"] and "p99 2900 ms" in r["legend"] and "last 60 s" in r["legend"], r["legend"]
    assert "last second: p50 2059 · p99 2059 ms" in r["note"], r["note"]

    # Failed requests: one name and one count on the FPS card and in the engine's table.
    assert "failed requests 3" in r["fpsLegend"], r["fpsLegend"]
    rows = {row[0]: row[1:] for row in r["outcomes"]}
    assert r["outcomes"][0] == ["requests", "last 60 s", "since start"]
    assert rows["ok"] == ["20", "50"] and rows["failed"] == ["3", "7"], rows
    assert rows["invalid"] == ["2", "6"] and rows["overloaded"] == ["1", "1"], rows
    assert not re.search(r"\berrors\b", r["text"]), "a count named `errors` beside `failed`"

    # Anonymous sessions by their labels, in opening order, not the list's recency order.
    assert r["sessions"] == ["session 3", "session 5", "session 7"], r["sessions"]
