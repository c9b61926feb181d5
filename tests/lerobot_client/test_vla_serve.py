"""LeRobot 0.6.1's own RobotClient, unmodified, against vla-serve's `transport.AsyncInference`
(the shipped demo policy), and the service's rules and refusals through LeRobot's own
generated stub: what the reference policy_server does (newest observation wins, a served
timestep or an unchanged joint state is skipped unless must_go, an empty reply when no
observation comes), one session per connection, and hostile pickles refused by name
without anything run.

The binary is $VLA_SERVE_BIN, else target/debug/vla-serve.
"""

from __future__ import annotations

import math
import os
import pickle  # nosec: the wire format under test
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.feature_utils import hw_to_dataset_features

import harness
import robot_double
import servers

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "models" / "demo"
CAMERA_HW = (96, 128)  # the robot's cameras; the demo policy takes 64 x 64
MOTORS = ["x", "y", "z", "grip"]
WAIT_S = 0.5  # --lerobot-observation-wait-secs
MAX_REQUEST = 1 << 20


def binary() -> str:
    path = os.environ.get("VLA_SERVE_BIN") or str(REPO / "target" / "debug" / "vla-serve")
    if not os.path.exists(path):
        pytest.fail(f"no vla-serve binary at {path}: run `cargo build` or set VLA_SERVE_BIN")
    return path


@pytest.fixture(scope="module")
def server():
    # LeRobot policy_server's skip distance (robot units), which these tests compare with;
    # the server's own default (`auto`) scales it to the policy's state statistics.
    args = ["--lerobot-observation-wait-secs", str(WAIT_S), "--max-request-bytes", str(MAX_REQUEST),
            "--lerobot-similar-state", "1.0"]
    with servers.VlaServeServer(binary(), DEMO, args) as s:
        yield s
        assert s.proc.poll() is None, s.log_tail()


def metric(s: servers.VlaServeServer, name: str) -> float:
    import urllib.request

    text = urllib.request.urlopen(f"http://{s.http_address}/metrics", timeout=10).read().decode()
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    raise AssertionError(f"no {name} in /metrics")


def alive(s: servers.VlaServeServer) -> bool:
    import urllib.request

    with urllib.request.urlopen(f"http://{s.http_address}/healthz", timeout=10) as r:
        return r.read() == b"OK\n"


# ---- the real RobotClient ------------------------------------------------------------


def double(**kw) -> robot_double.VlaDoubleConfig:
    return robot_double.config_for_policy(DEMO, camera_hw=CAMERA_HW, **kw)


def check_run(r: harness.RunResult, actions: int) -> None:
    s = r.summary()
    assert s["start_ok"], r.errors
    assert r.errors == [], r.errors
    assert s["actions_executed"] >= actions, s
    assert s["chunks"] >= 3 and s["chunk_sizes"] == [10], s
    assert s["foreign_chunks"] == 0 and all(c.own for c in r.chunks), s
    # LeRobot executes an action per timestep, in order, each one a full action of the
    # robot's 4 motors, all finite.
    harness.check_executed_in_order([a["timestep"] for a in r.executed], s["chunks"])
    assert all(len(a["values"]) == 4 and all(math.isfinite(v) for v in a["values"].values()) for a in r.executed)


def test_the_robot_client_gets_chunks_aggregates_and_executes_them(server):
    r = harness.run_client(server.address, double(), pretrained_name_or_path=DEMO, max_actions=40,
                           timeout_s=60, task="pick up the red cube")
    check_run(r, 40)
    # Each chunk answered this client's own observation (its stamp echoed).
    assert all(c.own for c in r.chunks)
    # Chunks that arrived while actions were still queued were blended into the queue.
    assert r.summary()["observations_must_go"] >= 1


def test_the_robot_client_carries_on_through_empty_replies_and_skipped_observations(server):
    # At 10 fps a chunk of 10 lasts a second, twice the server's wait: while the robot
    # executes it with more than 2 actions queued it sends nothing, GetActions answers
    # empty, and the client asks again; the observations it sends meanwhile barely move
    # the state and are skipped; each time its queue runs dry it sends must_go.
    skipped = metric(server, 'vla_lerobot_observations_total{outcome="skipped"}')
    empty = metric(server, "vla_lerobot_empty_replies_total")
    r = harness.run_client(server.address, double(action_gain=0.01), pretrained_name_or_path=DEMO,
                           max_actions=30, timeout_s=60, fps=10, chunk_size_threshold=0.2)
    check_run(r, 30)
    s = r.summary()
    assert s["get_actions_empty"] >= 1, s
    assert s["observations_must_go"] >= 2, s
    assert metric(server, "vla_lerobot_empty_replies_total") >= empty + s["get_actions_empty"]
    assert metric(server, 'vla_lerobot_observations_total{outcome="skipped"}') > skipped


