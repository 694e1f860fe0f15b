"""Message contracts: one pydantic v2 model per topic (DESIGN §4).

Every message carries a header: ``schema`` (the contract version; a receiver rejects any other),
``robot_id``, ``seq`` (per publisher, increasing) and ``stamp_ns`` (the sender's
``time.monotonic_ns()``: comparable only on the same host; δ never uses it).

Publishers fill ``robot_id``, ``seq`` and ``stamp_ns`` themselves (see ``common.transport``), so a
service builds a message from its payload fields only. ``docs/PROTOCOL.md`` describes the wire
format for implementations in other languages.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.arrays import Array

SCHEMA_VERSION = 1
ACTION_DIM = 10
POS_DIM = 3

#: loose sanity bound on any action component (metres for position; rot6d and gripper are O(1)).
#: The executor enforces the real workspace and limits; this only rejects absurd payloads.
ACTION_ABS_MAX = 10.0
#: images are at most 256x256x3 per camera per step, at most 4 observation steps
IMAGE_MAX_ELEMENTS = 4 * 256 * 256 * 3

#: largest episode, step, request id or scene id on the wire (int32). Receivers also check these
#: against a window of their own state (``common.transport.ChunkOrder``, the executor)
INT_MAX = 2**31 - 1
#: ``last_request_id`` before the executor has issued any request
NO_REQUEST = -1
#: largest stamp, sequence number or counter (int64)
INT64_MAX = 2**63 - 1
#: largest step time (``TrajectoryMsg.t0``) and largest trajectory length, in steps
T0_MAX = float(INT_MAX)

Actions = Array("float32", (None, ACTION_DIM), lo=-ACTION_ABS_MAX, hi=ACTION_ABS_MAX, max_elements=64 * ACTION_DIM)
#: a position in the robot base frame (m): within the same sanity bound as action positions
Position = Array("float64", (3,), lo=-ACTION_ABS_MAX, hi=ACTION_ABS_MAX)
#: a measured velocity (m/s) or acceleration (m/s²): loose, a glitching sensor may read high
Vec3 = Array("float64", (3,), lo=-1e3, hi=1e3)
#: (p, v, a) of an action in step time, rows: value, per-step velocity, per-step² acceleration
StartPVA = Array("float64", (3, ACTION_DIM), lo=-ACTION_ABS_MAX, hi=ACTION_ABS_MAX)
Goal = Array("float32", (3,), lo=-ACTION_ABS_MAX, hi=ACTION_ABS_MAX)

#: an episode, step or id: 0..INT_MAX
Index = Annotated[int, Field(ge=0, le=INT_MAX)]
#: a count (counters, histograms): 0..INT64_MAX
Count = Annotated[int, Field(ge=0, le=INT64_MAX)]
#: a key of a counter, gauge, metric or camera map
Name = Annotated[str, Field(min_length=1, max_length=96)]


class Message(BaseModel):
    """Base of every message: the header, and strictness (unknown fields are errors)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    TOPIC: ClassVar[str] = ""
    #: "latest" topics are state: a slow consumer wants the newest value only
    LATEST_ONLY: ClassVar[bool] = False

    schema_version: Literal[1] = Field(default=SCHEMA_VERSION, alias="schema")
    robot_id: str = Field(default="", max_length=64)
    seq: int = Field(default=0, ge=0, le=INT64_MAX)
    stamp_ns: int = Field(default=0, ge=0, le=INT64_MAX)


# --------------------------------------------------------------------------- trajectories


