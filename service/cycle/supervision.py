"""Supervision: the latched fault, comm health, stage alarms, following error and periods.

Each is a small object the update consults once per cycle; none does I/O. A check returns the
reason to latch a fault, or "".
"""

from __future__ import annotations

import math

from service.config import DaemonConfig
from service.cycle.events import SaveFault
from service.cycle.state import DEVICE_NAMES, Quad, Readings
from service.devices import CONTROL_STOP, StageSample
from service.motion import FF_HOLD_S
from service.store import LatchedFault

#: after an alarm-reset pulse, alarms are not acted on until both: this long (s; the 25 cycles
#: it was at the TCP default 250 Hz, in time so a fast loop does not cut the drive's own clearing
#: time short and a slow one does not ignore an alarm for 0.7 s) ...
_ALARM_GRACE_S = 0.1
#: ... and this many checks (stage readings): the reset sequence is written one step per
#: exchange (a CiA 402 fault reset: 0x00, then 0x80) and its effect read by the next one
_ALARM_GRACE_CHECKS = 4
#: float rounding of the cycles' timestamps (s)
_GRACE_EPS_S = 1e-9


class FaultLatch:
    """The latched fault: its reason, when it latched, whether it is recorded and safe.

    `safe`: recorded durably (the store committed it: `saved_token == token`) and STOP reached
    every stage, or a silent stage's own comm watchdog has run out."""

    def __init__(self, config: DaemonConfig, restored: LatchedFault | None) -> None:
        devs = config.devices
        self._watchdog_s = {g: devs.group_watchdog_ms(g) / 1000.0
                            for g in ("left_stage", "right_stage")}
        self.restored_fault = restored  # recorded by an earlier process, restored at start
        self.reason = ""
        self.t_wall_s: float | None = None
        self.seq = 0
        self.restored = False
        self.token = 0
        self.saved_token = -1
        self.safe = False
        self.stop_delivered = {"left_stage": False, "right_stage": False}

    def latch(self, reason: str, wall_s: float, seq: int) -> SaveFault:
        """Latch `reason` now; the event records it."""
        self.reason = reason
        self.t_wall_s = wall_s
        self.seq = seq
        self.restored = False
        self.safe = False
        self.stop_delivered = {k: False for k in self.stop_delivered}
        self.token += 1
        return SaveFault(LatchedFault(reason, wall_s, seq), self.token)

    def restore(self, f: LatchedFault) -> None:
        """Come up in a fault recorded before this start (already durable)."""
        self.reason = f.reason
        self.t_wall_s = f.t_s
        self.seq = f.seq
        self.restored = True
        self.token += 1
        self.saved_token = self.token
        self.safe = False
        self.stop_delivered = {k: False for k in self.stop_delivered}

    def clear(self) -> None:
        """The operator's reset."""
        self.reason = ""
        self.t_wall_s, self.seq = None, 0
        self.restored = self.safe = False
        self.token += 1  # a late commit of the old record cannot mark a new one saved
        self.restored_fault = None

    def update_safety(self, now: float, control: int, left: StageSample | None,
                      right: StageSample | None, last_ok_s: dict[str, float],
                      saved_token: int) -> None:
        """After a faulted cycle's stage exchanges: STOP counts as delivered to a stage whose
        exchange carrying it succeeded; a stage silent for longer than its comm watchdog
        (`watchdog_ms` > 0) has stopped by itself."""
        if saved_token > self.saved_token:
            self.saved_token = saved_token
        for name, sample in (("left_stage", left), ("right_stage", right)):
            if self.stop_delivered[name]:
                continue
            wd_s = self._watchdog_s[name]
            stopped_by_us = sample is not None and bool(control & CONTROL_STOP)
            stopped_itself = (sample is None and wd_s > 0
                              and now - last_ok_s[name] > wd_s)
            self.stop_delivered[name] = stopped_by_us or stopped_itself
        self.safe = (self.saved_token == self.token and all(self.stop_delivered.values()))


