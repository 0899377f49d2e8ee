"""An in-memory instrument (encoders + two first-order stages) for unit tests and `bench/`.

Not a simulator of the wire protocol (that is hil_tests/sim): it implements the `Instrument`
protocol of service.devices directly, so the control loop can be exercised without sockets.
The stages follow their setpoint at up to `speed_mm_s` while enabled and not stopped; a link can
be dropped (`fail[name] = True`) to make every exchange with that device raise `Disconnected`.
"""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass, field

from drivers.errors import Disconnected
from service.devices import (
    CONTROL_ALARM_RESET,
    CONTROL_ENABLE,
    CONTROL_STOP,
    EncoderSample,
    StageSample,
)


@dataclass
class FakeEncoders:
    """Counts of the three channels and the foot switch; set them from the test thread."""

    name: str = "encoders"
    bus: str = "fake"
    wheel_x: int = 0
    wheel_y: int = 0
    foot: int = 0
    foot_switch: bool = False
    fail: bool = False
    reads: int = 0

    async def read(self, deadline_s: float | None) -> EncoderSample:
        self.reads += 1
        await asyncio.sleep(0)
        if self.fail:
            raise Disconnected("link dropped (fake)", device=self.name, bus=self.bus)
        return EncoderSample(self.wheel_x, self.wheel_y, self.foot, self.foot_switch)


@dataclass
class FakeStage:
    """A stage pair of axes following the setpoint at `speed_mm_s` when enabled."""

    name: str
    bus: str = "fake"
    x_mm: float = 0.0
    y_mm: float = 0.0
    speed_mm_s: float = 1000.0
    control: int = 0
    alarm_code: int = 0
    watchdog_ms: int | None = None
    fail: bool = False
    instant: bool = True  # jump straight to the setpoint (exact tests)
    writes: list[tuple[float, float, float, int]] = field(default_factory=list)
    #: the feed-forward of each write (mm/s, x and y; zeros when none was passed)
    velocities: list[tuple[float, float]] = field(default_factory=list)
    _t: float = field(default_factory=time.monotonic)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    async def configure(self, watchdog_ms: int, deadline_s: float | None) -> None:
        await asyncio.sleep(0)
        if self.fail:
            raise Disconnected("link dropped (fake)", device=self.name, bus=self.bus)
        self.watchdog_ms = watchdog_ms

    def _sample(self) -> StageSample:
        status = (0x0002 if self.control & CONTROL_ENABLE else 0) | (0x0004 if self.alarm_code
                                                                     else 0)
        return StageSample(self.x_mm, self.y_mm, status, status, self.alarm_code)

    async def read(self, deadline_s: float | None) -> StageSample:
        await asyncio.sleep(0)
        if self.fail:
            raise Disconnected("link dropped (fake)", device=self.name, bus=self.bus)
        return self._sample()

    async def exchange(self, setpoint_x_mm: float, setpoint_y_mm: float, control: int,
                       deadline_s: float | None,
                       velocity_mm_s: tuple[float, float] | None = None) -> StageSample:
        await asyncio.sleep(0)
        if self.fail:
            raise Disconnected("link dropped (fake)", device=self.name, bus=self.bus)
        now = time.monotonic()
        with self._lock:
            dt = now - self._t
            self._t = now
            self.control = control
            self.writes.append((now, setpoint_x_mm, setpoint_y_mm, control))
            self.velocities.append(velocity_mm_s or (0.0, 0.0))
            if control & CONTROL_ALARM_RESET:
                self.alarm_code = 0
            if control & CONTROL_ENABLE and not control & CONTROL_STOP and not self.alarm_code:
                if self.instant:
                    self.x_mm, self.y_mm = setpoint_x_mm, setpoint_y_mm
                else:
                    step = self.speed_mm_s * dt
                    self.x_mm += max(-step, min(step, setpoint_x_mm - self.x_mm))
                    self.y_mm += max(-step, min(step, setpoint_y_mm - self.y_mm))
            return self._sample()


@dataclass
class FakeInstrument:
    """The three fake devices."""

    encoders: FakeEncoders = field(default_factory=FakeEncoders)
    left: FakeStage = field(default_factory=lambda: FakeStage("left_stage"))
    right: FakeStage = field(default_factory=lambda: FakeStage("right_stage"))
    connected: bool = False

    async def connect(self) -> None:
        self.connected = True

    async def close(self) -> None:
        self.connected = False
