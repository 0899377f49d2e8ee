"""The daemon's TOML config: one pydantic model, read once at start (`load_config`).

Nothing here runs at import time. Every model rejects unknown keys; validation errors are turned
into `ConfigFileError` whose message names each bad key by its dotted path and the value found.

Layout (see service/data/default.toml for a complete example)::

    state_dir = "/var/lib/dsplotter"        # SQLite point store + orientation history
    [buses.NAME]            kind = "tcp" | "rtu" + drivers.config.TcpBusConfig / RtuBusConfig
    [devices.encoders]      drivers.config.EncoderModuleConfig (bus = a key of [buses])
    [devices.left_stage]    drivers.config.StageControllerConfig
    [devices.right_stage]   drivers.config.StageControllerConfig
    [gear]                  counts -> known coordinates, per mode
    [limits]                soft limits per axis (mm), vmax (mm/s), amax (mm/s²), following error
    [loop]                  rate (Hz), RTU ceiling, comm-loss and period trip times, initial mode
    [recording]             default recording mode for the foot switch
    [orientation]           initial orientation file when the store holds none
    [api]                   bind address, bearer tokens, read protection, CORS, body limit
    [features]              feature codes for digitising (service/features.py)
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.config import BusConfig, EncoderModuleConfig, StageControllerConfig
from drivers.errors import ConfigError, ConfigErrors
from drivers.profiles import stage_axes
from service.columns import RecordingMode
from service.features import FeaturesConfig

#: strict types: `timeout_s = true` or `fc23 = "yes"` are errors, not 1.0 / True
_STRICT = ConfigDict(frozen=True, extra="forbid", strict=True)
#: a path field: a TOML string becomes a Path (strict mode would want a Path object)
LaxPath = Annotated[Path, Field(strict=False)]

#: The modes the loop knows: the solver's six plus the two states without a solver.
MODE_NAMES: tuple[str, ...] = (
    "disabled", "ap", "point", "contour", "profile", "parallax", "comparator")
#: Modes without parameters, usable as `loop.initial_mode`.
PLAIN_MODES = Literal["disabled", "ap", "point", "parallax"]
#: The four stage axes, in the order setpoints are handled everywhere in service/.
AXIS_NAMES: tuple[str, str, str, str] = ("xl_mm", "yl_mm", "xr_mm", "yr_mm")


class ConfigFileError(Exception):
    """The config cannot be used; `str(e)` lists each problem as `key.path: message (value)`."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        super().__init__(f"{path}: invalid config:\n  " + "\n  ".join(problems))


def _finite_nonzero(v: float, what: str) -> float:
    if not math.isfinite(v) or v == 0.0:
        raise ValueError(f"{what} must be finite and non-zero, got {v!r}")
    return v


class WheelGear(BaseModel):
    """Gear of the two hand-wheels: coordinate units per encoder count (sign = direction)."""

    model_config = _STRICT

    wheel_x: float
    wheel_y: float

    @field_validator("wheel_x", "wheel_y")
    @classmethod
    def _ok(cls, v: float) -> float:
        return _finite_nonzero(v, "a gear ratio")


class ModeGear(BaseModel):
    """Per-mode override of the gear ratios; unset fields fall back to the [gear] defaults."""

    model_config = _STRICT

    image_mm_per_count: WheelGear | None = None
    model_m_per_count: WheelGear | None = None
    foot_z_m_per_count: float | None = None
    foot_image_mm_per_count: float | None = None

    @field_validator("foot_z_m_per_count", "foot_image_mm_per_count")
    @classmethod
    def _ok(cls, v: float | None) -> float | None:
        return None if v is None else _finite_nonzero(v, "a gear ratio")


class GearConfig(BaseModel):
    """Encoder counts -> increments of the active mode's known coordinates.

    - wheels in the DS modes (known image coordinates, `*_mm`): `image_mm_per_count`
      (mm of image per count);
    - wheels in `ap` (known model coordinates X, Y): `model_m_per_count` (model metres per count);
    - foot disk where the mode knows Z (`ap`, `point`): `foot_z_m_per_count` (metres per count);
    - foot disk in `parallax` (drives x of the right photo): `foot_image_mm_per_count`.
    """

    model_config = _STRICT

    image_mm_per_count: WheelGear = WheelGear(wheel_x=0.001, wheel_y=0.001)
    model_m_per_count: WheelGear = WheelGear(wheel_x=0.01, wheel_y=0.01)
    foot_z_m_per_count: float = 0.01
    foot_image_mm_per_count: float = 0.001
    modes: dict[Literal["ap", "point", "contour", "profile", "parallax", "comparator"],
                ModeGear] = Field(default_factory=dict)

    @field_validator("foot_z_m_per_count", "foot_image_mm_per_count")
    @classmethod
    def _ok(cls, v: float) -> float:
        return _finite_nonzero(v, "a gear ratio")

    def for_mode(self, mode: str) -> GearConfig:
        """The effective ratios of `mode` (overrides applied, `modes` emptied)."""
        o = self.modes.get(mode)  # type: ignore[call-overload]
        upd: dict[str, Any] = {"modes": {}}
        if o is not None:
            upd.update({k: v for k, v in o.model_dump(exclude_none=True).items()})
            for k in ("image_mm_per_count", "model_m_per_count"):
                if k in upd:
                    upd[k] = WheelGear(**upd[k])
        return self.model_copy(update=upd)


class AxisLimitConfig(BaseModel):
    """Soft range of one stage axis (mm, the stage's own frame) and optional speed overrides."""

    model_config = _STRICT

    min_mm: float
    max_mm: float
    vmax_mm_s: float | None = Field(default=None, gt=0)
    amax_mm_s2: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _order(self) -> AxisLimitConfig:
        if not (math.isfinite(self.min_mm) and math.isfinite(self.max_mm)):
            raise ValueError(f"soft limits must be finite, got [{self.min_mm}, {self.max_mm}]")
        if self.min_mm >= self.max_mm:
            raise ValueError(f"min_mm {self.min_mm} must be below max_mm {self.max_mm}")
        return self


