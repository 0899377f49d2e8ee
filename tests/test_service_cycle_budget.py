"""One time budget per cycle: every device's exchange gets a deadline (config.deadline_offsets_s),
so a silent device costs at most the budget, never the bus timeout times the retries, and devices
sharing an RTU bus get consecutive slots (a silent one cannot starve the STOP of the others)."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import math
import time
import tomllib
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest

from drivers.errors import ModbusTimeout
from drivers.profiles import CONTROL_STOP
from service.config import ConfigFileError, default_config_path, parse_config
from service.controller import Controller
from service.fake_instrument import FakeInstrument
from service.orientation_schema import OrientationModel
from service.store import PointStore
from tests.service_support import orientation_doc

TIMEOUT_S = 20.0
#: what a fake device waits when it is given no deadline: a bus timeout far above the test's
#: patience, so a cycle without a deadline would visibly stall
NO_DEADLINE_WAIT_S = 60.0


def _data(tmp_path: Path) -> dict[str, Any]:
    d = tomllib.loads(default_config_path().read_text())
    d["state_dir"] = str(tmp_path)
    return d


def _shared_rtu(d: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    d["buses"] = {"rs485": {"kind": "rtu", "port": "/dev/null", "timeout_s": timeout_s,
                            "retries": 1}}
    for key in ("encoders", "left_stage", "right_stage"):
        d["devices"][key]["bus"] = "rs485"
    return d


def test_deadline_offsets_on_separate_buses_are_the_cycle_budget(tmp_path: Path) -> None:
    d = _data(tmp_path)
    d["buses"]["left"]["timeout_s"] = 0.08
    cfg = parse_config(d)
    # default budget: the longest bus timeout (0.08 s; more than the 4 ms period)
    assert cfg.cycle_budget_s == pytest.approx(0.08)
    assert cfg.deadline_offsets_s() == pytest.approx(
        {"encoders": 0.08, "left_stage": 0.08, "right_stage": 0.08})
    d["loop"]["cycle_budget_s"] = 0.02
    cfg = parse_config(d)
    assert cfg.deadline_offsets_s() == pytest.approx(
        {"encoders": 0.02, "left_stage": 0.02, "right_stage": 0.02})
    d["loop"]["cycle_budget_s"] = -1.0
    with pytest.raises(ConfigFileError, match=r"loop\.cycle_budget_s: .*greater than 0"):
        parse_config(d)


def test_devices_sharing_an_rtu_bus_get_consecutive_slots(tmp_path: Path) -> None:
    cfg = parse_config(_shared_rtu(_data(tmp_path), 0.05))
    # budget 0.05 s split in three would leave each device less than one bus timeout: each slot
    # is one bus timeout, the encoders first, then the left, then the right stage
    assert cfg.deadline_offsets_s() == pytest.approx(
        {"encoders": 0.05, "left_stage": 0.10, "right_stage": 0.15})
    d = _shared_rtu(_data(tmp_path), 0.01)
    d["loop"]["cycle_budget_s"] = 0.09
    assert parse_config(d).deadline_offsets_s() == pytest.approx(
        {"encoders": 0.03, "left_stage": 0.06, "right_stage": 0.09})


class _Silent:
    """Wraps a fake device's call: while `mute`, wait until the deadline (or, without one, a
    very long bus timeout) and raise ModbusTimeout; records (call time, deadline) of every call."""

    def __init__(self, call: Callable[..., Any], name: str) -> None:
        self.call = call
        self.name = name
        self.mute = False
        self.calls: list[tuple[float, float | None]] = []

    async def __call__(self, *args: Any, **kwargs: Any) -> Any:
        # the deadline by name: a stage exchange has the feed-forward velocity after it
        deadline = inspect.signature(self.call).bind(*args, **kwargs).arguments["deadline_s"]
        now = time.monotonic()
        self.calls.append((now, deadline))
        if self.mute:
            await asyncio.sleep(deadline - now if deadline is not None else NO_DEADLINE_WAIT_S)
            raise ModbusTimeout("no reply (fake)", device=self.name, bus="fake")
        return await self.call(*args, **kwargs)


async def _until(pred: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + TIMEOUT_S
    while time.monotonic() < end:
        if pred():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"timed out waiting for: {what}")


@contextlib.asynccontextmanager
async def _running(cfg: Any, inst: FakeInstrument, stereo: Any, tmp_path: Path
                   ) -> AsyncIterator[Controller]:
    """A controller on `inst`, started and running (auto_enable); stopped on exit."""
    store = PointStore(tmp_path / "s.sqlite")
    ctl = Controller(cfg, inst, store, stereo=stereo)
    ctl.start()
    try:
        assert await asyncio.to_thread(ctl.wait_ready, TIMEOUT_S)
        await _until(lambda: ctl.snapshot().state == "running", "running")
        yield ctl
    finally:
        ctl.request_stop()
        await asyncio.to_thread(ctl.join, TIMEOUT_S)
        store.close()


async def test_a_silent_device_costs_the_budget_and_the_stages_still_get_stop(
        tmp_path: Path) -> None:
    stereo = OrientationModel.model_validate(orientation_doc()).to_solver()
    inst = FakeInstrument()
    inst.left.x_mm, inst.left.y_mm = stereo.left.project(460.0, 5.0, 100.0)
    inst.right.x_mm, inst.right.y_mm = stereo.right.project(460.0, 5.0, 100.0)
    enc = _Silent(inst.encoders.read, "encoders")
    left = _Silent(inst.left.exchange, "left_stage")
    inst.encoders.read = enc  # type: ignore[method-assign]
    inst.left.exchange = left  # type: ignore[method-assign]
    d = _data(tmp_path)
    d["loop"].update({"rate_hz": 200.0, "initial_mode": "point", "auto_enable": True,
                      "cycle_budget_s": 0.03})
    cfg = parse_config(d)
    async with _running(cfg, inst, stereo, tmp_path) as ctl:
        n_right, n_enc, n_left = len(inst.right.writes), len(enc.calls), len(left.calls)
        enc.mute = True
        await _until(lambda: ctl.snapshot().state == "fault", "lost contact latched")
        n_seen = len(inst.right.writes)  # the fault latched at or before this write
        assert "lost contact with encoders" in ctl.snapshot().fault
        # the stage on another bus got its exchange in every cycle; each silent cycle lasts at
        # least the encoders' 30 ms deadline, so comm_loss_trip_ms holds at most trip / 30 ms
        # + 1 of them before the STOP (+ the one in flight); STOP goes out from the cycle the
        # fault latched in, so no later than one write after the fault was seen, and stays
        await _until(lambda: any(w[3] & CONTROL_STOP for w in inst.right.writes[n_right:]),
                     "STOP written to the right stage")
        words = [w[3] for w in inst.right.writes[n_right:]]
        first_stop = next(i for i, c in enumerate(words) if c & CONTROL_STOP)
        assert first_stop <= math.ceil(cfg.comm_loss_trip_s / 0.03) + 2
        assert first_stop <= n_seen - n_right + 1
        assert all(c & CONTROL_STOP for c in words[first_stop:])
        # every cycle exchange had a deadline within the cycle budget of its call
        calls = enc.calls[n_enc:] + left.calls[n_left:]
        assert len(calls) > 4 and all(dl is not None for _, dl in calls), calls
        assert all(dl - t <= 0.03 for t, dl in calls)  # type: ignore[operator]


async def test_on_a_shared_bus_the_encoder_slot_starts_when_the_stage_exchanges_are_in(
        tmp_path: Path) -> None:
    """Slow but answering stages (a loaded machine: each takes most of its slot) still leave
    the encoders their whole slot: the encoder deadline counts from the end of the previous
    cycle's stage exchanges, not from the cycle start (from the cycle start, those stages left
    the encoders a few ms, and that miss counted as the encoders' silence: lost contact)."""
    stereo = OrientationModel.model_validate(orientation_doc()).to_solver()
    inst = FakeInstrument()
    inst.left.x_mm, inst.left.y_mm = stereo.left.project(460.0, 5.0, 100.0)
    inst.right.x_mm, inst.right.y_mm = stereo.right.project(460.0, 5.0, 100.0)
    enc = _Silent(inst.encoders.read, "encoders")
    inst.encoders.read = enc  # type: ignore[method-assign]
    stage_done: list[float] = []
    real = inst.right.exchange

    async def slow_right(*args: Any) -> Any:
        await asyncio.sleep(0.02)  # answers, within its 30 ms slot, after the next cycle start
        try:
            return await real(*args)
        finally:
            stage_done.append(time.monotonic())

    inst.right.exchange = slow_right  # type: ignore[method-assign]
    d = _shared_rtu(_data(tmp_path), 0.01)  # the fake devices share one bus ("fake")
    d["loop"].update({"initial_mode": "point", "auto_enable": True, "cycle_budget_s": 0.09,
                      "rtu_ceiling_hz": 200.0})
    cfg = parse_config(d)
    slot_s = cfg.deadline_offsets_s()["encoders"]
    assert slot_s == pytest.approx(0.03)
    async with _running(cfg, inst, stereo, tmp_path) as ctl:
        n_enc = len(enc.calls)
        await _until(lambda: len(enc.calls) > n_enc + 20, "20 more cycles")
        calls, done = enc.calls[n_enc:], list(stage_done)
        # every encoder read after a stage exchange: its deadline is its whole slot after the
        # end of the last stage exchange before it (orders of events on one clock)
        checked = 0
        for t, deadline in calls:
            before = [x for x in done if x <= t]
            if before:
                assert deadline is not None and deadline >= before[-1] + slot_s, (t, deadline)
                checked += 1
        assert checked >= 20
        assert ctl.snapshot().state == "running"
        enc_dev = next(x for x in ctl.snapshot().devices if x.name == "encoders")
        assert enc_dev.missed == 0
