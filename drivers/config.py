"""Pydantic config models of buses and devices; the service config composes these.

Bus names are the keys of the service config's bus table; devices refer to a bus by that name.
All models are frozen and reject unknown keys.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from drivers.errors import ConfigError, ConfigErrors
from drivers.profiles import (
    ENCODER_CHANNELS,
    STAGE_COUNTS_PER_MM,
    get_profile,
    stage_axes,
)
from drivers.registers import DTYPES, NOT_BOOL, FieldSpec, RegisterMap

#: strict: no bool -> number, no "yes" -> bool, no number -> str coercion (a TOML value of the
#: wrong type is an error naming the key)
_FROZEN = ConfigDict(frozen=True, extra="forbid", strict=True)

#: The baud rates a serial adapter and a Modbus device commonly both support.
STANDARD_BAUDRATES: tuple[int, ...] = (1200, 2400, 4800, 9600, 14400, 19200, 38400, 57600,
                                       115200, 230400, 460800, 921600)


def _check_override_types(data: Any) -> Any:
    """Before-validator: an unknown ``dtype`` in ``registers`` names the device and the field."""
    if isinstance(data, Mapping) and isinstance(data.get("registers"), Mapping):
        device = str(data.get("name", ""))
        for fname, f in data["registers"].items():
            dtype = f.get("dtype") if isinstance(f, Mapping) else None
            if dtype is not None and dtype not in DTYPES:
                raise ConfigError(f"field {fname!r}: unknown type {dtype!r} (known: "
                                  f"{', '.join(DTYPES)})", device=device, field=fname,
                                  value=dtype)
    return data


class _BusCommon(BaseModel):
    model_config = _FROZEN

    timeout_s: float = Field(default=0.2, gt=0, le=30)  # per transaction attempt
    retries: int = Field(default=1, ge=0, le=10)  # extra attempts within the cycle budget
    reconnect_min_s: float = Field(default=0.05, gt=0, le=60)  # first reconnect backoff
    reconnect_max_s: float = Field(default=2.0, gt=0, le=300)  # backoff ceiling

    @model_validator(mode="after")
    def _backoff_order(self) -> _BusCommon:
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError(f"reconnect_max_s {self.reconnect_max_s} < reconnect_min_s "
                             f"{self.reconnect_min_s}")
        return self


class TcpBusConfig(_BusCommon):
    """Modbus TCP bus: one TCP connection to host:port (a device or a gateway)."""

    kind: Literal["tcp"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(default=502, ge=1, le=65535)

    @field_validator("host")
    @classmethod
    def _host_given(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("the TCP host must not be empty (a name or an address)")
        return v


class RtuBusConfig(_BusCommon):
    """Modbus RTU bus over a serial device (pyserial)."""

    kind: Literal["rtu"] = "rtu"
    port: str  # device path, e.g. /dev/ttyUSB0 or a pty
    baudrate: int = Field(default=115200, gt=0)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Annotated[Literal[1, 2], NOT_BOOL] = 1
    bytesize: Annotated[Literal[7, 8], NOT_BOOL] = 8
    inter_frame_gap: bool = True  # keep t3.5 of silence after a reply before the next request
    #: extra silence after a broadcast (loop.broadcast_latch) before the next request (ms): the
    #: Modbus serial line's "turnaround delay", for devices that need time to act on it; 0 = t3.5
    broadcast_turnaround_ms: float = Field(default=0.0, ge=0, le=1000)

    @field_validator("port")
    @classmethod
    def _port_path(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("the serial port must not be empty (e.g. /dev/ttyUSB0)")
        if not v.startswith("/"):
            raise ValueError("the serial port must be an absolute device path "
                             "(e.g. /dev/serial/by-id/... or /dev/dsplotter-rs485)")
        return v

    @field_validator("baudrate")
    @classmethod
    def _standard_baud(cls, v: int) -> int:
        if v not in STANDARD_BAUDRATES:
            raise ValueError(f"non-standard baud rate (standard: "
                             f"{', '.join(map(str, STANDARD_BAUDRATES))})")
        return v


BusConfig = Annotated[TcpBusConfig | RtuBusConfig, Field(discriminator="kind")]


class EncoderChannelConfig(BaseModel):
    """One encoder channel: direction, counter width and kind, jump limit."""

    model_config = _FROZEN

    direction: Annotated[Literal[1, -1], NOT_BOOL] = 1  # sign applied to counts
    counter_bits: Annotated[Literal[16, 32], NOT_BOOL] = 32  # where the device counter wraps
    mode: Literal["incremental", "absolute"] = "incremental"
    max_counts_per_cycle: int = Field(default=100_000, gt=0)  # larger jump = EncoderJump fault


class FootSwitchConfig(BaseModel):
    """Where the foot switch comes from: a bit of a register field, or a discrete input (FC02)."""

    model_config = _FROZEN

    source: Literal["none", "register_bit", "discrete_input"] = "register_bit"
    field: str = "switches"  # register_bit: the field holding the bit
    bit: int = Field(default=0, ge=0, le=31)  # register_bit: bit number
    address: int = Field(default=0, ge=0, le=0xFFFF)  # discrete_input: input address
    invert: bool = False  # True if the contact reads 0 when pressed


def _default_channels() -> dict[str, EncoderChannelConfig]:
    return {name: EncoderChannelConfig() for name in ENCODER_CHANNELS}


class EncoderModuleConfig(BaseModel):
    """One encoder module (device) with its channels (``wheel_x``, ``wheel_y``, ``foot``)."""

    model_config = _FROZEN

    name: str = "encoders"
    bus: str
    device_id: int = Field(default=1, ge=1, le=247)
    profile: str = "ds-encoder"
    registers: dict[str, FieldSpec] | None = None  # per-field override of the profile's map
    channels: dict[str, EncoderChannelConfig] = Field(default_factory=dict)
    foot_switch: FootSwitchConfig = Field(default_factory=FootSwitchConfig)

    _override_types = model_validator(mode="before")(_check_override_types)

    @model_validator(mode="before")
    @classmethod
    def _merge_channels(cls, data: Any) -> Any:
        """Channels not given keep their defaults (the profile's ``default_channels``: wheel_x,
        wheel_y, foot for ds-encoder, none for a counter module); every name must be a field
        of the map."""
        if not isinstance(data, Mapping):
            return data
        prof_name = data.get("profile", "ds-encoder")
        try:
            defaults = get_profile(prof_name).default_channels if isinstance(
                prof_name, str) else ENCODER_CHANNELS
        except ConfigError:
            defaults = ()  # the after-validator names the unknown profile
        given = data.get("channels")
        if given is None:
            given = {}
        if not isinstance(given, Mapping):
            return data
        return {**data, "channels": {**{n: EncoderChannelConfig() for n in defaults}, **given}}

    @model_validator(mode="after")
    def _check(self) -> EncoderModuleConfig:
        rmap = self.register_map()  # raises ConfigError (a ValueError) naming device/field/value
        for ch in self.channels:
            rmap.require([ch])
        if self.foot_switch.source == "register_bit":
            rmap.require([self.foot_switch.field])
        if not self.channels:
            raise ConfigError("no channels: name the counters used (e.g. channels.counter0 = {})",
                              device=self.name, field="channels", value=None, key="channels")
        return self

    def register_map(self) -> RegisterMap:
        """The validated register map: the profile's defaults with ``registers`` applied."""
        prof = get_profile(self.profile, device=self.name)
        if prof.device_kind != "encoder":
            raise ConfigError(f"profile {self.profile!r} is a "
                              f"{prof.device_kind} profile, not an encoder", device=self.name,
                              field="profile", value=self.profile, key="profile")
        return prof.register_map(self.name, self.registers)


