"""A CiA 402 drive's state machine as the simulator models it (issue 19).

`Cia402Drive` holds the state and answers controlword writes with the transitions of the
CiA 402 table (research notes 2.1: Synapticon SOMANET p.751, ABB FEPL-02 p.79, MR-J4-GF p.59):
shutdown 0x06 (2, 6, 8), switch on 0x07 (3, 5), enable operation 0x0F (4; 3 + 4 in one step
from Ready to Switch On), disable voltage (bit 1 = 0: 7, 9, 10, 12), quick stop (bit 2 = 0 with
bit 1 set: 11), fault reset on the rising edge of bit 7 (15). A fault (`trip`) sets the error
code (603Fh) and goes through Fault Reaction Active to Fault on the next `step`. The drive
powers up in Switch On Disabled (transitions 0 and 1 are automatic).

`Cia402StageModel` serves it on a transport: a single-axis drive with a CiA 402 profile
(behaviour ``cia402``, e.g. ``kinco-fd``), in profile position mode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drivers.behaviours import (
    SW_FAULT,
    SW_INTERNAL_LIMIT,
    SW_OPERATION_ENABLED,
    SW_QUICK_STOP,
    SW_READY_TO_SWITCH_ON,
    SW_SWITCH_ON_DISABLED,
    SW_SWITCHED_ON,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
)
from drivers.registers import FieldSpec, RegisterMap, decode, decode_raw
from hil_tests.sim.devices import FieldInfo, StageModel
from hil_tests.sim.scenario import StageSpec

_BITS = {
    "not_ready_to_switch_on": 0,  # set by a test (the model powers up in Switch On Disabled)
    "switch_on_disabled": SW_SWITCH_ON_DISABLED,
    "ready_to_switch_on": SW_READY_TO_SWITCH_ON | SW_QUICK_STOP,
    "switched_on": SW_READY_TO_SWITCH_ON | SW_SWITCHED_ON | SW_QUICK_STOP,
    "operation_enabled": (SW_READY_TO_SWITCH_ON | SW_SWITCHED_ON | SW_OPERATION_ENABLED
                          | SW_QUICK_STOP),
    "quick_stop_active": SW_READY_TO_SWITCH_ON | SW_SWITCHED_ON | SW_OPERATION_ENABLED,
    "fault_reaction_active": (SW_READY_TO_SWITCH_ON | SW_SWITCHED_ON | SW_OPERATION_ENABLED
                              | SW_FAULT),
    "fault": SW_FAULT,
}


@dataclass
class Cia402Drive:
    """One CiA 402 drive: state, controlword, error code, target reached."""

    state: str = "switch_on_disabled"
    controlword: int = 0
    error_code: int = 0
    target_reached: bool = True
    internal_limit: bool = False
    resets: int = 0
    history: list[str] = field(default_factory=list)  # the states entered, in order

    @property
    def statusword(self) -> int:
        w = _BITS[self.state] | SW_VOLTAGE_ENABLED
        if self.target_reached:
            w |= SW_TARGET_REACHED
        if self.internal_limit:
            w |= SW_INTERNAL_LIMIT
        return w

    def trip(self, error_code: int) -> None:
        """A drive fault (e.g. 0x8611 following error): Fault Reaction Active now, Fault on the
        next step (transitions 13, 14)."""
        self.error_code = error_code
        self.state = "fault_reaction_active"

    def step(self) -> None:
        """The drive's own transitions (fault reaction done -> Fault)."""
        if self.state == "fault_reaction_active":
            self.state = "fault"

    def write_control(self, word: int) -> None:
        """Apply a controlword write (the CiA 402 transition table)."""
        rising = word & ~self.controlword
        self.controlword = word
        st = self.state
        if st in ("fault", "fault_reaction_active"):
            if st == "fault" and rising & 0x0080:  # 15: the fault-reset edge
                self.state = "switch_on_disabled"
                self.error_code = 0
                self.resets += 1
            return
        if word & 0x0080:
            return  # bit 7 high outside a fault: no command
        ev, qs, so, eo = bool(word & 2), bool(word & 4), bool(word & 1), bool(word & 8)
        if not ev:  # disable voltage: 7, 9, 10, 12
            self.state = "switch_on_disabled"
        elif not qs:  # quick stop: 11 from Operation Enabled, 7/10 elsewhere
            self.state = ("quick_stop_active" if st == "operation_enabled"
                          else "switch_on_disabled")
        elif not so:  # shutdown: 2, 6, 8
            if st in ("switch_on_disabled", "switched_on", "operation_enabled"):
                self.state = "ready_to_switch_on"
        elif not eo:  # switch on / disable operation: 3, 5
            if st in ("ready_to_switch_on", "operation_enabled"):
                self.state = "switched_on"
        else:  # enable operation: 4, 16, or 3 + 4
            if st in ("switched_on", "ready_to_switch_on", "quick_stop_active"):
                self.state = "operation_enabled"


#: CiA 402 modes of operation (6060h) the model follows targets in
MODE_PROFILE_POSITION = 1
CW_NEW_SETPOINT = 0x0010  # bit 4: new set-point (rising edge takes the target)


