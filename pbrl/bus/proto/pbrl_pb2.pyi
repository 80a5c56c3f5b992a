from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Choice(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CHOICE_UNSPECIFIED: _ClassVar[Choice]
    LEFT: _ClassVar[Choice]
    RIGHT: _ClassVar[Choice]
    EQUAL: _ClassVar[Choice]
    SKIP: _ClassVar[Choice]
CHOICE_UNSPECIFIED: Choice
LEFT: Choice
RIGHT: Choice
EQUAL: Choice
SKIP: Choice

class Header(_message.Message):
    __slots__ = ("schema", "schema_major", "schema_minor", "run_id", "source_id", "incarnation", "seq", "stamp_ns")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    SCHEMA_MAJOR_FIELD_NUMBER: _ClassVar[int]
    SCHEMA_MINOR_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SOURCE_ID_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    schema: str
    schema_major: int
    schema_minor: int
    run_id: str
    source_id: str
    incarnation: int
    seq: int
    stamp_ns: int
    def __init__(self, schema: _Optional[str] = ..., schema_major: _Optional[int] = ..., schema_minor: _Optional[int] = ..., run_id: _Optional[str] = ..., source_id: _Optional[str] = ..., incarnation: _Optional[int] = ..., seq: _Optional[int] = ..., stamp_ns: _Optional[int] = ...) -> None: ...

class Array(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class NamedArray(_message.Message):
    __slots__ = ("name", "array")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ARRAY_FIELD_NUMBER: _ClassVar[int]
    name: str
    array: Array
    def __init__(self, name: _Optional[str] = ..., array: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class TrajectoryChunk(_message.Message):
    __slots__ = ("header", "env_id", "env_index", "obs", "action", "env_reward", "terminated", "truncated", "episode_id", "episode_step", "policy_version", "next_obs_step", "next_obs", "qpos", "qvel", "sim_time", "log_prob", "reset_seed", "success", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_INDEX_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    ENV_REWARD_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_STEP_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBS_STEP_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBS_FIELD_NUMBER: _ClassVar[int]
    QPOS_FIELD_NUMBER: _ClassVar[int]
    QVEL_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    LOG_PROB_FIELD_NUMBER: _ClassVar[int]
    RESET_SEED_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    env_id: str
    env_index: int
    obs: Array
    action: Array
    env_reward: Array
    terminated: Array
    truncated: Array
    episode_id: Array
    episode_step: Array
    policy_version: Array
    next_obs_step: Array
    next_obs: Array
    qpos: Array
    qvel: Array
    sim_time: Array
    log_prob: Array
    reset_seed: Array
    success: Array
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., env_id: _Optional[str] = ..., env_index: _Optional[int] = ..., obs: _Optional[_Union[Array, _Mapping]] = ..., action: _Optional[_Union[Array, _Mapping]] = ..., env_reward: _Optional[_Union[Array, _Mapping]] = ..., terminated: _Optional[_Union[Array, _Mapping]] = ..., truncated: _Optional[_Union[Array, _Mapping]] = ..., episode_id: _Optional[_Union[Array, _Mapping]] = ..., episode_step: _Optional[_Union[Array, _Mapping]] = ..., policy_version: _Optional[_Union[Array, _Mapping]] = ..., next_obs_step: _Optional[_Union[Array, _Mapping]] = ..., next_obs: _Optional[_Union[Array, _Mapping]] = ..., qpos: _Optional[_Union[Array, _Mapping]] = ..., qvel: _Optional[_Union[Array, _Mapping]] = ..., sim_time: _Optional[_Union[Array, _Mapping]] = ..., log_prob: _Optional[_Union[Array, _Mapping]] = ..., reset_seed: _Optional[_Union[Array, _Mapping]] = ..., success: _Optional[_Union[Array, _Mapping]] = ..., end: _Optional[int] = ...) -> None: ...

class PolicyWeights(_message.Message):
    __slots__ = ("header", "version", "algo", "spec_json", "tensors", "learner_step", "env_steps", "final", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    ALGO_FIELD_NUMBER: _ClassVar[int]
    SPEC_JSON_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    LEARNER_STEP_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    FINAL_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    version: int
    algo: str
    spec_json: str
    tensors: _containers.RepeatedCompositeFieldContainer[NamedArray]
    learner_step: int
    env_steps: int
    final: bool
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., version: _Optional[int] = ..., algo: _Optional[str] = ..., spec_json: _Optional[str] = ..., tensors: _Optional[_Iterable[_Union[NamedArray, _Mapping]]] = ..., learner_step: _Optional[int] = ..., env_steps: _Optional[int] = ..., final: _Optional[bool] = ..., end: _Optional[int] = ...) -> None: ...

class FlowControl(_message.Message):
    __slots__ = ("header", "window_chunks", "credits", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    WINDOW_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    CREDITS_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    window_chunks: int
    credits: _containers.RepeatedCompositeFieldContainer[Credit]
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., window_chunks: _Optional[int] = ..., credits: _Optional[_Iterable[_Union[Credit, _Mapping]]] = ..., end: _Optional[int] = ...) -> None: ...

class Credit(_message.Message):
    __slots__ = ("source_id", "incarnation", "granted_seq", "received_seq")
    SOURCE_ID_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    GRANTED_SEQ_FIELD_NUMBER: _ClassVar[int]
    RECEIVED_SEQ_FIELD_NUMBER: _ClassVar[int]
    source_id: str
    incarnation: int
    granted_seq: int
    received_seq: int
    def __init__(self, source_id: _Optional[str] = ..., incarnation: _Optional[int] = ..., granted_seq: _Optional[int] = ..., received_seq: _Optional[int] = ...) -> None: ...

class RewardModelSnapshot(_message.Message):
    __slots__ = ("header", "version", "spec_json", "tensors", "norm_mean", "norm_std", "num_labels", "heldout_accuracy", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    SPEC_JSON_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    NORM_MEAN_FIELD_NUMBER: _ClassVar[int]
    NORM_STD_FIELD_NUMBER: _ClassVar[int]
    NUM_LABELS_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_ACCURACY_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    version: int
    spec_json: str
    tensors: _containers.RepeatedCompositeFieldContainer[NamedArray]
    norm_mean: float
    norm_std: float
    num_labels: int
    heldout_accuracy: float
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., version: _Optional[int] = ..., spec_json: _Optional[str] = ..., tensors: _Optional[_Iterable[_Union[NamedArray, _Mapping]]] = ..., norm_mean: _Optional[float] = ..., norm_std: _Optional[float] = ..., num_labels: _Optional[int] = ..., heldout_accuracy: _Optional[float] = ..., end: _Optional[int] = ...) -> None: ...

class RewardPredictRequest(_message.Message):
    __slots__ = ("header", "obs", "action", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    obs: Array
    action: Array
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., obs: _Optional[_Union[Array, _Mapping]] = ..., action: _Optional[_Union[Array, _Mapping]] = ..., end: _Optional[int] = ...) -> None: ...

class RewardPredictReply(_message.Message):
    __slots__ = ("header", "model_version", "member_reward", "mean", "std", "error", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MEMBER_REWARD_FIELD_NUMBER: _ClassVar[int]
    MEAN_FIELD_NUMBER: _ClassVar[int]
    STD_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    model_version: int
    member_reward: Array
    mean: Array
    std: Array
    error: str
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., model_version: _Optional[int] = ..., member_reward: _Optional[_Union[Array, _Mapping]] = ..., mean: _Optional[_Union[Array, _Mapping]] = ..., std: _Optional[_Union[Array, _Mapping]] = ..., error: _Optional[str] = ..., end: _Optional[int] = ...) -> None: ...

class Segment(_message.Message):
    __slots__ = ("source_id", "env_index", "episode_id", "start_step", "obs", "action", "env_reward", "qpos", "qvel", "sim_time", "reset_seed", "prefix_action")
    SOURCE_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_INDEX_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    START_STEP_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    ENV_REWARD_FIELD_NUMBER: _ClassVar[int]
    QPOS_FIELD_NUMBER: _ClassVar[int]
    QVEL_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    RESET_SEED_FIELD_NUMBER: _ClassVar[int]
    PREFIX_ACTION_FIELD_NUMBER: _ClassVar[int]
    source_id: str
    env_index: int
    episode_id: int
    start_step: int
    obs: Array
    action: Array
    env_reward: Array
    qpos: Array
    qvel: Array
    sim_time: Array
    reset_seed: int
    prefix_action: Array
    def __init__(self, source_id: _Optional[str] = ..., env_index: _Optional[int] = ..., episode_id: _Optional[int] = ..., start_step: _Optional[int] = ..., obs: _Optional[_Union[Array, _Mapping]] = ..., action: _Optional[_Union[Array, _Mapping]] = ..., env_reward: _Optional[_Union[Array, _Mapping]] = ..., qpos: _Optional[_Union[Array, _Mapping]] = ..., qvel: _Optional[_Union[Array, _Mapping]] = ..., sim_time: _Optional[_Union[Array, _Mapping]] = ..., reset_seed: _Optional[int] = ..., prefix_action: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class PreferenceQuery(_message.Message):
    __slots__ = ("header", "query_id", "model_version", "acquisition", "score", "env_id", "left", "right", "lease_expires_ns", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ACQUISITION_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    LEFT_FIELD_NUMBER: _ClassVar[int]
    RIGHT_FIELD_NUMBER: _ClassVar[int]
    LEASE_EXPIRES_NS_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    query_id: str
    model_version: int
    acquisition: str
    score: float
    env_id: str
    left: Segment
    right: Segment
    lease_expires_ns: int
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., query_id: _Optional[str] = ..., model_version: _Optional[int] = ..., acquisition: _Optional[str] = ..., score: _Optional[float] = ..., env_id: _Optional[str] = ..., left: _Optional[_Union[Segment, _Mapping]] = ..., right: _Optional[_Union[Segment, _Mapping]] = ..., lease_expires_ns: _Optional[int] = ..., end: _Optional[int] = ...) -> None: ...

class Label(_message.Message):
    __slots__ = ("header", "query_id", "labeler_id", "teacher", "choice", "model_version", "response_time_s", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    LABELER_ID_FIELD_NUMBER: _ClassVar[int]
    TEACHER_FIELD_NUMBER: _ClassVar[int]
    CHOICE_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    RESPONSE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    query_id: str
    labeler_id: str
    teacher: str
    choice: Choice
    model_version: int
    response_time_s: float
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., query_id: _Optional[str] = ..., labeler_id: _Optional[str] = ..., teacher: _Optional[str] = ..., choice: _Optional[_Union[Choice, str]] = ..., model_version: _Optional[int] = ..., response_time_s: _Optional[float] = ..., end: _Optional[int] = ...) -> None: ...

class LabelAck(_message.Message):
    __slots__ = ("header", "query_id", "labeler_id", "accepted", "reason", "labels_total", "queue_length", "budget_total", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    LABELER_ID_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    LABELS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    QUEUE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    BUDGET_TOTAL_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    query_id: str
    labeler_id: str
    accepted: bool
    reason: str
    labels_total: int
    queue_length: int
    budget_total: int
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., query_id: _Optional[str] = ..., labeler_id: _Optional[str] = ..., accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., labels_total: _Optional[int] = ..., queue_length: _Optional[int] = ..., budget_total: _Optional[int] = ..., end: _Optional[int] = ...) -> None: ...

class Metrics(_message.Message):
    __slots__ = ("header", "role", "step", "values", "end")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    role: str
    step: int
    values: _containers.ScalarMap[str, float]
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., role: _Optional[str] = ..., step: _Optional[int] = ..., values: _Optional[_Mapping[str, float]] = ..., end: _Optional[int] = ...) -> None: ...

class ProcessStatus(_message.Message):
    __slots__ = ("header", "role", "state", "pid", "hostname", "detail", "info", "end")
    class State(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATE_UNSPECIFIED: _ClassVar[ProcessStatus.State]
        STARTING: _ClassVar[ProcessStatus.State]
        RUNNING: _ClassVar[ProcessStatus.State]
        STOPPING: _ClassVar[ProcessStatus.State]
        STOPPED: _ClassVar[ProcessStatus.State]
        FAILED: _ClassVar[ProcessStatus.State]
    STATE_UNSPECIFIED: ProcessStatus.State
    STARTING: ProcessStatus.State
    RUNNING: ProcessStatus.State
    STOPPING: ProcessStatus.State
    STOPPED: ProcessStatus.State
    FAILED: ProcessStatus.State
    class InfoEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    PID_FIELD_NUMBER: _ClassVar[int]
    HOSTNAME_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: Header
    role: str
    state: ProcessStatus.State
    pid: int
    hostname: str
    detail: str
    info: _containers.ScalarMap[str, str]
    end: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., role: _Optional[str] = ..., state: _Optional[_Union[ProcessStatus.State, str]] = ..., pid: _Optional[int] = ..., hostname: _Optional[str] = ..., detail: _Optional[str] = ..., info: _Optional[_Mapping[str, str]] = ..., end: _Optional[int] = ...) -> None: ...