class TrajectoryMsg(BaseModel):
    """A continuous piecewise polynomial in step time (see ``common.trajectory.Trajectory``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    t0: float = Field(ge=0.0, le=T0_MAX, allow_inf_nan=False)
    durations: Array("float64", (None,), lo=1e-6, hi=1e3, max_elements=256)
    coeffs: Array("float64", (None, ACTION_DIM, 6), lo=-1e6, hi=1e6, max_elements=256 * ACTION_DIM * 6)

    @field_validator("coeffs")
    @classmethod
    def _pieces_match(cls, v: np.ndarray, info):  # noqa: ANN001
        d = info.data.get("durations")
        if d is not None and v.shape[0] != d.shape[0]:
            raise ValueError(f"{v.shape[0]} coefficient pieces for {d.shape[0]} durations")
        return v

    @classmethod
    def from_trajectory(cls, traj) -> "TrajectoryMsg":  # noqa: ANN001 - common.trajectory.Trajectory
        """The wire form of a trajectory: coefficients padded to the six of a quintic."""
        c = np.zeros((traj.n_pieces, traj.dim, 6))
        c[:, :, : traj.coeffs.shape[2]] = traj.coeffs
        return cls(t0=float(traj.t0), durations=np.asarray(traj.durations, np.float64), coeffs=c)

    def to_trajectory(self):  # noqa: ANN201
        from common.trajectory import Trajectory

        return Trajectory(t0=self.t0, durations=self.durations, coeffs=self.coeffs)


# --------------------------------------------------------------------------- the pipeline


class PolicyRequest(Message):
    """executor -> inference: everything one inference needs (inference keeps no state)."""

    TOPIC: ClassVar[str] = "policy/request"
    LATEST_ONLY: ClassVar[bool] = True  # an older request is obsolete once a newer one exists

    request_id: Index
    episode: Index
    obs_step: Index
    obs: Array("float32", (None, None), lo=-1e3, hi=1e3, max_elements=16 * 256)  # (T_o, D_o)
    images: dict[Name, Array("uint8", (None, None, None, 3), max_elements=IMAGE_MAX_ELEMENTS)] = Field(
        default_factory=dict, max_length=4
    )
    future_actions: Actions | None = None  # A^c_t, (T_f, D_a), absent on the first request
    deadline_step: Index
    #: the step the answer will take effect at, when the executor knows it in advance (stepped
    #: clock: obs_step + d); None in realtime. The planner and refiner splice there.
    effect_step: Index | None = None
    #: with ``effect_step``: the committed plan's (p, v, a) there in step time, (3, D_a), or the
    #: hold where nothing is committed. Only this request is in flight, so nothing else can
    #: change the plan there before the answer: the start of the answer is known exactly
    effect_pva: StartPVA | None = None
    #: realtime clock: the wall time (ms) from the request within which the answer must reach
    #: the executor so that neither it nor the next answer starves (docs/PROTOCOL.md); None on
    #: the stepped clock (the world waits). The planner fits its work into what inference left of it
    budget_ms: float | None = Field(None, ge=0, le=1e6, allow_inf_nan=False)

    @field_validator("obs")
    @classmethod
    def _obs_rows(cls, v: np.ndarray) -> np.ndarray:
        if not 1 <= v.shape[0] <= 16:
            raise ValueError(f"{v.shape[0]} observation steps (1..16 allowed)")
        return v


class PolicyChunk(Message):
    """inference -> planner: a T_p x D_a action chunk for steps obs_step.. and the goal."""

    TOPIC: ClassVar[str] = "chunk/policy"

    request_id: Index
    episode: Index
    obs_step: Index
    actions: Actions
    goal: Goal
    variant: str = Field(max_length=32)
    model_id: str = Field(max_length=128)
    inference_ms: float = Field(ge=0, le=1e6, allow_inf_nan=False)
    effect_step: Index | None = None  # copied from the request
    effect_pva: StartPVA | None = None  # copied from the request
    budget_ms: float | None = Field(None, ge=0, le=1e6, allow_inf_nan=False)  # copied from the request

    def splice_step(self, state: "ExecState | None", lead: int) -> int:
        """The step this chunk will take effect at, as the planner and refiner predict it: the
        request's ``effect_step`` when the executor announced one (stepped clock: exact, so a
        stepped run does not depend on which ``exec/state`` a service happened to see), else
        ``lead`` steps after the newest state; never before ``obs_step``."""
        if self.effect_step is not None:
            return max(self.obs_step, self.effect_step)
        if state is None:
            return self.obs_step
        return max(self.obs_step, state.step + lead)

    def start_pva(self, state: "ExecState | None", step: int, fallback: np.ndarray, dt: float) -> np.ndarray:
        """(3, D_a) position, velocity and acceleration in step time where this chunk starts at
        ``step``: the request's announced ``effect_pva`` when ``step`` is its ``effect_step``
        (stepped clock: exact whatever state a service has seen), else ``state``'s
        :meth:`ExecState.splice_pva`, else at rest at ``fallback``."""
        if self.effect_pva is not None and self.effect_step is not None and step == self.effect_step:
            return np.array(self.effect_pva, dtype=np.float64)
        if state is not None and state.episode == self.episode:
            return state.splice_pva(step, fallback, dt)
        pva = np.zeros((3, len(fallback)))
        pva[0] = fallback
        return pva


Source = Literal["policy", "planner", "local_filter"]


class PlannedChunk(PolicyChunk):
    """planner -> refiner: the chunk, possibly replaced by a planned motion."""

    TOPIC: ClassVar[str] = "chunk/planned"

    source: Source
    trigger: str = Field(max_length=64)
    plan_ms: float = Field(ge=0, le=1e6, allow_inf_nan=False)
    plan_failed: bool = False


class ExecChunk(PlannedChunk):
    """refiner -> executor: the chunk as a continuous trajectory plus its samples at each step."""

    TOPIC: ClassVar[str] = "chunk/exec"

    trajectory: TrajectoryMsg | None = None
    samples: Actions  # the trajectory (or the keypoints, in bypass) at each action step
    refine_ms: float = Field(ge=0, le=1e6, allow_inf_nan=False)
    refine_failed: bool = False


class ExecState(Message):
    """executor -> planner, refiner, monitors: where the robot is and what it will do."""

    TOPIC: ClassVar[str] = "exec/state"
    LATEST_ONLY: ClassVar[bool] = True

    episode: Index
    step: Index
    ee_pos: Position
    ee_vel: Vec3
    ee_acc: Vec3
    gripper: float = Field(ge=0.0, le=1.0, allow_inf_nan=False)
    committed_start_step: Index
    committed: Actions  # committed actions for steps committed_start_step, ...
    committed_traj: TrajectoryMsg | None = None  # the refined trajectory being followed, if any
    #: the executor's command stream now: position (m), velocity (m/s), acceleration (m/s²).
    #: Where nothing is committed (before an episode's first chunk) a new chunk starts here, at
    #: the hold the executor commands, not at the measured pose, which settles from tick to tick
    #: and would make the start depend on which state a service happened to see
    cmd_pos: Position | None = None
    cmd_vel: Vec3 | None = None
    cmd_acc: Vec3 | None = None
    active_chunk: int = Field(ge=-1, le=INT_MAX)
    delta_last: int = Field(ge=-1, le=INT_MAX)
    t_d: Index
    delta_hist: list[Count] = Field(default_factory=list, max_length=64)
    counters: dict[Name, Count] = Field(default_factory=dict, max_length=64)
    #: the newest request id the executor has issued (-1: none yet). A receiver refuses a chunk
    #: that answers a later id: it cannot be an answer to anything asked
    last_request_id: int = Field(NO_REQUEST, ge=NO_REQUEST, le=INT_MAX)

    def committed_pva(self, step: int) -> np.ndarray | None:
        """(3, 10) value, velocity and acceleration of the committed plan at ``step``, in step time.

        From the refined trajectory when it covers ``step``, else by finite differences of the
        committed actions; None when nothing is committed there. The planner and the refiner
        both start from this state so that a new chunk joins the plan it replaces.
        """
        from common.trajectory import plan_pva

        c = np.asarray(self.committed, dtype=np.float64)
        start = self.committed_start_step
        tr = None if self.committed_traj is None else self.committed_traj.to_trajectory()
        return plan_pva(step, tr, lambda k: c[k - start] if 0 <= k - start < len(c) else None)

    def splice_pva(self, step: int, fallback: np.ndarray, dt: float) -> np.ndarray:
        """(3, 10) start state in step time for a chunk that takes effect at ``step``.

        The committed plan there (:meth:`committed_pva`); where nothing is committed, the
        position, velocity and acceleration of the executor's command stream (a hold at the
        episode's start) and ``fallback``'s other dimensions; from a producer that sends no
        command stream, the measured end effector. The planner and the refiner both start here.
        """
        from common.trajectory import command_pva

        pva = self.committed_pva(step)
        if pva is not None:
            return pva
        if self.cmd_pos is not None:
            zero = np.zeros(3)
            return command_pva(
                fallback,
                self.cmd_pos,
                zero if self.cmd_vel is None else self.cmd_vel,
                zero if self.cmd_acc is None else self.cmd_acc,
                dt,
            )
        return command_pva(fallback, self.ee_pos, self.ee_vel, np.zeros(3), dt)


# --------------------------------------------------------------------------- world and bookkeeping


class Obstacle(BaseModel):
    """A primitive obstacle with MuJoCo's size semantics (box: half-extents; sphere: [r];
    cylinder: [r, half-height]; capsule: [r, half-length]; axis = local z)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    kind: Literal["box", "sphere", "cylinder", "capsule"]
    pos: Position
    quat: Array("float64", (4,), lo=-1.0 - 1e-6, hi=1.0 + 1e-6)
    size: Array("float64", (None,), lo=1e-4, hi=10.0, max_elements=3)

    @field_validator("quat")
    @classmethod
    def _unit(cls, q: np.ndarray) -> np.ndarray:
        if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            raise ValueError("quaternion is not unit length")
        return q

    @field_validator("size")
    @classmethod
    def _size_len(cls, s: np.ndarray, info) -> np.ndarray:  # noqa: ANN001
        need = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}.get(info.data.get("kind"), None)
        if need is not None and s.shape[0] != need:
            raise ValueError(f"{info.data.get('kind')} needs {need} size values, got {s.shape[0]}")
        return s

    def as_dict(self) -> dict:
        """The plain-dict form the planner and the simulator use."""
        return {"kind": self.kind, "pos": self.pos, "quat": self.quat, "size": self.size}


