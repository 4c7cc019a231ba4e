from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GetPolicyInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class StateVector(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("data", "width", "height", "encoding")
    class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        ENCODING_RGB8: _ClassVar[Image.Encoding]
        ENCODING_PNG: _ClassVar[Image.Encoding]
    ENCODING_RGB8: Image.Encoding
    ENCODING_PNG: Image.Encoding
    DATA_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    width: int
    height: int
    encoding: Image.Encoding
    def __init__(self, data: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., encoding: _Optional[_Union[Image.Encoding, str]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("state", "image")
    STATE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    state: StateVector
    image: Image
    def __init__(self, state: _Optional[_Union[StateVector, _Mapping]] = ..., image: _Optional[_Union[Image, _Mapping]] = ...) -> None: ...

class Sampler(_message.Message):
    __slots__ = ("ddpm", "ddim")
    class Ddpm(_message.Message):
        __slots__ = ("steps",)
        STEPS_FIELD_NUMBER: _ClassVar[int]
        steps: int
        def __init__(self, steps: _Optional[int] = ...) -> None: ...
    class Ddim(_message.Message):
        __slots__ = ("steps",)
        STEPS_FIELD_NUMBER: _ClassVar[int]
        steps: int
        def __init__(self, steps: _Optional[int] = ...) -> None: ...
    DDPM_FIELD_NUMBER: _ClassVar[int]
    DDIM_FIELD_NUMBER: _ClassVar[int]
    ddpm: Sampler.Ddpm
    ddim: Sampler.Ddim
    def __init__(self, ddpm: _Optional[_Union[Sampler.Ddpm, _Mapping]] = ..., ddim: _Optional[_Union[Sampler.Ddim, _Mapping]] = ...) -> None: ...

class StartEpisodeRequest(_message.Message):
    __slots__ = ("episode_id", "instruction", "seed")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    instruction: str
    seed: int
    def __init__(self, episode_id: _Optional[str] = ..., instruction: _Optional[str] = ..., seed: _Optional[int] = ...) -> None: ...

class StartEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "seed")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    seed: int
    def __init__(self, episode_id: _Optional[str] = ..., seed: _Optional[int] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class EndEpisodeResponse(_message.Message):
    __slots__ = ("steps",)
    STEPS_FIELD_NUMBER: _ClassVar[int]
    steps: int
    def __init__(self, steps: _Optional[int] = ...) -> None: ...

class PlanRequest(_message.Message):
    __slots__ = ("episode_id", "instruction", "observation", "seed", "sampler", "force_replan")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    FORCE_REPLAN_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    instruction: str
    observation: Observation
    seed: int
    sampler: Sampler
    force_replan: bool
    def __init__(self, episode_id: _Optional[str] = ..., instruction: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., seed: _Optional[int] = ..., sampler: _Optional[_Union[Sampler, _Mapping]] = ..., force_replan: bool = ...) -> None: ...

class Skill(_message.Message):
    __slots__ = ("index", "replanned")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    REPLANNED_FIELD_NUMBER: _ClassVar[int]
    index: int
    replanned: bool
    def __init__(self, index: _Optional[int] = ..., replanned: bool = ...) -> None: ...

class Tensor(_message.Message):
    __slots__ = ("shape", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., data: _Optional[_Iterable[float]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ns", "encode_ns", "skill_ns", "denoise_ns", "inverse_ns", "total_ns", "batch_size")
    QUEUE_NS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_NS_FIELD_NUMBER: _ClassVar[int]
    SKILL_NS_FIELD_NUMBER: _ClassVar[int]
    DENOISE_NS_FIELD_NUMBER: _ClassVar[int]
    INVERSE_NS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_NS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_ns: int
    encode_ns: int
    skill_ns: int
    denoise_ns: int
    inverse_ns: int
    total_ns: int
    batch_size: int
    def __init__(self, queue_ns: _Optional[int] = ..., encode_ns: _Optional[int] = ..., skill_ns: _Optional[int] = ..., denoise_ns: _Optional[int] = ..., inverse_ns: _Optional[int] = ..., total_ns: _Optional[int] = ..., batch_size: _Optional[int] = ...) -> None: ...

class PlanResponse(_message.Message):
    __slots__ = ("episode_id", "action", "skill", "planned_latents", "step", "model_id", "checkpoint_sha256", "seed", "timing")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    SKILL_FIELD_NUMBER: _ClassVar[int]
    PLANNED_LATENTS_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_SHA256_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    action: _containers.RepeatedScalarFieldContainer[float]
    skill: Skill
    planned_latents: Tensor
    step: int
    model_id: str
    checkpoint_sha256: str
    seed: int
    timing: Timing
    def __init__(self, episode_id: _Optional[str] = ..., action: _Optional[_Iterable[float]] = ..., skill: _Optional[_Union[Skill, _Mapping]] = ..., planned_latents: _Optional[_Union[Tensor, _Mapping]] = ..., step: _Optional[int] = ..., model_id: _Optional[str] = ..., checkpoint_sha256: _Optional[str] = ..., seed: _Optional[int] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ...) -> None: ...

class ObservationSpec(_message.Message):
    __slots__ = ("kind", "shape", "dtype", "encoder")
    KIND_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    ENCODER_FIELD_NUMBER: _ClassVar[int]
    kind: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: str
    encoder: str
    def __init__(self, kind: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[str] = ..., encoder: _Optional[str] = ...) -> None: ...

class ActionSpec(_message.Message):
    __slots__ = ("dim", "low", "high")
    DIM_FIELD_NUMBER: _ClassVar[int]
    LOW_FIELD_NUMBER: _ClassVar[int]
    HIGH_FIELD_NUMBER: _ClassVar[int]
    dim: int
    low: _containers.RepeatedScalarFieldContainer[float]
    high: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, dim: _Optional[int] = ..., low: _Optional[_Iterable[float]] = ..., high: _Optional[_Iterable[float]] = ...) -> None: ...

class Limits(_message.Message):
    __slots__ = ("max_episodes", "episode_idle_ttl_ms", "max_instruction_bytes", "max_instruction_tokens", "max_batch_size", "max_message_bytes", "max_in_flight")
    MAX_EPISODES_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDLE_TTL_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_INSTRUCTION_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_INSTRUCTION_TOKENS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_IN_FLIGHT_FIELD_NUMBER: _ClassVar[int]
    max_episodes: int
    episode_idle_ttl_ms: int
    max_instruction_bytes: int
    max_instruction_tokens: int
    max_batch_size: int
    max_message_bytes: int
    max_in_flight: int
    def __init__(self, max_episodes: _Optional[int] = ..., episode_idle_ttl_ms: _Optional[int] = ..., max_instruction_bytes: _Optional[int] = ..., max_instruction_tokens: _Optional[int] = ..., max_batch_size: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., max_in_flight: _Optional[int] = ...) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = ("model_id", "checkpoint_sha256", "server_version", "observation", "action", "horizon", "replan_every", "num_skills", "diffusion_steps", "default_sampler", "guidance_weight", "language_encoder", "training_instructions", "limits", "weights", "planner")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_SHA256_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    REPLAN_EVERY_FIELD_NUMBER: _ClassVar[int]
    NUM_SKILLS_FIELD_NUMBER: _ClassVar[int]
    DIFFUSION_STEPS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_SAMPLER_FIELD_NUMBER: _ClassVar[int]
    GUIDANCE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    LANGUAGE_ENCODER_FIELD_NUMBER: _ClassVar[int]
    TRAINING_INSTRUCTIONS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    checkpoint_sha256: str
    server_version: str
    observation: ObservationSpec
    action: ActionSpec
    horizon: int
    replan_every: int
    num_skills: int
    diffusion_steps: int
    default_sampler: Sampler
    guidance_weight: float
    language_encoder: str
    training_instructions: _containers.RepeatedScalarFieldContainer[str]
    limits: Limits
    weights: str
    planner: str
    def __init__(self, model_id: _Optional[str] = ..., checkpoint_sha256: _Optional[str] = ..., server_version: _Optional[str] = ..., observation: _Optional[_Union[ObservationSpec, _Mapping]] = ..., action: _Optional[_Union[ActionSpec, _Mapping]] = ..., horizon: _Optional[int] = ..., replan_every: _Optional[int] = ..., num_skills: _Optional[int] = ..., diffusion_steps: _Optional[int] = ..., default_sampler: _Optional[_Union[Sampler, _Mapping]] = ..., guidance_weight: _Optional[float] = ..., language_encoder: _Optional[str] = ..., training_instructions: _Optional[_Iterable[str]] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., weights: _Optional[str] = ..., planner: _Optional[str] = ...) -> None: ...
