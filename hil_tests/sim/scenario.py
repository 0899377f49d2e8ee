"""The simulator's scenario file (TOML): devices, transports, virtual operators, scripted faults.

Validated by pydantic models that reject unknown keys; ``load_scenario`` turns every validation
failure into one ``ScenarioError`` whose text names each bad key (dotted path) and its value.
The format is documented in docs/simulator.md.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.errors import ConfigError
from drivers.profiles import STAGE_COUNTS_PER_MM, get_profile
from drivers.registers import FieldSpec, RegisterMap

_STRICT = ConfigDict(extra="forbid", frozen=True)

#: Device ids on a shared bus when a scenario does not give one (docs/ARCHITECTURE.md).
DEFAULT_DEVICE_IDS: dict[str, int] = {"encoders": 1, "left": 2, "right": 3}

FRAME_FAULTS = ("no_response", "exception", "bad_crc", "truncated", "garbage", "drop_connection")
DEVICE_FAULTS = ("stuck_encoder", "encoder_jump", "stage_alarm")
FaultKind = Literal["no_response", "exception", "bad_crc", "truncated", "garbage",
                    "drop_connection", "stuck_encoder", "encoder_jump", "stage_alarm"]


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the key(s) and value(s)."""


# ------------------------------------------------------------------------------------------------
# virtual operators (drive an encoder channel)


class HoldOperator(BaseModel):
    """Nobody touches the wheel: counts stay where they are (or where the control interface puts
    them)."""

    model_config = _STRICT
    kind: Literal["hold"] = "hold"


class ConstantOperator(BaseModel):
    """Turns the wheel at a constant rate (counts per second, signed)."""

    model_config = _STRICT
    kind: Literal["constant"] = "constant"
    rate_counts_s: float

    @field_validator("rate_counts_s")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError(f"must be finite, got {v!r}")
        return v


