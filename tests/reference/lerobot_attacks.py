"""Hostile messages that once exhausted vla-serve's LeRobot service, measured against it.

    .venv-test/bin/python tests/reference/lerobot_attacks.py [--bin target/release/vla-serve] [ATTACK ...]

A measurement to run by hand (not a pytest test). Each attack starts its own
`BIN serve --model demo --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0` under
`prlimit --as=4294967296` (4 GiB, so an attack that would blow up aborts the server, not
the machine; reported as "server aborted"), runs one bounded exchange against its gRPC port
(`transport.AsyncInference`, proto/lerobot/transport.proto), and stops it. Since each
server is fresh, its `VmHWM` (/proc/PID/status) is the attack's peak RSS; VmRSS and the
thread count are also sampled every 50 ms, which is what is left when the server died.
Afterwards it checks that the server still answers `GET /healthz`. Everything stays on
127.0.0.1. It prints a markdown table: attack | input size | server peak RSS | time |
answer | still serving.

| attack | what is sent |
|---|---|
| `clone-setup` | after `Ready`, a `SendPolicyInstructions` whose pickle memoises one long string and uses it as `observation.state`'s dtype, every one of its names and every `rename_map` key (about 115 KB and 562 KB) |
| `clone-obs` | after `Ready` and a valid setup, an observation whose pickle memoises one array and uses it as the value of many keys (about 131 KB and 1.85 MB) |
| `cpu` | a 2.1 MB observation: a 1.86M-item tuple memoised and passed to `numpy.dtype` by 20,000 REDUCEs; one, and two at once (two robots), with HTTP Acts (`POST /v1/sessions/s/act`, the demo's two 64 x 64 cameras, a state of 4) timed meanwhile |
| `streams` | 120 observation streams of BEGIN + 15 MiB, no END, on one connection; 300 over 3 connections |
| `parked` | one valid 15.98 MB observation (two 1632 x 1632 cameras) per robot, each robot its own connection (Ready, setup, observation, never GetActions): 60 and 234 robots |
| `cancel` | 8 robots at once, each sending the 15.98 MB observation (the heaviest within the limits) and cancelling after 0.7 s; the same cancelling as soon as the last part is sent; the same waiting for the answers |
| `nodes` | 15 MB of NONE / MEMOIZE opcodes as an observation |

With no ATTACK named, all run (several minutes). Pickles are written opcode by opcode as
tests/common/pickle.rs and tests/pickle_bombs.rs write them. Needs grpcio and
grpcio-tools (`.venv-test` has both; else `python3 -m venv /tmp/attackvenv &&
/tmp/attackvenv/bin/pip install grpcio grpcio-tools`); the stubs are generated into a
temporary directory at start. Observations go in 2 MiB parts, as LeRobot sends them.
"""

from __future__ import annotations

import argparse
import base64
import collections
import json
import struct
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "lerobot_client"))
from servers import VlaServeServer  # noqa: E402  (standard library only)

import grpc  # noqa: E402

MIB = 1 << 20
PART = 2 * MIB  # LeRobot's chunk size
AS_LIMIT = 4 << 30  # bytes: util-linux 2.38 reads "--as=4G" as 4 bytes
HELPERS = "lerobot.async_inference.helpers"
MOTORS = ["x", "y", "z", "grip"]
CAMERAS = ["scene", "wrist"]
STATE = [0.0, 0.0, 0.1, 0.0]
CLIP = 200


def stubs():
    """transport_pb2 / transport_pb2_grpc, generated into a temporary directory."""
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="lerobot-stubs-")
    proto_dir = ROOT / "proto" / "lerobot"
    rc = protoc.main(["protoc", f"-I{proto_dir}", f"--python_out={out}", f"--grpc_python_out={out}",
                      str(proto_dir / "transport.proto")])
    if rc != 0:
        sys.exit(f"protoc failed on {proto_dir / 'transport.proto'}")
    sys.path.insert(0, out)
    import transport_pb2
    import transport_pb2_grpc

    return transport_pb2, transport_pb2_grpc


pb, pb_grpc = stubs()


# --- pickles, opcode by opcode (tests/common/pickle.rs) ---------------------------------

