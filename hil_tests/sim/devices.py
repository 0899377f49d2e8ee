"""Device models: the encoder module and the stage controller, with their register images.

A device model holds physical state (counts, positions in mm, flags) and converts to and from the
register map it is served with (``drivers.registers``): ``fill(registers, start)`` writes the
current image into a register block, ``write(address, values, ...)`` applies a Modbus write. Both
are called with the world lock held; ``step(now_s, dt_s)`` advances the model one fixed physics
step."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drivers.profiles import (
    ALARM_COMM_WATCHDOG,
    ALARM_LIMIT,
    CONTROL_ALARM_RESET,
    CONTROL_ENABLE,
    CONTROL_STOP,
    STATUS_ALARM,
    STATUS_ENABLED,
    STATUS_IN_POSITION,
    STATUS_LIMIT_NEG,
    STATUS_LIMIT_POS,
    STATUS_MOVING,
    SWITCH_FOOT,
)
from drivers.registers import WIDTH, FieldSpec, RegisterMap, decode, decode_raw, encode_raw
from hil_tests.sim.operators import Hold, OperatorModel
from hil_tests.sim.physics import AxisPhysics
from hil_tests.sim.scenario import AxisSpec, EncoderSpec, StageSpec, switch_field_of

#: Modbus exception codes the models return.
ILLEGAL_FUNCTION = 1
ILLEGAL_ADDRESS = 2
ILLEGAL_VALUE = 3

_FC_KIND = {3: "holding", 6: "holding", 16: "holding", 22: "holding", 23: "holding", 4: "input"}
_INT_BITS = {"int16": 16, "uint16": 16, "int32": 32, "uint32": 32}


@dataclass(slots=True)
class WriteRecord:
    """One field written by a Modbus client: what the bench reads back from the write log."""

    seq: int
    t_s: float  # scenario time (seconds since start)
    device: str
    field: str
    address: int  # first register of the field
    registers: list[int]  # the field's registers after the write
    value: int | float  # raw decoded value (counts, control bits, ms)
    fc: int  # function code of the write
    transport: str  # "tcp" or the RTU bus name
    eng: float = 0.0  # engineering value per the field's scale/offset/sign (mm for positions)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"seq": self.seq, "t_s": self.t_s, "device": self.device, "field": self.field,
                "address": self.address, "registers": self.registers, "value": self.value,
                "eng": self.eng, "fc": self.fc, "transport": self.transport}


def check_register_space(rmap: RegisterMap) -> None:
    """The simulator serves holding and input fields in one address space: they must not overlap."""
    spans = sorted((s.address, s.end, n) for n, s in rmap.fields.items())
    for (_a0, e0, n0), (a1, _e1, n1) in itertools.pairwise(spans):
        if a1 < e0:
            raise ValueError(f"device {rmap.device!r}: fields {n0!r} and {n1!r} overlap in "
                             f"address (the simulator serves holding and input registers in one "
                             f"address space)")


@dataclass(frozen=True, slots=True)
class FieldInfo:
    """A served field with its layout precomputed (plain ints: the per-request path is hot)."""

    name: str
    spec: FieldSpec
    address: int
    end: int
    width: int
    kind: str
    writable: bool
    dtype: str
    big: bool  # word order
    mask: int  # 2^bits - 1 (integer types)
    lo: int  # integer range of the type
    hi: int


def _field_info(name: str, spec: FieldSpec) -> FieldInfo:
    bits = _INT_BITS.get(spec.dtype, 32)
    signed = spec.dtype in ("int16", "int32")
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return FieldInfo(name, spec, spec.address, spec.end, spec.width, spec.kind,
                     spec.access != "read", spec.dtype, spec.word_order == "big",
                     (1 << bits) - 1, lo, hi)


class DeviceModel:
    """Common register-image handling; subclasses provide ``getter``, ``apply``, ``step``,
    ``state`` and call ``_build_getters()`` at the end of their constructor."""

    kind: str = ""

    def __init__(self, name: str, rmap: RegisterMap) -> None:
        check_register_space(rmap)
        self.name = name
        self.rmap = rmap
        self.extra: dict[str, int | float] = {}  # writable fields without model semantics
        self.fields = sorted((_field_info(n, s) for n, s in rmap.fields.items()),
                             key=lambda f: f.address)
        self.by_name = {f.name: f for f in self.fields}
        self._get: dict[str, Callable[[], int | float]] = {}

    def _build_getters(self) -> None:
        self._get = {f.name: self.getter(f) for f in self.fields}

    # -- to be provided ------------------------------------------------------------------------
    def getter(self, f: FieldInfo) -> Callable[[], int | float]:
        """A function returning field ``f``'s raw register value now."""
        return lambda: self.extra.get(f.name, 0)

    def apply(self, name: str, spec: FieldSpec, regs: list[int], now_s: float) -> None:
        """Apply a client write of field ``name`` (its registers after the write)."""
        raise NotImplementedError

    def step(self, now_s: float, dt_s: float) -> None:
        """Advance one physics step ending at ``now_s``."""
        raise NotImplementedError

    def state(self) -> dict[str, Any]:
        """JSON-able state for the control interface."""
        raise NotImplementedError

    # -- register image ------------------------------------------------------------------------
    def encode_field(self, f: FieldInfo) -> list[int]:
        """Field ``f``'s registers now (the raw value's two's-complement bits, masked to the
        type; float32 as IEEE single)."""
        raw = self._get[f.name]()
        if f.dtype == "float32":
            return encode_raw("float32", f.spec.word_order, float(raw))
        u = int(raw) & f.mask
        if f.width == 1:
            return [u]
        return [u >> 16, u & 0xFFFF] if f.big else [u & 0xFFFF, u >> 16]

    def registers_of(self, name: str) -> list[int]:
        """The registers of field ``name`` now."""
        return self.encode_field(self.by_name[name])

    def fill(self, registers: list[int], start_address: int, address: int | None = None,
             count: int = 0) -> None:
        """Write the current image into ``registers`` (index 0 = start_address): of the fields
        overlapping [address, address + count), or of every field if ``address`` is None."""
        n = len(registers)
        for f in self.fields if address is None else self.fields_in(address, count):
            i = f.address - start_address
            if i >= 0 and i + f.width <= n:
                registers[i:i + f.width] = self.encode_field(f)

    def write_order(self, fields: list[FieldInfo]) -> list[FieldInfo]:
        """The order in which one write's fields take effect (default: by address)."""
        return fields

    def fields_in(self, address: int, count: int) -> list[FieldInfo]:
        """Fields overlapping registers [address, address + count)."""
        end = address + count
        return [f for f in self.fields if f.address < end and f.end > address]

    def check_access(self, fc: int, address: int, count: int, writing: bool) -> int | None:
        """Exception code for an access of the wrong register kind or a read-only field."""
        kind = _FC_KIND.get(fc)
        if kind is None:
            return ILLEGAL_FUNCTION
        for f in self.fields_in(address, count):
            if f.kind != kind or (writing and not f.writable):
                return ILLEGAL_ADDRESS
        return None

    def write(self, fc: int, address: int, values: list[int], now_s: float, *,
              transport: str, log: Any) -> int | None:
        """Apply a client write of ``values`` at ``address``; logs each field written.

        A partial write of a 32-bit field merges with its current registers. Returns an exception
        code (and changes nothing) if the access is not allowed.
        """
        if (code := self.check_access(fc, address, len(values), True)) is not None:
            return code
        end = address + len(values)
        for f in self.write_order(self.fields_in(address, len(values))):
            regs = self.encode_field(f)
            for k in range(f.width):
                a = f.address + k
                if address <= a < end:
                    regs[k] = values[a - address] & 0xFFFF
            self.apply(f.name, f.spec, regs, now_s)
            log(WriteRecord(0, now_s, self.name, f.name, f.address, regs,
                            decode_raw(f.dtype, f.spec.word_order, regs), fc, transport,
                            decode(f.spec, regs)))
        return None


