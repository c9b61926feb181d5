"""Runs LeRobot 0.6.1's unmodified `RobotClient` (lerobot.async_inference.robot_client)
against a policy server, with the robot double of robot_double.py, and measures it.

`run_client(server_address, robot_config, ...)` builds the real `RobotClientConfig`
and `RobotClient`, calls `start()` (Ready, then SendPolicyInstructions), runs
`receive_actions` in a daemon thread and `control_loop` in another thread, as
`async_client()` does (which runs the control loop in its main thread), and stops
(`client.stop()`, then joins both) once the robot has executed `max_actions` actions or
`timeout_s` has passed. LeRobot's code is not changed; the measuring wraps, on the one
client instance only:

- `client.stub` (a proxy around the generated stub): every RPC, its duration, reply size
  and gRPC error, and, with `capture_payloads`, the first PolicySetup, Observation and
  non-empty Actions bytes exactly as sent or received;
- `client._aggregate_action_queues`: every chunk the receiver accepted (it is called
  right after the reply is unpickled): its size, first timestep, and latency = the
  reply's receive wall time minus the first TimedAction's timestamp, which LeRobot's
  server stamps with the observation's own `time.time()`;
- `client.send_observation`: every observation sent (timestamp, timestep, must_go);
- `client.control_loop_action`: every executed action (LeRobot's timestep of it);
- `client.logger`: a per-client child logger of "robot_client", so ERROR / WARNING
  records are counted per client (those after the stop are counted apart: stopping
  closes the channel under the receiver's pending GetActions, which LeRobot logs as
  an error).

`run_clients(server_address, [cfg_a, cfg_b], ...)` runs several at once, each in its own
process with its own robot double, channel and result (see there why processes).

Import side effect: importing robot_client makes LeRobot open a log file
logs/robot_client_<time>.log under the working directory; this module imports it from
a scratch directory ($VLA_LEROBOT_LOG_DIR, default <tmp>/lerobot-client-logs) so that
no logs/ appears in the repository.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import pickle  # nosec: LeRobot's own wire format
import tempfile
import multiprocessing
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FIXTURE_PI0 = REPO / "tests" / "fixtures" / "lerobot" / "pi0"
LOG_DIR = Path(os.environ.get("VLA_LEROBOT_LOG_DIR", Path(tempfile.gettempdir()) / "lerobot-client-logs"))

import sys  # noqa: E402

if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

LOG_DIR.mkdir(parents=True, exist_ok=True)
with contextlib.chdir(LOG_DIR):
    import grpc  # noqa: E402
    from lerobot.async_inference import robot_client as _robot_client  # noqa: E402
    from lerobot.async_inference.configs import RobotClientConfig  # noqa: E402
    from lerobot.async_inference.helpers import TimedObservation  # noqa: E402

import robot_double  # noqa: E402  (registers robot type "vla_double")

RobotClient = _robot_client.RobotClient


def percentile(xs: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if xs else None


def check_executed_in_order(steps: list[int], chunks: int) -> None:
    """Executed timesteps must ascend. LeRobot's client can itself run one step twice: its
    control loop pops an action and records it as the latest only after `send_action`, so
    a chunk aggregated in between puts that step back. Such a repeat is the step just run,
    at most once per arriving chunk; anything else would be the server's doing."""
    assert steps == sorted(steps), steps
    repeats = [s for prev, s in zip(steps, steps[1:]) if s == prev]
    assert len(repeats) < max(chunks, 1) and len(set(repeats)) == len(repeats), steps


@dataclass
class Chunk:
    recv_time: float  # time.time() when GetActions returned it
    size: int
    first_timestep: int
    first_timestamp: float
    latency_ms: float  # recv_time - first_timestamp
    own: bool  # its first timestamp is one of this client's observations
    queue_before: int  # the client's action queue length when it arrived


@dataclass
class Rpc:
    method: str
    start: float
    end: float
    nbytes: int  # request bytes (SendObservations, SendPolicyInstructions) or reply bytes (GetActions)
    error: str | None = None


