"""pytest set-up for the LeRobot RobotClient tests (run with the LeRobot venv):

    .venv-lerobot/bin/python -m pytest tests/lerobot_client -q

Tests marked `lerobot_reference` start LeRobot's own policy_server (a reference check
of the harness, not a test of vla-serve); VLA_SKIP_LEROBOT_REFERENCE=1 skips them.
`lerobot_server` is that server (one per test module) serving any local policy
directory the client names; `start_lerobot_server(**kw)` starts another one.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

SKIP_ENV = "VLA_SKIP_LEROBOT_REFERENCE"


def pytest_configure(config):
    config.addinivalue_line(
        "markers", f"lerobot_reference: runs LeRobot's own policy_server (skipped when {SKIP_ENV}=1)"
    )


def pytest_collection_modifyitems(config, items):
    if os.environ.get(SKIP_ENV, "") not in ("", "0"):
        skip = pytest.mark.skip(reason=f"{SKIP_ENV} is set")
        for item in items:
            if "lerobot_reference" in item.keywords:
                item.add_marker(skip)


def start_lerobot_server(**kwargs):
    """LeRobot's policy_server on a free port, started and accepting connections
    (a `servers.LeRobotServer`; call `.stop()` or use it as a context manager)."""
    import servers

    kwargs.setdefault("obs_queue_timeout", 1.0)
    kwargs.setdefault("torch_threads", 1)
    return servers.LeRobotServer(**kwargs).start()


@pytest.fixture(scope="module")
def lerobot_server():
    srv = start_lerobot_server()
    try:
        yield srv
    finally:
        srv.stop()
