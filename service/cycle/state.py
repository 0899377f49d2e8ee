"""The loop's state and one cycle's readings: plain data, owned by the loop thread."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from service.devices import EncoderSample, StageSample
from service.gearing import Gearing
from solver.modes import Solution
from solver.photo import Stereo

Quad = tuple[float, float, float, float]
#: the three devices, in the order every per-device tuple uses
DEVICE_NAMES: tuple[str, str, str] = ("encoders", "left_stage", "right_stage")


@dataclass(slots=True)
class CycleState:
    """What the update carries from one cycle to the next (stage mm, model m)."""

    state: str = "starting"  # one of service.snapshot.STATES
    mode_name: str = "disabled"
    mode: Any = None  # the active solver mode (None when disabled)
    mode_params: tuple[tuple[str, Any], ...] = ()
    known: tuple[float, ...] = ()
    gearing: Gearing | None = None
    solution: Solution | None = None
    solver_error: str = ""
    counts: tuple[int, int, int] | None = None  # the last encoder counts
    foot_switch: bool = False
    actual: Quad = (0.0, 0.0, 0.0, 0.0)  # read back from the stages
    commanded: Quad = (0.0, 0.0, 0.0, 0.0)  # after safety, as written
    velocity: Quad = (0.0, 0.0, 0.0, 0.0)  # the feed-forward with `commanded` (mm/s)
    target: Quad = (0.0, 0.0, 0.0, 0.0)  # the solved stage coordinates
    enabled: bool = False
    braking: bool = False
    stereo: Stereo | None = None
    orientation_id: int | None = None
    seq: int = 0  # of the last published snapshot (the write phase counts it)
    solver_errors: int = 0
    limit_clips: int = 0


@dataclass(slots=True)
class Readings:
    """One cycle's inputs from the read phase (reused from cycle to cycle).

    `enc`/`left`/`right`: the samples, None if that exchange failed (`*_error` says why) or, for
    the stages, if none was in flight (`stages_in` False). `sent_control`/`sent_setpoints`: what
    the collected stage exchanges wrote; `effect`: the setpoints in effect when they read (the
    broadcast latch, see the field). `t_s`: monotonic time the readings were complete.
    `period_s`: since the previous cycle's start (0 for the first); `overran`: the previous
    cycle overran; `period_trip_armed`: start-up is over (Controller.arm_period_trip).
    `fault_saved_token`: the last latched fault the store has committed (writer thread).
    """

    enc: EncoderSample | None = None
    enc_error: str = ""
    enc_kind: str = ""  # drivers.errors.DriverError.kind of the failure ("" when ok)
    left: StageSample | None = None
    left_error: str = ""
    left_kind: str = ""
    right: StageSample | None = None
    right_error: str = ""
    right_kind: str = ""
    stages_in: bool = False
    sent_control: int = 0
    sent_setpoints: Quad | None = None
    #: under the broadcast latch (None without it, or before the first latch): the setpoints
    #: in effect in the stages when the collected exchanges read them, i.e. those of the last
    #: latch before (what the exchanges wrote was still pending), with their feed-forward
    #: velocities (mm/s) and when they were latched (monotonic s)
    effect: tuple[Quad, Quad, float] | None = None
    #: under the broadcast latch: when the collected exchanges' latch went out (monotonic s;
    #: 0: it did not, or no latch), and whether it was held back because it came too late
    #: (`Output.latch_by_s`: the stages kept extrapolating the setpoints before)
    latched_s: float = 0.0
    latch_skipped: bool = False
    stage_issue_s: float = 0.0  # when the collected stage exchanges were issued (monotonic)
    left_done_s: float = 0.0  # when each exchange ended (answered or failed), monotonic
    right_done_s: float = 0.0
    enc_issue_s: float = 0.0
    enc_done_s: float = 0.0
    t_s: float = 0.0
    period_s: float = 0.0
    overran: bool = False
    period_trip_armed: bool = False  # start-up is over: a long period is a fault
    fault_saved_token: int = -1
    commands: list[Any] = field(default_factory=list)  # Pending, in submission order
    acks: list[tuple[Any, int | None, BaseException | None]] = field(default_factory=list)