@dataclass
class RunResult:
    label: str
    server_address: str
    max_actions: int
    start_ok: bool = False
    setup_s: float | None = None  # start(): Ready + SendPolicyInstructions (policy loading on LeRobot's server)
    t_loop_start: float | None = None  # time.time() when the two threads were started
    elapsed_s: float | None = None  # loop start to stop
    timed_out: bool = False
    chunks: list[Chunk] = field(default_factory=list)
    rpcs: list[Rpc] = field(default_factory=list)
    observations: list[dict] = field(default_factory=list)  # timestamp, timestep, must_go, t_sent
    executed: list[dict] = field(default_factory=list)  # from the robot double
    errors: list[str] = field(default_factory=list)  # ERROR log records and thread crashes before the stop
    warnings: list[str] = field(default_factory=list)
    shutdown_errors: list[str] = field(default_factory=list)  # ERROR records after the stop began
    first_observation: dict | None = None  # key -> type / shape / dtype of the first observation sent
    policy_config: dict | None = None  # the RemotePolicyConfig the client sent
    action_queue_sizes: list[int] = field(default_factory=list)  # LeRobot's own per-action record
    payloads: dict[str, bytes] = field(default_factory=dict)  # with capture_payloads

    # ---- summaries -----------------------------------------------------------------
    @property
    def actions_executed(self) -> int:
        return len(self.executed)

    @property
    def actions_per_second(self) -> float | None:
        """Executed actions per second, from the first executed action to the last."""
        if len(self.executed) < 2:
            return None
        span = self.executed[-1]["wall_time"] - self.executed[0]["wall_time"]
        return (len(self.executed) - 1) / span if span > 0 else None

    @property
    def time_to_first_action_s(self) -> float | None:
        if not self.executed or self.t_loop_start is None:
            return None
        return self.executed[0]["wall_time"] - self.t_loop_start

    def latencies_ms(self, own_only: bool = True) -> list[float]:
        return [c.latency_ms for c in self.chunks if c.own or not own_only]

    def summary(self) -> dict[str, Any]:
        lat = self.latencies_ms()
        ga = [r for r in self.rpcs if r.method == "GetActions"]
        empty = [r for r in ga if r.error is None and r.nbytes == 0]
        obs_rpcs = [r for r in self.rpcs if r.method == "SendObservations" and r.error is None]
        return {
            "label": self.label,
            "server_address": self.server_address,
            "start_ok": self.start_ok,
            "setup_s": self.setup_s,
            "timed_out": self.timed_out,
            "elapsed_s": self.elapsed_s,
            "actions_executed": self.actions_executed,
            "actions_per_second": self.actions_per_second,
            "time_to_first_action_s": self.time_to_first_action_s,
            "chunks": len(self.chunks),
            "foreign_chunks": sum(not c.own for c in self.chunks),
            "chunk_sizes": sorted({c.size for c in self.chunks}),
            "chunk_latency_ms_median": percentile(lat, 50),
            "chunk_latency_ms_p95": percentile(lat, 95),
            "chunk_latency_ms_min": min(lat) if lat else None,
            "chunk_latency_ms_max": max(lat) if lat else None,
            "chunks_into_empty_queue": sum(c.queue_before == 0 for c in self.chunks),
            "get_actions_calls": len(ga),
            "get_actions_empty": len(empty),
            "get_actions_empty_ms_median": percentile([(r.end - r.start) * 1e3 for r in empty], 50),
            "get_actions_errors": sum(r.error is not None for r in ga),
            # From one GetActions reply to the client's next GetActions call.
            "get_actions_gap_ms_median": percentile([(b.start - a.end) * 1e3 for a, b in zip(ga, ga[1:])], 50),
            "observations_sent": len(self.observations),
            "observations_must_go": sum(o["must_go"] for o in self.observations),
            "observation_bytes_median": percentile([r.nbytes for r in obs_rpcs], 50),
            "send_observation_ms_median": percentile([(r.end - r.start) * 1e3 for r in obs_rpcs], 50),
            "errors": len(self.errors),
            "warnings": len(self.warnings),
            "shutdown_errors": len(self.shutdown_errors),
        }

    def to_dict(self, with_records: bool = True) -> dict[str, Any]:
        d = {"summary": self.summary()}
        if with_records:
            d.update(
                chunks=[asdict(c) for c in self.chunks],
                rpcs=[asdict(r) for r in self.rpcs],
                observations=self.observations,
                executed=self.executed,
                errors=self.errors,
                warnings=self.warnings,
                shutdown_errors=self.shutdown_errors,
                first_observation=self.first_observation,
                policy_config=self.policy_config,
                action_queue_sizes=self.action_queue_sizes,
            )
        return d


