"""The cycle's update (service.cycle.update.Update) driven cycle by cycle: no asyncio, no sockets,
no clock (the times are arguments), so the time-based trips are asserted exactly."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.profiles import CONTROL_ALARM_RESET, CONTROL_ENABLE, CONTROL_STOP, STATUS_ALARM
from service.commands import CommandRejected, Enable, Reset, SetMode, Stop
from service.cycle.events import AlarmCleared, ClearFault, Pending, SaveFault
from service.cycle.state import Readings
from service.cycle.update import Output, Update
from service.devices import EncoderSample, StageSample
from service.orientation_schema import OrientationModel
from solver.photo import Stereo
from tests.service_support import make_config, orientation_doc

PERIOD_S = 0.004  # 250 Hz
WALL0 = 1.8e9


def _stereo() -> Stereo:
    return OrientationModel.model_validate(orientation_doc()).to_solver()


class Rig:
    """An Update plus the instrument it pretends to talk to: samples in, setpoints out."""

    def __init__(self, tmp_path: Path, buses: tuple[str, str, str] = ("e", "l", "r"),
                 **loop: object) -> None:
        stereo = _stereo()
        self.cfg = make_config(tmp_path, initial_mode="point", auto_enable=True, **loop)
        self.u = Update(self.cfg, buses, stereo=stereo, orientation_id=1)
        self.t = 100.0
        self.counts = [0, 0, 0]
        xl, yl = stereo.left.project(460.0, 5.0, 100.0)
        xr, yr = stereo.right.project(460.0, 5.0, 100.0)
        self.pos = [xl, yl, xr, yr]
        self.sent: Output | None = None
        self.outputs: list[Output] = []

    def enc(self) -> EncoderSample:
        return EncoderSample(self.counts[0], self.counts[1], self.counts[2])

    def stage(self, side: int, code: int = 0, status: int = 0) -> StageSample:
        return StageSample(self.pos[side], self.pos[side + 1], status, status, code)

    def start(self, left: StageSample | None = None, right: StageSample | None = None) -> None:
        self.u.start(self.enc(), left or self.stage(0), right or self.stage(2), self.t, WALL0)

    def cycle(self, *, enc: bool = True, left: bool = True, right: bool = True,
              enc_kind: str = "timeout", left_kind: str = "timeout",
              period_s: float = PERIOD_S, armed: bool = False,
              commands: list[Pending] | None = None) -> Output:
        """One cycle `period_s` after the last: the stages follow the last setpoints at once."""
        self.t += period_s
        r = Readings(t_s=self.t, period_s=period_s, overran=period_s > PERIOD_S,
                     period_trip_armed=armed,
                     fault_saved_token=self.u.fault.token)
        r.enc = self.enc() if enc else None
        r.enc_issue_s = r.enc_done_s = self.t
        r.enc_error, r.enc_kind = ("", "") if enc else ("no reply", enc_kind)
        if self.sent is not None:
            r.stages_in = True
            r.sent_control, r.sent_setpoints = self.sent.control, self.sent.setpoints
            r.stage_issue_s = self.t - period_s  # issued by the previous cycle
            r.left_done_s = r.right_done_s = r.stage_issue_s  # at once (answer or failure)
            if self.sent.control & CONTROL_ENABLE:
                for side, ok in ((0, left), (2, right)):
                    if ok:
                        self.pos[side:side + 2] = self.sent.setpoints[side:side + 2]
            r.left = self.stage(0) if left else None
            r.left_error, r.left_kind = ("", "") if left else ("no reply", left_kind)
            r.right = self.stage(2) if right else None
            r.right_error, r.right_kind = ("", "") if right else ("no reply", "timeout")
        if commands:
            r.commands.extend(commands)
        out = self.u.step(r, self.t, WALL0 + self.t, period_s)
        self.sent = out
        self.outputs.append(out)
        return out

    def cycle_with_alarm(self, code: int, armed: bool) -> Output:
        """One cycle in which the left stage reads back in alarm `code` (both axes)."""
        stage = self.stage
        self.stage = lambda side, c=0, st=0: stage(  # type: ignore[method-assign]
            side, code if side == 0 else c, STATUS_ALARM if side == 0 else st)
        try:
            return self.cycle(armed=armed)
        finally:
            self.stage = stage  # type: ignore[method-assign]

    def run_until_running(self) -> None:
        for _ in range(3):
            self.cycle()
        assert self.u.st.state == "running"


class _Loop:
    """Stands in for the submitter's event loop: a Pending's answer is not sent here."""


def _pending(cmd: object) -> Pending:
    return Pending(cmd, _Loop(), None)  # type: ignore[arg-type]


def test_a_silent_encoder_holds_the_setpoints_and_trips_on_time(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    rig.counts[0] += 2000  # the operator turns the wheel: the setpoints travel
    moving = [rig.cycle().setpoints for _ in range(5)]
    assert len(set(moving)) == 5
    trip_s = rig.cfg.comm_loss_trip_s
    held = rig.outputs[-1].setpoints
    silent: list[Output] = []
    first_miss_t = rig.t + PERIOD_S  # the silence starts with the first read it does not answer
    while rig.u.st.state != "fault":
        silent.append(rig.cycle(enc=False))
        assert rig.t - first_miss_t <= trip_s + PERIOD_S, "no trip within the trip + 1 cycle"
    # ridden through: every silent cycle before the trip held the last setpoints, enabled
    assert all(o.setpoints == held and o.control & CONTROL_ENABLE for o in silent[:-1])
    assert rig.t - first_miss_t >= trip_s - 1e-9
    # the cycle that trips writes STOP (to both stages: one control word)
    assert silent[-1].control & CONTROL_STOP and not silent[-1].control & CONTROL_ENABLE
    assert "lost contact with encoders" in rig.u.fault.reason
    assert any(isinstance(e, SaveFault) for e in rig.u.events)
    enc = rig.u.comm.devs["encoders"]
    assert enc.missed == len(silent) and enc.kind_counts == {"timeout": len(silent)}


def test_a_short_stage_silence_is_ridden_through_and_counted(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    rig.counts[0] += 2000
    rig.cycle()
    before = rig.cycle().setpoints
    n = int(rig.cfg.comm_loss_trip_s / PERIOD_S) // 2  # half the trip time
    held = [rig.cycle(left=False).setpoints for _ in range(n)]
    assert set(held) == {before}  # the missed stage exchanges hold the setpoints
    after = [rig.cycle().setpoints for _ in range(3)]
    assert rig.u.st.state == "running" and after[-1] != before  # moving again, no fault
    left = rig.u.comm.devs["left_stage"]
    assert left.missed == n
    # from the issue of the first exchange it missed to the end of the last one
    assert left.longest_silence_s == pytest.approx((n - 1) * PERIOD_S)


def test_on_a_shared_bus_the_silent_stage_is_blamed_not_the_encoders(tmp_path: Path) -> None:
    rig = Rig(tmp_path, buses=("bus0", "bus0", "bus0"))
    rig.start()
    rig.run_until_running()
    # the left stage is silent; its exchanges use the encoders' time: their reads are skipped
    # (budget) or fail right after it
    for i in range(200):
        rig.cycle(left=False, enc=False, enc_kind="budget" if i % 2 else "frame")
        if rig.u.st.state == "fault":
            break
    assert "lost contact with left_stage on bus 'bus0'" in rig.u.fault.reason
    enc = rig.u.comm.devs["encoders"]
    assert enc.missed == 0 and enc.not_asked > 0


def test_on_separate_buses_an_encoder_miss_is_its_own(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    rig.cycle(left=False, enc=False)
    assert rig.u.comm.devs["encoders"].missed == 1


def test_a_long_period_trips_only_once_armed(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    long_s = rig.cfg.max_period_s + 0.01
    rig.cycle(period_s=long_s)  # start-up: counted only
    assert rig.u.st.state == "running"
    assert rig.u.periods.longest_s == pytest.approx(long_s)
    rig.cycle(period_s=rig.cfg.max_period_s, armed=True)  # at the limit: not beyond it
    assert rig.u.st.state == "running"
    out = rig.cycle(period_s=long_s, armed=True)
    assert rig.u.st.state == "fault" and "cycle period" in rig.u.fault.reason
    assert out.control & CONTROL_STOP


def test_many_late_cycles_are_no_fault(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    for _ in range(500):  # 180 Hz instead of 250, every cycle an overrun
        rig.cycle(period_s=1 / 180, armed=True)
    assert rig.u.st.state == "running" and rig.u.periods.overruns == 500


def test_a_comm_watchdog_alarm_at_start_is_cleared_and_logged(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start(left=rig.stage(0, code=1, status=STATUS_ALARM))
    assert rig.u.st.state == "running" and rig.u.fault.reason == ""  # auto_enable: no fault
    assert [e for e in rig.u.events if isinstance(e, AlarmCleared)] == [
        AlarmCleared("left_stage", 1)]
    out = rig.cycle()
    assert out.control & CONTROL_ALARM_RESET  # the pulse, once
    assert not rig.cycle().control & CONTROL_ALARM_RESET


@pytest.mark.parametrize("code", [2, 3, 4])
def test_any_other_alarm_at_start_latches_a_fault_and_no_pulse(tmp_path: Path,
                                                               code: int) -> None:
    rig = Rig(tmp_path)
    rig.start(left=rig.stage(0, code=1, status=STATUS_ALARM),
              right=StageSample(rig.pos[2], rig.pos[3], 0, STATUS_ALARM, code))
    assert rig.u.st.state == "fault"
    reason = rig.u.fault.reason
    # the code is the device's: the common view (AxisView) shows both axes in alarm; the
    # status words still say which axis flagged it
    assert f"right_stage alarm at start (axis x and y, code {code}" in reason
    assert "status x=0x0000 y=0x0004" in reason
    saved = [e for e in rig.u.events if isinstance(e, SaveFault)]
    assert len(saved) == 1 and saved[0].fault.reason == reason
    assert not any(isinstance(e, AlarmCleared) for e in rig.u.events)
    outs = [rig.cycle() for _ in range(30)]
    # nothing moves and nothing clears the alarm until the operator resets
    assert all(o.control == CONTROL_STOP for o in outs)
    assert rig.u.st.state == "fault" and rig.u.fault.reason == reason
    rig.u.events.clear()
    out = rig.cycle(commands=[_pending(Reset())])
    assert rig.u.st.state == "disabled" and rig.u.fault.reason == ""
    assert any(isinstance(e, ClearFault) for e in rig.u.events)
    assert out.control & CONTROL_ALARM_RESET  # the operator's reset gives the pulse


def test_reset_is_refused_while_a_device_is_silent(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    while rig.u.st.state != "fault":
        rig.cycle(right=False)
    rig.cycle(right=False, commands=[_pending(Reset())])
    (_p, res, err), = rig.u.replies
    assert res is None and isinstance(err, CommandRejected)
    assert "right_stage not answering" in err.reason


def test_a_single_miss_after_the_link_came_back_does_not_refuse_the_reset(
        tmp_path: Path) -> None:
    """Out of contact is silent for comm_loss_trip_ms, as for the trip: one exchange the
    encoders missed since they answered (a busy machine) is ridden through, not "not
    answering"; the stage still silent then is refused until it answers."""
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    while rig.u.st.state != "fault":
        rig.cycle(right=False)
    rig.cycle()  # the right stage answers again
    rig.cycle(enc=False, commands=[_pending(Reset())])  # the encoders miss one exchange
    (_p, res, err), = rig.u.replies
    assert err is None and res is not None
    assert rig.u.st.state == "disabled" and rig.u.fault.reason == ""
    # silent for the trip time again: the reset is refused, naming it
    for _ in range(3):
        rig.cycle()
    rig.u.replies.clear()
    rig.cycle(commands=[_pending(Enable())])
    assert rig.u.st.state == "running"
    while rig.u.st.state != "fault":
        rig.cycle(right=False)
    rig.u.replies.clear()
    rig.cycle(right=False, enc=False, commands=[_pending(Reset())])
    (_p, res, err), = rig.u.replies
    assert res is None and isinstance(err, CommandRejected)
    assert err.reason.endswith("right_stage not answering")


