"""Hostile and heavy clients against one vla-serve binary, for before / after figures.

    python3 tests/reference/hostile_clients.py BINARY [SCENARIO ...]

Each scenario starts `BINARY serve --model tiny` on free ports of 127.0.0.1 (nothing else
is ever contacted), runs a bounded exchange, prints one line and stops the server. With no
scenario named, all run (a few minutes). Standard library only.

| scenario | what it sends | what it reports |
|---|---|---|
| `flatten` | a 1 MB msgpack body: one 1,000,000-byte key over a map of 8,000 short keys | status, reply size, time, the server's peak RSS |
| `rtc` | 12 sessions of `euler-100` Acts, beside a robot sending `rtc {executed: 2, hz: 50}` for 20 s | the robot's replies by status, and its chunks by RTC status / delay source |
| `prompt` | 60 sessions, each one Act with an 8 MB prompt, `--max-cache-bytes 200000000` | the cache-bytes gauge against the RSS |
| `png` | 64 PNG Acts at once, each a 2600 x 1800 frame (14 MB decoded) | statuses and the server's peak RSS |
| `stalled` | 40 request bodies begun and never finished at `--max-connections 40`, then 20 probes; one at the defaults | probes served, stalled ones closed, when a stalled body is closed |
| `announced` | a head announcing 300 MiB, no body; a JSON body sent as `text/plain` | the first answer and its delay |

Peak RSS is the server's `VmHWM`, so each scenario runs on a fresh process.
"""

import base64
import json
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zlib

