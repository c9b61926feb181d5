"""The status page in headless Chromium against a `tiny` server under load from vla-load
(gRPC) and an openpi websocket client: it asks for the API key, then draws every chart
and lists the sessions, reads on a phone, and follows the colour scheme.

Set VLA_STATUS_SCREENSHOTS=DIR to keep the screenshots, taken once half a minute is on
the charts (the README's are made so)."""

from __future__ import annotations

import os
import pathlib
import shutil
import struct
import subprocess
import threading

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
