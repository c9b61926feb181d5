from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ImageEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_ENCODING_RGB8: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_JPEG: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_PNG: _ClassVar[ImageEncoding]

class ChunkKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CHUNK_KIND_FULL: _ClassVar[ChunkKind]
    CHUNK_KIND_REUSE: _ClassVar[ChunkKind]
IMAGE_ENCODING_RGB8: ImageEncoding
IMAGE_ENCODING_JPEG: ImageEncoding
IMAGE_ENCODING_PNG: ImageEncoding
CHUNK_KIND_FULL: ChunkKind
CHUNK_KIND_REUSE: ChunkKind

class GetMetadataRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class OpenSessionRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class OpenSessionResponse(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Image(_message.Message):
    __slots__ = ("height", "width", "encoding", "data")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    encoding: ImageEncoding
    data: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., encoding: _Optional[_Union[ImageEncoding, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("images", "state", "prompt")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Image
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Image, _Mapping]] = ...) -> None: ...
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    images: _containers.MessageMap[str, Image]
    state: _containers.RepeatedScalarFieldContainer[float]
    prompt: str
    def __init__(self, images: _Optional[_Mapping[str, Image]] = ..., state: _Optional[_Iterable[float]] = ..., prompt: _Optional[str] = ...) -> None: ...

class SamplerOverride(_message.Message):
    __slots__ = ("euler_steps", "two_step", "warm_steps")
    EULER_STEPS_FIELD_NUMBER: _ClassVar[int]
    TWO_STEP_FIELD_NUMBER: _ClassVar[int]
    WARM_STEPS_FIELD_NUMBER: _ClassVar[int]
    euler_steps: int
    two_step: bool
    warm_steps: int
    def __init__(self, euler_steps: _Optional[int] = ..., two_step: _Optional[bool] = ..., warm_steps: _Optional[int] = ...) -> None: ...

