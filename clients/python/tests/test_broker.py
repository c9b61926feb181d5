"""ActionBroker against a running server: real-time chunking from the client's side."""

import statistics

import numpy as np
import pytest

from vla_serve import ActionBroker, PolicyClient


def observe_stream():
    """A camera whose picture drifts a little per observation, and a moving state."""
    rng = np.random.default_rng(7)
    base = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    n = [0]

    def observe():
        n[0] += 1
        img = base.copy()
        img[: 8, : 8] = (n[0] * 9) % 256
        return {"base_0_rgb": img}, [0.1 * np.sin(0.1 * n[0])], "stack the blocks"

    return observe


class SimClock:
    """Simulated time: it moves only when the broker sleeps, so the ticks do not depend on
    how busy the machine is."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.now += dt


def run(server, guidance: bool, ticks: int = 45):
    clock = SimClock()
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        with ActionBroker(c, hz=50, replan_every=5, guidance=guidance, session=f"broker-{guidance}",
                          clock=clock, sleep=clock.sleep) as b:
            observe = observe_stream()
            actions = [b.action(observe) for _ in range(ticks)]
        c.close_session(b.session)
    # Paced at 50 Hz on the broker's clock: one tick of 20 ms between actions.
    assert clock.sleeps == pytest.approx([0.02] * (ticks - 1)), clock.sleeps
    return b, actions


def test_the_broker_switches_chunks_where_the_robot_is_and_guidance_shrinks_the_jump(server):
    guided, actions = run(server, True)
    assert all(a.shape == (8,) for a in actions)
    # A new chunk every 5 actions of the current one.
    assert len(guided.switches) >= 5, guided.switches
    for s in guided.switches:
        assert s.executed == 5, s
        assert s.rtc["status"] == "guided" and s.rtc["executed_source"] == "request", s.rtc
        assert s.rtc["executed"] == 5 and s.rtc["boundary_jump"] is not None
        assert 0 <= s.meanwhile < 10
    unguided, _ = run(server, False)
    assert all(s.rtc["status"] == "measured" for s in unguided.switches)
    g = statistics.median(s.rtc["boundary_jump"] for s in guided.switches)
    u = statistics.median(s.rtc["boundary_jump"] for s in unguided.switches)
    print(f"\nboundary jump median: guided {g:.4f}, unguided {u:.4f}")
    assert g < 0.25 * u, (g, u)


def test_rtc_fields_are_checked_and_reported(server):
    with PolicyClient(server.grpc_host, server.grpc_port) as c:
        img = {"base_0_rgb": np.zeros((32, 32, 3), np.uint8)}
        first = c.act(img, [0.0], "go", session="rtc-fields", rtc={"hz": 50})
        assert first.rtc["status"] == "cold" and first.rtc["cold_reason"] == "no_committed_chunk"
        assert first.rtc["boundary_jump"] is None
        second = c.act(img, [0.0], "go", session="rtc-fields", rtc={"executed": 3, "delay": 2, "hz": 50})
        assert second.rtc["status"] == "guided"
        assert (second.rtc["executed"], second.rtc["delay"]) == (3, 2)
        assert second.rtc["delay_source"] == "request"
        plain = c.act(img, [0.0], "go", session="rtc-fields")
        assert plain.rtc is None
        with pytest.raises(ValueError, match="unknown rtc fields"):
            c.act(img, [0.0], "go", rtc={"exectued": 3})
