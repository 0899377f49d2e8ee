"""The update of one cycle: (state, readings, commands, now) -> (setpoints, control word, events).

Pure: no asyncio, no sockets, no store, no clock of its own (times come in as arguments), so
unit tests drive it cycle by cycle (tests/test_cycle_update.py). The controller's read phase
fills a `Readings`, calls `step`, and its write phase issues the exchanges with the returned
setpoints and control word, performs `events` and, after publishing, sends `replies`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from service.commands import CommandRejected, SetMode
from service.config import DaemonConfig
from service.cycle.events import AlarmCleared, Event, Reply
from service.cycle.handlers import CommandHandler
from service.cycle.motion import Motion
from service.cycle.recording import Recorder
from service.cycle.state import CycleState, Quad, Readings
from service.cycle.supervision import (
    AlarmSupervisor,
    CommSupervisor,
    FaultLatch,
    FollowingErrorSupervisor,
    PeriodSupervisor,
    following_reference,
)
from service.devices import (
    CONTROL_ALARM_RESET,
    CONTROL_ENABLE,
    CONTROL_STOP,
    EncoderSample,
    StageSample,
    stage_fault,
)
from service.features import FeatureCapture
from service.store import LatchedFault
from solver.photo import Stereo

log = logging.getLogger("dsplotter.loop")

MAX_COMMANDS_PER_CYCLE = 64  # bounds the time one cycle spends on API commands


@dataclass(slots=True)
class Output:
    """What the write phase sends: the control word and the setpoints (mm) of both stages."""

    control: int
    setpoints: Quad
    #: the feed-forward velocity of each setpoint (mm/s; zero unless time-aligned and moving)
    velocities: Quad = (0.0, 0.0, 0.0, 0.0)
    #: under the broadcast latch: the latest instant (monotonic s) the latch of these
    #: setpoints may go out; later it is held back (None: always sent). A limited move's
    #: setpoints continue the drives' references at the instant they are expected to apply;
    #: applied much later they would jump back by the drives' motion meanwhile
    latch_by_s: float | None = None


def alarm_at_start(name: str, s: StageSample) -> str:
    """"" when stage `name` shows no alarm; else "code N: <device, axis, code and text named>"
    (from the behaviours' common view of the axes, drivers.behaviours.AxisView)."""
    alarms = s.alarm_views()
    if not alarms:
        return ""
    where = f"axis {' and '.join(a for a, _ in alarms)}"
    code = next((v.alarm_code for _, v in alarms if v.alarm_code), s.alarm_code)
    text = next((v.alarm_text for _, v in alarms if v.alarm_text), "")
    return (f"code {code}: {name} alarm at start ({where}, code {code}"
            f"{': ' + text if text else ''}, status x=0x{s.status_x:04x} "
            f"y=0x{s.status_y:04x}): not cleared, the operator's reset clears it")


def own_watchdog_alarm(s: StageSample | None) -> bool:
    """Every alarm of the stage is its comm watchdog (the daemon's absence caused it)."""
    if s is None:
        return False
    alarms = s.alarm_views()
    return bool(alarms) and all(v.comm_watchdog for _, v in alarms)


class Update:
    """The loop's state and its per-cycle update (see the module docstring)."""

    def __init__(self, config: DaemonConfig, buses: tuple[str, str, str], *,
                 stereo: Stereo | None = None, orientation_id: int | None = None,
                 restored_fault: LatchedFault | None = None) -> None:
        self.config = config
        self.st = CycleState(mode_name=config.loop.initial_mode, stereo=stereo,
                             orientation_id=orientation_id)
        self.fault = FaultLatch(config, restored_fault)
        self.comm = CommSupervisor(config, buses)
        self.alarms = AlarmSupervisor()
        self.following = FollowingErrorSupervisor(config)
        self.periods = PeriodSupervisor(config)
        self.motion = Motion(config)
        self.recorder = Recorder(config)
        self.handler = CommandHandler(self)
        #: filled by a step (and by latch / start), drained by the write phase
        self.events: list[Event] = []
        self.replies: list[Reply] = []
        #: digitising (service/features.py): its store writes go out as SaveFeature events
        self.features = FeatureCapture(config.features, self.events.append)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ the cycle
    def step(self, r: Readings, now: float, wall_s: float, dt: float) -> Output:
        """One cycle: supervision, commands, motion, recording -> setpoints and control word.
        `now`: the cycle's start (monotonic s), `wall_s` Unix s, `dt` the limiter's step (s)."""
        st = self.st
        self._supervise(r, now, wall_s)
        deltas, rising = self._encoder_increments(r.enc)
        self.motion.observe(r)
        if r.commands:
            self._apply_commands(r, wall_s)
        if r.acks:
            self.recorder.acks(r.acks)
        if st.state == "running":
            reason = self.motion.solve(st, deltas)
            if reason:  # a solver bug: stop where the stages are
                self.latch(reason, wall_s)
                self.motion.hold_actual(st)
            elif r.enc is not None and r.left is not None and r.right is not None:
                self.motion.limit(st, dt, self.motion.sample_time_s(r), r.t_s)
            else:
                # a missed encoder read (nothing moves) or a missed stage exchange: hold the
                # last setpoints of both stages (the next write repeats them, without
                # feed-forward; the pair stays coordinated, and a silent stage's own comm
                # watchdog is the backstop), so consecutive writes never differ by more than
                # one limiter step
                st.velocity = (0.0, 0.0, 0.0, 0.0)
                self.motion.planner.hold()
        else:
            self.motion.hold_actual(st)
        moving = st.state == "running" and not st.braking
        out = Output(self._control_word(), st.commanded,
                     st.velocity if moving else (0.0, 0.0, 0.0, 0.0),
                     self.motion.planner.latch_by_s if moving else None)
        # an open feature takes the foot switch (a vertex, or its run toggled)
        if rising and st.state != "fault" and self.features.on_foot(st, wall_s):
            rising = False
        self.features.on_cycle(now, st, wall_s)
        self.recorder.triggers(st, now, wall_s, rising, self.fault.reason, self.events,
                               self.replies)
        return out

    def _supervise(self, r: Readings, now: float, wall_s: float) -> None:
        """Comm health, the latched fault's safety, stage alarms, following error, periods."""
        st, comm = self.st, self.comm
        if r.stages_in:  # first: on a shared bus a stage's miss is not the encoders'
            comm.note("left_stage", r.left is not None, r.left_error, r.left_kind, r.t_s,
                      r.stage_issue_s, r.left_done_s)
            comm.note("right_stage", r.right is not None, r.right_error, r.right_kind, r.t_s,
                      r.stage_issue_s, r.right_done_s)
            if st.state == "fault":
                self.fault.update_safety(r.t_s, r.sent_control, r.left, r.right, comm.last_ok_s,
                                         r.fault_saved_token)
        comm.note("encoders", r.enc is not None, r.enc_error, r.enc_kind, r.t_s,
                  r.enc_issue_s, r.enc_done_s)
        self._take_actual(r.left, r.right)
        reason = self.periods.check(r.period_s, r.overran, r.period_trip_armed)
        if st.state != "fault":
            reason = comm.check(r.t_s) or reason
            if reason:
                self.latch(reason, wall_s)
        elif comm.n_silent:
            comm.check(r.t_s)  # the longest silence stays up to date
        if st.state != "fault" and (reason := stage_fault(r.left, r.right)):
            self.latch(reason, wall_s)  # found by a stage adapter (e.g. its watchdog read 0)
        reason = self.alarms.check(r.left, r.right, r.t_s)
        if reason and st.state != "fault":
            own = self._own_watchdog_alarms(r) if not r.period_trip_armed else []
            if own:  # still starting: the stage's watchdog ran out while the daemon started
                for name in own:
                    self.events.append(AlarmCleared(name, 1))
                self.alarms.pulse()
                self.motion.safety.reset(st.actual)  # bumpless from where the stages stopped
                st.commanded = st.actual
            else:
                self.latch(reason, wall_s)
        if (st.state == "running" and st.enabled and not st.braking and r.stages_in
                and r.sent_setpoints is not None and r.sent_control & CONTROL_ENABLE):
            # the actual positions were read by the exchange that wrote `sent`: compare with
            # the setpoints in effect then (those, or under the latch the last latched ones),
            # not with the ones about to be solved
            ref = following_reference(r)
            reason = self.following.check(ref, st.actual, r.t_s) if ref is not None else ""
            if reason:
                self.latch(reason, wall_s)
        else:  # not compared: an excess is continuous over compared cycles only
            self.following.reset()

    @staticmethod
    def _own_watchdog_alarms(r: Readings) -> list[str]:
        """The stages in alarm if every alarm is code 1 (comm watchdog), else []."""
        alarms = [(n, x) for n, x in (("left_stage", r.left), ("right_stage", r.right))
                  if x is not None and x.alarm]
        if alarms and all(own_watchdog_alarm(x) for _, x in alarms):
            return [n for n, _ in alarms]
        return []

    def _take_actual(self, left: StageSample | None, right: StageSample | None) -> None:
        st = self.st
        if left is not None and right is not None:
            st.actual = (left.actual_x_mm, left.actual_y_mm, right.actual_x_mm,
                         right.actual_y_mm)
        elif left is not None or right is not None:
            a = list(st.actual)
            if left is not None:
                a[0], a[1] = left.actual_x_mm, left.actual_y_mm
            if right is not None:
                a[2], a[3] = right.actual_x_mm, right.actual_y_mm
            st.actual = (a[0], a[1], a[2], a[3])

    def _encoder_increments(self, enc: EncoderSample | None) -> tuple[tuple[int, int, int], bool]:
        """(count increments since the last reading, the foot switch's rising edge)."""
        if enc is None:
            return (0, 0, 0), False
        st = self.st
        counts = (enc.wheel_x, enc.wheel_y, enc.foot)
        last = st.counts
        deltas = ((counts[0] - last[0], counts[1] - last[1], counts[2] - last[2])
                  if last is not None else (0, 0, 0))
        st.counts = counts
        rising = enc.foot_switch and not st.foot_switch
        st.foot_switch = enc.foot_switch
        return deltas, rising

    def _apply_commands(self, r: Readings, wall_s: float) -> None:
        replies = self.replies
        for p in r.commands:
            try:
                res = self.handler.apply(p, wall_s)
            except CommandRejected as e:
                replies.append((p, None, e))
                continue
            except Exception as e:  # a bug in a command must not kill the loop
                log.exception("command %r failed", p.cmd)
                replies.append((p, None, CommandRejected(f"internal error: {e!r}", 500)))
                continue
            if res is not None:
                replies.append((p, res, None))

    def _control_word(self) -> int:
        st = self.st
        word = CONTROL_STOP if st.state == "fault" else (CONTROL_ENABLE if st.enabled else 0)
        return self.alarms.control_bits(word, CONTROL_ALARM_RESET)

    # ------------------------------------------------------------------ outside the cycle
    def latch(self, reason: str, wall_s: float) -> None:
        """Latch a fault (no-op when one is latched): stages stop, the store records it."""
        st = self.st
        if st.state == "fault":
            return
        log.error("FAULT: %s", reason)
        st.state = "fault"
        st.enabled = False
        st.braking = False
        self.recorder.active = False
        self.events.append(self.fault.latch(reason, wall_s, st.seq + 1))

    def start(self, enc: EncoderSample, left: StageSample, right: StageSample,
              now: float, wall_s: float) -> None:
        """The devices answered at start: initialise bumplessly from the actual positions, in
        the fault recorded by an earlier process if there is one, else disabled with the
        initial mode (and enable) of the config.

        Alarms at start, read before any reset pulse: the stage's comm watchdog (the axes'
        `AxisView.comm_watchdog`: code 1 of a setpoint device), which ran out because the
        daemon was gone, is cleared by one alarm-reset pulse and logged; any
        other alarm (a drive fault, a following error, a limit) latches a fault naming the
        device, the axis and the code, and no pulse is given: only the operator's reset clears
        it."""
        st = self.st
        for name in ("encoders", "left_stage", "right_stage"):
            self.comm.note(name, True, "", "", now, now, now)
        st.counts = (enc.wheel_x, enc.wheel_y, enc.foot)
        st.foot_switch = enc.foot_switch
        st.actual = (left.actual_x_mm, left.actual_y_mm, right.actual_x_mm, right.actual_y_mm)
        self.motion.safety.reset(st.actual)
        st.commanded = st.target = st.actual
        if self.fault.restored_fault is not None:
            self._restore_fault(self.fault.restored_fault)
            return
        st.state = "disabled"
        problems = [alarm_at_start(name, s) for name, s in (("left_stage", left),
                                                             ("right_stage", right))
                    if not own_watchdog_alarm(s)]
        serious = [p for p in problems if p]
        if serious:
            st.mode_name = "disabled"
            self.latch("; ".join(p.partition(": ")[2] for p in serious), wall_s)
            return
        for name, s in (("left_stage", left), ("right_stage", right)):
            if s.alarm:
                self.events.append(AlarmCleared(name, s.alarm_code))
        self.alarms.pulse()
        self._init_initial_mode()

    def _restore_fault(self, f: LatchedFault) -> None:
        """Come up in a fault latched before this start: stages stopped, not enabled, no mode;
        no alarm-reset pulse (the operator's reset gives it)."""
        log.error("FAULT (latched before this start, %s): %s",
                  time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(f.t_s)), f.reason)
        st = self.st
        st.state = "fault"
        self.fault.restore(f)
        st.enabled = False
        st.mode_name = "disabled"
        self.alarms.reset_cycles = 0

    def _init_initial_mode(self) -> None:
        st = self.st
        name = self.config.loop.initial_mode
        st.mode_name = "disabled"
        if name != "disabled" and st.stereo is not None:
            try:
                self.handler.set_mode(SetMode(mode=name))
            except CommandRejected as e:
                log.warning("initial mode %s not possible: %s", name, e.reason)
        if self.config.loop.auto_enable and st.mode_name != "disabled":
            try:
                self.handler.enable()
            except CommandRejected as e:
                log.warning("auto enable not possible: %s", e.reason)
