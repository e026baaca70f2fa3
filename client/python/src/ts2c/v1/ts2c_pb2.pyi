from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class EnvMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ENV_MODE_TRAIN: _ClassVar[EnvMode]
    ENV_MODE_TEST: _ClassVar[EnvMode]
    ENV_MODE_TEACHER: _ClassVar[EnvMode]
ENV_MODE_TRAIN: EnvMode
ENV_MODE_TEST: EnvMode
ENV_MODE_TEACHER: EnvMode

class DecideItem(_message.Message):
    __slots__ = ("env_id", "step", "obs", "student_action", "teacher_action", "student_samples", "teacher_samples")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    STUDENT_ACTION_FIELD_NUMBER: _ClassVar[int]
    TEACHER_ACTION_FIELD_NUMBER: _ClassVar[int]
    STUDENT_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    TEACHER_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    env_id: int
    step: int
    obs: _containers.RepeatedScalarFieldContainer[float]
    student_action: _containers.RepeatedScalarFieldContainer[float]
    teacher_action: _containers.RepeatedScalarFieldContainer[float]
    student_samples: _containers.RepeatedScalarFieldContainer[float]
    teacher_samples: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, env_id: _Optional[int] = ..., step: _Optional[int] = ..., obs: _Optional[_Iterable[float]] = ..., student_action: _Optional[_Iterable[float]] = ..., teacher_action: _Optional[_Iterable[float]] = ..., student_samples: _Optional[_Iterable[float]] = ..., teacher_samples: _Optional[_Iterable[float]] = ...) -> None: ...

class DecideRequest(_message.Message):
    __slots__ = ("run_id", "worker_id", "items", "env_steps")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ITEMS_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    worker_id: str
    items: _containers.RepeatedCompositeFieldContainer[DecideItem]
    env_steps: bool
    def __init__(self, run_id: _Optional[str] = ..., worker_id: _Optional[str] = ..., items: _Optional[_Iterable[_Union[DecideItem, _Mapping]]] = ..., env_steps: _Optional[bool] = ...) -> None: ...

class Decision(_message.Message):
    __slots__ = ("action", "takeover", "teacher_action", "q_teacher_mean", "q_student_mean", "q_student_var", "reason", "mean_dq", "human")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    TAKEOVER_FIELD_NUMBER: _ClassVar[int]
    TEACHER_ACTION_FIELD_NUMBER: _ClassVar[int]
    Q_TEACHER_MEAN_FIELD_NUMBER: _ClassVar[int]
    Q_STUDENT_MEAN_FIELD_NUMBER: _ClassVar[int]
    Q_STUDENT_VAR_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    MEAN_DQ_FIELD_NUMBER: _ClassVar[int]
    HUMAN_FIELD_NUMBER: _ClassVar[int]
    action: _containers.RepeatedScalarFieldContainer[float]
    takeover: bool
    teacher_action: _containers.RepeatedScalarFieldContainer[float]
    q_teacher_mean: float
    q_student_mean: float
    q_student_var: float
    reason: str
    mean_dq: float
    human: bool
    def __init__(self, action: _Optional[_Iterable[float]] = ..., takeover: _Optional[bool] = ..., teacher_action: _Optional[_Iterable[float]] = ..., q_teacher_mean: _Optional[float] = ..., q_student_mean: _Optional[float] = ..., q_student_var: _Optional[float] = ..., reason: _Optional[str] = ..., mean_dq: _Optional[float] = ..., human: _Optional[bool] = ...) -> None: ...

class DecideResponse(_message.Message):
    __slots__ = ("decisions", "warmup", "ensemble_updates", "eps1", "eps2")
    DECISIONS_FIELD_NUMBER: _ClassVar[int]
    WARMUP_FIELD_NUMBER: _ClassVar[int]
    ENSEMBLE_UPDATES_FIELD_NUMBER: _ClassVar[int]
    EPS1_FIELD_NUMBER: _ClassVar[int]
    EPS2_FIELD_NUMBER: _ClassVar[int]
    decisions: _containers.RepeatedCompositeFieldContainer[Decision]
    warmup: bool
    ensemble_updates: int
    eps1: float
    eps2: float
    def __init__(self, decisions: _Optional[_Iterable[_Union[Decision, _Mapping]]] = ..., warmup: _Optional[bool] = ..., ensemble_updates: _Optional[int] = ..., eps1: _Optional[float] = ..., eps2: _Optional[float] = ...) -> None: ...