class PathOperator(BaseModel):
    """A scripted path: ``points`` = [[t_s, counts], ...], increasing t_s, linearly interpolated.

    The counter follows ``counts`` (relative to where it was at t = 0); held after the last point,
    or repeated from the first if ``repeat``."""

    model_config = _STRICT
    kind: Literal["path"] = "path"
    points: list[tuple[float, float]] = Field(min_length=2)
    repeat: bool = False

    @field_validator("points")
    @classmethod
    def _increasing(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for i, (t, c) in enumerate(v):
            if not (math.isfinite(t) and math.isfinite(c)):
                raise ValueError(f"point {i} {[t, c]!r} is not finite")
            if t < 0:
                raise ValueError(f"point {i}: time {t!r} is negative")
            if i and t <= v[i - 1][0]:
                raise ValueError(f"point {i}: time {t!r} does not increase (previous "
                                 f"{v[i - 1][0]!r})")
        return v


class RandomWalkOperator(BaseModel):
    """A seeded random walk of the turning rate: each second the rate changes by a normal step of
    ``sigma_rate_counts_s`` (Brownian in rate), clamped to ``max_rate_counts_s``."""

    model_config = _STRICT
    kind: Literal["random_walk"] = "random_walk"
    sigma_rate_counts_s: float = Field(default=500.0, ge=0)
    max_rate_counts_s: float = Field(default=5000.0, gt=0)
    seed: int | None = None  # default: the scenario seed + the channel's index


class SineSpec(BaseModel):
    """One sine term of the terrain: ``amplitude_m * sin(2π s / wavelength_m + phase)`` where s is
    the distance along the direction ``azimuth_deg`` (clockwise from +Y)."""

    model_config = _STRICT
    amplitude_m: float
    wavelength_m: float = Field(gt=0)
    azimuth_deg: float = 0.0
    phase_deg: float = 0.0


class TerrainSpec(BaseModel):
    """Terrain height: ``z0_m + slope_x * (X - x0_m) + slope_y * (Y - y0_m) + Σ sines``; model
    metres."""

    model_config = _STRICT
    z0_m: float = 0.0
    x0_m: float = 0.0
    y0_m: float = 0.0
    slope_x: float = 0.0
    slope_y: float = 0.0
    sines: list[SineSpec] = Field(default_factory=list)


class TerrainOperator(BaseModel):
    """Foot disk that follows a terrain surface: the left stage's actual (xl, yl) defines a ray of
    the left photo; its intersection with the terrain gives Z, and the foot counter is driven toward
    ``(Z - z_ref_m) * counts_per_m`` at no more than ``max_rate_counts_s``."""

    model_config = _STRICT
    kind: Literal["terrain"] = "terrain"
    orientation: str  # orientation JSON (service/orientation_schema.py), relative to the scenario
    terrain: TerrainSpec = Field(default_factory=TerrainSpec)
    stage: str = "left"  # the stage device whose actual (x, y) is the left photo coordinate
    counts_per_m: float = Field(default=10000.0, gt=0)
    z_ref_m: float = 0.0
    max_rate_counts_s: float = Field(default=20000.0, gt=0)


Operator = Annotated[
    HoldOperator | ConstantOperator | PathOperator | RandomWalkOperator | TerrainOperator,
    Field(discriminator="kind"),
]


# ------------------------------------------------------------------------------------------------
# devices


class ChannelSpec(BaseModel):
    """One encoder channel: counter width (wraps there), initial count and its operator."""

    model_config = _STRICT
    width_bits: Literal[16, 32] = 32
    initial_counts: int = 0
    operator: Operator = Field(default_factory=HoldOperator)


class SwitchEvent(BaseModel):
    """The foot switch pressed at ``t_s`` for ``duration_s`` (scenario time, seconds)."""

    model_config = _STRICT
    t_s: float = Field(ge=0)
    duration_s: float = Field(default=0.2, gt=0)


class _DeviceCommon(BaseModel):
    model_config = _STRICT
    device_id: int | None = Field(default=None, ge=1, le=247)  # RTU address (TCP answers any)
    tcp_port: int | None = Field(default=None, ge=0, le=65535)  # None: not on TCP; 0: pick free
    registers: dict[str, FieldSpec] | None = None  # per-field overrides of the profile's map


class EncoderSpec(_DeviceCommon):
    """An encoder module (profile ``ds-encoder`` unless told otherwise)."""

    kind: Literal["encoder"]
    profile: str = "ds-encoder"
    channels: dict[str, ChannelSpec] = Field(default_factory=dict)
    foot_switch: list[SwitchEvent] = Field(default_factory=list)
    #: field carrying the foot switch (bit 0); None: "switches" where the map has it, else none
    #: (a counter module: the foot switch is a discrete input, ``foot_switch_input``)
    switch_field: str | None = None
    # also serve the foot switch as this discrete input (FC02); None: no discrete inputs
    foot_switch_input: int | None = Field(default=None, ge=0, le=0xFFFF)


#: The position-loop drive's gains when a scenario gives none: the factory defaults of common
#: servo drives (docs/simulator.md, "Stage drive models", cites the manuals).
DEFAULT_KP_PER_S = 40.0
DEFAULT_KV_HZ = 40.0


class AxisSpec(BaseModel):
    """One stage axis: dynamics, travel limits, in-position tolerance, initial position (mm).

    ``drive``: the drive model (hil_tests/sim/physics.py): "position-loop" (a cyclic position
    loop with velocity feed-forward, gains ``kp_per_s`` and ``kv_hz``) or "profile" (a
    time-optimal move onto each setpoint), ``braking_mm_s2`` its large-error shaping; None: the
    device model's own (position-loop for
    the ds-stage / ds-axis model, profile for the CiA 402 and IAI models, which only take
    "profile")."""

    model_config = _STRICT
    v_max_mm_s: float = Field(default=50.0, gt=0)
    a_max_mm_s2: float = Field(default=500.0, gt=0)
    drive: Literal["profile", "position-loop"] | None = None
    kp_per_s: float = Field(default=DEFAULT_KP_PER_S, gt=0, le=10000)
    kv_hz: float = Field(default=DEFAULT_KV_HZ, gt=0, le=10000)
    #: > 0: the position loop's output shaped by ArduPilot's sqrt_controller with this braking
    #: acceleration (mm/s²), no overshoot after a large jump; 0: the drive's plain linear loop
    braking_mm_s2: float = Field(default=0.0, ge=0)
    min_mm: float = -125.0
    max_mm: float = 125.0
    in_position_mm: float = Field(default=0.001, ge=0)
    initial_mm: float = 0.0

    @model_validator(mode="after")
    def _limits(self) -> AxisSpec:
        if not self.min_mm < self.max_mm:
            raise ValueError(f"min_mm {self.min_mm!r} must be below max_mm {self.max_mm!r}")
        if self.kp_per_s > 2.0 * math.pi * self.kv_hz / 4.0:
            raise ValueError(f"kp_per_s {self.kp_per_s!r} is more than a quarter of the velocity "
                             f"loop's 2π·kv_hz ({2.0 * math.pi * self.kv_hz:.4g}/s): the "
                             f"position loop must be the slower loop of the cascade")
        if not self.min_mm <= self.initial_mm <= self.max_mm:
            raise ValueError(f"initial_mm {self.initial_mm!r} is outside [{self.min_mm!r}, "
                             f"{self.max_mm!r}]")
        return self


class StageSpec(_DeviceCommon):
    """A stage controller with axes x and y (profile ``ds-stage`` unless told otherwise)."""

    kind: Literal["stage"]
    profile: str = "ds-stage"
    counts_per_mm: float = Field(default=STAGE_COUNTS_PER_MM, gt=0)
    axes: dict[Literal["x", "y"], AxisSpec] = Field(default_factory=dict)
    watchdog_ms: int = Field(default=0, ge=0, le=65535)  # initial value of the register
    enabled: bool = False  # initial drive enable
    fc23: bool = True  # False: FC23 answers ILLEGAL FUNCTION (a device without read/write)
    limit_alarm: bool = False  # True: running into a travel limit also raises alarm code 3


DeviceSpec = Annotated[EncoderSpec | StageSpec, Field(discriminator="kind")]


# ------------------------------------------------------------------------------------------------
# transports, faults, top level


class RtuBusSpec(BaseModel):
    """One RTU bus: a serial port given by path, or (``port`` omitted) a pty pair the simulator
    creates; the devices on it are told apart by device id."""

    model_config = _STRICT
    name: str = Field(min_length=1)
    port: str | None = None
    baudrate: int = Field(default=115200, gt=0, le=4_000_000)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    bytesize: Literal[7, 8] = 8
    # hold responses back by the line time; None (auto): on for a pty (no baud rate), off for a
    # real serial port (whose line already takes that time)
    wire_time: bool | None = None
    processing_ms: float = Field(default=0.0, ge=0)  # extra device think time per request
    devices: list[str] = Field(min_length=1)


class FaultSpec(BaseModel):
    """A fault on one device, active from ``t_s`` for ``duration_s`` (None: until cleared) and/or
    for the next ``count`` responses (None: unlimited)."""

    model_config = _STRICT
    kind: FaultKind
    device: str
    t_s: float = Field(default=0.0, ge=0)
    duration_s: float | None = Field(default=None, gt=0)
    count: int | None = Field(default=None, ge=1)
    code: int | None = Field(default=None, ge=1, le=255)  # exception code / alarm code
    channel: str | None = None  # stuck_encoder, encoder_jump
    jump_counts: int = 1000  # encoder_jump
    garbage_bytes: int = Field(default=8, ge=1, le=256)  # garbage
    axis: Literal["x", "y", "both"] = "both"  # stage_alarm

    @model_validator(mode="after")
    def _params(self) -> FaultSpec:
        if self.kind == "exception" and self.code is None:
            raise ValueError("kind 'exception' needs 'code' (the Modbus exception code, 1-255)")
        if self.kind in ("stuck_encoder", "encoder_jump") and not self.channel:
            raise ValueError(f"kind {self.kind!r} needs 'channel' (e.g. 'foot')")
        return self


class SimSpec(BaseModel):
    """Process-wide settings."""

    model_config = _STRICT
    seed: int = 0
    physics_hz: float = Field(default=1000.0, ge=50, le=20000)
    control_port: int = Field(default=0, ge=0, le=65535)  # 0: pick a free port
    write_log_size: int = Field(default=200_000, ge=100)


class Scenario(BaseModel):
    """A whole scenario file."""

    model_config = _STRICT
    sim: SimSpec = Field(default_factory=SimSpec)
    devices: dict[str, DeviceSpec] = Field(min_length=1)
    rtu: list[RtuBusSpec] = Field(default_factory=list)
    faults: list[FaultSpec] = Field(default_factory=list)
    base_dir: str = ""  # directory relative paths are resolved against (set by load_scenario)

    @model_validator(mode="after")
    def _cross_check(self) -> Scenario:
        for name, dev in self.devices.items():
            _check_device(name, dev)
        on_rtu: dict[str, str] = {}
        bus_names: set[str] = set()
        for i, bus in enumerate(self.rtu):
            if bus.name in bus_names:
                raise ValueError(f"rtu[{i}].name: bus name {bus.name!r} used twice")
            bus_names.add(bus.name)
            ids: dict[int, str] = {}
            for dname in bus.devices:
                if dname not in self.devices:
                    raise ValueError(f"rtu[{i}].devices: unknown device {dname!r} (devices: "
                                     f"{', '.join(self.devices)})")
                if dname in on_rtu:
                    raise ValueError(f"rtu[{i}].devices: device {dname!r} is already on bus "
                                     f"{on_rtu[dname]!r}")
                on_rtu[dname] = bus.name
                did = device_id_of(dname, self.devices[dname])
                if did is None:
                    raise ValueError(f"devices.{dname}.device_id: needed on RTU bus "
                                     f"{bus.name!r} (no default id for this name)")
                if did in ids:
                    raise ValueError(f"rtu[{i}].devices: devices {ids[did]!r} and {dname!r} both "
                                     f"have device_id {did}")
                ids[did] = dname
        for name, dev in self.devices.items():
            if dev.tcp_port is None and name not in on_rtu:
                raise ValueError(f"devices.{name}: served on no transport (give tcp_port, or "
                                 f"list it in an [[rtu]] bus's devices)")
        ports = [d.tcp_port for d in self.devices.values() if d.tcp_port]
        if len(ports) != len(set(ports)):
            raise ValueError(f"devices.*.tcp_port: a fixed port is used twice ({sorted(ports)})")
        for i, f in enumerate(self.faults):
            check_fault(f, self, on_rtu, where=f"faults[{i}]")
        self._check_terrain()
        return self

    def _check_terrain(self) -> None:
        from hil_tests.sim.terrain import load_stereo

        for name, dev in self.devices.items():
            if not isinstance(dev, EncoderSpec):
                continue
            for ch, cs in dev.channels.items():
                op = cs.operator
                if not isinstance(op, TerrainOperator):
                    continue
                where = f"devices.{name}.channels.{ch}.operator"
                stage = self.devices.get(op.stage)
                if not isinstance(stage, StageSpec):
                    raise ValueError(f"{where}.stage: {op.stage!r} is not a stage device of the "
                                     f"scenario")
                path = Path(op.orientation)
                try:
                    load_stereo(path if path.is_absolute() else Path(self.base_dir) / path)
                except ValueError as e:
                    raise ValueError(f"{where}.orientation: {e}") from None


#: Stage profile behaviours whose simulator model is a profile drive (CiA 402 profile position,
#: IAI direct-data moves): a scenario may not give their axes another drive.
PROFILE_DRIVE_ONLY = ("cia402", "direct-data")


def device_id_of(name: str, dev: EncoderSpec | StageSpec) -> int | None:
    """The device id of ``name`` (given, or the default for encoders/left/right)."""
    return dev.device_id if dev.device_id is not None else DEFAULT_DEVICE_IDS.get(name)


def register_map_of(name: str, dev: EncoderSpec | StageSpec) -> RegisterMap:
    """The register map served for a device: its profile's defaults with the overrides applied.

    Raises ``ConfigError`` (from drivers) naming the device, field and value.
    """
    prof = get_profile(dev.profile, device=name)
    if prof.device_kind != dev.kind:
        raise ConfigError(f"device {name!r}: profile {dev.profile!r} is a {prof.device_kind} "
                          f"profile, not a {dev.kind}", device=name, field="profile",
                          value=dev.profile)
    scales = None
    if isinstance(dev, StageSpec):
        scales = {n: dev.counts_per_mm
                  for n in ("setpoint_x", "setpoint_y", "actual_x", "actual_y")}
    return prof.register_map(name, dev.registers, scale_overrides=scales)


def _check_device(name: str, dev: EncoderSpec | StageSpec) -> None:
    try:
        rmap = register_map_of(name, dev)
    except ConfigError as e:
        raise ValueError(f"devices.{name}: {e}") from None
    if isinstance(dev, StageSpec) and get_profile(dev.profile).behaviour in PROFILE_DRIVE_ONLY:
        for ax, a in dev.axes.items():
            if a.drive not in (None, "profile"):
                raise ValueError(f"devices.{name}.axes.{ax}.drive: {a.drive!r}: the simulator's "
                                 f"{dev.profile!r} model moves by its own profile generator "
                                 f"(drive 'profile' only)")
    if isinstance(dev, StageSpec) and get_profile(dev.profile).behaviour == "direct-data":
        # a direct-data model needs the device's own units (hil_tests/sim/iai.py)
        from drivers.directdata import DirectDataBehaviour

        for p in DirectDataBehaviour.map_problems(rmap):
            raise ValueError(f"devices.{name}.{p.key or p.field}: {p}")
    if isinstance(dev, EncoderSpec):
        for ch in dev.channels:
            if ch not in rmap.fields or ch == switch_field_of(rmap, dev):
                raise ValueError(f"devices.{name}.channels: {ch!r} is not a counter field of "
                                 f"the register map (fields: {', '.join(rmap.fields)})")
        if dev.switch_field is not None and dev.switch_field not in rmap.fields:
            raise ValueError(f"devices.{name}.switch_field: {dev.switch_field!r} is not a field "
                             f"of the register map")
        for ch, spec in dev.channels.items():
            if isinstance(spec.operator, TerrainOperator) and ch != "foot":
                raise ValueError(f"devices.{name}.channels.{ch}.operator: kind 'terrain' drives "
                                 f"the foot disk only (channel 'foot')")


def switch_field_of(rmap: RegisterMap, dev: EncoderSpec) -> str | None:
    """The field carrying the foot switch: the given one, else ``switches`` if the map has it."""
    if dev.switch_field is not None:
        return dev.switch_field
    return "switches" if "switches" in rmap.fields else None


def encoder_channels(rmap: RegisterMap, dev: EncoderSpec) -> list[str]:
    """The counter channels of an encoder device: every field except the switch field."""
    sw = switch_field_of(rmap, dev)
    return [n for n in rmap.fields if n != sw]


def check_fault(f: FaultSpec, sc: Scenario, on_rtu: dict[str, str] | None = None, *,
                where: str = "fault") -> None:
    """Raise ``ValueError`` if fault ``f`` cannot apply to its device in scenario ``sc``."""
    if on_rtu is None:
        on_rtu = {d: b.name for b in sc.rtu for d in b.devices}
    dev = sc.devices.get(f.device)
    if dev is None:
        raise ValueError(f"{where}.device: unknown device {f.device!r} (devices: "
                         f"{', '.join(sc.devices)})")
    if f.kind in ("stuck_encoder", "encoder_jump"):
        if not isinstance(dev, EncoderSpec):
            raise ValueError(f"{where}.kind: {f.kind!r} needs an encoder device, {f.device!r} is "
                             f"a {dev.kind}")
        chans = encoder_channels(register_map_of(f.device, dev), dev)
        if f.channel not in chans:
            raise ValueError(f"{where}.channel: {f.channel!r} is not a channel of {f.device!r} "
                             f"({', '.join(chans)})")
    if f.kind == "stage_alarm" and not isinstance(dev, StageSpec):
        raise ValueError(f"{where}.kind: 'stage_alarm' needs a stage device, {f.device!r} is an "
                         f"{dev.kind}")
    if f.kind == "bad_crc" and f.device not in on_rtu:
        raise ValueError(f"{where}.kind: 'bad_crc' needs an RTU device, {f.device!r} is on TCP "
                         f"only")
    if f.kind == "drop_connection" and dev.tcp_port is None:
        raise ValueError(f"{where}.kind: 'drop_connection' needs a TCP device, {f.device!r} is "
                         f"on RTU only")


_DEVICE_TAGS = ("encoder", "stage")
_OPERATOR_TAGS = ("hold", "constant", "path", "random_walk", "terrain")


def _fmt_loc(loc: tuple[Any, ...]) -> str:
    """Dotted key path of a pydantic error location, without the union-tag steps pydantic adds."""
    parts = [str(p) for p in loc if p not in ("function-after", "function-before")]
    keep: list[str] = []
    for i, p in enumerate(parts):
        if i == 2 and parts[0] == "devices" and p in _DEVICE_TAGS:
            continue
        if i and parts[i - 1] == "operator" and p in _OPERATOR_TAGS:
            continue
        keep.append(p)
    out = ""
    for p in keep:
        if p == "[key]":
            out += " (key)"
        elif p.isdigit():
            out += f"[{p}]"
        else:
            out += ("." if out else "") + p
    return out


def format_validation_error(e: ValidationError, source: str,
                            prefix: tuple[str, ...] = ()) -> str:
    """One line per error: ``source: key.path: message (got value)``; ``prefix`` is prepended
    to each key path."""
    lines = []
    for err in e.errors():
        loc = _fmt_loc((*prefix, *err["loc"]))
        msg = err["msg"].removeprefix("Value error, ")
        got = err.get("input")
        show = "" if isinstance(got, dict) or err["type"] == "missing" else f" (got {got!r})"
        lines.append(f"{source}: {loc + ': ' if loc else ''}{msg}{show}")
    return "\n".join(lines)


def parse_scenario(data: dict[str, Any], *, source: str = "scenario",
                   base_dir: str | Path = ".") -> Scenario:
    """Validate scenario data (already parsed TOML); raises ``ScenarioError``."""
    try:
        return Scenario.model_validate({**data, "base_dir": str(base_dir)})
    except ValidationError as e:
        raise ScenarioError(format_validation_error(e, source)) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; raises ``ScenarioError`` naming key and value."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read scenario: {e.strerror or e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    if "base_dir" in data:
        raise ScenarioError(f"{p}: base_dir: not a scenario key")
    return parse_scenario(data, source=str(p), base_dir=p.resolve().parent)