class DeviceComm:
    """One device's comm record: when it last answered, whether it is silent now, and what
    was ridden through (misses by kind, the longest silence)."""

    __slots__ = ("bus", "kind_counts", "last_error", "last_ok_s", "longest_silence_s",
                 "missed", "missed_at_s", "not_asked", "ok", "silent", "silent_since_s",
                 "silent_until_s")

    def __init__(self, bus: str) -> None:
        self.bus = bus
        self.ok = False  # the last exchange it was asked for succeeded
        self.silent = False  # missed an exchange since it last answered
        self.silent_since_s = -math.inf  # when the first exchange it missed was issued
        self.silent_until_s = -math.inf  # when the last exchange it missed ended
        self.last_ok_s = -math.inf
        self.last_error = ""
        self.missed_at_s = -math.inf  # when it last missed
        self.missed = 0  # exchanges it was asked for and did not answer
        self.not_asked = 0  # exchanges skipped: the bus's time went to another device
        self.kind_counts: dict[str, int] = {}  # `missed` by DriverError.kind
        self.longest_silence_s = 0.0


class CommSupervisor:
    """Comm health per device, on time: a device silent for `config.comm_loss_trip_s` has lost
    contact (a latched fault); shorter silences are ridden through (the update holds the
    setpoints meanwhile) and counted. A silence runs from the issue of the first exchange it did
    not answer to the end of the last one; time in which the loop did not ask (a stalled or
    starting loop) is the period trip's business, not the device's: a gap longer than
    `max_period_s` between two missed exchanges restarts the silence.

    Blame the silent device: an exchange that was not made because the cycle budget was spent
    by another device on the same bus (kind "budget"), or an encoder miss on a bus shared with a
    stage that missed in the same cycle (the stage exchange ran first and used the encoders'
    time, or its late reply garbled the encoders'), is not a miss of that device."""

    def __init__(self, config: DaemonConfig, buses: tuple[str, str, str]) -> None:
        self.trip_s = config.comm_loss_trip_s
        self.stall_s = config.max_period_s
        self.devs = {n: DeviceComm(b) for n, b in zip(DEVICE_NAMES, buses, strict=True)}
        self.enc_bus_stages = tuple(n for n, b in zip(DEVICE_NAMES[1:], buses[1:], strict=True)
                                    if b == buses[0])
        self.last_ok_s = {n: -math.inf for n in DEVICE_NAMES}  # (the fault latch reads it)
        self.n_silent = 0
        self.t_s = -math.inf  # the latest reading's time (`note`'s `now`)

    def note(self, name: str, ok: bool, error: str, kind: str, now: float,
             issued_s: float, done_s: float) -> None:
        """Book one finished exchange of device `name`, issued at `issued_s`, ended at `done_s`
        (`kind`: the DriverError kind; `now`: when the readings were complete)."""
        d = self.devs[name]
        self.t_s = now
        if ok:
            if d.silent:
                d.silent = False
                self.n_silent -= 1
                d.longest_silence_s = max(d.longest_silence_s,
                                          d.silent_until_s - d.silent_since_s)
            d.ok = True
            d.last_ok_s = self.last_ok_s[name] = now
            return
        if kind == "budget" or (name == "encoders" and any(
                self.devs[s].missed_at_s == now for s in self.enc_bus_stages)):
            d.not_asked += 1
            return
        d.ok = False
        d.missed += 1
        d.kind_counts[kind] = d.kind_counts.get(kind, 0) + 1
        d.last_error = error
        d.missed_at_s = now
        if not d.silent:
            d.silent = True
            d.silent_since_s = max(issued_s, d.last_ok_s)
            self.n_silent += 1
        elif issued_s - d.silent_until_s > self.stall_s:  # the loop stalled, not the device
            d.silent_since_s = issued_s
        d.silent_until_s = max(done_s, d.silent_since_s)

    def check(self, now: float) -> str:
        """The reason to latch (lost contact: the device silent longest, past the trip time),
        or ""; keeps the longest silence up to date."""
        if not self.n_silent:
            return ""
        worst: tuple[float, str] | None = None
        for name, d in self.devs.items():
            if not d.silent:
                continue
            silence = d.silent_until_s - d.silent_since_s
            if silence > d.longest_silence_s:
                d.longest_silence_s = silence
            if silence >= self.trip_s and (worst is None or silence > worst[0]):
                worst = (silence, name)
        if worst is None:
            return ""
        silence, name = worst
        d = self.devs[name]
        return (f"lost contact with {name} on bus {d.bus!r}: no answer for "
                f"{silence * 1000:.0f} ms (comm_loss_trip_ms {self.trip_s * 1000:.0f}, "
                f"{d.missed} exchanges missed): {d.last_error}")

    def down(self) -> list[str]:
        """The devices out of contact (a reset is refused while there are any): the last
        exchange failed and no answer came for `comm_loss_trip_s` up to the latest reading. A
        shorter silence is being ridden through, not "not answering": counted on the last
        exchange alone, one miss of a busy machine right after the link came back refused the
        operator's reset."""
        now = self.t_s
        return [n for n, d in self.devs.items()
                if not d.ok and now - d.last_ok_s >= self.trip_s]