class _Records(logging.Handler):
    def __init__(self, result: RunResult, stopping: threading.Event):
        super().__init__(logging.WARNING)
        self.result, self.stopping = result, stopping

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if record.levelno >= logging.ERROR:
            (self.result.shutdown_errors if self.stopping.is_set() else self.result.errors).append(msg)
        else:
            self.result.warnings.append(msg)


class _StubProbe:
    """Stands in for the client's AsyncInferenceStub and records every call."""

    def __init__(self, stub, result: RunResult, capture: bool):
        self._stub, self._result, self._capture = stub, result, capture
        self._lock = threading.Lock()
        self.last_reply = threading.local()

    def _record(self, rpc: Rpc) -> None:
        with self._lock:
            self._result.rpcs.append(rpc)

    def _call(self, method: str, request, nbytes: int, **kw):
        t0 = time.time()
        try:
            reply = getattr(self._stub, method)(request, **kw)
        except grpc.RpcError as e:
            self._record(Rpc(method, t0, time.time(), nbytes, f"{e.code()}: {e.details()}"))
            raise
        return t0, reply

    def Ready(self, request, **kw):  # noqa: N802
        t0, reply = self._call("Ready", request, 0, **kw)
        self._record(Rpc("Ready", t0, time.time(), 0))
        return reply

    def SendPolicyInstructions(self, request, **kw):  # noqa: N802
        if self._capture:
            self._result.payloads.setdefault("policy_setup", bytes(request.data))
        t0, reply = self._call("SendPolicyInstructions", request, len(request.data), **kw)
        self._record(Rpc("SendPolicyInstructions", t0, time.time(), len(request.data)))
        return reply

    def SendObservations(self, request_iterator, **kw):  # noqa: N802
        sent = []

        def counting():
            for msg in request_iterator:
                sent.append(msg.data)
                yield msg

        t0 = time.time()
        try:
            reply = self._stub.SendObservations(counting(), **kw)
        except grpc.RpcError as e:
            self._record(Rpc("SendObservations", t0, time.time(), sum(map(len, sent)), f"{e.code()}: {e.details()}"))
            raise
        self._record(Rpc("SendObservations", t0, time.time(), sum(map(len, sent))))
        if self._capture and "observation" not in self._result.payloads:
            self._result.payloads["observation"] = b"".join(sent)
        return reply

    def GetActions(self, request, **kw):  # noqa: N802
        t0, reply = self._call("GetActions", request, 0, **kw)
        t1 = time.time()
        self.last_reply.time = t1
        self._record(Rpc("GetActions", t0, t1, len(reply.data)))
        if self._capture and reply.data and "actions" not in self._result.payloads:
            self._result.payloads["actions"] = bytes(reply.data)
        return reply

    def __getattr__(self, name):
        return getattr(self._stub, name)


def describe_observation(obs: dict) -> dict:
    out = {}
    for k, v in obs.items():
        if isinstance(v, np.ndarray):
            out[k] = {"type": "numpy.ndarray", "shape": list(v.shape), "dtype": str(v.dtype)}
        else:
            out[k] = {"type": f"{type(v).__module__}.{type(v).__qualname__}", "value": v if isinstance(v, (int, float, str)) else repr(v)}
    return out


def _default_actions_per_chunk(path: str) -> int:
    try:
        return int(json.loads((Path(path) / "config.json").read_text())["chunk_size"])
    except (OSError, KeyError, ValueError):
        return 50


