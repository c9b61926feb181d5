"""A thin gRPC client for vla-serve."""

from __future__ import annotations

import dataclasses
import pathlib
import uuid
from typing import Any, Mapping, Optional, Sequence, Union

import grpc
import numpy as np

from ._proto import policy_pb2 as pb
from ._proto import policy_pb2_grpc as pb_grpc
from .errors import from_rpc_error
from .openpi import observation_to_request


def _f32(x: float) -> float:
    """A float32 field as the number it was set to: 0.4, not 0.4000000059604645 (the
    float32 widened to a Python float). numpy prints a float32 in the shortest form that
    reads back to it."""
    return float(str(np.float32(x)))


@dataclasses.dataclass(frozen=True)
class Metadata:
    model: str
    variant: str
    cameras: list[str]
    image_size: int
    action_horizon: int
    action_dim: int
    state_dim: int
    max_prompt_tokens: int
    sampler: str
    adaptor_fitted: bool
    reuse_enabled: bool
    reuse_rho: float
    reuse_mode: str
    refresh_every: int
    #: prefix-LLM token reuse on reuse chunks
    llm_reuse: bool
    # Actions of each chunk the policy was trained to execute (LeRobot's n_action_steps).
    action_steps: int
    #: the server's compute dtype: "f32", "bf16" or "f16" (empty from an older server)
    dtype: str = ""
    #: where the server's model runs: "cpu" or "cuda:N" (empty from an older server)
    device: str = ""
    #: where two-step sampling takes its second velocity (0 from an older server)
    two_step_mid_time: float = 0.0
    #: the drift rule the server's default reuse chunks check: "changed-fraction" or
    #: "key-cosine", and its threshold ("" and 0 when they check none)
    drift_metric: str = ""
    drift_threshold: float = 0.0
    #: the shape of ``act``'s ``noise``: (action_horizon, the model's padded action dim),
    #: which may be over the robot's ``action_dim`` (empty from an older server)
    noise_shape: tuple[int, ...] = ()


@dataclasses.dataclass(frozen=True)
class ActResult:
    session_id: str
    chunk_index: int
    #: float32, shape (horizon, action_dim)
    actions: np.ndarray
    #: milliseconds per stage: queue, decode, vit, llm, action, total
    timings: dict[str, float]
    #: "full" or "reuse"
    reuse_kind: str
    tokens_recomputed: int
    tokens_total: int
    #: prefix-LLM tokens (image and language) recomputed, of the whole prefix
    prefix_tokens_recomputed: int
    prefix_tokens_total: int
    #: why a full chunk was computed ("cold", "periodic", ...); "" on a reuse chunk
    full_reason: str
    prompt_truncated: bool
    #: real-time chunking's facts when the request asked for it: ``status`` ("guided",
    #: "measured" or "cold"), ``cold_reason``, ``executed``, ``executed_source``,
    #: ``delay``, ``delay_source`` ("request", "estimated" or "clamped"), ``horizon`` and
    #: ``boundary_jump`` (None when cold)
    rtc: Optional[dict] = None
    #: the scene's drift from the session's cache on a planned reuse chunk:
    #: ``key_cosine`` and ``changed_fraction``; None when no reuse chunk was planned
    drift: Optional[dict] = None
    #: what the warm-start sampler did when the chunk was asked of it: ``warm`` (True:
    #: started from the session's last chunk), ``cold_reason`` ("" when warm, else
    #: "no_previous_chunk", "prompt_changed", "scene_cut" or "previous_chunk_exhausted"),
    #: ``executed``, ``start_time`` and ``evaluations``
    warm: Optional[dict] = None
    #: the batch the request ran in on the server: ``size`` (requests of different
    #: sessions run as one pass, this one included; 1: alone) and ``wait_ms`` (how long
    #: the batch was held open for more, part of the queue time)
    batch: Optional[dict] = None