def test_two_robot_clients_at_once_do_not_reset_each_other(server):
    setups = metric(server, "vla_lerobot_setups_total")
    a, b = harness.run_clients(server.address, [double(image_seed=1), double(image_seed=2)],
                               pretrained_name_or_path=DEMO, max_actions=30, timeout_s=90)
    check_run(a, 30)
    check_run(b, 30)
    assert metric(server, "vla_lerobot_setups_total") == setups + 2


# ---- the service's rules, through LeRobot's stub ------------------------------------------


def features(cameras=("scene", "wrist"), hw=CAMERA_HW):
    hw_features = {f"{m}.pos": float for m in MOTORS}
    hw_features.update({c: (*hw, 3) for c in cameras})
    return hw_to_dataset_features(hw_features, "observation", use_video=False)


def setup(**kw) -> bytes:
    cfg = dict(policy_type="pi0", pretrained_name_or_path="user/some-checkpoint", lerobot_features=features(),
               actions_per_chunk=10, device="cpu")
    cfg.update(kw)
    return pickle.dumps(RemotePolicyConfig(**cfg))


def obs_dict(state=(0.0, 0.0, 0.1, 0.0), cameras=("scene", "wrist"), hw=CAMERA_HW, task="pick up the red cube"):
    o = {f"{m}.pos": float(v) for m, v in zip(MOTORS, state)}
    for i, c in enumerate(cameras):
        o[c] = np.full((*hw, 3), 40 * i + 20, np.uint8)
    o["task"] = task
    return o


def observation(timestep, state=(0.0, 0.0, 0.1, 0.0), must_go=False, **kw) -> TimedObservation:
    return TimedObservation(timestamp=time.time(), timestep=timestep, observation=obs_dict(state, **kw),
                            must_go=must_go)


class Robot:
    """One connection speaking the protocol by hand, with LeRobot's own stub."""

    def __init__(self, s: servers.VlaServeServer, ready=True, setup_bytes: bytes | None = None):
        # Its own connection: gRPC would otherwise give every channel of this process to
        # the server one shared connection, and the server one robot.
        self.channel = grpc.insecure_channel(s.address, options=[("grpc.use_local_subchannel_pool", 1)])
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        if ready:
            self.stub.Ready(services_pb2.Empty(), timeout=10)
            self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=setup_bytes or setup()), timeout=10)

    def send(self, payload) -> None:
        data = payload if isinstance(payload, bytes) else pickle.dumps(payload)
        self.stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation), timeout=10)

    def actions(self) -> list[TimedAction]:
        data = self.stub.GetActions(services_pb2.Empty(), timeout=10).data
        return pickle.loads(data) if data else []

    def close(self):
        self.channel.close()


@pytest.fixture
def robot(server):
    r = Robot(server)
    yield r
    r.close()


def test_actions_are_timed_torch_tensors_from_the_observation(robot):
    obs = observation(5)
    robot.send(obs)
    chunk = robot.actions()
    assert len(chunk) == 10
    for i, a in enumerate(chunk):
        assert isinstance(a, TimedAction)
        assert a.get_timestep() == 5 + i
        assert a.get_timestamp() == pytest.approx(obs.timestamp + i / 30, abs=1e-9)
        assert isinstance(a.action, torch.Tensor) and a.action.dtype == torch.float32
        assert a.action.shape == (4,) and torch.isfinite(a.action).all()
    assert chunk[0].get_timestamp() == obs.timestamp  # echoed exactly


def test_no_observation_in_time_answers_empty(robot):
    t = time.monotonic()
    assert robot.actions() == []
    assert WAIT_S * 0.9 <= time.monotonic() - t < WAIT_S + 5


def test_served_or_unchanged_observations_are_skipped_unless_must_go(server, robot):
    skipped = metric(server, 'vla_lerobot_observations_total{outcome="skipped"}')
    robot.send(observation(5))
    assert robot.actions()[0].get_timestep() == 5
    robot.send(observation(5, state=(3.0, 0, 0.1, 0)))  # a timestep served already
    robot.send(observation(6, state=(0.5, 0, 0.1, 0)))  # moved less than 1.0
    assert robot.actions() == []
    assert metric(server, 'vla_lerobot_observations_total{outcome="skipped"}') == skipped + 2
    robot.send(observation(6, state=(0.5, 0, 0.1, 0), must_go=True))
    assert robot.actions()[0].get_timestep() == 6
    robot.send(observation(7, state=(2.0, 0, 0.1, 0)))  # moved 1.5
    assert robot.actions()[0].get_timestep() == 7