# --------------------------------------------------------------------------------------------------
# encoder module


@dataclass(slots=True)
class Channel:
    """One encoder channel: the (unwrapped, fractional) count and what drives it."""

    name: str
    width_bits: int
    counts: float
    operator: OperatorModel = field(default_factory=Hold)
    stuck: bool = False

    @property
    def counter(self) -> int:
        """The device counter: floor of the count (float noise of 1e-6 ignored), wrapped at the
        channel width (0 … 2^w − 1)."""
        return math.floor(self.counts + 1e-6) % (1 << self.width_bits)


class EncoderModel(DeviceModel):
    """Encoder module: counter channels (wrapping at 16/32 bit) and a switch word (bit 0 = foot)."""

    kind = "encoder"

    def __init__(self, name: str, rmap: RegisterMap, spec: EncoderSpec,
                 channel_names: list[str]) -> None:
        super().__init__(name, rmap)
        self.spec = spec
        self.switch_field = switch_field_of(rmap, spec)
        self.channels: dict[str, Channel] = {}
        for ch in channel_names:
            cs = spec.channels.get(ch)
            width = cs.width_bits if cs else 32
            self.channels[ch] = Channel(ch, width, float(cs.initial_counts if cs else 0))
        self.foot_manual = False
        self.foot_events = [(e.t_s, e.t_s + e.duration_s) for e in spec.foot_switch]
        self.switch_word = 0
        self.now_s = 0.0
        self._build_getters()

    def getter(self, f: FieldInfo) -> Callable[[], int | float]:
        if f.name == self.switch_field:
            return lambda: self.switch_word
        ch = self.channels.get(f.name)
        if ch is None:
            return super().getter(f)
        # the counter's bits: in a signed register of the counter's own width this reads as
        # two's complement, in a wider one as 0 … 2^w − 1
        return lambda: ch.counter

    def apply(self, name: str, spec: FieldSpec, regs: list[int], now_s: float) -> None:
        raw = decode_raw(spec.dtype, spec.word_order, regs)
        if name in self.channels:
            self.channels[name].counts = float(raw)  # a preset of the counter
        elif name == self.switch_field:
            self.switch_word = int(raw)
        else:
            self.extra[name] = raw

    def discrete_inputs(self, address: int, count: int) -> list[bool] | None:
        """FC02: the foot switch at ``foot_switch_input`` is the only discrete input; ``None``
        (ILLEGAL DATA ADDRESS) for any other range."""
        a = self.spec.foot_switch_input
        if a is None or address != a or count != 1:
            return None
        return [bool(self.switch_word & (1 << SWITCH_FOOT))]

    def foot_pressed(self) -> bool:
        """The foot switch: pressed through the control interface or by a scripted event."""
        return self.foot_manual or any(a <= self.now_s < b for a, b in self.foot_events)

    def step(self, now_s: float, dt_s: float) -> None:
        self.now_s = now_s
        for ch in self.channels.values():
            new = ch.operator.advance(now_s, dt_s, ch.counts)
            if not ch.stuck:
                ch.counts = new
        bit = 1 << SWITCH_FOOT
        self.switch_word = (self.switch_word | bit) if self.foot_pressed() else (
            self.switch_word & ~bit)

    def state(self) -> dict[str, Any]:
        return {
            "kind": "encoder",
            "channels": {
                n: {"counts": c.counts, "counter": c.counter, "width_bits": c.width_bits,
                    "stuck": c.stuck, "operator": c.operator.describe()}
                for n, c in self.channels.items()},
            "foot_switch": self.foot_pressed(),
            "switches": self.switch_word,
        }