def run_client(
    server_address: str,
    robot_config: robot_double.VlaDoubleConfig,
    *,
    policy_type: str = "pi0",
    pretrained_name_or_path: str | Path = FIXTURE_PI0,
    actions_per_chunk: int | None = None,
    fps: int = 30,
    chunk_size_threshold: float = 0.5,
    aggregate_fn_name: str = "weighted_average",
    task: str = "pick up the cube",
    max_actions: int = 20,
    timeout_s: float = 60.0,
    start_timeout_s: float | None = None,
    policy_device: str = "cpu",
    label: str | None = None,
    capture_payloads: bool = False,
    join_timeout_s: float = 10.0,
    start_delay_s: float = 0.0,
) -> RunResult:
    """One RobotClient against `server_address` until `max_actions` actions ran or
    `timeout_s` (from the start of the control loop; `start()` has `start_timeout_s`,
    by default `timeout_s`) passed. A local `pretrained_name_or_path` is made absolute:
    LeRobot's server resolves it on its own filesystem, from its own working directory."""
    if start_delay_s:
        time.sleep(start_delay_s)
    p = Path(str(pretrained_name_or_path))
    pretrained = str(p.resolve()) if p.exists() else str(pretrained_name_or_path)
    if actions_per_chunk is None:
        actions_per_chunk = _default_actions_per_chunk(pretrained)
    label = label or f"client-{id(robot_config):x}"
    result = RunResult(label=label, server_address=server_address, max_actions=max_actions)

    cfg = RobotClientConfig(
        policy_type=policy_type,
        pretrained_name_or_path=pretrained,
        robot=robot_config,
        actions_per_chunk=actions_per_chunk,
        task=task,
        server_address=server_address,
        policy_device=policy_device,
        chunk_size_threshold=chunk_size_threshold,
        fps=fps,
        aggregate_fn_name=aggregate_fn_name,
    )
    client = RobotClient(cfg)  # builds and connects the robot double, opens the channel
    robot: robot_double.VlaDouble = client.robot
    result.policy_config = {
        "policy_type": client.policy_config.policy_type,
        "pretrained_name_or_path": client.policy_config.pretrained_name_or_path,
        "lerobot_features": client.policy_config.lerobot_features,
        "actions_per_chunk": client.policy_config.actions_per_chunk,
        "device": client.policy_config.device,
        "rename_map": client.policy_config.rename_map,
    }

    stopping = threading.Event()
    done = threading.Event()
    logger = logging.getLogger(f"{RobotClient.prefix}.{label}")
    handler = _Records(result, stopping)
    logger.addHandler(handler)
    client.logger = logger  # instance attribute: the class's logger is shared by all clients

    probe = _StubProbe(client.stub, result, capture_payloads)
    client.stub = probe
    own_timestamps: set[float] = set()
    lock = threading.Lock()

    inner_send = client.send_observation

    def send_observation(obs: TimedObservation) -> bool:
        with lock:
            own_timestamps.add(obs.get_timestamp())
            if result.first_observation is None:
                result.first_observation = describe_observation(obs.get_observation())
            result.observations.append({"timestamp": obs.get_timestamp(), "timestep": obs.get_timestep(),
                                        "must_go": bool(obs.must_go), "t_sent": time.time()})
        return inner_send(obs)

    client.send_observation = send_observation

    inner_aggregate = client._aggregate_action_queues  # noqa: SLF001

    def aggregate(incoming, aggregate_fn=None):
        recv = getattr(probe.last_reply, "time", time.time())
        if incoming:
            with client.action_queue_lock:
                before = client.action_queue.qsize()
            first = incoming[0]
            with lock:
                own = first.get_timestamp() in own_timestamps
            result.chunks.append(Chunk(recv, len(incoming), int(first.get_timestep()), float(first.get_timestamp()),
                                       (recv - first.get_timestamp()) * 1e3, own, before))
        return inner_aggregate(incoming, aggregate_fn)

    client._aggregate_action_queues = aggregate  # noqa: SLF001

    inner_action = client.control_loop_action

    def control_loop_action(verbose: bool = False):
        out = inner_action(verbose)
        with client.latest_action_lock:
            step = client.latest_action
        if robot.executed:
            robot.executed[-1].timestep = step
        if robot.executed_count() >= max_actions:
            done.set()
        return out

    client.control_loop_action = control_loop_action

    def guarded(name, fn, *a, **kw):
        try:
            fn(*a, **kw)
        except Exception as e:  # noqa: BLE001
            (result.shutdown_errors if stopping.is_set() else result.errors).append(f"{name} thread crashed: {e!r}")
        finally:
            if not stopping.is_set():
                done.set()  # a thread that ends early ends the run

    try:
        # start() has no deadline of its own: run it in a thread.
        started: dict[str, Any] = {}
        t0 = time.perf_counter()
        st = threading.Thread(target=lambda: started.setdefault("ok", client.start()), daemon=True)
        st.start()
        st.join(start_timeout_s or timeout_s)
        result.setup_s = time.perf_counter() - t0
        result.start_ok = bool(started.get("ok"))
        if not result.start_ok:
            if st.is_alive():
                result.errors.append(f"start() did not return in {start_timeout_s or timeout_s}s")
            stopping.set()
            client.stop()
            st.join(join_timeout_s)
            return result

        receiver = threading.Thread(target=guarded, args=("receive_actions", client.receive_actions), daemon=True,
                                    name=f"{label}-receive")
        control = threading.Thread(target=guarded, args=("control_loop", client.control_loop),
                                   kwargs={"task": task}, daemon=True, name=f"{label}-control")
        result.t_loop_start = time.time()
        receiver.start()
        control.start()
        result.timed_out = not done.wait(timeout_s)
        stopping.set()
        t_stop = time.time()
        client.stop()
        control.join(join_timeout_s)
        receiver.join(join_timeout_s)
        result.elapsed_s = t_stop - result.t_loop_start
        for name, th in (("control_loop", control), ("receive_actions", receiver)):
            if th.is_alive():
                result.shutdown_errors.append(f"{name} thread still alive {join_timeout_s}s after stop()")
    finally:
        logger.removeHandler(handler)
        result.executed = [asdict(e) for e in robot.executed_snapshot()]
        result.action_queue_sizes = list(client.action_queue_size)
    return result