#: an arm part's end points lie within this of the TCP (m): a longer arm is not one the
#: workspace limits were made for
ARM_REACH_MAX = 1.5


class ArmPart(BaseModel):
    """A part of the arm that can touch an obstacle, as a capsule: the segment ``a``-``b`` swept
    by a sphere of ``radius``. ``a`` and ``b`` are offsets from the TCP in world axes (m), for the
    arm's configuration when the scene was sent (docs/PROTOCOL.md, "Arm parts")."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    name: str = Field(min_length=1, max_length=32)
    a: Array("float64", (3,), lo=-ARM_REACH_MAX, hi=ARM_REACH_MAX)
    b: Array("float64", (3,), lo=-ARM_REACH_MAX, hi=ARM_REACH_MAX)
    radius: float = Field(ge=0.005, le=0.3, allow_inf_nan=False)
    #: the part turns with the hand (no joint between it and the TCP: the hand, the fingers, the
    #: flange), so a planner may turn it with each action's orientation (``Scene.tcp_rot6d``)
    rigid: bool = False


class Scene(Message):
    """robot_sim (or perception) -> planner: obstacles and workspace; on change and at 1 Hz.

    ``arm``: the parts of the arm beyond the hand that must keep clear of the obstacles (empty:
    the planner keeps its hand sphere clear only). The sender gives the scene a new ``scene_id``
    when its obstacles or the arm's shape change; the planner rebuilds on a new id only.
    """

    TOPIC: ClassVar[str] = "scene"
    LATEST_ONLY: ClassVar[bool] = True

    scene_id: Index
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=64)
    workspace_lo: Position
    workspace_hi: Position
    arm: list[ArmPart] = Field(default_factory=list, max_length=16)
    #: the hand's orientation (rot6d, world axes) when ``arm`` was measured; None: not given
    tcp_rot6d: Array("float64", (6,), lo=-1.0 - 1e-6, hi=1.0 + 1e-6) | None = None

    @field_validator("tcp_rot6d")
    @classmethod
    def _rotation(cls, r: np.ndarray | None) -> np.ndarray | None:
        if r is None:
            return r
        a, b = r[:3], r[3:]
        # two unit columns, orthogonal: a rotation's first two columns (loosely, for float32 senders)
        if abs(np.linalg.norm(a) - 1) > 1e-3 or abs(np.linalg.norm(b) - 1) > 1e-3 or abs(a @ b) > 1e-3:
            raise ValueError("tcp_rot6d must be the first two columns of a rotation matrix")
        return r

    @field_validator("workspace_hi")
    @classmethod
    def _box(cls, hi: np.ndarray, info) -> np.ndarray:  # noqa: ANN001
        lo = info.data.get("workspace_lo")
        if lo is not None and not bool(np.all(hi > lo)):
            raise ValueError("workspace_hi must exceed workspace_lo on every axis")
        return hi


class EpisodeEvent(Message):
    """robot_sim -> all: episode start and end."""

    TOPIC: ClassVar[str] = "episode"

    event: Literal["start", "end"]
    episode: Index
    task: str = Field(max_length=64)
    seed: int = Field(ge=-INT64_MAX - 1, le=INT64_MAX)
    outcome: Literal["success", "failure", "timeout", "aborted"] | None = None
    metrics: dict[Name, float] = Field(default_factory=dict, max_length=64)
    #: why an episode was aborted (a driver fault names the driver call), else None
    reason: str | None = Field(None, max_length=300)


class FaultStatus(Message):
    """robot_sim -> operators: the executor's driver-fault latch; on change and at 1 Hz while latched."""

    TOPIC: ClassVar[str] = "fault"
    LATEST_ONLY: ClassVar[bool] = True

    latched: bool
    call: str | None = Field(None, max_length=32)  # the driver call that failed ("read_state", ...)
    kind: str | None = Field(None, max_length=32)  # "raised", "nonfinite", "over_budget", "following_error", "exited"
    reason: str = Field("", max_length=300)
    episode: int = Field(-1, ge=-1, le=INT_MAX)  # the episode it happened in, -1 unknown