class Cia402StageModel(StageModel):
    """A single-axis CiA 402 drive (axis x) on the simulator's transports.

    - ``control`` is the controlword (6040h): the `Cia402Drive` transition table; in Operation
      Enabled, with modes of operation (``mode``, where the map has it) = 1 profile position,
      the rising edge of bit 4 takes the last target written to ``setpoint_x`` (607Ah) and the
      axis moves to it (bit 5, change set immediately, assumed set: a move under way is
      replaced). Entering Operation Enabled holds the axis where it is.
    - ``status_x`` is the statusword (6041h): the state bits, bit 10 target reached (at the
      target and at rest), bit 11 internal limit (the target beyond a travel limit).
    - ``alarm_code`` (where the map has it) is the error code 603Fh.
    - A fault (``raise_alarm``: the control interface's /alarm, a scenario stage_alarm) goes
      through Fault Reaction Active (the axis brakes) to Fault; only the bit-7 edge clears it.
    - Quick stop: the axis brakes, then the drive goes to Switch On Disabled (option code 2).
    - No comm watchdog (the shipped Kinco profile documents none): a silent host leaves it
      holding its last target.
    """

    default_drive = "profile"  # profile position mode: the drive's own profile generator

    def __init__(self, name: str, rmap: RegisterMap, spec: StageSpec) -> None:
        self.cia = Cia402Drive()
        self.mode = 0
        self.pending_mm: float | None = None  # written to 607Ah, not yet taken
        super().__init__(name, rmap, spec)
        self.control = 0
        self.enabled = False
        self.cia.history.append(self.cia.state)

    # -- commands -------------------------------------------------------------------------------
    def raise_alarm(self, code: int, axes: tuple[str, ...] = ("x", "y")) -> None:
        super().raise_alarm(code, axes)
        self.cia.trip(code)
        self._note()

    @property
    def in_alarm(self) -> bool:
        return self.cia.state in ("fault", "fault_reaction_active")

    def reset_alarm(self, now_s: float) -> None:
        """The control interface's reset: as a fault-reset edge."""
        if self.cia.state == "fault":
            self.cia.state = "switch_on_disabled"
            self.cia.error_code = 0
            self.cia.resets += 1
        self.alarm_code = 0
        for a in self.axes.values():
            a.alarm = False
        self._note()

    def restart(self, now_s: float) -> None:
        super().restart(now_s)
        self.cia = Cia402Drive()
        self.mode = 0
        self.pending_mm = None
        self._note()

    def set_control(self, word: int, now_s: float) -> None:
        before = self.cia.state
        rising = word & ~self.cia.controlword
        self.cia.write_control(word)
        self.control = word
        st = self.cia.state
        if st != before:
            self._note()
            if st == "switch_on_disabled" and before == "fault":
                self.alarm_code = 0
                for a in self.axes.values():
                    a.alarm = False
        ax = self.axes["x"]
        if st == "operation_enabled" and before != "operation_enabled":
            ax.setpoint_mm = ax.phys.pos_mm  # hold where it is
        if (st == "operation_enabled" and rising & CW_NEW_SETPOINT
                and self.pending_mm is not None
                and ("mode" not in self.by_name or self.mode == MODE_PROFILE_POSITION)):
            ax.setpoint_mm = self.pending_mm
        self.enabled = st == "operation_enabled"

    def _note(self) -> None:
        h = self.cia.history
        if not h or h[-1] != self.cia.state:
            h.append(self.cia.state)

    # -- register image -------------------------------------------------------------------------
    def getter(self, f: FieldInfo) -> Callable[[], int | float]:
        if f.name == "status_x":
            return lambda: self.cia.statusword
        if f.name == "control":
            return lambda: self.cia.controlword
        if f.name == "alarm_code":
            return lambda: self.cia.error_code
        if f.name == "mode":
            return lambda: self.mode
        if f.name == "setpoint_x":
            spec = f.spec
            k, off = spec.sign * spec.scale, spec.offset
            ax = self.axes["x"]
            return lambda: round(k * ((self.pending_mm if self.pending_mm is not None
                                       else ax.setpoint_mm) - off))
        return super().getter(f)

    def apply(self, name: str, spec: FieldSpec, regs: list[int], now_s: float) -> None:
        if name == "setpoint_x":
            self.pending_mm = decode(spec, regs)
        elif name == "mode":
            self.mode = int(decode_raw(spec.dtype, spec.word_order, regs))
        else:
            super().apply(name, spec, regs, now_s)

    # -- physics --------------------------------------------------------------------------------
    def step(self, now_s: float, dt_s: float) -> None:
        self.now_s = now_s
        before = self.cia.state
        self.cia.step()
        if self.cia.state != before:
            self._note()
        ax = self.axes["x"]
        p = ax.phys
        drive = self.cia.state == "operation_enabled"
        p.step(ax.setpoint_mm if drive else None, dt_s)
        if self.cia.state == "quick_stop_active" and p.vel_mm_s == 0.0:
            self.cia.state = "switch_on_disabled"  # quick stop option code 2
            self._note()
        self.enabled = self.cia.state == "operation_enabled"
        ax.limit_pos = ax.setpoint_mm > p.max_mm
        ax.limit_neg = ax.setpoint_mm < p.min_mm
        self.cia.internal_limit = ax.limit_pos or ax.limit_neg
        self.cia.target_reached = (p.vel_mm_s == 0.0 and abs(ax.setpoint_mm - p.pos_mm)
                                   <= ax.spec.in_position_mm)

    def state(self) -> dict[str, Any]:
        return {**super().state(), "model": "cia402", "cia402_state": self.cia.state,
                "statusword": self.cia.statusword, "controlword": self.cia.controlword,
                "error_code": self.cia.error_code, "mode": self.mode,
                "resets": self.cia.resets, "history": list(self.cia.history),
                "pending_mm": self.pending_mm}
