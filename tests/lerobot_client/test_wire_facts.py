"""Facts of LeRobot 0.6.1's async-inference wire format that a server implementing
`transport.AsyncInference` relies on, checked against LeRobot's own code (no server):

- an Actions reply with empty `data` is what LeRobot's server sends when no
  observation came within its obs_queue_timeout; the client calls GetActions again at
  once (no sleep, no backoff);
- the Actions payload need not be torch's own tensor pickle: any pickle of a list of
  `lerobot.async_inference.helpers.TimedAction` whose `action` unpickles to a
  torch.Tensor works; here `torch.tensor([floats...])` through a REDUCE, which is
  much simpler to write from another language than torch's storage format;
- the globals an Observation pickle (a TimedObservation of the double's raw
  observation) names, with numpy 2.
"""

from __future__ import annotations

import pickle  # nosec: LeRobot's wire format
import pickletools
import struct
import time

import pytest

harness = pytest.importorskip("harness")
import robot_double  # noqa: E402
from lerobot.async_inference.helpers import TimedObservation  # noqa: E402
from lerobot.transport import services_pb2  # noqa: E402


def _str(x: str) -> bytes:
    b = x.encode()
    return b"\x8c" + bytes([len(b)]) + b  # SHORT_BINUNICODE


def minimal_actions_pickle(actions: list[list[float]], t0: float, dt: float, step0: int) -> bytes:
    """A list of TimedAction(timestamp, timestep, action=torch.tensor([...])), written
    opcode by opcode (protocol 4, no memo)."""
    out = b"\x80\x04]("  # PROTO 4, EMPTY_LIST, MARK
    for i, a in enumerate(actions):
        out += _str("lerobot.async_inference.helpers") + _str("TimedAction") + b"\x93)\x81"  # STACK_GLOBAL, (), NEWOBJ
        out += b"}("  # EMPTY_DICT, MARK
        out += _str("timestamp") + b"G" + struct.pack(">d", t0 + i * dt)
        out += _str("timestep") + b"J" + struct.pack("<i", step0 + i)
        out += _str("action") + _str("torch") + _str("tensor") + b"\x93]("
        out += b"".join(b"G" + struct.pack(">d", v) for v in a)
        out += b"e\x85R"  # APPENDS, TUPLE1, REDUCE: torch.tensor([...])
        out += b"ub"  # SETITEMS, BUILD
    return out + b"e."  # APPENDS, STOP


def test_empty_actions_reply_is_a_zero_length_message():
    assert services_pb2.Actions().SerializeToString() == b""
    assert services_pb2.Actions.FromString(b"").data == b""


def test_client_executes_a_hand_written_actions_pickle():
    cfg = robot_double.VlaDoubleConfig(motors=["a", "b", "c"])
    # The channel is lazy: no server is contacted.
    client = harness.RobotClient(harness.RobotClientConfig(
        policy_type="pi0", pretrained_name_or_path="unused", robot=cfg, actions_per_chunk=3,
        server_address="127.0.0.1:9"))
    try:
        now = time.time()
        chunk = pickle.loads(minimal_actions_pickle([[0.5, 1.0, -1.0], [1.0, 2.0, 3.0], [0.0, 0.0, 1.0]],
                                                    now, 1 / 30, 0))
        # What receive_actions does with a reply, then two control-loop steps.
        assert chunk[0].get_action().device.type == "cpu"
        client.action_chunk_size = max(client.action_chunk_size, len(chunk))
        client._aggregate_action_queues(chunk, client.config.aggregate_fn)  # noqa: SLF001
        client.control_loop_action()
        client.control_loop_action()
        ex = client.robot.executed
        assert [e.values for e in ex] == [{"a.pos": 0.5, "b.pos": 1.0, "c.pos": -1.0},
                                          {"a.pos": 1.0, "b.pos": 2.0, "c.pos": 3.0}]
        assert client.latest_action == 1
        # An overlapping chunk is blended with the queue: weighted_average 0.3 old + 0.7 new.
        again = pickle.loads(minimal_actions_pickle([[9.0, 9.0, 9.0], [10.0, 10.0, 10.0]], now, 1 / 30, 1))
        client._aggregate_action_queues(again, client.config.aggregate_fn)  # noqa: SLF001
        client.control_loop_action()
        assert ex[-1].values == pytest.approx({"a.pos": 7.0, "b.pos": 7.0, "c.pos": 7.3})  # timestep 2
    finally:
        client.stop()


def _globals(data: bytes) -> set[str]:
    """The module.name of every global a pickle loads (strings followed through the memo)."""
    names, pushed, memo = set(), [], {}
    for op, arg, _ in pickletools.genops(data):
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
            pushed.append(arg)
        elif op.name == "MEMOIZE":
            memo[len(memo)] = pushed[-1] if pushed else None
        elif op.name in ("BINGET", "LONG_BINGET", "GET"):
            pushed.append(memo.get(int(arg)))
        elif op.name == "STACK_GLOBAL":
            names.add(f"{pushed[-2]}.{pushed[-1]}")
            pushed.append(None)
        elif op.name == "GLOBAL":
            names.add(arg.replace(" ", "."))
            pushed.append(None)
        else:
            pushed.append(None)
    return names


def test_observation_pickle_globals():
    robot = robot_double.VlaDouble(robot_double.VlaDoubleConfig())
    robot.connect()
    raw = robot.get_observation()
    raw["task"] = "pick up the cube"
    data = pickle.dumps(TimedObservation(timestamp=time.time(), observation=raw, timestep=0, must_go=True))
    assert data[:2] == b"\x80\x04"  # protocol 4 (Python 3.12's default)
    import numpy

    mod = "numpy._core.multiarray" if numpy.__version__ >= "2" else "numpy.core.multiarray"
    assert _globals(data) == {"lerobot.async_inference.helpers.TimedObservation", f"{mod}._reconstruct",
                              "numpy.ndarray", "numpy.dtype"}
    robot32 = robot_double.VlaDouble(robot_double.VlaDoubleConfig(state_value_type="float32"))
    robot32.connect()
    # numpy scalars add numpy's scalar constructor.
    assert f"{mod}.scalar" in _globals(pickle.dumps(robot32.get_observation()))