def _default_axis() -> AxisLimitConfig:
    return AxisLimitConfig(min_mm=-120.0, max_mm=120.0)


class AxesLimits(BaseModel):
    """The four stage axes: left x, left y, right x, right y."""

    model_config = _STRICT

    xl_mm: AxisLimitConfig = Field(default_factory=_default_axis)
    yl_mm: AxisLimitConfig = Field(default_factory=_default_axis)
    xr_mm: AxisLimitConfig = Field(default_factory=_default_axis)
    yr_mm: AxisLimitConfig = Field(default_factory=_default_axis)


#: Config keys that were retired, with what replaces them (refused with this message).
RETIRED_LOOP_KEYS: dict[str, str] = {
    "comm_fault_cycles": "a device now trips on time, not on failed cycles: set "
                         "loop.comm_loss_trip_ms (docs/service.md, 'Supervision')",
    "overrun_limit": "overruns now trip on time, not on a count in a row: set "
                     "loop.max_period_ms (docs/service.md, 'Supervision')",
}
RETIRED_LIMITS_KEYS: dict[str, str] = {
    "following_error_cycles": "the following error now trips on time, not on cycles in a row: "
                              "set limits.following_error_ms (docs/service.md, 'Supervision')",
}


def _refuse_retired(section: str, retired: dict[str, str], data: Any) -> Any:
    """A section's raw data unchanged, or the first retired key it still has refused, naming
    what replaces it (never silently ignored)."""
    if isinstance(data, dict):
        for key, why in retired.items():
            if key in data:
                raise _KeyedError(f"{section}.{key}", f"retired: {why}", data[key])
    return data


class LimitsConfig(BaseModel):
    """Safety limits applied to every setpoint, and the following-error bound."""

    model_config = _STRICT

    vmax_mm_s: float = Field(default=40.0, gt=0, le=10_000)  # per axis, stage frame
    amax_mm_s2: float = Field(default=400.0, gt=0, le=1_000_000)
    following_error_mm: float = Field(default=1.0, gt=0)  # |actual - commanded| bound, per axis
    #: how long (ms, on the cycles' timestamps) |actual - setpoint in effect| must stay beyond
    #: `following_error_mm` on some axis before it latches a fault; no single gap between two
    #: samples counts for more than half of it (a stall alone never trips). 200: twice what the
    #: retired 25 cycles were at the TCP default 250 Hz, below the default comm-loss trip
    #: (docs/service.md, "Supervision")
    following_error_ms: float = Field(default=200.0, gt=0, le=60_000)
    #: a limited move with `loop.lookahead_ff`: the change of a stage's feed-forward velocity from
    #: one write to the next it is planned for (mm/s): it speeds up by at most this per write and
    #: brakes on a schedule of the same rate (at most amax either way; the discrete braking steps
    #: and the last write's drop to zero come out up to a few mm/s above it). A drive follows a
    #: step of its velocity reference linearly, without reaching its torque limit, up to about its
    #: torque-limited acceleration / (2π · speed-loop bandwidth): 500 mm/s² / (2π · 40 Hz) = 2 mm/s
    #: for the simulated ds-stage. Beyond it the axes that move most saturate first and the stages
    #: leave the model point (docs/PERFORMANCE.md, issue 14). At 250 Hz amax bounds alone; on a 35
    #: Hz RTU bus a move accelerates at ~70 mm/s²
    ff_step_mm_s: float = Field(default=2.0, gt=0, le=10_000)
    axes: AxesLimits = Field(default_factory=AxesLimits)
    # precision bound: the largest ground displacement (m) per 1 um of error in one known stage
    # coordinate a step may have (service/precision.py); None switches the check off. 1 m per um
    # is far beyond any usable geometry (a 1:50 000 photo gives ~0.1 m per um) and refuses the
    # degenerate sets near S1 (hundreds of m per um).
    max_ground_m_per_um: float | None = Field(default=1.0, gt=0, le=1e9)

    @model_validator(mode="before")
    @classmethod
    def _retired(cls, data: Any) -> Any:
        return _refuse_retired("limits", RETIRED_LIMITS_KEYS, data)

    def axis(self, name: str) -> tuple[float, float, float, float]:
        """(min_mm, max_mm, vmax_mm_s, amax_mm_s2) of axis `name` ("xl_mm", ...)."""
        a: AxisLimitConfig = getattr(self.axes, name)
        return (a.min_mm, a.max_mm, a.vmax_mm_s or self.vmax_mm_s,
                a.amax_mm_s2 or self.amax_mm_s2)


