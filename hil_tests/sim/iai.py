"""An IAI ROBO Cylinder controller (one axis) as the simulator models it (profile
``iai-robo-cylinder``, drivers/iai_robo.py; issue 19).

What the model does, each from the manual pages the profile cites (and what it chooses where
the manual is open, marked "model choice"):

- Movement command: a write that touches PCMD (9900h-9901h) is a new numerical movement command
  to that target, with the band, speed and acceleration last written (9902h-9906h, in the same
  FC10 or before); a write of VCMD/ACMD alone changes the running move's speed/acceleration
  (example 3, p.161); INP alone starts nothing. The FC10 is echoed (the acknowledgement).
  While the servo is off, a movement command is not taken (DSS1.SV: "no move is accepted") and
  counted in ``refused`` (model choice: no alarm, no exception; the manual does not say).
- The servo: coil SON (0403h) FF00h switches the servo on after a servo-ON delay
  (`SERVO_ON_DELAY_S`, model choice) unless a major alarm or the emergency stop is active;
  0000h switches it off (the axis brakes to a stop).
- Pause: coil STP (040Ah) FF00h decelerates and holds; 0000h resumes the remaining travel.
- Alarm: ``raise_alarm`` (scenario fault ``stage_alarm``, control interface) sets ALMC and
  DSS1.ALMH, the servo goes off. Alarm reset: coil ALRS (0407h) written FF00h and then 0000h: the
  alarm clears when the 0000h is written after the FF00h (model choice for the manual's "first
  set to FF00H and then changed to 0000H"); a pause is cancelled with its remaining travel. The
  servo stays off until SON is written FF00h again (model choice, see the profile's open
  points).
- Status: DSS1 (9005h) PWR always, SV, ALMH, STP, HEND (the controller comes up homed: model
  choice), PEND = servo on, a command taken and the axis at rest within the band of its target;
  DSSE (9007h) MOVE while the axis moves; DSS2 ENBS always; ALMC (9002h); PNOW (9000h) in
  0.01 mm, high word first.
- No communication timeout: a controller whose host goes silent finishes its last command and
  holds (the manual documents none).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivers import iai_robo as iai
from drivers.registers import FieldSpec, RegisterMap, decode, decode_raw
from hil_tests.sim.devices import ILLEGAL_ADDRESS, FieldInfo, StageModel, WriteRecord
from hil_tests.sim.scenario import StageSpec

#: the servo turns on this long after SON FF00h (the controller's "servo ON delay" parameter)
SERVO_ON_DELAY_S = 0.02
_COIL_NAMES = {iai.COIL_SON: "coil SON", iai.COIL_ALRS: "coil ALRS", iai.COIL_STP: "coil STP",
               iai.COIL_HOME: "coil HOME"}


class IaiRoboModel(StageModel):
    """One ROBO Cylinder axis (x); axis y exists for the bench's sake and never moves."""

    kind = "stage"
    default_drive = "profile"  # direct-data moves: the controller's own profile
    #: function codes of the controller: 03, 05, 06, 10h (manual 5.3-5.6): no FC23
    FC23 = False

    def __init__(self, name: str, rmap: RegisterMap, spec: StageSpec) -> None:
        for n in ("actual_x", "setpoint_x"):
            if rmap[n].scale != iai.COUNTS_PER_MM:
                raise ValueError(f"device {name!r}: profile {iai.PROFILE!r} counts 0.01 mm: "
                                 f"counts_per_mm must be 100, got {rmap[n].scale:g}")
        self.son = bool(spec.enabled)
        self.sv = bool(spec.enabled)
        self.sv_at: float | None = None
        self.stp = False
        self.alrs = False
        self.home_coil = False
        self.hend = True
        self.emg = False
        self.almh = False
        self.commanded = False  # a movement command taken since the servo came on
        self.band_mm = iai.DEFAULT_BAND_MM
        self.speed_mm_s = iai.DEFAULT_SPEED_MM_S
        self.accel_g = iai.DEFAULT_ACCEL_G
        self.commands = 0  # movement commands taken
        self.refused = 0  # movement commands while the servo was off
        self.resets = 0
        self._pending: set[str] = set()
        self._new_target = 0.0
        super().__init__(name, rmap, spec)
        self.watchdog_ms = 0  # the controller has none
        self.enabled = self.sv

    # -- register image -----------------------------------------------------------------------
    def dss1(self) -> int:
        """Device status register 1."""
        w = iai.DSS1_PWR
        if self.emg:
            w |= iai.DSS1_EMGS
        if self.sv:
            w |= iai.DSS1_SV
        if self.almh:
            w |= iai.DSS1_ALMH
        if self.stp:
            w |= iai.DSS1_STP
        if self.hend:
            w |= iai.DSS1_HEND
        if self.pend():
            w |= iai.DSS1_PEND
        return w

    def pend(self) -> bool:
        """Position complete: servo on, a command taken, at rest within the band."""
        ax = self.axes["x"]
        return (self.sv and self.commanded and ax.phys.vel_mm_s == 0.0
                and abs(ax.phys.pos_mm - ax.setpoint_mm) <= self.band_mm + 1e-9)

    def status_word(self, ax: Any) -> int:
        return self.dss1() if ax.name == "x" else 0

    def getter(self, f: FieldInfo) -> Callable[[], int | float]:
        x = self.axes["x"]
        lo, hi = f.lo, f.hi
        k, off = f.spec.sign * f.spec.scale, f.spec.offset

        def counts(mm: float) -> int:  # the stage's mm -> device counts (the map's offset)
            return min(max(round(k * (mm - off)), lo), hi)

        table: dict[str, Callable[[], int | float]] = {
            "actual_x": lambda: counts(x.phys.pos_mm),
            "setpoint_x": lambda: counts(x.setpoint_mm),
            "alarm_code": lambda: self.alarm_code,
            "status_x": self.dss1,
            "dss2": lambda: iai.DSS2_ENBS,
            "dsse": lambda: iai.DSSE_MOVE if x.phys.vel_mm_s != 0.0 else 0,
            "band": lambda: round(self.band_mm * 100),
            "speed": lambda: round(self.speed_mm_s * 100),
            "accel": lambda: round(self.accel_g * 100),
        }
        return table.get(f.name) or super().getter(f)

    def apply(self, name: str, spec: FieldSpec, regs: list[int], now_s: float) -> None:
        value = decode(spec, regs)
        if name == "setpoint_x":
            self._new_target = value
        elif name == "band":
            self.band_mm = value
        elif name == "speed":
            self.speed_mm_s = value
        elif name == "accel":
            self.accel_g = value
        else:
            self.extra[name] = decode_raw(spec.dtype, spec.word_order, regs)
        self._pending.add(name)

    def write(self, fc: int, address: int, values: list[int], now_s: float, *,
              transport: str, log: Any) -> int | None:
        """A register write; the movement command is taken once the whole write is applied."""
        self._pending.clear()
        code = super().write(fc, address, values, now_s, transport=transport, log=log)
        if code is None and self._pending:
            self._commit()
        return code

    def _commit(self) -> None:
        x = self.axes["x"]
        x.phys.v_max_mm_s = min(max(self.speed_mm_s, 0.01), x.spec.v_max_mm_s)
        x.phys.a_max_mm_s2 = min(max(self.accel_g, 0.01) * iai.G_MM_S2, x.spec.a_max_mm_s2)
        if "setpoint_x" not in self._pending:
            return  # speed / acceleration / band only: the running move goes on with them
        if not self.sv or self.almh:
            self.refused += 1
            return
        x.setpoint_mm = self._new_target
        self.commanded = True
        self.commands += 1
        self.last_keepalive_s = self.now_s

    # -- coils (FC05) -------------------------------------------------------------------------
    def coil(self, address: int) -> bool | None:
        """A coil's state (the FC05 echo), None for an address the model does not serve."""
        return {iai.COIL_SON: self.son, iai.COIL_ALRS: self.alrs, iai.COIL_STP: self.stp,
                iai.COIL_HOME: self.home_coil}.get(address)

    def write_coil(self, address: int, on: bool, now_s: float, *, transport: str,
                   log: Callable[[WriteRecord], None]) -> int | None:
        """FC05; an exception code for a coil the model does not serve."""
        if address not in _COIL_NAMES:
            return ILLEGAL_ADDRESS
        if address == iai.COIL_SON:
            self.son = on
            if on and not self.sv and not self.almh and not self.emg:
                self.sv_at = now_s + SERVO_ON_DELAY_S
            elif not on:
                self.sv, self.sv_at = False, None
        elif address == iai.COIL_ALRS:
            if self.alrs and not on:  # FF00h then 0000h: the reset
                if self.stp:  # a reset during a pause cancels the remaining travel
                    x = self.axes["x"]
                    x.setpoint_mm = x.phys.pos_mm
                self.reset_alarm(now_s)
            self.alrs = on
        elif address == iai.COIL_STP:
            self.stp = on
        elif address == iai.COIL_HOME:
            if on and not self.home_coil and self.sv:
                self.hend = True  # model choice: homing is instantaneous, in place
            self.home_coil = on
        self.control = 1 if self.son else 0
        log(WriteRecord(0, now_s, self.name, _COIL_NAMES[address], address,
                        [0xFF00 if on else 0], int(on), 5, transport, float(on)))
        return None

    # -- alarms, restart ----------------------------------------------------------------------
    def raise_alarm(self, code: int, axes: tuple[str, ...] = ("x", "y")) -> None:
        self.alarm_code = code
        self.almh = True
        for a in axes:
            self.axes[a].alarm = True
        self.sv, self.sv_at = False, None
        self.enabled = False

    @property
    def in_alarm(self) -> bool:
        return self.almh or self.alarm_code != 0

    def reset_alarm(self, now_s: float) -> None:
        super().reset_alarm(now_s)
        self.almh = False
        self.resets += 1

    def set_control(self, word: int, now_s: float) -> None:
        """Not a register of this controller (the bench's control route only)."""

    def restart(self, now_s: float) -> None:
        """A power blip: servo off, coils off, alarms cleared; the axis brakes where it is."""
        super().restart(now_s)
        self.son = self.sv = self.stp = self.alrs = self.home_coil = False
        self.sv_at = None
        self.almh = False
        self.commanded = False
        self.watchdog_ms = 0

    # -- physics ------------------------------------------------------------------------------
    def step(self, now_s: float, dt_s: float) -> None:
        self.now_s = now_s
        if self.sv_at is not None and now_s >= self.sv_at:
            self.sv_at = None
            if self.son and not self.almh and not self.emg:
                self.sv = True
                self.commanded = False
                x = self.axes["x"]
                x.setpoint_mm = x.phys.pos_mm  # the servo holds where it is
        self.enabled = self.sv
        drive = self.sv and not self.stp and not self.almh
        for ax in self.axes.values():
            target = ax.setpoint_mm if (drive and ax.name == "x") else None
            ax.phys.step(target, dt_s)

    def state(self) -> dict[str, Any]:
        base = super().state()
        x = base["axes"]["x"]
        x["in_position"] = self.pend()
        x["status"] = self.dss1()
        return {**base, "model": iai.PROFILE, "son": self.son, "servo_on": self.sv,
                "paused": self.stp, "homed": self.hend, "alarm_major": self.almh,
                "commands": self.commands, "refused": self.refused, "resets": self.resets,
                "band_mm": self.band_mm, "speed_mm_s": self.speed_mm_s,
                "accel_g": self.accel_g, "dss1": self.dss1()}


#: stage profiles with their own device model (the others: `StageModel`)
STAGE_MODELS: dict[str, type[StageModel]] = {iai.PROFILE: IaiRoboModel}