class Transition(_message.Message):
    __slots__ = ("worker_id", "env_id", "seq", "obs", "next_obs", "behavior_action", "student_action", "teacher_action", "reward", "cost", "terminated", "truncated", "takeover", "takeover_next", "next_teacher_action", "human_action", "human_takeover", "branch", "warmup", "fallback")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBS_FIELD_NUMBER: _ClassVar[int]
    BEHAVIOR_ACTION_FIELD_NUMBER: _ClassVar[int]
    STUDENT_ACTION_FIELD_NUMBER: _ClassVar[int]
    TEACHER_ACTION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    TAKEOVER_FIELD_NUMBER: _ClassVar[int]
    TAKEOVER_NEXT_FIELD_NUMBER: _ClassVar[int]
    NEXT_TEACHER_ACTION_FIELD_NUMBER: _ClassVar[int]
    HUMAN_ACTION_FIELD_NUMBER: _ClassVar[int]
    HUMAN_TAKEOVER_FIELD_NUMBER: _ClassVar[int]
    BRANCH_FIELD_NUMBER: _ClassVar[int]
    WARMUP_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    env_id: int
    seq: int
    obs: _containers.RepeatedScalarFieldContainer[float]
    next_obs: _containers.RepeatedScalarFieldContainer[float]
    behavior_action: _containers.RepeatedScalarFieldContainer[float]
    student_action: _containers.RepeatedScalarFieldContainer[float]
    teacher_action: _containers.RepeatedScalarFieldContainer[float]
    reward: float
    cost: float
    terminated: bool
    truncated: bool
    takeover: bool
    takeover_next: bool
    next_teacher_action: _containers.RepeatedScalarFieldContainer[float]
    human_action: bool
    human_takeover: bool
    branch: str
    warmup: bool
    fallback: bool
    def __init__(self, worker_id: _Optional[str] = ..., env_id: _Optional[int] = ..., seq: _Optional[int] = ..., obs: _Optional[_Iterable[float]] = ..., next_obs: _Optional[_Iterable[float]] = ..., behavior_action: _Optional[_Iterable[float]] = ..., student_action: _Optional[_Iterable[float]] = ..., teacher_action: _Optional[_Iterable[float]] = ..., reward: _Optional[float] = ..., cost: _Optional[float] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ..., takeover: _Optional[bool] = ..., takeover_next: _Optional[bool] = ..., next_teacher_action: _Optional[_Iterable[float]] = ..., human_action: _Optional[bool] = ..., human_takeover: _Optional[bool] = ..., branch: _Optional[str] = ..., warmup: _Optional[bool] = ..., fallback: _Optional[bool] = ...) -> None: ...

class PushTransitionsRequest(_message.Message):
    __slots__ = ("run_id", "transitions", "worker_id", "batch")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    BATCH_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    transitions: _containers.RepeatedCompositeFieldContainer[Transition]
    worker_id: str
    batch: int
    def __init__(self, run_id: _Optional[str] = ..., transitions: _Optional[_Iterable[_Union[Transition, _Mapping]]] = ..., worker_id: _Optional[str] = ..., batch: _Optional[int] = ...) -> None: ...

class TransitionsAck(_message.Message):
    __slots__ = ("worker_id", "batch", "accepted", "duplicates", "error")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    BATCH_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    DUPLICATES_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    batch: int
    accepted: int
    duplicates: int
    error: str
    def __init__(self, worker_id: _Optional[str] = ..., batch: _Optional[int] = ..., accepted: _Optional[int] = ..., duplicates: _Optional[int] = ..., error: _Optional[str] = ...) -> None: ...

class PushTransitionsResponse(_message.Message):
    __slots__ = ("accepted", "duplicates")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    DUPLICATES_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    duplicates: int
    def __init__(self, accepted: _Optional[int] = ..., duplicates: _Optional[int] = ...) -> None: ...

class GetPolicyRequest(_message.Message):
    __slots__ = ("run_id", "newer_than")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    NEWER_THAN_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    newer_than: int
    def __init__(self, run_id: _Optional[str] = ..., newer_than: _Optional[int] = ...) -> None: ...