class LoopConfig(BaseModel):
    """Cycle timing and fault thresholds.

    All buses TCP: a fixed period of 1/`rate_hz`, deadline-scheduled; a cycle finishing after its
    deadline is an overrun. Any RTU bus: the loop runs as fast as the buses allow, at most
    `rtu_ceiling_hz`; a cycle longer than `rtu_max_period_s` is an overrun. Overruns are counted,
    not a fault: only a period longer than `max_period_ms` latches one.
    `cycle_budget_s`: the time all of one cycle's transactions (retries included) may take; unset
    = the longest bus timeout, at least one period (see `DaemonConfig.deadline_offsets_s`).
    `comm_loss_trip_ms`: a device silent this long (no answer to any exchange) latches a fault;
    shorter silences are ridden through. `max_period_ms`: a cycle period (start to start) longer
    than this latches a fault. Both unset = derived from the stage watchdog
    (`DaemonConfig.comm_loss_trip_s`, `DaemonConfig.max_period_s`).
    """

    model_config = _STRICT

    rate_hz: float = Field(default=250.0, gt=0, le=10000)
    rtu_ceiling_hz: float = Field(default=100.0, gt=0, le=10000)
    rtu_max_period_s: float = Field(default=0.1, gt=0, le=10)
    comm_loss_trip_ms: float | None = Field(default=None, gt=0, le=60_000)
    max_period_ms: float | None = Field(default=None, gt=0, le=60_000)
    cycle_budget_s: float | None = Field(default=None, gt=0, le=10)
    initial_mode: PLAIN_MODES = "disabled"
    auto_enable: bool = False  # enable the stages at start (else wait for POST /enable)
    #: the devices must all answer within this at start, else the daemon exits 69 (keep it below
    #: the unit's TimeoutStartSec=)
    start_timeout_s: float = Field(default=60.0, gt=0, le=600)
    #: time-aligned setpoints (service.motion): each stage's setpoints solved for the instant
    #: its write takes effect; false = every stage gets the point of the encoder reading
    time_align: bool = True
    #: the broadcast latch (issue 14): every stage receives its setpoints into pending
    #: registers, then one RTU broadcast (unit 0, no reply) of the profile's `latch` register
    #: makes all of them take their setpoints at the same instant. Needs every stage device on
    #: one RTU bus and a profile with the fields `latch_mode` and `latch` (ds-stage). "auto"
    #: (the default): on exactly where that holds (`DaemonConfig.latch_on`); true: on, and
    #: refused where it cannot work; false: off (the stages' `latch_mode` is written 0)
    broadcast_latch: bool | Literal["auto"] = "auto"
    #: during a limited move (the coordinated limiter travelling toward a still target: a jump
    #: of the wheels, a mode change) with a feed-forward stage: the feed-forward is the
    #: velocity onto the limiter's next setpoint, each setpoint continues the drives'
    #: references from the last write (or latch) in real time, the accelerations keep every
    #: feed-forward step within `limits.ff_step_mm_s`, and a latch too late for it is held
    #: back (service.motion, `SetpointPlanner.lookahead_ff`; docs/service.md "Setpoints in
    #: motion"); false: zero feed-forward during such a move, each drive chases standing
    #: setpoints (the 60 mm step's parallax 6-16 µm on one shared RTU bus, 0.1 µm with it)
    lookahead_ff: bool = True

    @model_validator(mode="before")
    @classmethod
    def _retired(cls, data: Any) -> Any:
        return _refuse_retired("loop", RETIRED_LOOP_KEYS, data)


class RecordingConfig(BaseModel):
    """What the foot switch records: single points, every T seconds or every D model metres."""

    model_config = _STRICT

    mode: RecordingMode = "single"
    interval_s: float = Field(default=1.0, gt=0)
    distance_m: float = Field(default=1.0, gt=0)
    foot_switch: bool = True  # the foot switch triggers recording
    label: str = ""  # default label / feature code


class OrientationConfig(BaseModel):
    """Orientation restored at start: the newest stored one, else `initial_file` if set."""

    model_config = _STRICT

    initial_file: LaxPath | None = None  # JSON per service/orientation_schema.py
    # orientation sessions (service/orientation_sessions.py): residuals above these are flagged
    # unless a session sets its own bound: fiducials, y-parallax, resection (um); absolute (m)
    max_residual_um: float = Field(default=10.0, gt=0, le=1e5)
    max_residual_m: float = Field(default=0.5, gt=0, le=1e5)
    # the model CRS of an orientation document without its own `crs` (service/crs.py):
    # "EPSG:<code>", WKT, or "local" (not georeferenced)
    crs: str = "local"

    @field_validator("crs")
    @classmethod
    def _crs_ok(cls, v: str) -> str:
        from service.crs import parse_crs

        return parse_crs(v).text


class ApiConfig(BaseModel):
    """REST API bind and auth. Tokens: `token`, else `token_file` (whole file), else the
    `token_env` variable from the process environment or `env_file` (KEY=VALUE lines)."""

    model_config = _STRICT

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)  # 0 = any free port (tests)
    token: str | None = Field(default=None, min_length=8, repr=False)
    token_file: LaxPath | None = None
    env_file: LaxPath | None = None
    token_env: str = "DSPLOTTER_API_TOKEN"
    protect_reads: bool = False  # GET routes need the token too
    cors_origins: list[str] = Field(default_factory=list)  # empty = CORS off
    #: Host names (besides the bound address, and localhost on a loopback bind) the API answers
    #: to; a request with any other `Host` gets 421 (DNS rebinding). Bound to a wildcard address
    #: (0.0.0.0, ::), any IP-literal Host is accepted too.
    allowed_hosts: list[str] = Field(default_factory=list)
    #: Behind a reverse proxy that sets its own Host: the Host check is left to the proxy
    #: (only `allowed_hosts`, when given, is still enforced).
    behind_proxy: bool = False
    max_body_bytes: int = Field(default=1_000_000, gt=0)
    #: a request body not complete this long after it is asked for (fewer bytes than its
    #: Content-Length) is answered 408 and its connection closed (api/strict.py)
    body_timeout_s: float = Field(default=3.0, gt=0, le=60)
    #: a request line and headers not complete this long after their first byte (or after the
    #: connection opened) are answered 408 and the connection closed (api/header_deadline.py)
    header_timeout_s: float = Field(default=5.0, gt=0, le=60)
    #: "separate": the API runs in a process of its own, so requests never take the control
    #: loop's interpreter lock (docs/PERFORMANCE.md, measure 5); "inline": a thread of the
    #: daemon process (one process fewer; API load then slows the loop)
    process: Literal["separate", "inline"] = "separate"
    #: niceness added to the API process (0-19): under CPU contention the loop goes first.
    #: "auto": 19 when the control process runs under the default scheduler, 0 when it runs
    #: real-time (the unit's SCHED_FIFO): the loop then preempts the API whatever its nice, and
    #: a nice only slows the API's answers against other programs (issue 16)
    nice: int | Literal["auto"] = "auto"

    @field_validator("nice", mode="wrap")
    @classmethod
    def _nice_auto_or_0_to_19(cls, v: Any, _handler: Any) -> int | str:
        """One error naming both choices (not one per member of the union)."""
        if v == "auto" or (type(v) is int and 0 <= v <= 19):
            return v
        raise ValueError('must be "auto" or an integer 0-19')

    def resolve_token(self) -> str | None:
        """The bearer token, read once at start; None = mutating routes refuse (401)."""
        if self.token:
            return self.token
        if self.token_file is not None:
            try:
                t = self.token_file.read_text().strip()
            except OSError as e:
                raise ConfigFileError(str(self.token_file), [
                    f"api.token_file: cannot read {str(self.token_file)!r}: "
                    f"{e.strerror or e}"]) from None
            if len(t) < 8:
                raise ConfigFileError(str(self.token_file),
                                      ["api.token_file: token shorter than 8 characters"])
            return t
        val = os.environ.get(self.token_env)
        if not val and self.env_file is not None:
            try:
                text = self.env_file.read_text()
            except OSError as e:
                raise ConfigFileError(str(self.env_file), [
                    f"api.env_file: cannot read {str(self.env_file)!r}: "
                    f"{e.strerror or e}"]) from None
            for line in text.splitlines():
                k, sep, v = line.strip().partition("=")
                if sep and k.strip() == self.token_env:
                    val = v.strip().strip('"').strip("'")
        return val or None