class CounterModuleModel(EncoderModel):
    """A counter module with the Advantech ADAM-6051 layout (profile ``adam-6051``).

    - Counter n is a 32-bit unsigned counter in holding registers 2n (low word) and 2n+1 (high
      word): counter = reg[2n+1] * 65536 + reg[2n] (ADAM-6051W manual p.33). It wraps at 2^32.
    - The counter registers are read only (writes answer ILLEGAL DATA ADDRESS).
    - Digital inputs DI0..DI13 are discrete inputs 0..13 (FC02); the foot switch is the one at
      ``foot_switch_input``, the others read 0.
    - Simplification: a channel follows its operator both ways (an up/down count); whether the
      module counts down at all (it counts DI pulses) is an open point of the profile.
    """

    kind = "encoder"
    N_INPUTS = 14

    def __init__(self, name: str, rmap: RegisterMap, spec: EncoderSpec,
                 channel_names: list[str]) -> None:
        super().__init__(name, rmap, spec, channel_names)
        for ch in self.channels.values():
            ch.width_bits = 32

    def discrete_inputs(self, address: int, count: int) -> list[bool] | None:
        if count < 1 or address + count > self.N_INPUTS:
            return None
        foot = self.spec.foot_switch_input
        pressed = bool(self.switch_word & (1 << SWITCH_FOOT))
        return [pressed and a == foot for a in range(address, address + count)]

    def state(self) -> dict[str, Any]:
        return {**super().state(), "model": "adam-6051"}