class Policy(_message.Message):
    __slots__ = ("version", "safetensors")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    SAFETENSORS_FIELD_NUMBER: _ClassVar[int]
    version: int
    safetensors: bytes
    def __init__(self, version: _Optional[int] = ..., safetensors: _Optional[bytes] = ...) -> None: ...

class StatsRequest(_message.Message):
    __slots__ = ("run_id",)
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    def __init__(self, run_id: _Optional[str] = ...) -> None: ...

class LearnerStats(_message.Message):
    __slots__ = ("updates", "env_steps", "replay_len", "critic_loss", "actor_loss", "alpha", "rejected", "takeover_next", "policy_version", "updates_owed", "finished", "undecodable", "takeover_starts", "episodes", "egpo_lambda", "stored_by_worker", "human_actions", "human_takeovers", "decided", "cost_warmup", "cost_after_warmup")
    class StoredByWorkerEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class DecidedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    REPLAY_LEN_FIELD_NUMBER: _ClassVar[int]
    CRITIC_LOSS_FIELD_NUMBER: _ClassVar[int]
    ACTOR_LOSS_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    TAKEOVER_NEXT_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    UPDATES_OWED_FIELD_NUMBER: _ClassVar[int]
    FINISHED_FIELD_NUMBER: _ClassVar[int]
    UNDECODABLE_FIELD_NUMBER: _ClassVar[int]
    TAKEOVER_STARTS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    EGPO_LAMBDA_FIELD_NUMBER: _ClassVar[int]
    STORED_BY_WORKER_FIELD_NUMBER: _ClassVar[int]
    HUMAN_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    HUMAN_TAKEOVERS_FIELD_NUMBER: _ClassVar[int]
    DECIDED_FIELD_NUMBER: _ClassVar[int]
    COST_WARMUP_FIELD_NUMBER: _ClassVar[int]
    COST_AFTER_WARMUP_FIELD_NUMBER: _ClassVar[int]
    updates: int
    env_steps: int
    replay_len: int
    critic_loss: float
    actor_loss: float
    alpha: float
    rejected: int
    takeover_next: int
    policy_version: int
    updates_owed: int
    finished: bool
    undecodable: int
    takeover_starts: int
    episodes: int
    egpo_lambda: float
    stored_by_worker: _containers.ScalarMap[str, int]
    human_actions: int
    human_takeovers: int
    decided: _containers.ScalarMap[str, int]
    cost_warmup: float
    cost_after_warmup: float
    def __init__(self, updates: _Optional[int] = ..., env_steps: _Optional[int] = ..., replay_len: _Optional[int] = ..., critic_loss: _Optional[float] = ..., actor_loss: _Optional[float] = ..., alpha: _Optional[float] = ..., rejected: _Optional[int] = ..., takeover_next: _Optional[int] = ..., policy_version: _Optional[int] = ..., updates_owed: _Optional[int] = ..., finished: _Optional[bool] = ..., undecodable: _Optional[int] = ..., takeover_starts: _Optional[int] = ..., episodes: _Optional[int] = ..., egpo_lambda: _Optional[float] = ..., stored_by_worker: _Optional[_Mapping[str, int]] = ..., human_actions: _Optional[int] = ..., human_takeovers: _Optional[int] = ..., decided: _Optional[_Mapping[str, int]] = ..., cost_warmup: _Optional[float] = ..., cost_after_warmup: _Optional[float] = ...) -> None: ...