class StageControllerConfig(BaseModel):
    """One stage controller (axes x, y) or single-axis drive (profile ``ds-axis``): scaling,
    FC23 use and the device comm watchdog."""

    model_config = _FROZEN

    name: str = "stage"
    bus: str
    device_id: int = Field(default=2, ge=1, le=247)
    profile: str = "ds-stage"
    registers: dict[str, FieldSpec] | None = None  # per-field override of the profile's map
    counts_per_mm: float = Field(default=STAGE_COUNTS_PER_MM, gt=0)  # setpoint/actual scale
    fc23: bool = False  # the device supports FC23: one read/write transaction per cycle
    #: device comm timeout, the shipped default.toml's; 0 = off
    watchdog_ms: int = Field(default=500, ge=0, le=65535)
    #: velocity feed-forward (the profile's `velocity_<axis>` fields, issue 14): the loop writes
    #: the mark's velocity with the setpoints (in the same write where the fields are contiguous
    #: with them, the ds-stage motion block; else one more FC16 first). "auto" (the default):
    #: on where the fields are that motion block, on every layout, or with the broadcast latch
    #: where the map has them at all (`DaemonConfig.feed_forward_on`); true: on (refused
    #: without the fields); false: off
    feed_forward: bool | Literal["auto"] = "auto"

    _override_types = model_validator(mode="before")(_check_override_types)

    @model_validator(mode="after")
    def _check(self) -> StageControllerConfig:
        from drivers.behaviours import behaviour_of
        rmap = self.register_map()
        problems = behaviour_of(get_profile(self.profile, device=self.name),
                                device=self.name).map_problems(rmap)
        if self.feed_forward is True:
            names = tuple(f"velocity_{a}" for a in stage_axes(rmap))
            missing = [n for n in names if n not in rmap.fields]
            if missing:
                problems.append(ConfigError(
                    f"feed_forward needs the field(s) {', '.join(missing)} (profile "
                    f"{self.profile!r} has no velocity feed-forward)", device=self.name,
                    field=missing[0], value=None, key="feed_forward"))
            elif len(rmap.blocks(names)) != 1:
                problems.append(ConfigError(
                    f"the feed-forward fields {', '.join(names)} must be one contiguous block",
                    device=self.name, field=names[0], value=None, key="feed_forward"))
        if len(problems) == 1:
            raise problems[0]
        if problems:
            raise ConfigErrors(problems)
        return self

    @property
    def has_feed_forward_fields(self) -> bool:
        """The map has one contiguous block of `velocity_<axis>` fields (what
        ``feed_forward = true`` needs)."""
        rmap = self.register_map()
        names = tuple(f"velocity_{a}" for a in stage_axes(rmap))
        return bool(names) and all(n in rmap.fields for n in names) and len(
            rmap.blocks(names)) == 1

    @property
    def device_watchdog_ms(self) -> int:
        """The comm watchdog the device really runs with (ms): ``watchdog_ms``, or 0 when its
        map has no ``watchdog_ms`` register (a profile with a ``no_watchdog_reason``: such a
        device does not stop by itself when the host goes silent)."""
        return self.watchdog_ms if "watchdog_ms" in self.register_map().fields else 0

    def axes(self) -> tuple[str, ...]:
        """The axes of the device's profile: ("x", "y") or ("x",)."""
        return get_profile(self.profile, device=self.name).axes

    def register_map(self) -> RegisterMap:
        """The validated map: profile defaults, ``counts_per_mm`` on the four position fields,
        then the ``registers`` overrides merged over them (a key an override does not name,
        e.g. ``scale``, keeps that value)."""
        prof = get_profile(self.profile, device=self.name)
        if prof.device_kind != "stage":
            raise ConfigError(f"profile {self.profile!r} is a "
                              f"{prof.device_kind} profile, not a stage", device=self.name,
                              field="profile", value=self.profile, key="profile")
        scales = {n: self.counts_per_mm
                  for n in ("setpoint_x", "setpoint_y", "actual_x", "actual_y")}
        return prof.register_map(self.name, self.registers, scale_overrides=scales)
