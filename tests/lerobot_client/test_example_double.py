"""examples/lerobot_robot_double.py as a user runs it: its own process, LeRobot's
RobotClient driving the double against vla-serve serving the demo policy, with the
command docs/api.md gives; a refused setup exits non-zero (LeRobot's own client exits 0).

The binary is $VLA_SERVE_BIN, else target/debug/vla-serve.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("lerobot")

import servers  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "lerobot_robot_double.py"
DEMO = REPO / "models" / "demo"


def binary() -> str:
    path = os.environ.get("VLA_SERVE_BIN") or str(REPO / "target" / "debug" / "vla-serve")
    if not os.path.exists(path):
        pytest.fail(f"no vla-serve binary at {path}: run `cargo build` or set VLA_SERVE_BIN")
    return path


@pytest.fixture(scope="module")
def server():
    # The robot's --fps below, and a skip distance for the demo's state in metres.
    with servers.VlaServeServer(binary(), DEMO, ["--lerobot-fps", "20", "--lerobot-similar-state", "0.003"]) as s:
        yield s
        assert s.proc.poll() is None, s.log_tail()


def metric(s: servers.VlaServeServer, name: str) -> float:
    text = urllib.request.urlopen(f"http://{s.http_address}/metrics", timeout=10).read().decode()
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(name))


def run_example(tmp_path, *args, timeout=180):
    # From a scratch directory: LeRobot's client writes logs/ under the working directory.
    return subprocess.run([sys.executable, str(EXAMPLE), *args], cwd=tmp_path, capture_output=True, text=True,
                          timeout=timeout)


def test_the_documented_command_drives_the_demo_policy(server, tmp_path):
    chunks_before = metric(server, 'vla_requests_total{transport="lerobot"')
    run = run_example(tmp_path, "--server", server.address, "--fps", "20", "--task", "pick up the red cube",
                      "--actions", "40", "--seconds", "120")
    assert run.returncode == 0, run.stdout + run.stderr
    m = re.search(r"executed (\d+) actions in ([\d.]+) s \(([\d.]+) actions/s at --fps 20\); state (.*)", run.stdout)
    assert m, run.stdout
    assert int(m.group(1)) >= 40
    # Paced by LeRobot's control loop at the robot's fps (a loaded machine runs slower).
    assert 5 < float(m.group(3)) < 24, m.group(0)
    # The state moved: the demo's actions, integrated.
    state = [float(v.split("=")[1]) for v in m.group(4).split(", ")]
    assert len(state) == 4 and any(abs(v) > 1e-4 for v in state), state
    # 40 actions of chunks of at most the demo's horizon of 10: several chunks served.
    assert metric(server, 'vla_requests_total{transport="lerobot"') - chunks_before >= 4
    assert (tmp_path / "logs").is_dir()  # LeRobot's own log file, kept out of the repository


def test_a_refused_setup_exits_non_zero_with_the_reason(server, tmp_path):
    run = run_example(tmp_path, "--server", server.address, "--policy-type", "smolvla", "--actions", "5",
                      "--seconds", "30")
    assert run.returncode == 1, run.stdout + run.stderr
    assert "refused the robot's setup" in run.stderr
    # LeRobot's log line carries the server's reason, naming the field and both variants.
    said = run.stdout + run.stderr
    assert "policy_type" in said and "smolvla" in said and "pi0" in said, said


def test_every_option_is_documented():
    run = subprocess.run([sys.executable, str(EXAMPLE), "--help"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    text = " ".join(run.stdout.split())
    for option in ("--server HOST:PORT", "--fps FPS", "--task TASK", "--policy-type", "--policy-dir DIR",
                   "--camera-size HxW", "--actions-per-chunk", "--chunk-size-threshold", "--gain", "--actions ACTIONS",
                   "--seconds SECONDS"):
        assert option in text, option
    assert "--lerobot-fps" in text and "(default: 30)" in text and "(default: None)" not in text