def test_the_newest_observation_wins(server, robot):
    replaced = metric(server, 'vla_lerobot_observations_total{outcome="replaced"}')
    robot.send(observation(10, must_go=True))
    robot.send(observation(11, must_go=True))
    assert robot.actions()[0].get_timestep() == 11
    assert robot.actions() == []
    assert metric(server, 'vla_lerobot_observations_total{outcome="replaced"}') == replaced + 1


def test_each_connection_is_its_own_robot(server):
    a, b = Robot(server), Robot(server)
    a.send(observation(30, must_go=True))
    b.send(observation(40, must_go=True))
    c = Robot(server)  # a third robot's Ready resets neither
    assert a.actions()[0].get_timestep() == 30
    assert b.actions()[0].get_timestep() == 40
    assert c.actions() == []
    b.close()
    a.send(observation(31, state=(5, 0, 0.1, 0)))
    assert a.actions()[0].get_timestep() == 31
    a.close()
    c.close()


def test_actions_per_chunk_caps_the_chunk_and_renames_map_cameras(server):
    r = Robot(server, setup_bytes=setup(actions_per_chunk=3, lerobot_features=features(("front", "wrist")),
                                        rename_map={"observation.images.front": "observation.images.scene"}))
    r.send(observation(1, cameras=("front", "wrist")))
    assert [a.get_timestep() for a in r.actions()] == [1, 2, 3]
    r.close()
    r = Robot(server, setup_bytes=setup(actions_per_chunk=50))
    r.send(observation(1))
    assert len(r.actions()) == 10, "capped at the model's horizon"
    r.close()


def status_code(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value.code(), e.value.details()


def test_calls_out_of_order_say_what_comes_first(server):
    r = Robot(server, ready=False)
    code, msg = status_code(lambda: r.send(observation(1)))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "Ready" in msg
    r.stub.Ready(services_pb2.Empty(), timeout=10)
    code, msg = status_code(r.actions)
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "SendPolicyInstructions" in msg
    r.close()


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(policy_type="smolvla"), ["policy_type", "pi0", "smolvla"]),
        (dict(lerobot_features=features(("front", "wrist"))),
         ['lerobot_features["observation.images.front"]', "observation.images.scene",
          "--lerobot-rename observation.images.front="]),
        (dict(actions_per_chunk=0), ["actions_per_chunk"]),
        (dict(lerobot_features=features() | {
            "observation.images.scene": {"dtype": "image", "shape": (96, 128, 1), "names": None}}),
         ["observation.images.scene", "shape"]),
    ],
)
def test_setups_the_model_cannot_serve_are_refused_naming_the_field(server, kw, words):
    r = Robot(server, ready=False)
    r.stub.Ready(services_pb2.Empty(), timeout=10)
    code, msg = status_code(lambda: r.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=setup(**kw))))
    assert code == grpc.StatusCode.INVALID_ARGUMENT, msg
    for w in words:
        assert w in msg, msg
    r.close()


# ---- hostile and malformed pickles -----------------------------------------------------

MARKER = Path(os.environ.get("TMPDIR", "/tmp")) / f"vla-serve-pwned-{os.getpid()}"


class Evil:
    def __init__(self, fn="system"):
        self.fn = fn

    def __reduce__(self):
        import os as os_module
        import subprocess

        if self.fn == "system":
            return (os_module.system, (f"touch {MARKER}",))
        return (subprocess.Popen, (["touch", str(MARKER)],))


def nested(depth: int) -> bytes:
    return b"\x80\x04" + b"]" * depth + b"a" * (depth - 1) + b"."


def shaped(**kw):
    o = obs_dict()
    o.update(kw)
    return TimedObservation(time.time(), 3, o, True)


