"""The immutable snapshot the control loop publishes every cycle (read by the API, never blocks).

Every field is a plain immutable value (floats, strings, tuples, frozen dataclasses), so a
snapshot can be handed to any thread. Stage coordinates are in mm of each stage's own frame, model
coordinates in metres, times in seconds (`t_mono_s` monotonic, `t_wall_s` Unix time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

#: Loop states: starting (connecting, reading the stages), disabled (stages held, not enabled),
#: running (enabled, following the active mode), fault (latched, stages stopped; needs reset),
#: stopped (daemon shutting down).
STATES: tuple[str, ...] = ("starting", "disabled", "running", "fault", "stopped")


@dataclass(frozen=True, slots=True)
class StageCoords:
    """The four instrument coordinates (mm): left x', y' and right x'', y''."""

    xl_mm: float = 0.0
    yl_mm: float = 0.0
    xr_mm: float = 0.0
    yr_mm: float = 0.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(xl_mm, yl_mm, xr_mm, yr_mm)."""
        return (self.xl_mm, self.yl_mm, self.xr_mm, self.yr_mm)


@dataclass(frozen=True, slots=True)
class ModelPoint:
    """Model (ground) point in metres; `valid` is False where no model point is defined
    (comparator mode, or no orientation loaded)."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    valid: bool = False


@dataclass(frozen=True, slots=True)
class DeviceHealth:
    """One device as the loop sees it."""

    name: str  # "encoders", "left_stage", "right_stage"
    bus: str
    ok: bool  # the last transaction succeeded
    consecutive_errors: int
    transactions: int
    errors: int
    last_error: str = ""
    latency_ms: float = 0.0  # last transaction round trip
    status_x: int = 0  # stages: status words (bits per drivers.profiles), encoders: switches
    status_y: int = 0
    alarm_code: int = 0
    # the driver's counters (drivers.bus.DeviceStats), refreshed every 150 cycles (one device
    # per 50-cycle statistics update)
    bus_transactions: int = 0  # Modbus calls (setpoint cycles, control words, reads)
    errors_by_kind: tuple[tuple[str, int], ...] = ()  # failed attempts by DriverError.kind
    retries: int = 0  # extra attempts
    reconnects: int = 0  # successful (re)connections of its bus
    last_latency_ms: float | None = None  # of successful attempts; None before any
    p50_latency_ms: float | None = None  # over the last 1024 successful attempts
    p99_latency_ms: float | None = None
    wire_ms_per_cycle: float | None = None  # RTU: theoretical line time per cycle; None on TCP
    # ridden through (service.cycle.supervision.CommSupervisor): exchanges it was asked for and
    # did not answer (by DriverError.kind), exchanges skipped because another device on its
    # bus used the cycle's time, the longest time without an answer (ms, the current silence
    # included)
    missed: int = 0
    missed_by_kind: tuple[tuple[str, int], ...] = ()
    not_asked: int = 0
    longest_silence_ms: float = 0.0


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Cycle timing: measured over the last ~1000 cycles."""

    cycles: int = 0
    nominal_period_ms: float = 0.0
    rate_hz: float = 0.0  # measured mean rate
    period_p50_ms: float = 0.0
    period_p99_ms: float = 0.0
    period_max_ms: float = 0.0
    busy_p99_ms: float = 0.0  # time spent in a cycle (I/O + solve), 99th percentile
    overruns: int = 0  # cycles past their deadline since start (counted, not a fault)
    consecutive_overruns: int = 0
    solver_errors: int = 0
    limit_clips: int = 0
    longest_period_ms: float = 0.0  # since start (a period > max_period_ms is a fault)
    max_period_ms: float = 0.0  # the period trip (config.max_period_s)
    comm_loss_trip_ms: float = 0.0  # the silence trip (config.comm_loss_trip_s)
    #: issue 14: the broadcast latch in use (loop.broadcast_latch as resolved), the latches sent
    #: and those that failed (a failed latch is counted, never a fault by itself: the stages
    #: keep their last setpoints and their comm watchdog stops them if it lasts)
    broadcast_latch: bool = False
    latches: int = 0
    latch_errors: int = 0
    #: latches held back because they came too late for a limited move's setpoints
    #: (`Output.latch_by_s`; the stages kept following the last latched ones)
    latches_held: int = 0
    #: any stage gets the velocity feed-forward (devices.*.feed_forward as resolved)
    feed_forward: bool = False


@dataclass(frozen=True, slots=True)
class RecordingState:
    """Point recording: mode single/time/distance; `active` = a time/distance run is going."""

    mode: str = "single"
    active: bool = False
    interval_s: float = 1.0
    distance_m: float = 1.0
    label: str = ""
    code: str = ""
    points_committed: int = 0
    last_point_id: int | None = None


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Everything the API shows about one cycle. Immutable; published atomically."""

    seq: int
    t_mono_s: float
    t_wall_s: float
    state: str  # one of STATES
    mode: str  # "disabled" or a solver mode name
    mode_params: tuple[tuple[str, Any], ...] = ()
    known: tuple[tuple[str, float], ...] = ()  # the active mode's known coordinates by name
    model: ModelPoint = field(default_factory=ModelPoint)
    target: StageCoords = field(default_factory=StageCoords)  # the solved stage coordinates
    commanded: StageCoords = field(default_factory=StageCoords)  # after safety, as written
    actual: StageCoords = field(default_factory=StageCoords)  # read back from the stages
    yparallax_um: float = 0.0
    known_set: str = ""  # profile mode: "left" or "handover"
    fault: str = ""  # latched fault reason ("" when none)
    fault_t_wall_s: float | None = None  # Unix time the fault latched (None when none)
    fault_seq: int = 0  # seq of the snapshot that first showed it (of the process that latched)
    fault_restored: bool = False  # latched before this process started (restored from the store)
    fault_safe: bool = False  # faulted and safe: recorded durably, STOP reached every stage or a
    #                          silent stage's own comm watchdog has run out (systemd pings go on)
    solver_error: str = ""  # why the last rejected step was rejected ("" when none)
    # precision of the current solution (service/precision.py): per known stage coordinate
    # (name, dX, dY, dZ) in model m per 1 um of stage error, and the largest norm (None: no
    # solution, or singular)
    sensitivity: tuple[tuple[str, float, float, float], ...] = ()
    ground_m_per_um: float | None = None
    foot_switch: bool = False
    orientation_id: int | None = None
    devices: tuple[DeviceHealth, ...] = ()
    loop: LoopStats = field(default_factory=LoopStats)
    recording: RecordingState = field(default_factory=RecordingState)
    enabled: bool = False  # the stages' enable bit is commanded

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (nested dataclasses as dicts, pairs as dicts)."""
        d = asdict(self)
        d["mode_params"] = dict(self.mode_params)
        d["known"] = dict(self.known)
        d["sensitivity"] = {n: [dx, dy, dz] for n, dx, dy, dz in self.sensitivity}
        for dev, health in zip(d["devices"], self.devices, strict=True):
            dev["errors_by_kind"] = dict(health.errors_by_kind)
            dev["missed_by_kind"] = dict(health.missed_by_kind)
        return d