AXES: tuple[str, ...] = ("xl", "yl", "xr", "yr")
#: the logical stage each axis belongs to, and its axis there (the update side's view)
AXIS_GROUP: dict[str, tuple[str, str]] = {"xl": ("left_stage", "x"), "yl": ("left_stage", "y"),
                                          "xr": ("right_stage", "x"), "yr": ("right_stage", "y")}
CHANNELS: tuple[str, ...] = ("wheel_x", "wheel_y", "foot")
#: the three exchange groups of a cycle (the update side's devices)
GROUPS: tuple[str, ...] = ("encoders", "left_stage", "right_stage")


class TopologyConfig(BaseModel):
    """Which device serves each axis and encoder channel: ``"<device>.<axis>"`` for an axis
    (axis x or y of a stage controller, x of a single-axis drive), ``"<device>.<field>"`` for
    a channel (a counter field of an encoder/counter module), ``foot_switch = "<device>"`` (the
    module whose ``foot_switch`` is used). Devices are ``encoders``, ``left_stage``,
    ``right_stage`` and the keys of ``[devices.stages]`` / ``[devices.counters]``."""

    model_config = _STRICT

    xl: str
    yl: str
    xr: str
    yr: str
    wheel_x: str
    wheel_y: str
    foot: str
    foot_switch: str | None = None  # None: no foot switch


def _ref(v: str) -> tuple[str, str]:
    dev, _, part = v.partition(".")
    return dev, part