def test_a_comm_watchdog_alarm_during_start_up_is_cleared_after_it_is_a_fault(
        tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    for _ in range(30):  # past the alarm grace of the start's pulse
        rig.cycle()
    rig.u.events.clear()
    # still starting (not armed): the stage's watchdog ran out while the daemon started
    out = rig.cycle_with_alarm(code=1, armed=False)
    assert rig.u.st.state == "running"
    assert AlarmCleared("left_stage", 1) in rig.u.events
    assert out.control & CONTROL_ALARM_RESET  # the pulse goes out with this cycle
    for _ in range(30):
        rig.cycle(armed=True)
    out = rig.cycle_with_alarm(code=1, armed=True)  # once started, it is a fault
    assert rig.u.st.state == "fault" and "left_stage alarm (code 1" in rig.u.fault.reason
    assert out.control & CONTROL_STOP


def test_a_stalled_loop_is_not_a_silent_device(tmp_path: Path) -> None:
    """Two missed reads with a start-up stall between them: the loop did not ask for that long,
    the encoders were not silent for it (the period trip is what watches stalls)."""
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    rig.cycle(enc=False)
    rig.cycle(enc=False, period_s=rig.cfg.max_period_s + 0.5)  # not armed: still starting
    assert rig.u.st.state == "running"
    assert rig.u.comm.devs["encoders"].longest_silence_s < rig.cfg.comm_loss_trip_s


def _mode(spec: dict[str, object]) -> SetMode:
    from pydantic import TypeAdapter

    from service.orientation_schema import ModeSpec
    return SetMode(str(spec["mode"]), TypeAdapter(ModeSpec).validate_python(spec))


@pytest.mark.parametrize(("after", "stop_first"), [("ap", False), ("point", False),
                                                   ("ap", True)])
def test_a_mode_after_the_comparator_reaches_its_target(tmp_path: Path, after: str,
                                                        stop_first: bool) -> None:
    """The comparator leaves the stages on four setpoints whose rays do not meet (the held stage
    is offset); the next point mode (switched to while running, or enabled after a stop) must
    still travel to its target and reach it (the coordinated limiter must not hold for ever)."""
    rig = Rig(tmp_path)
    rig.start()
    rig.run_until_running()
    hold = (rig.pos[0] - 2.0, rig.pos[1] + 1.0)
    rig.cycle(commands=[_pending(_mode({"mode": "comparator", "photo": "right",
                                        "hold_x_mm": hold[0], "hold_y_mm": hold[1]}))])
    for _ in range(2000):
        rig.cycle()
        if rig.u.st.commanded == rig.u.st.target and rig.u.motion.safety.at_rest:
            break
    assert tuple(rig.pos[:2]) == pytest.approx(hold, abs=1e-9)
    if stop_first:
        rig.cycle(commands=[_pending(Stop())])
        for _ in range(2000):
            if rig.u.st.state == "disabled":
                break
            rig.cycle()
        assert rig.u.st.state == "disabled"
    rig.cycle(commands=[_pending(_mode({"mode": after}))])
    rig.cycle(commands=[_pending(Enable())])
    st = rig.u.st
    assert st.state == "running" and st.enabled
    target = st.target
    assert max(abs(a - b) for a, b in zip(st.commanded, target, strict=True)) > 1e-3
    for _ in range(5000):
        rig.cycle()
        if st.commanded == st.target:
            break
    assert st.state == "running" and not st.solver_error
    assert st.commanded == st.target == target
    rig.cycle()  # the stages take the last setpoints
    assert st.commanded == st.target == target
    assert rig.pos == pytest.approx(list(target), abs=1e-9)