class AlarmSupervisor:
    """Stage alarms, and the alarm-reset pulse: after a pulse alarms get a grace to clear, on
    time (`_ALARM_GRACE_S` from the first check after the pulse, on the cycles' timestamps,
    passed in) and at least `_ALARM_GRACE_CHECKS` checks, not a count of cycles alone."""

    def __init__(self) -> None:
        self.reset_cycles = 0  # cycles the control word still carries ALARM_RESET
        self.in_grace = False
        self.grace_checks = 0  # checks since the pulse
        self.grace_since_s: float | None = None  # the first of them

    def pulse(self) -> None:
        """Give one alarm-reset pulse."""
        self.reset_cycles = 1
        self.in_grace = True
        self.grace_checks = 0
        self.grace_since_s = None

    def control_bits(self, word: int, reset_bit: int) -> int:
        """`word` with the reset bit while a pulse is due (consumes one cycle of it)."""
        if self.reset_cycles > 0:
            self.reset_cycles -= 1
            return word | reset_bit
        return word

    def check(self, left: StageSample | None, right: StageSample | None, t_s: float) -> str:
        """The reason to latch (a stage alarm), or ""; `t_s`: the cycle's time (monotonic s),
        which the grace after a pulse runs on."""
        if self.in_grace:
            if self.grace_since_s is None:
                self.grace_since_s = t_s
            self.grace_checks += 1
            if (self.grace_checks <= _ALARM_GRACE_CHECKS
                    or t_s - self.grace_since_s + _GRACE_EPS_S < _ALARM_GRACE_S):
                return ""
            self.in_grace = False
        for name, s in (("left_stage", left), ("right_stage", right)):
            if s is not None and (alarms := s.alarm_views()):
                # the behaviours' common view (AxisView), not the raw status bits
                code = next((v.alarm_code for _, v in alarms if v.alarm_code), s.alarm_code)
                text = next((v.alarm_text for _, v in alarms if v.alarm_text), "")
                return (f"{name} alarm (code {code}{': ' + text if text else ''}, axis "
                        f"{' and '.join(a for a, _ in alarms)}, status "
                        f"x=0x{s.status_x:04x} y=0x{s.status_y:04x})")
        return ""




def following_reference(r: Readings) -> Quad | None:
    """The setpoints the stages were following when the collected exchanges read the actual
    positions (mm), None without collected setpoints.

    Without the broadcast latch a setpoint takes effect when written, and the exchange (FC23,
    or FC16 then FC03) writes before it reads: the written setpoints. Under the latch what the
    exchange wrote was pending (it takes effect at the latch after the exchange): the
    setpoints of the last latch before it (`r.effect`), moved on by their feed-forward from
    that latch to the read (at most FF_HOLD_S). The read's instant is estimated as the middle
    of each stage's exchange: the latch needs both stages on one bus, where the right
    exchange follows the left one (its end includes the latch frame). Before the first latch
    (`r.effect` None) the written setpoints."""
    sent = r.sent_setpoints
    if sent is None or r.effect is None:
        return sent
    sp, v, since = r.effect
    read_l = 0.5 * (r.stage_issue_s + r.left_done_s)
    read_r = 0.5 * (max(r.left_done_s, r.stage_issue_s) + r.right_done_s)
    age_l = min(max(read_l - since, 0.0), FF_HOLD_S)
    age_r = min(max(read_r - since, 0.0), FF_HOLD_S)
    return (sp[0] + v[0] * age_l, sp[1] + v[1] * age_l,
            sp[2] + v[2] * age_r, sp[3] + v[3] * age_r)


#: float rounding of the cycles' timestamps (s): an excess this close to the bound has reached it
_FOLLOWING_EPS_S = 1e-9