def to_hwc_uint8(image: np.ndarray, name: str) -> np.ndarray:
    """HWC or CHW, uint8 or float in [0, 1] (scaled by 255 and truncated, as openpi)."""
    a = np.asarray(image)
    if a.ndim != 3:
        raise ValueError(f"image {name!r}: expected (H, W, 3) or (3, H, W), got shape {a.shape}")
    if a.shape[-1] != 3 and a.shape[0] == 3:
        a = np.transpose(a, (1, 2, 0))
    if a.shape[-1] != 3:
        raise ValueError(f"image {name!r}: expected 3 colour channels, got shape {a.shape}")
    if np.issubdtype(a.dtype, np.floating):
        a = (np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    elif a.dtype != np.uint8:
        raise ValueError(f"image {name!r}: expected uint8 or float, got {a.dtype}")
    return np.ascontiguousarray(a)


def _sampler(sampler: Optional[str]) -> Optional[pb.SamplerOverride]:
    if sampler is None:
        return None
    if sampler == "two-step":
        return pb.SamplerOverride(two_step=True)
    if sampler == "euler":
        return pb.SamplerOverride(euler_steps=10)
    if sampler.startswith("euler-") and sampler[6:].isdigit():
        return pb.SamplerOverride(euler_steps=int(sampler[6:]))
    if sampler.startswith("warm-") and sampler[5:].isdigit():
        return pb.SamplerOverride(warm_steps=int(sampler[5:]))
    raise ValueError(f"unknown sampler {sampler!r} (two-step, euler, euler-N or warm-N)")


class PolicyClient:
    """vla-serve over gRPC.

    >>> with PolicyClient("localhost", 50051) as client:
    ...     result = client.act({"base_0_rgb": frame}, state, "pick up the cube")
    ...     result.actions.shape  # (horizon, action_dim)

    ``infer(obs)`` takes openpi's observation dict (LIBERO, DROID or ALOHA keys) and
    answers openpi's result dict, so code written for ``openpi_client`` switches by
    changing the line that builds the policy.

    A server started with ``--tls-cert`` / ``--tls-key`` is reached with ``tls=True``
    (its certificate checked against the system's roots) or ``tls_ca="cert.pem"`` (the
    PEM file its certificate must chain to: for a self-signed server, its own
    certificate). ``host`` must then be a name or address the certificate lists.
    """

    def __init__(
        self,
        host: str = "localhost",
        port: int = 50051,
        api_key: Optional[str] = None,
        timeout: Optional[float] = None,
        session: Optional[str] = None,
        tls: bool = False,
        tls_ca: Optional[Union[str, pathlib.Path]] = None,
    ) -> None:
        target = f"{host}:{port}"
        options = [
            ("grpc.max_send_message_length", 64 << 20),
            ("grpc.max_receive_message_length", 64 << 20),
        ]
        if tls or tls_ca is not None:
            # Read here, so a wrong path fails now rather than at the first call.
            roots = pathlib.Path(tls_ca).read_bytes() if tls_ca is not None else None
            creds = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(target, creds, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._metadata = [("authorization", f"Bearer {api_key}")] if api_key else []
        self._timeout = timeout
        #: The session ``infer`` uses (one per client, as one openpi connection).
        self.session = session or f"py-{uuid.uuid4().hex[:16]}"
        self._meta: Optional[Metadata] = None

    def _call(self, method, request, session: Optional[str] = None):
        md = list(self._metadata)
        if session:
            md.append(("x-session-id", session))
        try:
            return method(request, metadata=md, timeout=self._timeout)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None

    def metadata(self) -> Metadata:
        m = self._call(self._stub.GetMetadata, pb.GetMetadataRequest())
        self._meta = Metadata(
            model=m.model,
            variant=m.variant,
            cameras=list(m.cameras),
            image_size=m.image_size,
            action_horizon=m.action_horizon,
            action_dim=m.action_dim,
            state_dim=m.state_dim,
            max_prompt_tokens=m.max_prompt_tokens,
            sampler=m.sampler,
            adaptor_fitted=m.adaptor_fitted,
            reuse_enabled=m.reuse.enabled,
            reuse_rho=_f32(m.reuse.rho),
            reuse_mode=m.reuse.mode,
            refresh_every=m.reuse.refresh_every,
            llm_reuse=m.reuse.llm_reuse,
            action_steps=m.action_steps or m.action_horizon,
            dtype=m.dtype,
            device=m.device,
            two_step_mid_time=_f32(m.two_step_mid_time),
            drift_metric=m.reuse.drift_metric,
            drift_threshold=_f32(m.reuse.drift_threshold),
            noise_shape=tuple(m.noise_shape),
        )
        return self._meta

    def open_session(self) -> str:
        return self._call(self._stub.OpenSession, pb.OpenSessionRequest()).session_id

    def close_session(self, session: Optional[str] = None) -> None:
        """Frees a session's cache on the server now (default: this client's)."""
        sid = session or self.session
        self._call(self._stub.CloseSession, pb.CloseSessionRequest(session_id=sid), sid)

    def act(
        self,
        images: Mapping[str, np.ndarray],
        state: Optional[Sequence[float]] = None,
        prompt: str = "",
        session: Optional[str] = None,
        sampler: Optional[str] = None,
        seed: Optional[int] = None,
        reuse: Optional[Union[bool, float]] = None,
        llm_reuse: Optional[bool] = None,
        rtc: Optional[Mapping[str, Any]] = None,
        noise: Optional[Any] = None,
        executed: Optional[int] = None,
    ) -> ActResult:
        """One action chunk. ``images`` by the model's camera names (see ``metadata()``);
        an unknown session id starts cold on the server. ``sampler``: ``two-step``,
        ``euler`` or ``euler-N``; ``reuse``: ``False`` recomputes every vision token, a
        float in (0, 1] is this request's rho; ``llm_reuse`` turns prefix-LLM token reuse
        on or off for this request; None keeps the server's settings. ``rtc`` asks for
        real-time chunking: any of ``executed``, ``delay``, ``horizon``, ``hz`` and
        ``guidance`` (see docs/inference.md, Real-time chunking); ``{}`` lets the server
        estimate them. ``noise`` is the flow-matching sampler's initial noise x_1 itself,
        shape ``metadata().noise_shape`` (action horizon x the model's padded action dim,
        LeRobot's ``predict_action_chunk(batch, noise=...)`` tensor without its batch
        axis; a torch tensor goes through ``.numpy()``), or flat in row-major order; it
        wins over ``seed``, and the same noise gives the same chunk. ``executed``: actions
        of the session's last chunk the robot had executed when it took this observation,
        what the ``warm-N`` sampler shifts that chunk by (the server's ``--warm-executed``
        when None)."""
        sid = session or self.session
        obs = pb.Observation(
            state=[float(x) for x in np.asarray(state if state is not None else [], dtype=np.float64).ravel()],
            prompt=prompt,
        )
        for name, image in images.items():
            a = to_hwc_uint8(image, name)
            obs.images[name].CopyFrom(
                pb.Image(height=a.shape[0], width=a.shape[1], encoding=pb.IMAGE_ENCODING_RGB8, data=a.tobytes())
            )
        req = pb.ActRequest(session_id=sid, observation=obs, seed=seed)
        if executed is not None:
            req.executed = int(executed)
        if noise is not None:
            req.noise.extend(self._noise(noise))
        if llm_reuse is not None:
            req.llm_reuse = bool(llm_reuse)
        s = _sampler(sampler)
        if s is not None:
            req.sampler.CopyFrom(s)
        if reuse is False:
            req.reuse.CopyFrom(pb.ReuseOverride(enabled=False))
        elif reuse is not None and reuse is not True:
            req.reuse.CopyFrom(pb.ReuseOverride(enabled=True, rho=float(reuse)))
        if rtc is not None:
            unknown = set(rtc) - {"executed", "delay", "horizon", "hz", "guidance"}
            if unknown:
                raise ValueError(f"unknown rtc fields {sorted(unknown)}")
            req.rtc.SetInParent()
            for key, value in rtc.items():
                if value is not None:
                    setattr(req.rtc, key, value)
        r = self._call(self._stub.Act, req, sid)
        return _result(r)

    def _noise(self, noise: Any) -> np.ndarray:
        """``noise`` flat and row-major, its shape checked against the server's when it has
        rows (a flat list carries none, so the server checks only its length)."""
        a = np.asarray(noise, dtype=np.float32)
        if a.ndim == 2:
            shape = (self._meta or self.metadata()).noise_shape
            if shape and tuple(a.shape) != tuple(shape):
                raise ValueError(f"noise: expected shape {tuple(shape)}, got {a.shape}")
        elif a.ndim != 1 or a.size == 0:
            raise ValueError(f"noise: expected (action_horizon, action_dim) or flat, got shape {a.shape}")
        return a.ravel()

    def infer(
        self,
        obs: Mapping[str, Any],
        sampler: Optional[str] = None,
        reuse: Optional[Union[bool, float]] = None,
        rtc: Optional[Mapping[str, Any]] = None,
    ) -> dict:
        """openpi's ``infer``: an observation dict in, ``{"actions", "policy_timing",
        "server_timing", ...}`` out, actions trimmed to the embodiment's dims (plus
        ``rtc`` when asked for, see ``act``). A ``noise`` key in ``obs`` is ``act``'s
        ``noise``, as on the server's websocket."""
        meta = self._meta or self.metadata()
        images, state, prompt, action_dim = observation_to_request(obs, meta.cameras, meta.action_dim)
        noise = obs.get("noise")
        r = self.act(images, state, prompt, sampler=sampler, reuse=reuse, rtc=rtc, noise=noise)
        t = r.timings
        return {
            "actions": r.actions[:, :action_dim],
            "policy_timing": {"infer_ms": t["vit"] + t["llm"] + t["action"]},
            "server_timing": {"infer_ms": t["total"]},
            "chunk_index": r.chunk_index,
            "reuse": {"kind": r.reuse_kind, "tokens_recomputed": r.tokens_recomputed, "tokens_total": r.tokens_total},
            **({"rtc": r.rtc} if r.rtc is not None else {}),
        }

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _result(r: pb.ActResponse) -> ActResult:
    actions = np.frombuffer(r.actions, dtype="<f4").astype(np.float32)
    if actions.size != r.horizon * r.action_dim:
        raise ValueError(f"{actions.size} actions for a ({r.horizon}, {r.action_dim}) chunk")
    t = r.timings
    return ActResult(
        session_id=r.session_id,
        chunk_index=r.chunk_index,
        actions=actions.reshape(r.horizon, r.action_dim),
        timings={
            "queue": t.queue_ms,
            "decode": t.decode_ms,
            "vit": t.vit_ms,
            "llm": t.llm_ms,
            "action": t.action_ms,
            "total": t.total_ms,
        },
        reuse_kind="reuse" if r.reuse.kind == pb.CHUNK_KIND_REUSE else "full",
        tokens_recomputed=r.reuse.tokens_recomputed,
        tokens_total=r.reuse.tokens_total,
        prefix_tokens_recomputed=r.reuse.prefix_tokens_recomputed,
        prefix_tokens_total=r.reuse.prefix_tokens_total,
        full_reason=r.reuse.full_reason,
        prompt_truncated=r.prompt_truncated,
        rtc=_rtc_facts(r) if r.HasField("rtc") else None,
        warm=(
            {
                "warm": r.warm.warm,
                "cold_reason": r.warm.cold_reason,
                "executed": r.warm.executed,
                "start_time": r.warm.start_time,
                "evaluations": r.warm.evaluations,
            }
            if r.HasField("warm")
            else None
        ),
        batch=(
            {"size": r.batch.size, "wait_ms": r.batch.wait_ms}
            if r.HasField("batch")
            else None
        ),
        drift=(
            {
                "key_cosine": r.reuse.drift.key_cosine,
                "changed_fraction": r.reuse.drift.changed_fraction,
            }
            if r.reuse.HasField("drift")
            else None
        ),
    )


def _rtc_facts(r: pb.ActResponse) -> dict:
    f = r.rtc
    return {
        "status": f.status,
        "cold_reason": f.cold_reason,
        "executed": f.executed,
        "executed_source": f.executed_source,
        "delay": f.delay,
        "delay_source": f.delay_source,
        "horizon": f.horizon,
        "boundary_jump": f.boundary_jump if f.HasField("boundary_jump") else None,
    }