def _barrier_init(barrier) -> None:
    global _START_BARRIER
    _START_BARRIER = barrier


_START_BARRIER = None


def _run_in_child(server_address: str, robot_config, label: str, kwargs: dict) -> RunResult:
    if _START_BARRIER is not None:
        _START_BARRIER.wait()  # every child has imported LeRobot and torch: start together
    return run_client(server_address, robot_config, label=label, **kwargs)


def run_clients(server_address: str, robot_configs: list, *, labels: list[str] | None = None,
                stagger_s: float = 0.0, **kwargs) -> list[RunResult]:
    """Several `run_client`s at once against one server, each in its own process with its
    own robot double, channel and result, as separate robots are. (In one process, gRPC
    gives every channel to the same address with the same options one shared connection,
    its global subchannel pool, so a server that tells robots apart by connection would
    see one robot.) The clients start together once every process has imported LeRobot;
    `stagger_s` delays each start after the first."""
    labels = labels or [f"client-{i}" for i in range(len(robot_configs))]
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(len(robot_configs))
    with ProcessPoolExecutor(len(robot_configs), mp_context=ctx, initializer=_barrier_init,
                             initargs=(barrier,)) as pool:
        futures = []
        for i, cfg in enumerate(robot_configs):
            kw = dict(kwargs)
            if i and stagger_s:
                kw["start_delay_s"] = i * stagger_s
            futures.append(pool.submit(_run_in_child, server_address, cfg, labels[i], kw))
        return [f.result() for f in futures]


def decode_payloads(result: RunResult) -> dict[str, Any]:
    """The captured payloads unpickled (needs LeRobot importable, as the client has)."""
    return {k: pickle.loads(v) for k, v in result.payloads.items()}  # nosec: our own capture
