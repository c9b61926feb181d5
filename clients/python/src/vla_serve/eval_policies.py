"""The servers ``python -m vla_serve.eval`` runs its episodes against: vla-serve's gRPC API
(per-request sampler, RTC, the warm-start shift, a shadow baseline) and any
openpi-protocol server through ``openpi-client``. Each answers one Act as a dict of the
actions, the round trip and server times, and what the server did (reuse, RTC, warm
start)."""

from __future__ import annotations

import sys
import time
import uuid
from typing import Any, Optional

import numpy as np


class GrpcPolicy:
    """vla-serve's gRPC API: the task's cameras mapped onto the model's by name, else in
    order."""

    def __init__(self, host: str, port: int, api_key: Optional[str], sampler: Optional[str]) -> None:
        from .client import PolicyClient

        self.client = PolicyClient(host, port, api_key=api_key, timeout=120)
        self.meta = self.client.metadata()
        self.sampler = sampler
        self.describe = {
            "model": self.meta.model, "sampler": self.meta.sampler, "adaptor_fitted": self.meta.adaptor_fitted,
            "reuse_enabled": self.meta.reuse_enabled, "reuse_rho": self.meta.reuse_rho,
            "refresh_every": self.meta.refresh_every, "llm_reuse": self.meta.llm_reuse,
            "action_horizon": self.meta.action_horizon, "device": self.meta.device, "dtype": self.meta.dtype,
            "two_step_mid_time": self.meta.two_step_mid_time,
            "drift_metric": self.meta.drift_metric, "drift_threshold": self.meta.drift_threshold,
        }

    def cameras(self, task_cameras: list[str]) -> dict[str, str]:
        model = self.meta.cameras
        by_name = {t: m for t in task_cameras for m in model if m == t or m.endswith("." + t)}
        if len(by_name) == len(task_cameras):
            return by_name
        return dict(zip(task_cameras, model))

    def new_session(self) -> str:
        return f"eval-{uuid.uuid4().hex[:12]}"

    def act(self, obs: dict, session: str, rtc: Optional[dict], seed: int, mapping: dict[str, str],
            executed: int = 0) -> dict:
        images = {mapping[c]: img for c, img in obs["images"].items() if c in mapping}
        t = time.perf_counter()
        r = self.client.act(images, obs["state"], obs["prompt"], session=session, sampler=self.sampler, seed=seed, rtc=rtc,
                            executed=executed)
        return {
            "warm": r.warm,
            "actions": r.actions,
            "round_trip_ms": (time.perf_counter() - t) * 1000,
            "server_ms": r.timings["total"],
            "reuse": r.reuse_kind == "reuse",
            "full_reason": r.full_reason,
            "rtc": r.rtc,
            "batch": r.batch,
        }

    def baseline(self, obs: dict, session: str, seed: int, mapping: dict[str, str]) -> np.ndarray:
        images = {mapping[c]: img for c, img in obs["images"].items() if c in mapping}
        r = self.client.act(images, obs["state"], obs["prompt"], session=session, sampler="euler-10", seed=seed,
                            reuse=False, llm_reuse=False)
        return r.actions

    def end_session(self, session: str) -> None:
        self.client.close_session(session)

    def close(self) -> None:
        self.client.close()


class OpenpiPolicy:
    """Any openpi-protocol server (openpi's own, vla-serve's websocket), through
    ``openpi-client``, one connection per episode; the observation in openpi's LIBERO
    layout (``observation/image``, ``observation/wrist_image``, ``observation/state``)."""

    def __init__(self, host: str, port: int, api_key: Optional[str]) -> None:
        try:
            from openpi_client import websocket_client_policy
        except ImportError:
            sys.exit("--protocol openpi needs openpi-client: pip install openpi-client typing_extensions")
        self._make = lambda: websocket_client_policy.WebsocketClientPolicy(host, port, api_key=api_key)
        self._conn = None
        self.describe: dict[str, Any] = {"protocol": "openpi"}

    def cameras(self, task_cameras: list[str]) -> dict[str, str]:
        keys = ("observation/image", "observation/wrist_image")
        return dict(zip(task_cameras, keys))

    def new_session(self) -> str:
        self._conn = self._make()
        self.describe["server_metadata"] = self._conn.get_server_metadata()
        return "openpi"

    def act(self, obs: dict, session: str, rtc: Optional[dict], seed: int, mapping: dict[str, str],
            executed: int = 0) -> dict:
        # `executed` cannot travel in openpi's messages: a warm-start server takes its
        # --warm-executed.
        if rtc is not None:
            raise SystemExit("--rtc needs vla-serve's gRPC API (--protocol grpc)")
        request = {mapping[c]: img for c, img in obs["images"].items() if c in mapping}
        request["observation/state"] = np.asarray(obs["state"], dtype=np.float32)
        request["prompt"] = obs["prompt"]
        t = time.perf_counter()
        reply = self._conn.infer(request)
        server = reply.get("server_timing", {}).get("infer_ms")
        return {
            "actions": np.asarray(reply["actions"], dtype=np.float32),
            "round_trip_ms": (time.perf_counter() - t) * 1000,
            "server_ms": server,
            "reuse": (reply.get("reuse") or {}).get("kind") == "reuse",
            "full_reason": (reply.get("reuse") or {}).get("full_reason"),
            "rtc": None,
        }

    def end_session(self, session: str) -> None:
        # openpi-client has no close(), and its websocket's reader thread keeps a dropped
        # connection open (and the server's session held) until the process exits.
        ws = getattr(self._conn, "_ws", None)
        if ws is not None:
            ws.close()
        self._conn = None

    def close(self) -> None:
        if self._conn is not None:
            self.end_session("openpi")