#: encoder profiles with their own device model (the others: `EncoderModel`)
ENCODER_MODELS: dict[str, type[EncoderModel]] = {"adam-6051": CounterModuleModel}


# --------------------------------------------------------------------------------------------------
# stage controller


@dataclass(slots=True)
class Axis:
    """One stage axis: physics plus its flags and the last commanded setpoint (mm)."""

    name: str
    spec: AxisSpec
    phys: AxisPhysics
    setpoint_mm: float
    alarm: bool = False
    limit_pos: bool = False
    limit_neg: bool = False
    #: velocity feed-forward (the optional ``velocity_<axis>`` field, mm/s): written before the
    #: setpoint, taken over when the setpoint arrives; the target then moves on at that speed
    #: from the setpoint's arrival (for at most `FF_HOLD_S`)
    ff_pending_mm_s: float = 0.0
    ff_mm_s: float = 0.0
    setpoint_t_s: float = 0.0
    #: latch mode (``latch_mode`` = 1): the setpoint written since the last latch (None: none
    #: fresh), taken over with the feed-forward by the next latch
    pending_mm: float | None = None

    def target_mm(self, now_s: float) -> tuple[float, float]:
        """(target, its velocity) at ``now_s``: the setpoint moved on by the feed-forward."""
        if self.ff_mm_s == 0.0:
            return self.setpoint_mm, 0.0
        age = now_s - self.setpoint_t_s
        if age >= FF_HOLD_S:  # no new setpoint for long: the target stops where it got to
            return self.setpoint_mm + self.ff_mm_s * FF_HOLD_S, 0.0
        return self.setpoint_mm + self.ff_mm_s * max(age, 0.0), self.ff_mm_s


#: How long a feed-forward velocity moves the target on after its setpoint (s): several cycles
#: of the slowest loop; a host that stops writing leaves a target that stops by itself.
FF_HOLD_S = 0.1