HOSTILE = [
    ("os.system in the observation", pickle.dumps(TimedObservation(0.0, 1, {"task": Evil()}, True)), "posix.system"),
    ("subprocess.Popen as the observation", pickle.dumps(Evil("popen")), "subprocess.Popen"),
    ("builtins.eval", b"\x80\x04cbuiltins\neval\n(X\x04\x00\x00\x001+1tR.", "builtins.eval"),
    ("truncated", pickle.dumps(observation(1))[:-40], "ends early"),
    ("not a pickle", os.urandom(300), "TimedObservation"),
    ("a plain dict", pickle.dumps({"timestamp": 0.0, "timestep": 1}), "expected a TimedObservation"),
    ("nested 200k deep", nested(200_000), "TimedObservation"),
    ("a 4-channel image", pickle.dumps(shaped(scene=np.zeros((96, 128, 4), np.uint8))), '["scene"].shape'),
    ("a float image", pickle.dumps(shaped(scene=np.zeros((96, 128, 3), np.float32))), '["scene"].dtype'),
    ("a 2-D image", pickle.dumps(shaped(scene=np.zeros((96, 128), np.uint8))), '["scene"].shape'),
    ("a camera missing", pickle.dumps(TimedObservation(0.0, 1, {k: v for k, v in obs_dict().items()
                                                                if k != "wrist"}, True)), '["wrist"]: missing'),
    ("a motor as a string", pickle.dumps(shaped(**{"x.pos": "left"})), '["x.pos"]: expected a number'),
    ("the task as a number", pickle.dumps(shaped(task=3)), '["task"]: expected a string'),
]


@pytest.mark.parametrize("name, payload, words", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_and_malformed_observations_are_refused_and_nothing_runs(server, robot, name, payload, words):
    code, msg = status_code(lambda: robot.send(payload))
    assert code == grpc.StatusCode.INVALID_ARGUMENT, (name, msg)
    assert words in msg, msg
    assert not MARKER.exists(), "a pickle ran code"
    assert alive(server)
    # The connection goes on serving.
    robot.send(observation(100, must_go=True))
    assert robot.actions()[0].get_timestep() == 100


def test_hostile_policy_setups_are_refused_and_nothing_runs(server):
    r = Robot(server, ready=False)
    r.stub.Ready(services_pb2.Empty(), timeout=10)
    for payload, words in [(pickle.dumps(Evil()), "posix.system"),
                           (pickle.dumps(observation(1)), "TimedObservation"),
                           (setup()[:-9], "ends early")]:
        code, msg = status_code(lambda: r.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=payload)))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and words in msg, msg
    assert not MARKER.exists()
    r.close()


def parts(data: bytes, n: int, states=None):
    size = math.ceil(len(data) / n)
    states = states or [services_pb2.TRANSFER_BEGIN] + [services_pb2.TRANSFER_MIDDLE] * (n - 2) + [
        services_pb2.TRANSFER_END]
    return [services_pb2.Observation(transfer_state=s, data=data[i * size:(i + 1) * size])
            for i, s in enumerate(states)]


def test_an_observation_in_parts_is_reassembled_within_the_size_cap(server, robot):
    data = pickle.dumps(observation(20, must_go=True))
    robot.stub.SendObservations(iter(parts(data, 3)), timeout=10)
    assert robot.actions()[0].get_timestep() == 20
    # Parts each under the message cap, together over --max-request-bytes.
    big = pickle.dumps(shaped(scene=np.zeros((600, 600, 3), np.uint8)))
    assert len(big) > MAX_REQUEST
    code, msg = status_code(lambda: robot.stub.SendObservations(iter(parts(big, 4)), timeout=10))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "max-request-bytes" in msg, msg
    # One message over the cap (LeRobot's own 2 MiB parts).
    code, msg = status_code(lambda: robot.send(big))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED, msg
    code, msg = status_code(lambda: robot.stub.SendObservations(
        iter([services_pb2.Observation(transfer_state=services_pb2.TRANSFER_UNKNOWN, data=data)]), timeout=10))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "transfer_state" in msg, msg
    code, msg = status_code(lambda: robot.stub.SendObservations(
        iter(parts(data, 2, [services_pb2.TRANSFER_BEGIN, services_pb2.TRANSFER_MIDDLE])), timeout=10))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "TRANSFER_END" in msg, msg
    assert alive(server)


def test_the_api_key_guards_the_service():
    with servers.VlaServeServer(binary(), DEMO, ["--api-key", "s3cret"]) as s:
        stub = services_pb2_grpc.AsyncInferenceStub(grpc.insecure_channel(s.address))
        code, _ = status_code(lambda: stub.Ready(services_pb2.Empty(), timeout=10))
        assert code == grpc.StatusCode.UNAUTHENTICATED
        stub.Ready(services_pb2.Empty(), timeout=10, metadata=[("authorization", "Bearer s3cret")])
