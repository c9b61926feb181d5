"""The harness's failure path, without a policy server: a RobotClient whose start()
fails (nothing listening) gives a result with start_ok False and the client's logged
error, promptly, and leaves no thread running."""

from __future__ import annotations

import threading
import time

import pytest

harness = pytest.importorskip("harness")
import robot_double  # noqa: E402
import servers  # noqa: E402


def test_start_failure_is_reported():
    port = servers.free_port()  # nothing listens there
    before = threading.active_count()
    t = time.monotonic()
    r = harness.run_client(f"127.0.0.1:{port}", robot_double.VlaDoubleConfig(), max_actions=5, timeout_s=30)
    assert time.monotonic() - t < 30
    assert not r.start_ok
    assert r.actions_executed == 0 and r.chunks == []
    assert any("Failed to connect to policy server" in e for e in r.errors), r.errors
    assert [x.method for x in r.rpcs] == ["Ready"] and "UNAVAILABLE" in r.rpcs[0].error
    time.sleep(0.2)
    assert threading.active_count() <= before + 1  # grpc may keep one poller thread


def test_executed_order_allows_only_the_clients_own_repeat():
    harness.check_executed_in_order([0, 1, 2, 2, 3, 4, 5, 5, 6], chunks=3)
    for bad, chunks in [([0, 2, 1], 3),            # out of order
                        ([0, 1, 1, 2, 2, 3], 2),   # more repeats than chunks could cause
                        ([0, 1, 1, 1, 2], 5)]:     # one step run three times
        with pytest.raises(AssertionError):
            harness.check_executed_in_order(bad, chunks)