class DevicesConfig(BaseModel):
    """The devices; each names its bus (a key of [buses]). Today's layout (one encoder module,
    two two-axis stages) is the default topology; ``[devices.stages.*]`` (single-axis drives or
    stage controllers), ``[devices.counters.*]`` (counter modules) and ``[devices.topology]``
    wire other parts."""

    model_config = _STRICT

    encoders: EncoderModuleConfig | None = None
    left_stage: StageControllerConfig | None = None
    right_stage: StageControllerConfig | None = None
    stages: dict[str, StageControllerConfig] = Field(default_factory=dict)
    counters: dict[str, EncoderModuleConfig] = Field(default_factory=dict)
    topology: TopologyConfig | None = None

    @model_validator(mode="before")
    @classmethod
    def _names(cls, data: Any) -> Any:
        if isinstance(data, dict):
            data = dict(data)
            for key in ("encoders", "left_stage", "right_stage"):
                if isinstance(data.get(key), dict) and "name" not in data[key]:
                    data[key] = {"name": key, **data[key]}
            for table in ("stages", "counters"):
                if isinstance(data.get(table), dict):
                    data[table] = {k: ({"name": k, **v} if isinstance(v, dict) and "name" not in v
                                       else v) for k, v in data[table].items()}
        return data

    @model_validator(mode="after")
    def _wiring(self) -> DevicesConfig:
        problems: list[_KeyedError] = []
        if self.topology is None:
            for key in ("encoders", "left_stage", "right_stage"):
                if getattr(self, key) is None:
                    problems.append(_KeyedError(f"devices.{key}", "missing (needed without "
                                                "[devices.topology])", None))
        else:
            names = [*self.stages, *self.counters]
            for key in ("encoders", "left_stage", "right_stage"):
                if getattr(self, key) is not None:
                    names.append(key)
            dup = {n for n in names if names.count(n) > 1}
            for n in sorted(dup):
                problems.append(_KeyedError(f"devices.stages.{n}", "the name is used by "
                                            "another device", n))
            stages, counters = self.all_stages(), self.all_counters()
            t = self.topology
            for ax in AXES:
                dev, part = _ref(getattr(t, ax))
                if dev not in stages:
                    problems.append(_KeyedError(f"devices.topology.{ax}", f"unknown stage/drive "
                                                f"{dev!r} (known: {', '.join(stages)})",
                                                getattr(t, ax)))
                elif part not in stages[dev].axes():
                    problems.append(_KeyedError(f"devices.topology.{ax}", f"device {dev!r} has "
                                                f"no axis {part!r} (axes: "
                                                f"{', '.join(stages[dev].axes())})",
                                                getattr(t, ax)))
            refs = [getattr(t, ax) for ax in AXES]
            for r in sorted({r for r in refs if refs.count(r) > 1}):
                problems.append(_KeyedError("devices.topology", f"{r!r} serves two axes", r))
            for ch in CHANNELS:
                dev, part = _ref(getattr(t, ch))
                if dev not in counters:
                    problems.append(_KeyedError(f"devices.topology.{ch}", f"unknown encoder/"
                                                f"counter module {dev!r} (known: "
                                                f"{', '.join(counters)})", getattr(t, ch)))
                elif part not in counters[dev].channels:
                    problems.append(_KeyedError(f"devices.topology.{ch}", f"module {dev!r} has "
                                                f"no channel {part!r} (channels: "
                                                f"{', '.join(counters[dev].channels)})",
                                                getattr(t, ch)))
            if t.foot_switch is not None and t.foot_switch not in counters:
                problems.append(_KeyedError("devices.topology.foot_switch", f"unknown module "
                                            f"{t.foot_switch!r}", t.foot_switch))
        if len(problems) == 1:
            raise problems[0]
        if problems:
            raise _KeyedErrors(problems)
        return self

    def all_stages(self) -> dict[str, StageControllerConfig]:
        """Every stage controller / drive by device name."""
        out = {k: v for k in ("left_stage", "right_stage")
               if (v := getattr(self, k)) is not None}
        return out | dict(self.stages)

    def all_counters(self) -> dict[str, EncoderModuleConfig]:
        """Every encoder / counter module by device name."""
        return ({"encoders": self.encoders} if self.encoders is not None else {}) | dict(
            self.counters)

    def resolved_topology(self) -> TopologyConfig:
        """The topology; without ``[devices.topology]`` today's layout."""
        if self.topology is not None:
            return self.topology
        return TopologyConfig(xl="left_stage.x", yl="left_stage.y", xr="right_stage.x",
                              yr="right_stage.y", wheel_x="encoders.wheel_x",
                              wheel_y="encoders.wheel_y", foot="encoders.foot",
                              foot_switch="encoders")

    def group_devices(self) -> dict[str, list[str]]:
        """The devices of each exchange group (encoders, left_stage, right_stage), in the order
        the cycle serves them: a device with several axes (or channels) is one exchange."""
        t = self.resolved_topology()
        out: dict[str, list[str]] = {g: [] for g in GROUPS}
        refs = {"encoders": [t.wheel_x, t.wheel_y, t.foot],
                "left_stage": [t.xl, t.yl], "right_stage": [t.xr, t.yr]}
        for g, rs in refs.items():
            for r in rs:
                dev = _ref(r)[0]
                if dev not in out[g]:
                    out[g].append(dev)
        if t.foot_switch is not None and t.foot_switch not in out["encoders"]:
            out["encoders"].append(t.foot_switch)
        return out

    def group_watchdog_ms(self, group: str) -> int:
        """A stage group's comm watchdog (ms): the longest of its devices' (by then every one
        of them stopped by itself), 0 when any of them has none."""
        st = self.all_stages()
        wds = [st[d].device_watchdog_ms for d in self.group_devices()[group]]
        return 0 if not wds or min(wds) == 0 else max(wds)

    def group_bus(self, group: str) -> str:
        """The bus of a group: its devices' bus, or ``a+b`` when they sit on several."""
        devs = {**self.all_stages(), **self.all_counters()}
        buses: list[str] = []
        for d in self.group_devices()[group]:
            if devs[d].bus not in buses:
                buses.append(devs[d].bus)
        return "+".join(buses)


#: The register fields a stage needs for `loop.broadcast_latch` (drivers/profiles.py ds-stage).
LATCH_FIELDS = ("latch_mode", "latch")


def _motion_block(st: Any) -> bool:
    """The stage's setpoint and velocity fields are one contiguous block of its map (the
    ds-stage motion block, registers 0-7): the feed-forward then goes out in the cycle's one
    write with the setpoints (drivers.stage), at no extra transaction."""
    rmap = st.register_map()
    axes = stage_axes(rmap)
    names = (*(f"setpoint_{a}" for a in axes), *(f"velocity_{a}" for a in axes))
    return bool(axes) and all(n in rmap.fields for n in names) and len(rmap.blocks(names)) == 1