BIN = sys.argv[1] if len(sys.argv) > 1 else sys.exit(__doc__)
ACT_HEAD = "POST /v1/sessions/s/act HTTP/1.1\r\nHost: x\r\nContent-Type: {}\r\nContent-Length: {}\r\n\r\n"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, *extra):
        self.http = free_port()
        self.proc = subprocess.Popen(
            [BIN, "serve", "--model", "tiny", "--http-addr", f"127.0.0.1:{self.http}",
             "--grpc-addr", f"127.0.0.1:{free_port()}", *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(600):
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.http}/readyz", timeout=1)
                return
            except Exception:
                time.sleep(0.1)
        raise SystemExit("the server did not start")

    def memory_mb(self, key="VmHWM"):
        for line in open(f"/proc/{self.proc.pid}/status"):
            if line.startswith(key):
                return int(line.split()[1]) / 1024
        return float("nan")

    def post(self, path, body, ctype="application/json", timeout=300):
        req = urllib.request.Request(f"http://127.0.0.1:{self.http}{path}", data=body,
                                     headers={"content-type": ctype}, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def stop(self):
        self.proc.kill()
        self.proc.wait()


def mp_str(s):
    b = s.encode()
    n = len(b)
    if n < 32:
        return bytes([0xa0 | n]) + b
    return b"\xdb" + struct.pack(">I", n) + b


def mp_map(n):
    return bytes([0x80 | n]) if n < 16 else b"\xdf" + struct.pack(">I", n)


def act_body(prompt, rtc=None, sampler=None):
    img = base64.b64encode(bytes(32 * 32 * 3)).decode()
    d = {"images": {"base_0_rgb": {"height": 32, "width": 32, "data": img}},
         "state": [0.0] * 8, "prompt": prompt, "seed": 1}
    if rtc is not None:
        d["rtc"] = rtc
    if sampler:
        d["sampler"] = sampler
    return json.dumps(d).encode()


def flatten():
    s = Server()
    leaves = [format(i, "x") for i in range(8000)]
    body = mp_map(1) + mp_str("k" * 1_000_000) + mp_map(len(leaves)) + b"".join(
        mp_str(k) + b"\xc0" for k in leaves)
    t = time.time()
    status, reply = s.post("/v1/sessions/a/act", body, "application/msgpack")
    took = time.time() - t
    alive = s.proc.poll() is None
    print(f"flatten: {len(body) / 1e6:.2f} MB body -> {status}, {len(reply)}-byte reply in "
          f"{took * 1000:.0f} ms; peak RSS {s.memory_mb():.0f} MB; server alive: {alive}")
    s.stop()


def rtc():
    s = Server()
    stop = time.time() + 20
    def load(i):
        while time.time() < stop:
            s.post(f"/v1/sessions/load-{i}/act", act_body("load", sampler="euler-100"))
    loaders = [threading.Thread(target=load, args=(i,)) for i in range(12)]
    for t in loaders:
        t.start()
    time.sleep(2)
    codes, kinds = {}, {}
    while time.time() < stop - 1:
        status, reply = s.post("/v1/sessions/robot/act", act_body("robot", {"executed": 2, "hz": 50}))
        codes[status] = codes.get(status, 0) + 1
        if status == 200:
            r = json.loads(reply).get("rtc") or {}
            k = f"{r.get('status')}/{r.get('delay_source')}"
            kinds[k] = kinds.get(k, 0) + 1
        time.sleep(0.02)
    for t in loaders:
        t.join()
    print(f"rtc: beside 12 sessions of euler-100, the robot's replies by status {codes}; "
          f"its chunks by rtc status/delay_source {kinds}")
    s.stop()


def prompt():
    s = Server("--max-cache-bytes", "200000000")
    for i in range(60):
        s.post(f"/v1/sessions/p{i}/act", act_body(f"x{i} " * 2_000_000))
    metrics = urllib.request.urlopen(f"http://127.0.0.1:{s.http}/metrics").read().decode()
    gauge = next(l for l in metrics.splitlines() if l.startswith("vla_session_cache_bytes"))
    print(f"prompt: 60 sessions with 8 MB prompts, cap 200 MB: {gauge}; "
          f"RSS {s.memory_mb('VmRSS'):.0f} MB")
    s.stop()


def png_of(w, h):
    raw = b"".join(b"\x00" + bytes(w * 3) for _ in range(h))
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def png():
    s = Server()
    frame = png_of(2600, 1800)
    body = json.dumps({"images": {"base_0_rgb": {"encoding": "png", "data": base64.b64encode(frame).decode()}},
                       "state": [0.0] * 8, "prompt": "go", "sampler": "euler-20"}).encode()
    codes = {}
    def one(i):
        status, _ = s.post(f"/v1/sessions/png-{i}/act", body)
        codes[status] = codes.get(status, 0) + 1
    ts = [threading.Thread(target=one, args=(i,)) for i in range(64)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    print(f"png: 64 Acts of a {len(frame) / 1e3:.0f} KB PNG (14 MB decoded) at once: statuses {codes}; "
          f"peak RSS {s.memory_mb():.0f} MB")
    s.stop()


def begun(port):
    c = socket.create_connection(("127.0.0.1", port))
    c.sendall(ACT_HEAD.format("application/json", 1000).encode() + b'{"images"')
    return c


def closed_within(c, limit):
    t = time.time()
    c.settimeout(limit)
    try:
        while c.recv(4096):
            pass
    except socket.timeout:
        return None
    except OSError:
        pass
    return time.time() - t


def stalled():
    s = Server("--max-connections", "40")
    held = [begun(s.http) for _ in range(40)]
    time.sleep(0.5)
    served = 0
    for _ in range(20):
        try:
            with socket.create_connection(("127.0.0.1", s.http), timeout=3) as c:
                c.settimeout(3)
                c.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
                served += c.recv(64).startswith(b"HTTP/1.1 200")
        except OSError:
            pass
    still_open = 0
    for c in held:
        c.setblocking(False)
        try:
            still_open += c.recv(1, socket.MSG_PEEK) != b""
        except BlockingIOError:
            still_open += 1
        except OSError:
            pass
    s.stop()
    print(f"stalled: at --max-connections 40 with 40 bodies begun and never finished, "
          f"{served}/20 new clients served; {40 - still_open} stalled closed")
    s = Server()
    t = closed_within(begun(s.http), 45)
    print("stalled: at the defaults a stalled body was",
          "still open at 45 s" if t is None else f"closed after {t:.1f} s")
    s.stop()


def announced():
    s = Server()
    c = socket.create_connection(("127.0.0.1", s.http))
    c.settimeout(15)
    t = time.time()
    c.sendall(ACT_HEAD.format("application/json", 300 << 20).encode())
    try:
        first = c.recv(64)
        print(f"announced: 300 MiB content-length, no body: {first[:12]!r} after "
              f"{(time.time() - t) * 1000:.1f} ms")
    except socket.timeout:
        print("announced: 300 MiB content-length, no body: no answer within 15 s")
    body = act_body("go")
    c = socket.create_connection(("127.0.0.1", s.http))
    c.settimeout(15)
    c.sendall(ACT_HEAD.format("text/plain", len(body)).encode() + body)
    print(f"announced: a JSON body sent as text/plain: {c.recv(64)[:12]!r}")
    s.stop()


SCENARIOS = {f.__name__: f for f in (flatten, rtc, prompt, png, stalled, announced)}
for name in sys.argv[2:] or SCENARIOS:
    SCENARIOS[name]()