class ClearFault(Message):
    """operator -> robot_sim: clear a latched driver fault (``lago clear-fault``)."""

    TOPIC: ClassVar[str] = "control/clear_fault"

    operator: str = Field(min_length=1, max_length=64)
    note: str = Field("", max_length=256)


class LatencyStats(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    n: Count
    p50_ms: float = Field(ge=0, allow_inf_nan=False)
    p95_ms: float = Field(ge=0, allow_inf_nan=False)
    p99_ms: float = Field(ge=0, allow_inf_nan=False)


class Telemetry(Message):
    """every service, 1 Hz, on ``telemetry/<service>``."""

    TOPIC: ClassVar[str] = "telemetry"

    service: str = Field(max_length=64)
    pid: int = Field(ge=0, le=INT_MAX)
    uptime_s: float = Field(ge=0, allow_inf_nan=False)
    counters: dict[Name, Count] = Field(default_factory=dict, max_length=1024)
    gauges: dict[Name, float] = Field(default_factory=dict, max_length=256)
    latency: dict[Name, LatencyStats] = Field(default_factory=dict, max_length=64)


#: topic name -> message type, for tools that subscribe by name
TOPICS: dict[str, type[Message]] = {
    m.TOPIC: m
    for m in (
        PolicyRequest,
        PolicyChunk,
        PlannedChunk,
        ExecChunk,
        ExecState,
        Scene,
        EpisodeEvent,
        Telemetry,
        FaultStatus,
        ClearFault,
    )
}