class FollowingErrorSupervisor:
    """|actual - setpoint in effect| beyond `limits.following_error_mm` on any axis,
    continuously for `limits.following_error_ms` (the reference: `following_reference`), on
    time, not on cycles: the same bound at 250 Hz as on a shared RTU bus at 36 Hz.

    The exchange reads the actual positions right after it wrote the setpoints: a stage that
    follows perfectly is still where the previous setpoint sent it. So each axis is allowed the
    distance its own reference moved since the previous compared sample on top of the bound
    (0 at rest: the bound alone; on a 10 Hz CiA 402 bus at 40 mm/s, 4 mm). A stage that does
    not follow falls further behind every cycle and still trips.

    Time is passed in (the cycle's `Readings.t_s`), never read here. An excess runs from its
    first sample beyond the bound; each later sample beyond it adds the time since the previous
    one, but no single gap counts for more than half the bound: one stalled period (the period
    trip's business) never turns one or two bad samples into a trip; a trip needs at least
    three samples beyond the bound and the bound's time. A sample within the bound, or a cycle
    that does not compare (`reset`: not running, braking, no exchange collected), ends it."""

    __slots__ = ("beyond_s", "bound_mm", "bound_ms", "bound_s", "last_s", "max_gap_s", "prev",
                 "samples")

    def __init__(self, config: DaemonConfig) -> None:
        self.bound_mm = config.limits.following_error_mm
        self.bound_ms = config.limits.following_error_ms
        self.bound_s = self.bound_ms / 1000.0
        self.max_gap_s = 0.5 * self.bound_s  # the most one gap between two samples counts
        self.samples = 0  # in a row beyond the bound
        self.beyond_s = 0.0  # the time they count
        self.last_s = 0.0  # the timestamp of the last of them
        self.prev: Quad | None = None  # the reference of the previous compared sample

    def reset(self) -> None:
        """No excess running and no previous reference (a cycle that did not compare, an
        enable, a reset)."""
        self.samples = 0
        self.beyond_s = 0.0
        self.prev = None

    def check(self, sent: Quad, actual: Quad, t_s: float) -> str:
        """Compare the actual positions with the setpoints in effect when the exchange read
        them (`following_reference`), at the cycle's time `t_s` (monotonic s); the reason to
        latch, or ""."""
        prev = self.prev if self.prev is not None else sent
        self.prev = sent
        worst = err = step = 0.0
        for i in range(4):
            e = abs(sent[i] - actual[i])
            d = abs(sent[i] - prev[i])
            if e - d > worst:
                worst, err, step = e - d, e, d
        if worst <= self.bound_mm:
            self.samples = 0
            self.beyond_s = 0.0
            return ""
        if self.samples:
            self.beyond_s += min(max(t_s - self.last_s, 0.0), self.max_gap_s)
        self.samples += 1
        self.last_s = t_s
        if self.beyond_s + _FOLLOWING_EPS_S >= self.bound_s:
            own = (f" (of {err:.3f} mm, less its setpoint's own step {step:.3f} mm)"
                   if step > 0.0 else "")
            return (f"following error {worst:.3f} mm{own} exceeds {self.bound_mm} mm for "
                    f"{self.beyond_s * 1000:.0f} ms (limits.following_error_ms "
                    f"{self.bound_ms:g})")
        return ""


class PeriodSupervisor:
    """Cycle periods, on time: a period (start to start) longer than `config.max_period_s`
    latches a fault once armed (`armed`: after start-up, see Controller.arm_period_trip);
    overruns (a cycle past its deadline) are counted, never a fault by themselves: a loop that
    runs at 180 Hz instead of 250 is not unsafe, the limiter uses the measured dt."""

    def __init__(self, config: DaemonConfig) -> None:
        self.max_s = config.max_period_s
        self.overruns = 0
        self.consecutive = 0
        self.longest_s = 0.0

    def check(self, period_s: float, overran: bool, armed: bool) -> str:
        """Book the previous cycle (`overran`) and this period; the reason to latch, or ""."""
        if overran:
            self.overruns += 1
            self.consecutive += 1
        else:
            self.consecutive = 0
        if period_s > self.longest_s:
            self.longest_s = period_s
        if armed and period_s > self.max_s:
            return (f"cycle period {period_s * 1000:.0f} ms exceeds loop.max_period_ms "
                    f"{self.max_s * 1000:.0f}: the loop was stalled")
        return ""