class P:
    """A pickle written opcode by opcode (protocol 4 header; protocol-5 style arrays)."""

    def __init__(self, header: bool = True):
        self.b = bytearray(b"\x80\x04" if header else b"")

    def op(self, b: bytes) -> "P":
        self.b += b
        return self

    def str(self, s: str) -> "P":
        e = s.encode()
        return self.op(b"X" + struct.pack("<I", len(e)) + e)

    def bytes(self, data: bytes) -> "P":
        return self.op(b"\x8e" + struct.pack("<Q", len(data)) + data)

    def int(self, n: int) -> "P":
        return self.op(b"J" + struct.pack("<I", n))

    def float(self, x: float) -> "P":
        return self.op(b"G" + struct.pack(">d", x))

    def put(self, key: int) -> "P":
        return self.op(b"r" + struct.pack("<I", key))

    def get(self, key: int) -> "P":
        return self.op(b"j" + struct.pack("<I", key))

    def glob(self, module: str, name: str) -> "P":
        return self.str(module).str(name).op(b"\x93")

    def dtype_u1(self) -> "P":
        """`np.dtype("u1")` with its byte order set, as numpy pickles it."""
        return (self.glob("numpy", "dtype").str("u1").op(b"\x89\x88\x87R").op(b"(K\x03").str("|")
                .op(b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb"))

    def array(self, data: bytes, h: int, w: int) -> "P":
        """A protocol-5 `_frombuffer` array of `data`, shape (h, w, 3)."""
        return (self.glob("numpy.core.numeric", "_frombuffer").op(b"(").bytes(data).dtype_u1()
                .int(h).int(w).op(b"K\x03\x87").str("C").op(b"tR"))

    def observation(self, body) -> bytes:
        """`TimedObservation(timestamp, timestep, observation={...})`, the pairs from `body`."""
        self.glob(HELPERS, "TimedObservation").op(b")\x81}(").str("timestamp").op(b"G" + bytes(8))
        self.str("timestep").op(b"K\x01").str("observation").op(b"}(")
        body(self)
        return bytes(self.op(b"uub.").b)

    def stop(self) -> bytes:
        return bytes(self.op(b".").b)


def setup_pickle(h: int, w: int) -> bytes:
    """A valid `RemotePolicyConfig` for the demo's robot, cameras of h x w."""
    p = (P().glob(HELPERS, "RemotePolicyConfig").op(b")\x81}(").str("policy_type").str("pi0")
         .str("pretrained_name_or_path").str("user/model").str("lerobot_features").op(b"}(")
         .str("observation.state").op(b"}(").str("dtype").str("float32").str("shape")
         .int(len(MOTORS)).op(b"\x85").str("names").op(b"("))
    for m in MOTORS:
        p.str(f"{m}.pos")
    p.op(b"lu")
    for c in CAMERAS:
        (p.str(f"observation.images.{c}").op(b"}(").str("dtype").str("image").str("shape")
         .int(h).int(w).op(b"K\x03\x87").str("names").op(b"(").str("height").str("width")
         .str("channels").op(b"lu"))
    return p.op(b"u").str("actions_per_chunk").op(b"K\x05").str("device").str("cpu").op(b"ub").stop()


def observation_pickle(h: int, w: int, fill: int = 1) -> bytes:
    """A valid `TimedObservation` of the demo's robot, cameras of h x w."""
    image = bytes([fill]) * (h * w * 3)

    def body(p):
        for m, v in zip(MOTORS, STATE):
            p.str(f"{m}.pos").float(v)
        for c in CAMERAS:
            p.str(c).array(image, h, w)
        p.str("task").str("pick up the red cube")

    return P().observation(body)


def clone_setup(string_bytes: int, names: int, keys: int) -> bytes:
    """A memoised string at every use (tests/pickle_bombs.rs): the dtype of
    `observation.state`, each of its `names` names and each `rename_map` key."""
    p = (P().glob(HELPERS, "RemotePolicyConfig").op(b")\x81}(").str("lerobot_features").op(b"}(")
         .str("observation.state").op(b"}(").str("dtype").str("k" * string_bytes).put(0)
         .str("names").op(b"("))
    for _ in range(names):
        p.get(0)
    p.op(b"lu").op(b"u").str("rename_map").op(b"}(")
    for i in range(keys):
        p.get(0).str(str(i))
    return p.op(b"uub").stop()


def clone_observation(image_bytes: int, keys: int) -> bytes:
    """A memoised array at every key (tests/pickle_bombs.rs)."""
    image = bytes([7]) * image_bytes

    def body(p):
        p.str("front").array(image, 1, image_bytes // 3).put(1)
        for i in range(keys):
            p.str(f"k{i}").get(1)

    return P().observation(body)


def cpu_bomb(items: int, reduces: int) -> bytes:
    """A long argument tuple at every REDUCE (tests/pickle_bombs.rs): `numpy.dtype`
    memoised, an `items`-item tuple memoised, then `reduces` x (get, get, REDUCE, POP)."""
    p = P().glob("numpy", "dtype").put(2).str("f4").op(b"(")
    p.op(b"N" * items).op(b"t").put(3).op(b"0")
    p.op((b"j" + struct.pack("<I", 2) + b"j" + struct.pack("<I", 3) + b"R0") * reduces)
    return p.op(b"N").stop()


def node_flood(total_bytes: int) -> bytes:
    """One-byte opcodes, each a node or a memo entry: NONE, MEMOIZE, ..."""
    return b"\x80\x04" + b"N\x94" * ((total_bytes - 3) // 2) + b"."


# --- the server -------------------------------------------------------------------------

class Server(VlaServeServer):
    """vla-serve under `prlimit --as` (4 GiB), its memory and threads sampled every 50 ms."""

    def __init__(self, binary, extra=()):
        super().__init__(binary, "demo", extra, start_timeout_s=120)
        self.cmd = ["prlimit", f"--as={AS_LIMIT}", "--", *self.cmd]  # prlimit execs: same pid
        self.max_rss_kb = 0
        self.max_threads = 0
        self._stop = threading.Event()
        self.began = self.ended = None

    def begin(self):
        """The attack's traffic starts (robots are connected and set up)."""
        self.began = time.monotonic()

    def end(self):
        """Every answer to the attack is in (before the client cleans up)."""
        self.ended = time.monotonic()

    def start(self):
        super().start()
        self.pid = self.proc.pid
        self.idle_rss_kb = self.status("VmRSS") or 0
        self.idle_threads = self.status("Threads") or 0
        threading.Thread(target=self._sample, daemon=True).start()
        return self

    def status(self, key: str) -> int | None:
        try:
            with open(f"/proc/{self.pid}/status") as f:
                for line in f:
                    if line.startswith(key + ":"):
                        return int(line.split()[1])
        except (OSError, ValueError):
            return None
        return None

    def _sample(self):
        while not self._stop.is_set() and self.proc.poll() is None:
            rss, threads = self.status("VmRSS"), self.status("Threads")
            if rss:
                self.max_rss_kb = max(self.max_rss_kb, rss)
            if threads:
                self.max_threads = max(self.max_threads, threads)
            self._stop.wait(0.05)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def http(self, method: str, path: str, body: bytes | None = None, timeout: float = 10.0):
        req = urllib.request.Request(f"http://{self.http_address}{path}", data=body, method=method,
                                     headers={"content-type": "application/json"} if body else {})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def healthy(self) -> str:
        if not self.alive():
            return "no (server aborted)"
        try:
            status, body = self.http("GET", "/healthz", timeout=10)
            return "yes" if status == 200 else f"no (/healthz {status})"
        except OSError as e:
            return f"no (/healthz: {e})"

    def abort_reason(self) -> str:
        rc = self.proc.returncode
        why = f"signal {-rc}" if rc is not None and rc < 0 else f"exit {rc}"
        lines = [x for x in self.log_tail(20000).splitlines() if x.strip()]
        alloc = [x for x in lines if "memory allocation" in x]
        last = (alloc or lines or [""])[-1].strip()
        return f"server aborted ({why}): {last}"[:CLIP]

    def stop(self, timeout_s: float = 10.0):
        self._stop.set()
        super().stop(timeout_s)


def channel(address: str) -> grpc.Channel:
    # Its own subchannel: each channel is its own connection, so its own robot.
    return grpc.insecure_channel(address, options=[
        ("grpc.use_local_subchannel_pool", 1),
        ("grpc.max_send_message_length", 64 * MIB),
        ("grpc.max_receive_message_length", 64 * MIB),
    ])


class Robot:
    """One connection: Ready, then (unless `setup` is None) SendPolicyInstructions."""

    def __init__(self, address: str, setup: bytes | None = None):
        self.channel = channel(address)
        self.stub = pb_grpc.AsyncInferenceStub(self.channel)
        self.stub.Ready(pb.Empty(), timeout=30)
        if setup is not None:
            self.stub.SendPolicyInstructions(pb.PolicySetup(data=setup), timeout=30)

    def close(self):
        self.channel.close()


def parts(data: bytes):
    """LeRobot's chunking: one part is END alone; else BEGIN, MIDDLE..., END."""
    if len(data) <= PART:
        yield pb.Observation(transfer_state=pb.TRANSFER_END, data=data)
        return
    for i in range(0, len(data), PART):
        state = pb.TRANSFER_BEGIN if i == 0 else (pb.TRANSFER_END if i + PART >= len(data) else pb.TRANSFER_MIDDLE)
        yield pb.Observation(transfer_state=state, data=data[i:i + PART])


def outcome(call) -> str:
    """`OK` or `CODE: message`, clipped."""
    try:
        call()
        return "OK"
    except grpc.RpcError as e:
        return f"{e.code().name}: {e.details() or ''}"[:CLIP]


def tally(answers) -> str:
    """Distinct answers with their counts, most common first, each clipped (to 200
    characters when there is one, 100 when there are several)."""
    counts = collections.Counter(a or "no answer" for a in answers)
    if len(answers) == 1:
        return answers[0][:CLIP]
    clip = CLIP if len(counts) == 1 else CLIP // 2
    return "; ".join(f"{n} x {a[:clip]}" for a, n in counts.most_common())


def size(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.0f} KB"


# --- the attacks ------------------------------------------------------------------------

SETUP = setup_pickle(64, 64)


def attack_clone_setup(srv, string_bytes, names, keys):
    bomb = clone_setup(string_bytes, names, keys)
    robot = Robot(srv.address)
    try:
        srv.begin()
        answer = outcome(lambda: robot.stub.SendPolicyInstructions(pb.PolicySetup(data=bomb), timeout=120))
        srv.end()
    finally:
        robot.close()
    return size(len(bomb)), answer, ""


def attack_clone_obs(srv, image_bytes, keys):
    bomb = clone_observation(image_bytes, keys)
    robot = Robot(srv.address, SETUP)
    try:
        srv.begin()
        answer = outcome(lambda: robot.stub.SendObservations(parts(bomb), timeout=120))
        srv.end()
    finally:
        robot.close()
    return size(len(bomb)), answer, ""


class ActProbe:
    """HTTP Acts one after another (at most 2,000, each within 300 s) while an attack runs."""

    def __init__(self, srv):
        meta = json.loads(srv.http("GET", "/v1/metadata")[1])["model"]
        n = meta["image_size"]
        img = {"height": n, "width": n, "encoding": "rgb8", "data": base64.b64encode(bytes(n * n * 3)).decode()}
        self.body = json.dumps({"images": {c: img for c in meta["cameras"]}, "state": [0.0] * meta["state_dim"],
                                "prompt": "pick up the red cube"}).encode()
        self.srv, self.lat, self.fails = srv, [], []
        self.done = threading.Event()

    def act(self) -> float:
        t = time.monotonic()
        status, body = self.srv.http("POST", "/v1/sessions/probe/act", self.body, timeout=300)
        if status != 200:
            raise RuntimeError(f"HTTP {status}: {body[:100]!r}")
        return (time.monotonic() - t) * 1000

    def baseline(self) -> float:
        return sorted(self.act() for _ in range(5))[2]

    def run(self):
        for _ in range(2000):
            if self.done.is_set() or not self.srv.alive():
                return
            try:
                self.lat.append(self.act())
            except Exception as e:  # noqa: BLE001 (reported, not raised)
                self.fails.append(str(e)[:80])
                return

    def report(self, before: float) -> str:
        if not self.lat:
            return f"HTTP Act: none answered ({'; '.join(self.fails) or 'no time'}), {before:.0f} ms before"
        s = sorted(self.lat)
        text = (f"HTTP Act meanwhile: median {s[len(s) // 2]:.0f} ms, max {s[-1]:.0f} ms over {len(s)} "
                f"(before: {before:.0f} ms)")
        return text + (f", failed: {self.fails[0]}" if self.fails else "")


def attack_cpu(srv, at_once, items=1_860_000, reduces=20_000):
    bomb = cpu_bomb(items, reduces)
    robots = [Robot(srv.address, SETUP) for _ in range(at_once)]
    probe = ActProbe(srv)
    before = probe.baseline()
    answers = [None] * at_once

    def send(i):
        answers[i] = outcome(lambda: robots[i].stub.SendObservations(parts(bomb), timeout=300))

    threads = [threading.Thread(target=send, args=(i,)) for i in range(at_once)]
    prober = threading.Thread(target=probe.run)
    srv.begin()
    for t in threads:
        t.start()
    prober.start()
    for t in threads:
        t.join(310)
    srv.end()
    probe.done.set()
    prober.join(310)
    for r in robots:
        r.close()
    input_size = size(len(bomb)) if at_once == 1 else f"{at_once} x {size(len(bomb))}"
    return input_size, tally(answers), probe.report(before)


def attack_streams(srv, streams, conns, mib=15, hold_s=80.0):
    """`streams` SendObservations of BEGIN + `mib` MiB (2 MiB parts), never END, spread over
    `conns` connections; the client holds each open up to `hold_s`."""
    robots = [Robot(srv.address, SETUP) for _ in range(conns)]
    release = threading.Event()
    chunk = b"\x01" * PART
    total = mib * MIB

    def unfinished():
        sent = 0
        while sent < total:
            n = min(PART, total - sent)
            yield pb.Observation(transfer_state=pb.TRANSFER_BEGIN if sent == 0 else pb.TRANSFER_MIDDLE,
                                 data=chunk[:n])
            sent += n
        release.wait(hold_s)  # no END: the stream stays open, half sent

    srv.begin()
    calls = [robots[i % conns].stub.SendObservations.future(unfinished(), timeout=hold_s + 10)
             for i in range(streams)]
    deadline = time.monotonic() + hold_s + 20
    answers = []
    for c in calls:
        try:
            c.result(timeout=max(0.1, deadline - time.monotonic()))
            answers.append("OK")
        except grpc.FutureTimeoutError:
            answers.append("no answer within the client's hold")
        except grpc.RpcError as e:
            answers.append(f"{e.code().name}: {e.details() or ''}")
    srv.end()
    release.set()
    for c in calls:
        c.cancel()
    for r in robots:
        r.close()
    where = "one connection" if conns == 1 else f"{conns} connections"
    return f"{streams} x {mib} MiB on {where}", tally(answers), ""


PARKED_OBS = None


def parked_observation() -> bytes:
    global PARKED_OBS
    if PARKED_OBS is None:
        PARKED_OBS = observation_pickle(1632, 1632)
    return PARKED_OBS


def attack_parked(srv, robots_n):
    obs = parked_observation()
    setup = setup_pickle(1632, 1632)
    robots: list[Robot | None] = [None] * robots_n
    answers = [None] * robots_n

    def one(i):
        try:
            robots[i] = Robot(srv.address, setup)
        except grpc.RpcError as e:
            answers[i] = f"setup {e.code().name}: {e.details() or ''}"
            return
        answers[i] = outcome(lambda: robots[i].stub.SendObservations(parts(obs), timeout=120))

    srv.begin()
    with ThreadPoolExecutor(8) as pool:
        list(pool.map(one, range(robots_n)))
    srv.end()
    time.sleep(1.0)  # the last ones parked; every connection still open
    rss_parked = srv.status("VmRSS")
    for r in robots:
        if r is not None:
            r.close()
    note = f"VmRSS with all {robots_n} connected: {rss_parked / 1024:.0f} MB" if rss_parked else ""
    return f"{robots_n} robots x {size(len(obs))}", tally(answers), note


def attack_cancel(srv, clients=8, cancel_after: float | str | None = 0.7):
    """`clients` robots at once, each sending the 15.98 MB observation (the heaviest one
    within every limit: two 1632 x 1632 cameras to resize), cancelling `cancel_after`
    seconds after the call began, or "sent": as soon as its last part is handed to gRPC,
    while the server decodes; None waits for the answers."""
    obs = parked_observation()
    robots = [Robot(srv.address, SETUP) for _ in range(clients)]
    calls = []

    def sent_then_cancel(i):
        yield from parts(obs)
        threading.Timer(0.01, lambda: calls[i].cancel()).start()

    srv.begin()
    for i, r in enumerate(robots):
        calls.append(r.stub.SendObservations.future(sent_then_cancel(i) if cancel_after == "sent" else parts(obs),
                                                    timeout=120))
    if isinstance(cancel_after, (int, float)):
        for c in calls:
            threading.Timer(cancel_after, c.cancel).start()
    answers = []
    for c in calls:
        try:
            c.result(timeout=130)
            answers.append("OK")
        except grpc.FutureCancelledError:
            answers.append("CANCELLED (by the client)")
        except grpc.FutureTimeoutError:
            answers.append("no answer in 130 s")
        except grpc.RpcError as e:
            answers.append(f"{e.code().name}: {e.details() or ''}")
    srv.end()
    time.sleep(3.0)  # what the clients left behind runs on; the sampler watches
    for r in robots:
        r.close()
    verb = {None: "waiting", "sent": "cancelling once sent"}.get(cancel_after, f"cancelling at {cancel_after} s")
    note = f"server threads: {srv.idle_threads} idle, at most {srv.max_threads}"
    return f"{clients} x {size(len(obs))}, {verb}", tally(answers), note


def attack_nodes(srv, total=15_000_000):
    bomb = node_flood(total)
    robot = Robot(srv.address, SETUP)
    try:
        srv.begin()
        answer = outcome(lambda: robot.stub.SendObservations(parts(bomb), timeout=120))
        srv.end()
    finally:
        robot.close()
    return size(len(bomb)), answer, ""


ATTACKS = {
    "clone-setup": [
        ("1. clone bomb, SendPolicyInstructions (small)", lambda s: attack_clone_setup(s, 50 << 10, 6_000, 2_300)),
        ("1. clone bomb, SendPolicyInstructions (large)", lambda s: attack_clone_setup(s, 100 << 10, 34_000, 20_000)),
    ],
    "clone-obs": [
        ("1. clone bomb, observation (small)", lambda s: attack_clone_obs(s, 65_535, 4_400)),
        ("1. clone bomb, observation (large)", lambda s: attack_clone_obs(s, 600_000, 78_000)),
    ],
    "cpu": [
        ("2. CPU bomb, one observation", lambda s: attack_cpu(s, 1)),
        ("2. CPU bomb, two at once", lambda s: attack_cpu(s, 2)),
    ],
    "streams": [
        ("3. unfinished streams, one connection", lambda s: attack_streams(s, 120, 1)),
        ("3. unfinished streams, 3 connections", lambda s: attack_streams(s, 300, 3)),
    ],
    "parked": [
        ("4. parked observations, 60 robots", lambda s: attack_parked(s, 60)),
        ("4. parked observations, 234 robots", lambda s: attack_parked(s, 234)),
    ],
    "cancel": [
        ("5. 8 heavy observations, cancelled at 0.7 s", lambda s: attack_cancel(s)),
        ("5. 8 heavy observations, cancelled once sent", lambda s: attack_cancel(s, cancel_after="sent")),
        ("5. 8 heavy observations, waited for", lambda s: attack_cancel(s, cancel_after=None)),
    ],
    "nodes": [
        ("6. node amplification", lambda s: attack_nodes(s)),
    ],
}


def run_one(binary, name, attack):
    srv = Server(binary).start()
    try:
        t0 = time.monotonic()
        try:
            input_size, answer, note = attack(srv)
        except Exception as e:  # noqa: BLE001 (a dead server shows up as the client's error)
            input_size, answer, note = "?", f"client error: {type(e).__name__}: {e}"[:CLIP], ""
        elapsed = (srv.ended or time.monotonic()) - (srv.began or t0)
        time.sleep(0.3)
        serving = srv.healthy()
        if srv.alive():
            hwm = srv.status("VmHWM") or srv.max_rss_kb
            peak = f"{hwm / 1024:.0f} MB (idle {srv.idle_rss_kb / 1024:.0f} MB)"
        else:
            peak = f"aborted; {srv.max_rss_kb / 1024:.0f} MB last sampled"
            answer = f"{srv.abort_reason()} / client: {answer}"[:CLIP]
        if note:
            serving += f"; {note}"
        return [name, input_size, peak, f"{elapsed:.1f} s", answer, serving]
    finally:
        srv.stop()


def cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=str(ROOT / "target" / "release" / "vla-serve"))
    ap.add_argument("attacks", nargs="*", metavar="ATTACK", help=f"any of {', '.join(ATTACKS)} (default: all)")
    args = ap.parse_args()
    unknown = [a for a in args.attacks if a not in ATTACKS]
    if unknown:
        ap.error(f"unknown attack {', '.join(unknown)}: choose from {', '.join(ATTACKS)}")
    if not Path(args.bin).exists():
        sys.exit(f"no binary at {args.bin}: cargo build --release --bin vla-serve")
    chosen = args.attacks or list(ATTACKS)
    rows = []
    for key in chosen:
        for name, attack in ATTACKS[key]:
            row = run_one(args.bin, name, attack)
            print(" | ".join(row), file=sys.stderr, flush=True)
            rows.append(row)
    print()
    print(f"`{Path(args.bin).name}` under `prlimit --as={AS_LIMIT}` (4 GiB), a fresh `serve --model demo` per row:")
    print()
    print("| attack | input size | server peak RSS | time | answer | still serving |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(cell(c) for c in row) + " |")


if __name__ == "__main__":
    main()