class ArbiterStats(_message.Message):
    __slots__ = ("decided", "takeovers", "transitions", "ensemble_updates", "fallbacks", "refused_invalid_argument", "refused_resource_exhausted", "refused_not_found", "teacher_answered", "teacher_late", "teacher_absent", "teacher_invalid", "teacher_connections", "undecodable")
    DECIDED_FIELD_NUMBER: _ClassVar[int]
    TAKEOVERS_FIELD_NUMBER: _ClassVar[int]
    TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    ENSEMBLE_UPDATES_FIELD_NUMBER: _ClassVar[int]
    FALLBACKS_FIELD_NUMBER: _ClassVar[int]
    REFUSED_INVALID_ARGUMENT_FIELD_NUMBER: _ClassVar[int]
    REFUSED_RESOURCE_EXHAUSTED_FIELD_NUMBER: _ClassVar[int]
    REFUSED_NOT_FOUND_FIELD_NUMBER: _ClassVar[int]
    TEACHER_ANSWERED_FIELD_NUMBER: _ClassVar[int]
    TEACHER_LATE_FIELD_NUMBER: _ClassVar[int]
    TEACHER_ABSENT_FIELD_NUMBER: _ClassVar[int]
    TEACHER_INVALID_FIELD_NUMBER: _ClassVar[int]
    TEACHER_CONNECTIONS_FIELD_NUMBER: _ClassVar[int]
    UNDECODABLE_FIELD_NUMBER: _ClassVar[int]
    decided: int
    takeovers: int
    transitions: int
    ensemble_updates: int
    fallbacks: int
    refused_invalid_argument: int
    refused_resource_exhausted: int
    refused_not_found: int
    teacher_answered: int
    teacher_late: int
    teacher_absent: int
    teacher_invalid: int
    teacher_connections: int
    undecodable: int
    def __init__(self, decided: _Optional[int] = ..., takeovers: _Optional[int] = ..., transitions: _Optional[int] = ..., ensemble_updates: _Optional[int] = ..., fallbacks: _Optional[int] = ..., refused_invalid_argument: _Optional[int] = ..., refused_resource_exhausted: _Optional[int] = ..., refused_not_found: _Optional[int] = ..., teacher_answered: _Optional[int] = ..., teacher_late: _Optional[int] = ..., teacher_absent: _Optional[int] = ..., teacher_invalid: _Optional[int] = ..., teacher_connections: _Optional[int] = ..., undecodable: _Optional[int] = ...) -> None: ...

class TeacherQuery(_message.Message):
    __slots__ = ("query_id", "obs", "batch", "obs_dim", "deadline_ms", "worker_id", "env_id")
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    BATCH_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    query_id: int
    obs: _containers.RepeatedScalarFieldContainer[float]
    batch: int
    obs_dim: int
    deadline_ms: int
    worker_id: str
    env_id: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, query_id: _Optional[int] = ..., obs: _Optional[_Iterable[float]] = ..., batch: _Optional[int] = ..., obs_dim: _Optional[int] = ..., deadline_ms: _Optional[int] = ..., worker_id: _Optional[str] = ..., env_id: _Optional[_Iterable[int]] = ...) -> None: ...

class TeacherReply(_message.Message):
    __slots__ = ("query_id", "action", "name", "abstain", "human", "takeover")
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    ABSTAIN_FIELD_NUMBER: _ClassVar[int]
    HUMAN_FIELD_NUMBER: _ClassVar[int]
    TAKEOVER_FIELD_NUMBER: _ClassVar[int]
    query_id: int
    action: _containers.RepeatedScalarFieldContainer[float]
    name: str
    abstain: _containers.RepeatedScalarFieldContainer[bool]
    human: bool
    takeover: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, query_id: _Optional[int] = ..., action: _Optional[_Iterable[float]] = ..., name: _Optional[str] = ..., abstain: _Optional[_Iterable[bool]] = ..., human: _Optional[bool] = ..., takeover: _Optional[_Iterable[bool]] = ...) -> None: ...

class Metrics(_message.Message):
    __slots__ = ("run_id", "source", "step", "values", "kind")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    source: str
    step: int
    values: _containers.ScalarMap[str, float]
    kind: str
    def __init__(self, run_id: _Optional[str] = ..., source: _Optional[str] = ..., step: _Optional[int] = ..., values: _Optional[_Mapping[str, float]] = ..., kind: _Optional[str] = ...) -> None: ...

class ClaimWorkerSlot(_message.Message):
    __slots__ = ("holder",)
    HOLDER_FIELD_NUMBER: _ClassVar[int]
    holder: str
    def __init__(self, holder: _Optional[str] = ...) -> None: ...

class WorkerSlot(_message.Message):
    __slots__ = ("index",)
    INDEX_FIELD_NUMBER: _ClassVar[int]
    index: int
    def __init__(self, index: _Optional[int] = ...) -> None: ...

class EnvOpen(_message.Message):
    __slots__ = ("run_id", "session", "num_envs", "mode")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    session: str
    num_envs: int
    mode: EnvMode
    def __init__(self, run_id: _Optional[str] = ..., session: _Optional[str] = ..., num_envs: _Optional[int] = ..., mode: _Optional[_Union[EnvMode, str]] = ...) -> None: ...