class DaemonConfig(BaseModel):
    """The whole daemon config (TOML)."""

    model_config = _STRICT

    state_dir: LaxPath = Path("/var/lib/dsplotter")
    buses: dict[str, Annotated[BusConfig, Field()]]
    devices: DevicesConfig
    gear: GearConfig = Field(default_factory=GearConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    orientation: OrientationConfig = Field(default_factory=OrientationConfig)
    api: ApiConfig = Field(default_factory=ApiConfig)
    features: FeaturesConfig = Field(default_factory=FeaturesConfig)  # service/features.py

    @model_validator(mode="after")
    def _cross_checks(self) -> DaemonConfig:
        """Every cross-field problem at once (a `_KeyedErrors`)."""
        problems = (cross_problems(self.model_dump()) + self._trip_problems()
                    + self._latch_problems())
        if len(problems) == 1:
            raise problems[0]
        if problems:
            raise _KeyedErrors(problems)
        return self

    def _trip_problems(self) -> list[_KeyedError]:
        out = []
        wd_ms = self.stage_watchdog_ms
        trip, per = self.loop.comm_loss_trip_ms, self.loop.max_period_ms
        if wd_ms and trip is not None and trip > wd_ms / 2:
            out.append(_KeyedError("loop.comm_loss_trip_ms",
                                   f"must be at most half the stage watchdog ({wd_ms} ms): the "
                                   "daemon must latch and stop the other stages before a "
                                   "silent stage's own watchdog stops it", trip))
        if wd_ms and per is not None and per >= wd_ms:
            out.append(_KeyedError("loop.max_period_ms",
                                   f"must be below the stage watchdog ({wd_ms} ms)", per))
        return out

    def _latch_problems(self) -> list[_KeyedError]:
        """`loop.broadcast_latch = true` where it cannot work (`_latch_obstacles`)."""
        if self.loop.broadcast_latch is not True:
            return []
        return self._latch_obstacles()

    def _latch_obstacles(self) -> list[_KeyedError]:
        """Why a broadcast latch cannot work here: TCP (no broadcast), the stages on several
        buses (one broadcast reaches one bus), a profile without the latch fields."""
        key = "loop.broadcast_latch"
        stages = self.devices.all_stages()
        buses = sorted({st.bus for st in stages.values()})
        if len(buses) != 1:
            return [_KeyedError(key, "needs every stage device on one bus (a broadcast reaches "
                                f"one bus; the stages are on {', '.join(buses)})", True)]
        bus = self.buses.get(buses[0])
        if bus is None:
            return []  # unknown bus: reported by cross_problems
        if bus.kind != "rtu":
            return [_KeyedError(key, f"needs an RTU bus (bus {buses[0]!r} is {bus.kind}: "
                                "Modbus TCP has no broadcast)", True)]
        out = []
        for name, st in stages.items():
            missing = [f for f in LATCH_FIELDS if f not in st.register_map().fields]
            if missing:
                out.append(_KeyedError(key, f"device {name!r} (profile {st.profile!r}) has no "
                                       f"field(s) {', '.join(missing)}: it cannot latch", True))
        return out

    @property
    def latch_on(self) -> bool:
        """The broadcast latch is used: `loop.broadcast_latch` true, or "auto" (the default)
        with every stage on one RTU bus and the latch fields in every stage's map."""
        v = self.loop.broadcast_latch
        if v == "auto":
            return not self._latch_obstacles()
        return bool(v)

    def feed_forward_on(self, device: str) -> bool:
        """Stage `device` gets the velocity feed-forward: its `feed_forward` true, or "auto"
        (the default) where its map has the velocity fields as one write with the setpoints
        (the ds-stage motion block, `_motion_block`: no extra transaction, on every layout), or
        has the fields at all and the broadcast latch is on. Without the feed-forward a
        position-loop drive lags its setpoint by v/Kp (1 mm at the limiter's 40 mm/s with a
        factory Kp of 40/s: the shipped `limits.following_error_mm`; fast wheels at vmax
        tripped it on three RTU buses before the supervisor allowed the setpoint's own step);
        docs/PERFORMANCE.md, issue 14, sixth pass. Before, "auto" was on only with the latch
        (the arrival jitter of the setpoints without it, §7, measured again there)."""
        st = self.devices.all_stages()[device]
        if st.feed_forward == "auto":
            return st.has_feed_forward_fields and (self.latch_on or _motion_block(st))
        return bool(st.feed_forward)

    @property
    def any_feed_forward(self) -> bool:
        """Any stage gets the velocity feed-forward (`feed_forward_on`)."""
        return any(self.feed_forward_on(n) for n in self.devices.all_stages())

    @property
    def latch_bus(self) -> str:
        """The bus of the broadcast latch ("" when it is off, `latch_on`)."""
        if not self.latch_on:
            return ""
        return next(iter(self.devices.all_stages().values())).bus

    @property
    def stage_watchdog_ms(self) -> int:
        """The shorter of the two stages' comm watchdogs (ms); 0 when both are off."""
        wds = [st.device_watchdog_ms for st in self.devices.all_stages().values()
               if st.device_watchdog_ms > 0]
        return min(wds) if wds else 0

    @property
    def comm_loss_trip_s(self) -> float:
        """How long a device may be silent before it latches a fault (s): `loop.comm_loss_trip_ms`,
        else half the stage watchdog (a silent stage stops itself at its watchdog, so the daemon
        latches and sends STOP to the others well before; with the default 200 ms watchdog and
        50 ms bus timeouts, 100 ms rides through one timed-out exchange and its retry), or without
        a watchdog four times the longest bus timeout (at least 100 ms)."""
        if self.loop.comm_loss_trip_ms is not None:
            return self.loop.comm_loss_trip_ms / 1000.0
        wd_ms = self.stage_watchdog_ms
        if wd_ms:
            return wd_ms / 2000.0
        return max(0.1, 4 * max(b.timeout_s for b in self.buses.values()))

    @property
    def max_period_s(self) -> float:
        """The longest cycle period (start to start, s) that is not a fault: `loop.max_period_ms`,
        else three quarters of the stage watchdog (the cycle that sees it still writes STOP
        before the stages' own watchdog runs out), or without a watchdog 250 ms."""
        if self.loop.max_period_ms is not None:
            return self.loop.max_period_ms / 1000.0
        wd_ms = self.stage_watchdog_ms
        return 0.75 * wd_ms / 1000.0 if wd_ms else 0.25

    @property
    def any_rtu(self) -> bool:
        """True when any bus is RTU (the loop then free-runs up to the RTU ceiling)."""
        return any(b.kind == "rtu" for b in self.buses.values())

    @property
    def period_s(self) -> float:
        """The nominal cycle period (s): 1/rate_hz on TCP, 1/rtu_ceiling_hz with any RTU bus."""
        return 1.0 / (self.loop.rtu_ceiling_hz if self.any_rtu else self.loop.rate_hz)

    @property
    def cycle_budget_s(self) -> float:
        """The time (s) one cycle's transactions may take, retries included:
        `loop.cycle_budget_s`, else the longest bus timeout (at least one period)."""
        if self.loop.cycle_budget_s is not None:
            return self.loop.cycle_budget_s
        return max(self.period_s, max(b.timeout_s for b in self.buses.values()))

    def deadline_offsets_s(self) -> dict[str, float]:
        """Per device (encoders, left_stage, right_stage): its exchange's deadline after the
        cycle start (s), passed down to the drivers (each attempt gets min(bus timeout, the time
        left); a retry only while time is left). A device alone on its bus gets the whole cycle
        budget, so a silent one costs at most that and never delays the other buses (they run
        concurrently). Devices sharing an RTU bus are served in the order encoders, left_stage,
        right_stage and get consecutive slots of max(budget / k, bus timeout) each: a silent
        device ahead in the queue cannot use up the time of those behind it, so their STOP still
        goes out in the same cycle."""
        budget = self.cycle_budget_s
        order = GROUPS
        bus_of = {key: self.devices.group_bus(key) for key in order}
        # a group of several devices (single-axis drives, two counter modules) is that many
        # exchanges in turn: it gets that many slots
        n_of = {key: len(self.devices.group_devices()[key]) for key in order}
        out: dict[str, float] = {}
        for key in order:
            peers = [k for k in order if bus_of[k] == bus_of[key]]
            if len(peers) == 1 and n_of[key] == 1:
                out[key] = budget
                continue
            k = sum(n_of[p] for p in peers)
            slot = max(budget / k,
                       max(self.buses[b].timeout_s for b in bus_of[key].split("+")))
            out[key] = slot * sum(n_of[p] for p in peers[:peers.index(key) + 1])
        return out

    @property
    def db_path(self) -> Path:
        """The SQLite file of points and orientations."""
        return self.state_dir / "dsplotter.sqlite"


class _KeyedError(ValueError):
    """A cross-field error that knows its dotted key and value (reported as such)."""

    def __init__(self, key: str, message: str, value: object) -> None:
        self.key = key
        self.value = value
        super().__init__(message)


_DEFAULT_IDS = {"encoders": 1, "left_stage": 2, "right_stage": 2}


def cross_problems(d: Any) -> list[_KeyedError]:
    """The cross-field problems of a config document (raw TOML data or a model dump; keys of
    the wrong type are skipped, the field validation reports them): unknown bus references,
    two devices on one bus slot, two buses on one serial port, a relative state_dir, the API on
    every interface without a token file."""
    def table(v: Any) -> dict[str, Any]:
        return v if isinstance(v, dict) else {}

    problems: list[_KeyedError] = []
    buses = table(d.get("buses")) if isinstance(d, dict) else {}
    if not isinstance(d, dict):
        return problems
    if "buses" in d and not buses:
        problems.append(_KeyedError("buses", "at least one bus is needed in [buses]", None))
    state_dir = d.get("state_dir", "/var/lib/dsplotter")
    if isinstance(state_dir, str | Path) and not Path(state_dir).is_absolute():
        problems.append(_KeyedError("state_dir", "must be an absolute path (the service's "
                                    "working directory is not the config's)", str(state_dir)))
    devices = table(d.get("devices"))
    seen: dict[tuple[str, Any], str] = {}
    entries: list[tuple[str, Any, Any]] = [(k, table(devices.get(k)), _DEFAULT_IDS[k])
                                           for k in ("encoders", "left_stage", "right_stage")]
    for tname, dflt in (("stages", 2), ("counters", 1)):
        for k, v in table(devices.get(tname)).items():
            entries.append((f"{tname}.{k}", table(v), dflt))
    for key, dev, default_id in entries:
        bus = dev.get("bus")
        if not isinstance(bus, str):
            continue
        if buses and bus not in buses:
            problems.append(_KeyedError(
                f"devices.{key}.bus", f"unknown bus {bus!r} (buses: {', '.join(buses)})", bus))
            continue
        slot = (bus, dev.get("device_id", default_id))
        if slot in seen:
            problems.append(_KeyedError(
                f"devices.{key}.device_id", f"device id {slot[1]} on bus {bus!r} is already "
                f"used by devices.{seen[slot]}", slot[1]))
        else:
            seen[slot] = key
    ports: dict[str, str] = {}
    for name, bus in buses.items():
        bus = table(bus)
        port = bus.get("port")
        if bus.get("kind") != "rtu" or not isinstance(port, str) or not port:
            continue
        if port in ports:
            problems.append(_KeyedError(
                f"buses.{name}.port", f"serial port already used by buses.{ports[port]} "
                "(devices sharing a line go on one bus)", port))
        else:
            ports[port] = name
    api = table(d.get("api"))
    host = api.get("host", "127.0.0.1")
    if (isinstance(host, str) and host.strip() in ("0.0.0.0", "::", "")
            and api.get("token_file") is None and api.get("env_file") is None):
        problems.append(_KeyedError(
            "api.host", "listening on every interface needs api.token_file (a file only the "
            "service can read); without it the API stays on 127.0.0.1", host))
    return problems


class _KeyedErrors(ValueError):
    """Several `_KeyedError`s of one validator."""

    def __init__(self, errors: list[_KeyedError]) -> None:
        self.errors = errors
        super().__init__("; ".join(str(e) for e in errors))


#: keys whose values are never shown in a message (secrets; also a misspelt `api.tokn`)
_SECRET_PARTS = ("token", "tokn", "secret", "passw")


def _shown(key: str, value: object) -> str:
    """` (value …)` for a message, or a note that the value is withheld for a secret key."""
    last = key.rsplit(".", 1)[-1].lower()
    if any(p in last for p in _SECRET_PARTS) and not last.endswith(("_file", "_env")):
        return " (value not shown)"
    if isinstance(value, dict | list) or value is None:
        return ""
    return f" (value {value!r})"


def _user_loc(loc: tuple[Any, ...]) -> str:
    """The dotted key as the user wrote it: without the union tags pydantic inserts
    (`buses.rs485.rtu.port` -> `buses.rs485.port`)."""
    parts = [str(p) for p in loc]
    if len(parts) >= 3 and parts[0] == "buses" and parts[2] in ("tcp", "rtu"):
        del parts[2]
    return ".".join(parts) or "(top level)"


def _driver_problems(prefix: str, err: ConfigError) -> list[str]:
    errs = err.errors if isinstance(err, ConfigErrors) else [err]
    out = []
    for e in errs:
        key = f"{prefix}.{e.key}" if e.key else prefix
        out.append(f"{key}: {e.message}{_shown(key, e.value)}")
    return out


def _format_errors(err: ValidationError) -> list[str]:
    """One line per problem: `dotted.key: message (value …)`."""
    out: list[str] = []
    for e in err.errors():
        key = _user_loc(e["loc"])
        ctx_err = (e.get("ctx") or {}).get("error")
        if isinstance(ctx_err, _KeyedErrors):
            out += [f"{k.key}: {k}{_shown(k.key, k.value)}" for k in ctx_err.errors]
            continue
        if isinstance(ctx_err, _KeyedError):
            out.append(f"{ctx_err.key}: {ctx_err}{_shown(ctx_err.key, ctx_err.value)}")
            continue
        if isinstance(ctx_err, ConfigError):
            out += _driver_problems(key, ctx_err)
            continue
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "missing":
            out.append(f"{key}: required key is missing")
        elif e["type"] == "extra_forbidden":
            out.append(f"{key}: unknown key{_shown(key, e['input'])}")
        else:
            out.append(f"{key}: {msg}{_shown(key, e.get('input'))}")
    return out


def parse_config(data: dict[str, Any], *, source: str = "<config>",
                 base_dir: Path | None = None) -> DaemonConfig:
    """Validate a parsed TOML document. Relative paths resolve against `base_dir`.

    Raises `ConfigFileError` listing every problem by dotted key and value.
    """
    try:
        cfg = DaemonConfig.model_validate(data)
    except ValidationError as e:
        problems = _format_errors(e)
        # the cross-field checks run in the model only once every field is valid: run them on
        # the document too, so one pass reports everything
        for k in cross_problems(data):
            line = f"{k.key}: {k}{_shown(k.key, k.value)}"
            if line not in problems:
                problems.append(line)
        raise ConfigFileError(source, problems) from None
    except ConfigError as e:  # a drivers ConfigError raised outside pydantic's wrapping
        raise ConfigFileError(source, _driver_problems("devices", e)) from None
    except ValueError as e:
        raise ConfigFileError(source, [str(e)]) from None
    if base_dir is not None:
        cfg = _resolve_paths(cfg, base_dir)
    return cfg


def _resolve_paths(cfg: DaemonConfig, base: Path) -> DaemonConfig:
    def r(p: Path | None) -> Path | None:
        return None if p is None or p.is_absolute() else base / p

    api = cfg.api.model_copy(update={k: r(getattr(cfg.api, k)) or getattr(cfg.api, k)
                                     for k in ("token_file", "env_file")})
    ori = cfg.orientation.model_copy(
        update={"initial_file": r(cfg.orientation.initial_file) or cfg.orientation.initial_file})
    return cfg.model_copy(update={"api": api, "orientation": ori})


def config_warnings(cfg: DaemonConfig) -> list[str]:
    """What may be legitimate but usually is a mistake, one line per item, keyed like errors:
    a stage comm watchdog switched off, a field the profile ships no address for and the config
    does not give (the profile's ``absent_warnings``), a cycle whose bus slots add up to more
    than the period trip, a serial port that is absent or not a character device (the adapter
    may just be unplugged now)."""
    import stat

    out: list[str] = []
    from drivers.behaviours import behaviour_of
    from drivers.profiles import get_profile

    for key, st in cfg.devices.all_stages().items():
        where = f"devices.{key}" if key in ("left_stage", "right_stage") else (
            f"devices.stages.{key}")
        prof = get_profile(st.profile)
        if w := behaviour_of(prof).watchdog_warning(prof, st.watchdog_ms, where):
            out.append(w)
        for name, why in prof.absent_warnings.items():  # fields with no shipped address
            if name not in (st.registers or {}):
                out.append(f"{where}.registers.{name}: not given: {why}")
    offsets = cfg.deadline_offsets_s()
    worst_s = max(offsets.values(), default=0.0)
    if worst_s > cfg.max_period_s:
        last = max(offsets, key=lambda k: offsets[k])
        out.append(f"loop.max_period_ms: a cycle in which the devices up to {last} use their "
                   f"whole bus slots (one glitch that times them all out) takes "
                   f"{worst_s * 1000:.0f} ms, more than the period trip's "
                   f"{cfg.max_period_s * 1000:.0f} ms: it would latch 'the loop was stalled' "
                   "instead of being ridden through; give loop.max_period_ms >= "
                   f"{worst_s * 1000:.0f} or shorter bus timeouts")
    for name, bus in cfg.buses.items():
        if bus.kind != "rtu":
            continue
        try:
            st = os.stat(bus.port)
        except OSError as e:
            out.append(f"buses.{name}.port: cannot open {bus.port!r}: {e.strerror or e} "
                       "(adapter unplugged?)")
            continue
        if not stat.S_ISCHR(st.st_mode):
            out.append(f"buses.{name}.port: {bus.port!r} is not a character device")
    return out


def load_config(path: str | Path) -> DaemonConfig:
    """Read and validate the TOML file at `path` (once, at start). Raises `ConfigFileError`."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigFileError(str(p), [f"cannot read the file: {e.strerror or e}"]) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigFileError(str(p), [f"not valid TOML: {e}"]) from None
    return parse_config(data, source=str(p), base_dir=p.resolve().parent)


def default_config_path() -> Path:
    """The embedded default config (matches the simulator's default scenario)."""
    return Path(__file__).resolve().parent / "data" / "default.toml"