class StageModel(DeviceModel):
    """Stage controller with axes x and y, per the ``ds-stage`` semantics in docs/simulator.md.

    - ``control`` bit0 enable (level), bit1 alarm reset (rising edge), bit2 stop (level).
    - An alarm disables the drive (axes brake to a stop); a rising edge of bit1 clears it, and the
      drive is enabled again if bit0 is set.
    - Comm watchdog: ``watchdog_ms`` > 0 and no write of a setpoint (or of ``watchdog_ms``) for
      longer than that → alarm code 1 on both axes.
    """

    kind = "stage"
    #: the drive model of an axis whose spec gives none (hil_tests/sim/physics.py): a cyclic
    #: position loop with feed-forward (the ds-stage's position + velocity setpoints); the
    #: CiA 402 and IAI models, which move by their own profile generator, say "profile"
    default_drive = "position-loop"

    def __init__(self, name: str, rmap: RegisterMap, spec: StageSpec) -> None:
        super().__init__(name, rmap)
        self.spec = spec
        self.axes: dict[str, Axis] = {}
        for ax in ("x", "y"):
            a = spec.axes.get(ax) or AxisSpec()
            phys = AxisPhysics(a.v_max_mm_s, a.a_max_mm_s2, a.min_mm, a.max_mm, a.initial_mm,
                               drive=a.drive or self.default_drive, kp_per_s=a.kp_per_s,
                               kv_hz=a.kv_hz, braking_mm_s2=a.braking_mm_s2)
            self.axes[ax] = Axis(ax, a, phys, a.initial_mm)
        self.control = CONTROL_ENABLE if spec.enabled else 0
        self.enabled = spec.enabled
        self.alarm_code = 0
        self.watchdog_ms = spec.watchdog_ms
        self.last_keepalive_s = 0.0
        self.now_s = 0.0
        self.restarts = 0
        #: broadcast latch (optional ``latch_mode``/``latch`` fields): with latch_mode != 0 the
        #: setpoint writes are pending until a ``latch`` write, applied in the next physics step
        self.latch_mode = 0
        self.latch_requested = False
        self.latches = 0  # latch writes that applied fresh setpoints
        self.stale_latches = 0  # latch writes without a fresh setpoint (nothing applied)
        self._build_getters()

    # -- commands (from writes, faults, the control interface) ----------------------------------
    def raise_alarm(self, code: int, axes: tuple[str, ...] = ("x", "y")) -> None:
        """Trip an alarm: the drive disables and the axes brake to a stop."""
        self.alarm_code = code
        for a in axes:
            self.axes[a].alarm = True
        self.enabled = False

    @property
    def in_alarm(self) -> bool:
        """Any axis in alarm (or a code latched)."""
        return self.alarm_code != 0 or any(a.alarm for a in self.axes.values())

    def reset_alarm(self, now_s: float) -> None:
        """Clear the alarm (the comm watchdog restarts from now)."""
        self.alarm_code = 0
        for a in self.axes.values():
            a.alarm = False
        self.last_keepalive_s = now_s

    def restart(self, now_s: float) -> None:
        """A power blip of the controller: every register back to 0 (control, so the drive is
        disabled; ``watchdog_ms``, so the comm watchdog is off; the setpoints), alarms cleared;
        the axes brake to a stop where they are."""
        self.control = 0
        self.enabled = False
        self.watchdog_ms = 0
        self.alarm_code = 0
        for a in self.axes.values():
            a.alarm = False
            a.setpoint_mm = 0.0
            a.ff_mm_s = a.ff_pending_mm_s = 0.0
            a.pending_mm = None
        self.latch_mode = 0
        self.latch_requested = False
        self.last_keepalive_s = now_s
        self.restarts += 1

    def set_control(self, word: int, now_s: float) -> None:
        """Apply a control-word write."""
        rising = word & ~self.control
        self.control = word
        if rising & CONTROL_ALARM_RESET:
            self.reset_alarm(now_s)
        self.enabled = bool(word & CONTROL_ENABLE) and not self.in_alarm

    # -- register image -------------------------------------------------------------------------
    def _mm_field(self, name: str) -> tuple[str, str] | None:
        for prefix in ("setpoint_", "actual_", "velocity_"):
            if name.startswith(prefix) and name[len(prefix):] in self.axes:
                return prefix[:-1], name[len(prefix):]
        return None

    def status_word(self, ax: Axis) -> int:
        """The status bits of one axis."""
        p = ax.phys
        word = 0
        if abs(ax.setpoint_mm - p.pos_mm) <= ax.spec.in_position_mm:
            word |= STATUS_IN_POSITION
        if self.enabled:
            word |= STATUS_ENABLED
        if ax.alarm:
            word |= STATUS_ALARM
        if ax.limit_pos:
            word |= STATUS_LIMIT_POS
        if ax.limit_neg:
            word |= STATUS_LIMIT_NEG
        if p.vel_mm_s != 0.0:
            word |= STATUS_MOVING
        return word

    def getter(self, f: FieldInfo) -> Callable[[], int | float]:
        mm = self._mm_field(f.name)
        if mm is not None:
            ax = self.axes[mm[1]]
            spec = f.spec
            k, off = spec.sign * spec.scale, spec.offset
            if f.dtype == "float32":
                if mm[0] == "setpoint":
                    return lambda: k * (ax.setpoint_mm - off)
                if mm[0] == "velocity":
                    return lambda: k * (ax.ff_pending_mm_s - off)
                return lambda: k * (ax.phys.pos_mm - off)
            lo, hi = f.lo, f.hi

            def counts(value_mm: float) -> int:  # saturates at the register's range
                return min(max(round(k * (value_mm - off)), lo), hi)

            if mm[0] == "setpoint":
                return lambda: counts(ax.setpoint_mm)
            if mm[0] == "velocity":
                return lambda: counts(ax.ff_pending_mm_s)
            return lambda: counts(ax.phys.pos_mm)
        if f.name == "control":
            return lambda: self.control
        if f.name == "watchdog_ms":
            return lambda: self.watchdog_ms
        if f.name == "latch_mode":
            return lambda: self.latch_mode
        if f.name.startswith("status_") and f.name[7:] in self.axes:
            ax_s = self.axes[f.name[7:]]
            return lambda: self.status_word(ax_s)
        if f.name == "alarm_code":
            return lambda: self.alarm_code
        return super().getter(f)

    def write_order(self, fields: list[FieldInfo]) -> list[FieldInfo]:
        """One write of setpoints and velocities (the motion block) takes effect as one: the
        velocities first, so the setpoints take them over (as a velocity written before)."""
        if len(fields) < 2:
            return fields
        return sorted(fields, key=lambda f: not f.name.startswith("velocity_"))

    def apply(self, name: str, spec: FieldSpec, regs: list[int], now_s: float) -> None:
        mm = self._mm_field(name)
        if mm is not None and mm[0] == "setpoint":
            ax = self.axes[mm[1]]
            if self.latch_mode:  # pending until the latch (no keepalive before it applies)
                ax.pending_mm = decode(spec, regs)
                return
            ax.setpoint_mm = decode(spec, regs)
            ax.ff_mm_s, ax.setpoint_t_s = ax.ff_pending_mm_s, now_s
            self.last_keepalive_s = now_s
        elif name == "latch_mode":
            self.latch_mode = int(decode_raw(spec.dtype, spec.word_order, regs))
            if not self.latch_mode:  # off: pending setpoints are dropped (a re-arm keeps them)
                for a in self.axes.values():
                    a.pending_mm = None
                self.latch_requested = False
        elif name == "latch":
            if self.latch_mode:
                self.latch_requested = True
        elif mm is not None and mm[0] == "velocity":
            self.axes[mm[1]].ff_pending_mm_s = decode(spec, regs)
        elif name == "control":
            self.set_control(int(decode_raw(spec.dtype, spec.word_order, regs)), now_s)
        elif name == "watchdog_ms":
            self.watchdog_ms = int(decode_raw(spec.dtype, spec.word_order, regs))
            self.last_keepalive_s = now_s
        else:
            self.extra[name] = decode_raw(spec.dtype, spec.word_order, regs)

    # -- physics --------------------------------------------------------------------------------
    def apply_latch(self, now_s: float) -> bool:
        """Take the pending setpoints (with their feed-forward) as of ``now_s``; True if any
        was fresh (that feeds the comm watchdog). A latch without fresh setpoints applies
        nothing: no setpoint twice, no keepalive."""
        self.latch_requested = False
        fresh = False
        for ax in self.axes.values():
            if ax.pending_mm is None:
                continue
            ax.setpoint_mm, ax.pending_mm = ax.pending_mm, None
            ax.ff_mm_s, ax.setpoint_t_s = ax.ff_pending_mm_s, now_s
            fresh = True
        if fresh:
            self.last_keepalive_s = now_s
            self.latches += 1
        else:
            self.stale_latches += 1
        return fresh

    def step(self, now_s: float, dt_s: float) -> None:
        self.now_s = now_s
        if self.latch_requested:  # the broadcast latch, at this step's instant
            self.apply_latch(now_s)
        if (self.watchdog_ms > 0 and not self.in_alarm
                and (now_s - self.last_keepalive_s) * 1000.0 > self.watchdog_ms):
            self.raise_alarm(ALARM_COMM_WATCHDOG)
        drive = self.enabled and not (self.control & CONTROL_STOP) and not self.in_alarm
        for ax in self.axes.values():
            p = ax.phys
            if drive:
                target, v_ff = ax.target_mm(now_s)
                p.step(target, dt_s, v_ff)
            else:
                p.step(None, dt_s)
            # flagged while the commanded setpoint lies beyond a limit (motion refused there)
            ax.limit_pos = ax.setpoint_mm > p.max_mm
            ax.limit_neg = ax.setpoint_mm < p.min_mm
            if (self.spec.limit_alarm and drive and not ax.alarm
                    and ((ax.limit_pos and p.at_max) or (ax.limit_neg and p.at_min))):
                # running into the limit with the setpoint beyond it
                self.raise_alarm(ALARM_LIMIT, (ax.name,))
                drive = False

    def set_position(self, axis: str, pos_mm: float) -> None:
        """Bench command: put an axis at ``pos_mm`` at rest, setpoint included."""
        ax = self.axes[axis]
        ax.phys.pos_mm = min(max(pos_mm, ax.phys.min_mm), ax.phys.max_mm)
        ax.phys.vel_mm_s = 0.0
        ax.setpoint_mm = ax.phys.pos_mm
        ax.ff_mm_s = ax.ff_pending_mm_s = 0.0

    def state(self) -> dict[str, Any]:
        return {
            "kind": "stage",
            "enabled": self.enabled,
            "control": self.control,
            "alarm_code": self.alarm_code,
            "watchdog_ms": self.watchdog_ms,
            "last_keepalive_s": self.last_keepalive_s,
            "restarts": self.restarts,
            "latch_mode": self.latch_mode,
            "latches": self.latches,
            "stale_latches": self.stale_latches,
            "axes": {
                n: {"pos_mm": a.phys.pos_mm, "vel_mm_s": a.phys.vel_mm_s,
                    "setpoint_mm": a.setpoint_mm, "ff_mm_s": a.ff_mm_s, "alarm": a.alarm,
                    "pending_mm": a.pending_mm,
                    "limit_pos": a.limit_pos,
                    "limit_neg": a.limit_neg, "status": self.status_word(a),
                    "in_position": bool(self.status_word(a) & STATUS_IN_POSITION),
                    "moving": a.phys.vel_mm_s != 0.0,
                    "v_max_mm_s": a.phys.v_max_mm_s, "a_max_mm_s2": a.phys.a_max_mm_s2,
                    "drive": a.phys.drive, "kp_per_s": a.phys.kp_per_s, "kv_hz": a.phys.kv_hz,
                    "braking_mm_s2": a.phys.braking_mm_s2,
                    "min_mm": a.phys.min_mm, "max_mm": a.phys.max_mm}
                for n, a in self.axes.items()},
        }


__all__ = ["ENCODER_MODELS", "WIDTH", "CounterModuleModel", "EncoderModel", "StageModel",
           "WriteRecord"]