class EvalDue(_message.Message):
    __slots__ = ("step", "episodes", "teacher_episodes", "final_eval", "run_finished", "episodes_in", "teacher_episodes_in")
    STEP_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    TEACHER_EPISODES_FIELD_NUMBER: _ClassVar[int]
    FINAL_EVAL_FIELD_NUMBER: _ClassVar[int]
    RUN_FINISHED_FIELD_NUMBER: _ClassVar[int]
    EPISODES_IN_FIELD_NUMBER: _ClassVar[int]
    TEACHER_EPISODES_IN_FIELD_NUMBER: _ClassVar[int]
    step: int
    episodes: int
    teacher_episodes: int
    final_eval: bool
    run_finished: bool
    episodes_in: int
    teacher_episodes_in: int
    def __init__(self, step: _Optional[int] = ..., episodes: _Optional[int] = ..., teacher_episodes: _Optional[int] = ..., final_eval: _Optional[bool] = ..., run_finished: _Optional[bool] = ..., episodes_in: _Optional[int] = ..., teacher_episodes_in: _Optional[int] = ...) -> None: ...

class EnvReport(_message.Message):
    __slots__ = ("env_id", "reset", "obs", "reward", "cost", "terminated", "truncated", "reset_obs", "teacher_action")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    RESET_OBS_FIELD_NUMBER: _ClassVar[int]
    TEACHER_ACTION_FIELD_NUMBER: _ClassVar[int]
    env_id: int
    reset: bool
    obs: _containers.RepeatedScalarFieldContainer[float]
    reward: float
    cost: float
    terminated: bool
    truncated: bool
    reset_obs: _containers.RepeatedScalarFieldContainer[float]
    teacher_action: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, env_id: _Optional[int] = ..., reset: _Optional[bool] = ..., obs: _Optional[_Iterable[float]] = ..., reward: _Optional[float] = ..., cost: _Optional[float] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ..., reset_obs: _Optional[_Iterable[float]] = ..., teacher_action: _Optional[_Iterable[float]] = ...) -> None: ...

class EnvTick(_message.Message):
    __slots__ = ("tick", "envs")
    TICK_FIELD_NUMBER: _ClassVar[int]
    ENVS_FIELD_NUMBER: _ClassVar[int]
    tick: int
    envs: _containers.RepeatedCompositeFieldContainer[EnvReport]
    def __init__(self, tick: _Optional[int] = ..., envs: _Optional[_Iterable[_Union[EnvReport, _Mapping]]] = ...) -> None: ...

class EnvRequest(_message.Message):
    __slots__ = ("open", "tick")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    open: EnvOpen
    tick: EnvTick
    def __init__(self, open: _Optional[_Union[EnvOpen, _Mapping]] = ..., tick: _Optional[_Union[EnvTick, _Mapping]] = ...) -> None: ...

class EnvAction(_message.Message):
    __slots__ = ("env_id", "action", "decision", "student_action")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    DECISION_FIELD_NUMBER: _ClassVar[int]
    STUDENT_ACTION_FIELD_NUMBER: _ClassVar[int]
    env_id: int
    action: _containers.RepeatedScalarFieldContainer[float]
    decision: Decision
    student_action: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, env_id: _Optional[int] = ..., action: _Optional[_Iterable[float]] = ..., decision: _Optional[_Union[Decision, _Mapping]] = ..., student_action: _Optional[_Iterable[float]] = ...) -> None: ...

class EnvReply(_message.Message):
    __slots__ = ("tick", "envs", "policy_version", "warmup", "worker_id", "eval", "eval_episode")
    TICK_FIELD_NUMBER: _ClassVar[int]
    ENVS_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    WARMUP_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    EVAL_FIELD_NUMBER: _ClassVar[int]
    EVAL_EPISODE_FIELD_NUMBER: _ClassVar[int]
    tick: int
    envs: _containers.RepeatedCompositeFieldContainer[EnvAction]
    policy_version: int
    warmup: bool
    worker_id: str
    eval: EvalDue
    eval_episode: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, tick: _Optional[int] = ..., envs: _Optional[_Iterable[_Union[EnvAction, _Mapping]]] = ..., policy_version: _Optional[int] = ..., warmup: _Optional[bool] = ..., worker_id: _Optional[str] = ..., eval: _Optional[_Union[EvalDue, _Mapping]] = ..., eval_episode: _Optional[_Iterable[int]] = ...) -> None: ...