class ReuseOverride(_message.Message):
    __slots__ = ("enabled", "rho")
    ENABLED_FIELD_NUMBER: _ClassVar[int]
    RHO_FIELD_NUMBER: _ClassVar[int]
    enabled: bool
    rho: float
    def __init__(self, enabled: _Optional[bool] = ..., rho: _Optional[float] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("session_id", "observation", "sampler", "seed", "reuse", "llm_reuse", "rtc", "noise", "executed")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    REUSE_FIELD_NUMBER: _ClassVar[int]
    LLM_REUSE_FIELD_NUMBER: _ClassVar[int]
    RTC_FIELD_NUMBER: _ClassVar[int]
    NOISE_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    observation: Observation
    sampler: SamplerOverride
    seed: int
    reuse: ReuseOverride
    llm_reuse: bool
    rtc: RtcRequest
    noise: _containers.RepeatedScalarFieldContainer[float]
    executed: int
    def __init__(self, session_id: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., sampler: _Optional[_Union[SamplerOverride, _Mapping]] = ..., seed: _Optional[int] = ..., reuse: _Optional[_Union[ReuseOverride, _Mapping]] = ..., llm_reuse: _Optional[bool] = ..., rtc: _Optional[_Union[RtcRequest, _Mapping]] = ..., noise: _Optional[_Iterable[float]] = ..., executed: _Optional[int] = ...) -> None: ...

class WarmFacts(_message.Message):
    __slots__ = ("warm", "cold_reason", "executed", "start_time", "evaluations")
    WARM_FIELD_NUMBER: _ClassVar[int]
    COLD_REASON_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_FIELD_NUMBER: _ClassVar[int]
    START_TIME_FIELD_NUMBER: _ClassVar[int]
    EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    warm: bool
    cold_reason: str
    executed: int
    start_time: float
    evaluations: int
    def __init__(self, warm: _Optional[bool] = ..., cold_reason: _Optional[str] = ..., executed: _Optional[int] = ..., start_time: _Optional[float] = ..., evaluations: _Optional[int] = ...) -> None: ...

class RtcRequest(_message.Message):
    __slots__ = ("executed", "delay", "horizon", "hz", "guidance")
    EXECUTED_FIELD_NUMBER: _ClassVar[int]
    DELAY_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    HZ_FIELD_NUMBER: _ClassVar[int]
    GUIDANCE_FIELD_NUMBER: _ClassVar[int]
    executed: int
    delay: int
    horizon: int
    hz: float
    guidance: bool
    def __init__(self, executed: _Optional[int] = ..., delay: _Optional[int] = ..., horizon: _Optional[int] = ..., hz: _Optional[float] = ..., guidance: _Optional[bool] = ...) -> None: ...

class RtcFacts(_message.Message):
    __slots__ = ("status", "cold_reason", "executed", "executed_source", "delay", "delay_source", "horizon", "boundary_jump")
    STATUS_FIELD_NUMBER: _ClassVar[int]
    COLD_REASON_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_SOURCE_FIELD_NUMBER: _ClassVar[int]
    DELAY_FIELD_NUMBER: _ClassVar[int]
    DELAY_SOURCE_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    BOUNDARY_JUMP_FIELD_NUMBER: _ClassVar[int]
    status: str
    cold_reason: str
    executed: int
    executed_source: str
    delay: int
    delay_source: str
    horizon: int
    boundary_jump: float
    def __init__(self, status: _Optional[str] = ..., cold_reason: _Optional[str] = ..., executed: _Optional[int] = ..., executed_source: _Optional[str] = ..., delay: _Optional[int] = ..., delay_source: _Optional[str] = ..., horizon: _Optional[int] = ..., boundary_jump: _Optional[float] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("queue_ms", "decode_ms", "vit_ms", "llm_ms", "action_ms", "total_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    VIT_MS_FIELD_NUMBER: _ClassVar[int]
    LLM_MS_FIELD_NUMBER: _ClassVar[int]
    ACTION_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    decode_ms: float
    vit_ms: float
    llm_ms: float
    action_ms: float
    total_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., decode_ms: _Optional[float] = ..., vit_ms: _Optional[float] = ..., llm_ms: _Optional[float] = ..., action_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class ReuseFacts(_message.Message):
    __slots__ = ("kind", "tokens_recomputed", "tokens_total", "full_reason", "prefix_tokens_recomputed", "prefix_tokens_total", "drift")
    KIND_FIELD_NUMBER: _ClassVar[int]
    TOKENS_RECOMPUTED_FIELD_NUMBER: _ClassVar[int]
    TOKENS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    FULL_REASON_FIELD_NUMBER: _ClassVar[int]
    PREFIX_TOKENS_RECOMPUTED_FIELD_NUMBER: _ClassVar[int]
    PREFIX_TOKENS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    DRIFT_FIELD_NUMBER: _ClassVar[int]
    kind: ChunkKind
    tokens_recomputed: int
    tokens_total: int
    full_reason: str
    prefix_tokens_recomputed: int
    prefix_tokens_total: int
    drift: Drift
    def __init__(self, kind: _Optional[_Union[ChunkKind, str]] = ..., tokens_recomputed: _Optional[int] = ..., tokens_total: _Optional[int] = ..., full_reason: _Optional[str] = ..., prefix_tokens_recomputed: _Optional[int] = ..., prefix_tokens_total: _Optional[int] = ..., drift: _Optional[_Union[Drift, _Mapping]] = ...) -> None: ...

class Drift(_message.Message):
    __slots__ = ("key_cosine", "changed_fraction")
    KEY_COSINE_FIELD_NUMBER: _ClassVar[int]
    CHANGED_FRACTION_FIELD_NUMBER: _ClassVar[int]
    key_cosine: float
    changed_fraction: float
    def __init__(self, key_cosine: _Optional[float] = ..., changed_fraction: _Optional[float] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("session_id", "chunk_index", "horizon", "action_dim", "actions", "timings", "reuse", "prompt_truncated", "rtc", "warm", "batch")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    REUSE_FIELD_NUMBER: _ClassVar[int]
    PROMPT_TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    RTC_FIELD_NUMBER: _ClassVar[int]
    WARM_FIELD_NUMBER: _ClassVar[int]
    BATCH_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    chunk_index: int
    horizon: int
    action_dim: int
    actions: bytes
    timings: StageTimings
    reuse: ReuseFacts
    prompt_truncated: bool
    rtc: RtcFacts
    warm: WarmFacts
    batch: BatchFacts
    def __init__(self, session_id: _Optional[str] = ..., chunk_index: _Optional[int] = ..., horizon: _Optional[int] = ..., action_dim: _Optional[int] = ..., actions: _Optional[bytes] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., reuse: _Optional[_Union[ReuseFacts, _Mapping]] = ..., prompt_truncated: _Optional[bool] = ..., rtc: _Optional[_Union[RtcFacts, _Mapping]] = ..., warm: _Optional[_Union[WarmFacts, _Mapping]] = ..., batch: _Optional[_Union[BatchFacts, _Mapping]] = ...) -> None: ...

class BatchFacts(_message.Message):
    __slots__ = ("size", "wait_ms")
    SIZE_FIELD_NUMBER: _ClassVar[int]
    WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    size: int
    wait_ms: float
    def __init__(self, size: _Optional[int] = ..., wait_ms: _Optional[float] = ...) -> None: ...

class ReuseSettings(_message.Message):
    __slots__ = ("enabled", "rho", "mode", "refresh_every", "llm_reuse", "drift_metric", "drift_threshold")
    ENABLED_FIELD_NUMBER: _ClassVar[int]
    RHO_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    REFRESH_EVERY_FIELD_NUMBER: _ClassVar[int]
    LLM_REUSE_FIELD_NUMBER: _ClassVar[int]
    DRIFT_METRIC_FIELD_NUMBER: _ClassVar[int]
    DRIFT_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    enabled: bool
    rho: float
    mode: str
    refresh_every: int
    llm_reuse: bool
    drift_metric: str
    drift_threshold: float
    def __init__(self, enabled: _Optional[bool] = ..., rho: _Optional[float] = ..., mode: _Optional[str] = ..., refresh_every: _Optional[int] = ..., llm_reuse: _Optional[bool] = ..., drift_metric: _Optional[str] = ..., drift_threshold: _Optional[float] = ...) -> None: ...

class Metadata(_message.Message):
    __slots__ = ("model", "variant", "cameras", "image_size", "action_horizon", "action_dim", "state_dim", "max_prompt_tokens", "sampler", "adaptor_fitted", "reuse", "weights", "tokenizer", "action_steps", "dtype", "device", "two_step_mid_time", "noise_shape")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    VARIANT_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    ACTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    MAX_PROMPT_TOKENS_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    ADAPTOR_FITTED_FIELD_NUMBER: _ClassVar[int]
    REUSE_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    TOKENIZER_FIELD_NUMBER: _ClassVar[int]
    ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    TWO_STEP_MID_TIME_FIELD_NUMBER: _ClassVar[int]
    NOISE_SHAPE_FIELD_NUMBER: _ClassVar[int]
    model: str
    variant: str
    cameras: _containers.RepeatedScalarFieldContainer[str]
    image_size: int
    action_horizon: int
    action_dim: int
    state_dim: int
    max_prompt_tokens: int
    sampler: str
    adaptor_fitted: bool
    reuse: ReuseSettings
    weights: str
    tokenizer: str
    action_steps: int
    dtype: str
    device: str
    two_step_mid_time: float
    noise_shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, model: _Optional[str] = ..., variant: _Optional[str] = ..., cameras: _Optional[_Iterable[str]] = ..., image_size: _Optional[int] = ..., action_horizon: _Optional[int] = ..., action_dim: _Optional[int] = ..., state_dim: _Optional[int] = ..., max_prompt_tokens: _Optional[int] = ..., sampler: _Optional[str] = ..., adaptor_fitted: _Optional[bool] = ..., reuse: _Optional[_Union[ReuseSettings, _Mapping]] = ..., weights: _Optional[str] = ..., tokenizer: _Optional[str] = ..., action_steps: _Optional[int] = ..., dtype: _Optional[str] = ..., device: _Optional[str] = ..., two_step_mid_time: _Optional[float] = ..., noise_shape: _Optional[_Iterable[int]] = ...) -> None: ...
