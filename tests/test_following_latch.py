"""The following error's reference under the broadcast latch (loop.broadcast_latch): the
setpoints an exchange writes are pending when that exchange reads the actual positions (they
take effect at the latch after it), so the stage is compared with the setpoints in effect then,
the last latched ones moved on by their feed-forward. Driven cycle by cycle (no clock, no
sockets): the Readings are constructed."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.profiles import CONTROL_ENABLE
from service.cycle.state import Quad, Readings
from service.cycle.supervision import FF_HOLD_S, following_reference
from service.cycle.update import Output, Update
from service.devices import EncoderSample, StageSample
from service.orientation_schema import OrientationModel
from tests.service_support import make_config, orientation_doc

PERIOD_S = 0.04  # a shared RTU bus' real period: one vmax step (40 mm/s) is 1.6 mm > 1 mm
WALL0 = 1.8e9


def test_reference_without_the_latch_is_what_the_exchange_wrote() -> None:
    r = Readings(sent_setpoints=(1.0, 2.0, 3.0, 4.0))
    assert following_reference(r) == (1.0, 2.0, 3.0, 4.0)
    assert following_reference(Readings()) is None


def test_reference_under_the_latch_is_the_last_latched_setpoint_moved_on_by_its_ff() -> None:
    r = Readings(sent_setpoints=(9.0, 9.0, 9.0, 9.0),
                 effect=((1.0, 2.0, 3.0, 4.0), (10.0, -20.0, 0.0, 5.0), 100.0))
    # issued 5 ms after that latch; on the one bus the left exchange, then the right one
    r.stage_issue_s, r.left_done_s, r.right_done_s = 100.005, 100.015, 100.035
    ref = following_reference(r)  # read in the middle of each: 10 ms and 25 ms after the latch
    assert ref == pytest.approx((1.1, 1.8, 3.0, 4.125))
    # a stage that got no latch for long: its target stopped FF_HOLD_S after the last one
    r.stage_issue_s = r.left_done_s = r.right_done_s = 105.0
    assert following_reference(r) == pytest.approx(
        (1.0 + 10.0 * FF_HOLD_S, 2.0 - 20.0 * FF_HOLD_S, 3.0, 4.0 + 5.0 * FF_HOLD_S))
    # a read before that latch (not possible; never extrapolated backwards)
    r.stage_issue_s = r.left_done_s = r.right_done_s = 99.0
    assert following_reference(r) == (1.0, 2.0, 3.0, 4.0)


class LatchRig:
    """An Update and two stages behind the broadcast latch: an exchange writes pending
    setpoints and reads the stage following the previous latch's (reached at once)."""

    def __init__(self, tmp_path: Path) -> None:
        stereo = OrientationModel.model_validate(orientation_doc()).to_solver()
        # the rig's stages reach each latched setpoint at once and take no feed-forward
        # (`effect` velocities zero): the planner's ramp of a drive without the look-ahead
        # (loop.lookahead_ff false: 400 mm/s², vmax after 0.1 s), the reference is the subject
        self.cfg = make_config(tmp_path, initial_mode="point", auto_enable=True,
                               lookahead_ff=False)
        self.u = Update(self.cfg, ("bus0", "bus0", "bus0"), stereo=stereo, orientation_id=1)
        self.t = 100.0
        self.counts = [0, 0, 0]
        xl, yl = stereo.left.project(460.0, 5.0, 100.0)
        xr, yr = stereo.right.project(460.0, 5.0, 100.0)
        self.pos = [xl, yl, xr, yr]
        self.sent: Output | None = None
        self.latched: tuple[Quad, float] | None = None  # in effect: setpoints, when latched
        self.stuck = False  # the stages stop following
        self.gaps: list[float] = []  # |written - actual| of each compared cycle

    def _stage(self, side: int) -> StageSample:
        return StageSample(self.pos[side], self.pos[side + 1], 0, 0, 0)

    def start(self) -> None:
        enc = EncoderSample(*self.counts)
        self.u.start(enc, self._stage(0), self._stage(2), self.t, WALL0)

    def cycle(self) -> Output:
        self.t += PERIOD_S
        r = Readings(t_s=self.t, period_s=PERIOD_S, period_trip_armed=True,
                     fault_saved_token=self.u.fault.token)
        r.enc = EncoderSample(*self.counts)
        r.enc_issue_s = r.enc_done_s = self.t
        if self.sent is not None:
            issued = self.t - PERIOD_S
            r.stages_in = True
            r.sent_control, r.sent_setpoints = self.sent.control, self.sent.setpoints
            r.stage_issue_s = r.left_done_s = r.right_done_s = issued
            if self.latched is not None and self.sent.control & CONTROL_ENABLE and not self.stuck:
                self.pos = list(self.latched[0])  # read while the written ones are pending
            r.left, r.right = self._stage(0), self._stage(2)
            r.effect = (None if self.latched is None
                        else (self.latched[0], (0.0, 0.0, 0.0, 0.0), self.latched[1]))
            self.gaps.append(max(abs(a - b) for a, b in zip(self.sent.setpoints, self.pos,
                                                            strict=True)))
            self.latched = (self.sent.setpoints, issued)  # the latch after the exchange
        out = self.u.step(r, self.t, WALL0 + self.t, PERIOD_S)
        self.sent = out
        return out


def test_a_long_move_at_vmax_under_the_latch_is_no_following_error(tmp_path: Path) -> None:
    rig = LatchRig(tmp_path)
    rig.start()
    for _ in range(3):
        rig.cycle()
    assert rig.u.st.state == "running"
    rig.counts[0] += 60_000  # 600 m of model: the limiter runs at vmax for ~1.5 s
    cycles = round(3 * rig.cfg.limits.following_error_ms / 1000.0 / PERIOD_S)
    for _ in range(cycles):
        rig.cycle()
    bound = rig.cfg.limits.following_error_mm
    # what the exchange wrote is one vmax step (1.6 mm) ahead of the stage that read it,
    # beyond the bound for longer than the bound's time (the comparison with the written
    # setpoints tripped on this) ...
    run = longest = 0
    for g in rig.gaps:
        run = run + 1 if g > bound else 0
        longest = max(longest, run)
    assert (longest - 1) * PERIOD_S * 1000.0 > rig.cfg.limits.following_error_ms
    # ... but the stage follows the setpoints in effect exactly: no following error
    assert rig.u.st.state == "running", rig.u.fault.reason
    assert rig.u.following.samples == 0


def test_a_stage_that_stops_following_under_the_latch_still_trips(tmp_path: Path) -> None:
    rig = LatchRig(tmp_path)
    rig.start()
    for _ in range(3):
        rig.cycle()
    rig.counts[0] += 60_000
    rig.stuck = True  # the stages stand still while the setpoints travel
    cycles = round(rig.cfg.limits.following_error_ms / 1000.0 / PERIOD_S)  # 5 at 25 Hz
    n = 0
    while rig.u.st.state != "fault" and n < cycles + 10:
        rig.cycle()
        n += 1
    assert rig.u.st.state == "fault"
    assert "following error" in rig.u.fault.reason
    assert "ms (limits.following_error_ms 200)" in rig.u.fault.reason
    # the bound is passed once the latched setpoints are 1 mm plus their own last step away
    # (accelerating at 400 mm/s² from rest at 25 Hz: the 4th cycle of the move), then 200 ms on
    assert cycles <= n <= cycles + 6, n
