"""Reference check: LeRobot's unmodified RobotClient, driving the robot double, against
LeRobot's own policy_server serving tests/fixtures/lerobot/pi0. It checks the harness
and the double, not vla-serve. VLA_SKIP_LEROBOT_REFERENCE=1 skips it.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytestmark = pytest.mark.lerobot_reference

harness = pytest.importorskip("harness")
import robot_double  # noqa: E402

FIXTURE = harness.FIXTURE_PI0


def fixture_double(**kw):
    # 96 x 128 cameras: the server resizes them to the policy's 32 x 32.
    return robot_double.config_for_policy(FIXTURE, camera_hw=(96, 128), **kw)


def test_one_client_gets_chunks_and_executes_actions(lerobot_server):
    r = harness.run_client(lerobot_server.address, fixture_double(), pretrained_name_or_path=FIXTURE,
                           max_actions=20, timeout_s=120, capture_payloads=True)
    s = r.summary()
    assert r.start_ok, r.errors
    assert not r.timed_out, s
    assert r.actions_executed >= 20
    assert r.errors == [], r.errors
    # Chunks of actions_per_chunk (the fixture's chunk_size, 10) answering our own observations.
    assert len(r.chunks) >= 2
    assert {c.size for c in r.chunks} == {10}
    assert all(c.own for c in r.chunks)
    assert all(0 < c.latency_ms < 60_000 for c in r.chunks)
    # The client executes actions in timestep order.
    harness.check_executed_in_order([e["timestep"] for e in r.executed], len(r.chunks))
    # Each action has the fixture's 7 values; the double's state moved.
    assert all(len(e["values"]) == 7 for e in r.executed)
    assert np.abs(np.array(r.executed[-1]["state_after"])).sum() > 0
    assert r.actions_per_second and 0 < r.actions_per_second <= 31

    # What the client sent: RemotePolicyConfig and a raw observation.
    assert r.policy_config["rename_map"] == {}
    assert r.policy_config["actions_per_chunk"] == 10
    feats = r.policy_config["lerobot_features"]
    assert list(feats) == ["observation.state", "observation.images.top", "observation.images.wrist"]
    assert feats["observation.state"]["names"] == [f"joint_{i}.pos" for i in range(6)]
    assert feats["observation.images.top"]["shape"] == (96, 128, 3)
    obs = r.first_observation
    assert obs["joint_0.pos"]["type"] == "builtins.float"
    assert obs["top"] == {"type": "numpy.ndarray", "shape": [96, 128, 3], "dtype": "uint8"}
    assert obs["task"]["value"] == "pick up the cube"
    decoded = harness.decode_payloads(r)
    assert decoded["observation"].must_go is True  # the first observation always must go
    actions = decoded["actions"]
    assert len(actions) == 10 and actions[0].get_action().shape == (7,)
    assert pickle.loads(r.payloads["policy_setup"]).lerobot_features == feats


def test_two_clients_at_once(lerobot_server):
    """Both clients run; LeRobot's server has one observation queue and one policy for
    all clients (each Ready resets it), so a chunk may answer the other client's
    observation: counted, not failed."""
    cfgs = [fixture_double(image_seed=0), fixture_double(image_seed=1)]
    results = harness.run_clients(lerobot_server.address, cfgs, pretrained_name_or_path=FIXTURE,
                                  max_actions=10, timeout_s=120)
    for r in results:
        assert r.start_ok, r.errors
        assert r.actions_executed >= 1, r.summary()
    assert sum(len(r.chunks) for r in results) >= 2
