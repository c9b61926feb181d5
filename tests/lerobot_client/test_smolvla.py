"""LeRobot 0.6.1's own RobotClient, unmodified, with `--policy_type smolvla` against
vla-serve serving a LeRobot SmolVLA directory as it is (the parity fixture that
tests/reference/make_smolvla_fixtures.py writes with LeRobot's `save_pretrained`): the
client's setup is accepted, its observations come back as chunks of the policy's robot
actions, and a setup the policy cannot serve is refused to the client and logged on the
server with its reason.

The binary is $VLA_SERVE_BIN, else target/debug/vla-serve.
"""

from __future__ import annotations

import math
import pickle  # nosec: the wire format under test
from pathlib import Path

import grpc
import pytest
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.utils.feature_utils import hw_to_dataset_features

import harness
import robot_double
import servers

REPO = Path(__file__).resolve().parents[2]
SMOLVLA = REPO / "tests" / "fixtures" / "lerobot" / "smolvla"
CAMERA_HW = (48, 64)  # the robot's cameras; the policy takes 32 x 32


@pytest.fixture(scope="module")
def server():
    with servers.VlaServeServer(servers.vla_serve_binary(), SMOLVLA, ["--lerobot-observation-wait-secs", "0.5"]) as s:
        yield s
        assert s.proc.poll() is None, s.log_tail()


def test_the_robot_client_runs_a_smolvla_policy(server):
    double = robot_double.config_for_policy(SMOLVLA, camera_hw=CAMERA_HW)
    r = harness.run_client(server.address, double, policy_type="smolvla", pretrained_name_or_path=SMOLVLA,
                           max_actions=30, timeout_s=60, task="pick up the cube")
    s = r.summary()
    assert s["start_ok"], r.errors
    assert r.errors == [], r.errors
    assert s["actions_executed"] >= 30, s
    # The policy's chunk of 10, each action its 6 robot values, all finite, in order.
    assert s["chunks"] >= 3 and s["chunk_sizes"] == [10], s
    assert all(c.own for c in r.chunks), s
    harness.check_executed_in_order([a["timestep"] for a in r.executed], s["chunks"])
    assert all(len(a["values"]) == 6 and all(math.isfinite(v) for v in a["values"].values()) for a in r.executed)


def test_a_setup_the_policy_cannot_serve_is_refused_and_logged_with_its_reason(server):
    hw = {f"joint_{i}.pos": float for i in range(5)}
    hw.update({c: (*CAMERA_HW, 3) for c in ("top", "wrist")})
    features = hw_to_dataset_features(hw, "observation", use_video=False)
    cfg = RemotePolicyConfig(policy_type="pi0", pretrained_name_or_path="user/a-pi0",
                             lerobot_features=features, actions_per_chunk=10, device="cpu")
    with grpc.insecure_channel(server.address) as channel:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        stub.Ready(services_pb2.Empty(), timeout=10)
        with pytest.raises(grpc.RpcError) as refused:
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(cfg)), timeout=10)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "policy_type" in refused.value.details() and "smolvla" in refused.value.details()
    # The server says why too, not only the client.
    log = server.log_tail(20000)
    assert "policy_type" in log and "smolvla" in log, log[-2000:]
