"""The broadcast latch (issue 14, `loop.broadcast_latch`): the config refusals, the simulator's
latch semantics (pending setpoints, one instant for every stage, the comm watchdog), the bus
schedule in latch mode and the RTU broadcast on the wire (unit 0, no reply)."""

from __future__ import annotations

import asyncio
import os
import tomllib
import tty
from typing import Any

import pytest

from drivers.bus import RtuBus
from drivers.errors import DriverError
from drivers.profiles import ALARM_COMM_WATCHDOG
from drivers.registers import decode, encode
from hil_tests.sim.devices import StageModel
from hil_tests.sim.scenario import parse_scenario
from hil_tests.sim.world import World
from service.config import ConfigFileError, default_config_path, parse_config
from service.motion import BusSchedule

# ---------------------------------------------------------------- config


def _shared_rtu() -> dict[str, Any]:
    """The default config with the three devices on one RTU bus (ids 1, 2, 3)."""
    d = tomllib.loads(default_config_path().read_text())
    d["buses"] = {"bus0": {"kind": "rtu", "port": "/dev/null", "baudrate": 115200,
                           "timeout_s": 0.05}}
    for key, did in (("encoders", 1), ("left_stage", 2), ("right_stage", 3)):
        d["devices"][key]["bus"] = "bus0"
        d["devices"][key]["device_id"] = did
    d["loop"]["broadcast_latch"] = True
    return d


def _problems(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigFileError) as ei:
        parse_config(data)
    return str(ei.value)


def test_latch_auto_is_off_and_feed_forward_auto_on_on_the_default_tcp_config() -> None:
    d = tomllib.loads(default_config_path().read_text())
    cfg = parse_config(d)
    assert cfg.loop.broadcast_latch == "auto" and not cfg.latch_on and cfg.latch_bus == ""
    assert cfg.devices.left_stage is not None and cfg.devices.left_stage.feed_forward == "auto"
    # the feed-forward goes in the ds-stage motion block on every layout (issue 14, sixth pass)
    assert cfg.feed_forward_on("left_stage") and cfg.any_feed_forward


def test_latch_on_one_shared_rtu_bus_is_accepted() -> None:
    cfg = parse_config(_shared_rtu())
    assert cfg.latch_on and cfg.latch_bus == "bus0"


def test_auto_latches_with_feed_forward_on_one_shared_rtu_bus() -> None:
    d = _shared_rtu()
    del d["loop"]["broadcast_latch"]  # the default: "auto"
    cfg = parse_config(d)
    assert cfg.latch_on and cfg.latch_bus == "bus0"
    assert cfg.feed_forward_on("left_stage") and cfg.feed_forward_on("right_stage")


def test_auto_stays_off_where_the_latch_cannot_work_without_a_refusal() -> None:
    # TCP, one bus per device (the default config)
    assert not parse_config(tomllib.loads(default_config_path().read_text())).latch_on
    # TCP, both stages on one connection
    d = tomllib.loads(default_config_path().read_text())
    d["devices"]["right_stage"]["bus"] = "left"
    d["devices"]["right_stage"]["device_id"] = 3
    assert not parse_config(d).latch_on
    # one RTU bus, but a stage profile without the latch (and velocity) fields
    d = _shared_rtu()
    del d["loop"]["broadcast_latch"]
    d["devices"]["left_stage"]["profile"] = "ds-axis"
    cfg = parse_config(d)
    assert not cfg.latch_on and cfg.latch_bus == ""
    # no velocity fields on the ds-axis stage; the ds-stage one has its motion block
    assert not cfg.feed_forward_on("left_stage") and cfg.feed_forward_on("right_stage")
    # the stages on two RTU buses
    d = _shared_rtu()
    del d["loop"]["broadcast_latch"]
    d["buses"]["bus1"] = dict(d["buses"]["bus0"], port="/dev/zero")
    d["devices"]["right_stage"]["bus"] = "bus1"
    assert not parse_config(d).latch_on


def test_false_and_true_force_the_latch_and_the_feed_forward() -> None:
    d = _shared_rtu()
    d["loop"]["broadcast_latch"] = False
    cfg = parse_config(d)
    assert not cfg.latch_on and cfg.any_feed_forward  # ff auto: the motion block, latch or not
    d["devices"]["left_stage"]["feed_forward"] = True
    d["devices"]["right_stage"]["feed_forward"] = False
    cfg = parse_config(d)
    assert cfg.feed_forward_on("left_stage") and not cfg.feed_forward_on("right_stage")
    d = _shared_rtu()  # latch true, feed-forward forced off
    for k in ("left_stage", "right_stage"):
        d["devices"][k]["feed_forward"] = False
    cfg = parse_config(d)
    assert cfg.latch_on and not cfg.any_feed_forward


def test_the_instrument_gets_the_resolved_latch_and_feed_forward() -> None:
    from service.hardware import DriverInstrument
    d = _shared_rtu()
    del d["loop"]["broadcast_latch"]
    inst = DriverInstrument(parse_config(d))
    stages = [a.stage for a in inst.stage_devices.values()]
    assert inst.latch_bus is not None and inst._latch_addresses == (25,)
    assert all(st.latch and st.feed_forward and st.motion_block for st in stages)
    d["loop"]["broadcast_latch"] = False
    inst = DriverInstrument(parse_config(d))
    assert inst.latch_bus is None
    stages = [a.stage for a in inst.stage_devices.values()]
    assert not any(st.latch for st in stages)
    assert all(st.feed_forward and st.motion_block for st in stages)  # one write, no latch


def test_latch_refused_on_tcp() -> None:
    d = tomllib.loads(default_config_path().read_text())
    d["devices"]["right_stage"]["bus"] = "left"
    d["devices"]["right_stage"]["device_id"] = 3
    d["loop"]["broadcast_latch"] = True
    msg = _problems(d)
    assert "loop.broadcast_latch" in msg and "needs an RTU bus" in msg and "tcp" in msg


def test_latch_refused_with_the_stages_on_different_buses() -> None:
    d = tomllib.loads(default_config_path().read_text())  # left and right: two buses
    d["loop"]["broadcast_latch"] = True
    msg = _problems(d)
    assert "loop.broadcast_latch" in msg and "one bus" in msg and "left" in msg


def test_latch_refused_for_a_profile_without_the_latch_fields() -> None:
    d = _shared_rtu()
    d["devices"]["left_stage"]["profile"] = "ds-axis"  # no latch_mode / latch fields
    msg = _problems(d)
    assert ("loop.broadcast_latch: device 'left_stage' (profile 'ds-axis') has no field(s) "
            "latch_mode, latch") in msg


# ---------------------------------------------------------------- simulator


def _world(names: tuple[str, ...] = ("left", "right")) -> World:
    devs: dict[str, Any] = {n: {"kind": "stage", "tcp_port": 0, "enabled": True}
                            for n in names}
    devs["encoders"] = {"kind": "encoder", "tcp_port": 0}
    return World(parse_scenario({"devices": devs}), clock=lambda: 0.0)


def _write(w: World, dev: str, field: str, value: float) -> None:
    st = w.devices[dev]
    spec = st.rmap[field]
    assert st.write(16, spec.address, encode(spec, value), w.time_s, transport="test",
                    log=w.log_write) is None


def _stage(w: World, dev: str) -> StageModel:
    st = w.devices[dev]
    assert isinstance(st, StageModel)
    return st


def _run(w: World, seconds: float) -> None:
    for _ in range(round(seconds / w.dt_s)):
        w.advance(w.time_s + w.dt_s)


def test_without_latch_mode_the_setpoint_applies_at_once() -> None:
    w = _world()
    _write(w, "left", "setpoint_x", 5.0)
    assert _stage(w, "left").axes["x"].setpoint_mm == 5.0


def test_pending_setpoints_wait_for_the_latch_and_apply_in_the_next_step() -> None:
    w = _world()
    for dev in ("left", "right"):
        _write(w, dev, "latch_mode", 1)
        _write(w, dev, "setpoint_x", 5.0)
    left, right = _stage(w, "left"), _stage(w, "right")
    _run(w, 0.05)
    assert left.axes["x"].setpoint_mm == 0.0 and left.axes["x"].pending_mm == 5.0
    assert left.axes["x"].phys.pos_mm == 0.0  # nothing moved on a pending setpoint
    for dev in ("left", "right"):  # the broadcast: every device, one instant
        _write(w, dev, "latch", 1)
    assert left.axes["x"].setpoint_mm == 0.0  # taken in the physics step, not in the write
    t_latch = w.time_s
    _run(w, w.dt_s)
    for st in (left, right):
        assert st.axes["x"].setpoint_mm == 5.0 and st.axes["x"].pending_mm is None
        assert st.axes["x"].setpoint_t_s == pytest.approx(t_latch + w.dt_s)
        assert st.latches == 1
    _run(w, 0.5)
    assert left.axes["x"].phys.pos_mm == pytest.approx(right.axes["x"].phys.pos_mm)


def test_a_latch_without_fresh_setpoints_applies_nothing_and_does_not_feed_the_watchdog() -> None:
    w = _world(("left",))
    st = _stage(w, "left")
    _write(w, "left", "watchdog_ms", 100)
    _write(w, "left", "latch_mode", 1)
    _write(w, "left", "setpoint_x", 2.0)
    _write(w, "left", "latch", 1)
    _run(w, w.dt_s)
    assert st.axes["x"].setpoint_mm == 2.0 and st.latches == 1
    st.axes["x"].setpoint_mm = 7.0  # marks: a stale pending setpoint would overwrite it
    for _ in range(20):  # latches every 10 ms, no new setpoints: nothing applied twice
        _write(w, "left", "latch", 1)
        _run(w, 0.01)
    assert st.axes["x"].setpoint_mm == 7.0
    assert st.latches == 1 and st.stale_latches == 20
    # ... and no keepalive: the watchdog tripped 100 ms after the last applied latch
    assert st.alarm_code == ALARM_COMM_WATCHDOG and not st.enabled


def test_setpoints_without_latches_trip_the_watchdog() -> None:
    w = _world(("left",))
    st = _stage(w, "left")
    _write(w, "left", "watchdog_ms", 100)
    _write(w, "left", "latch_mode", 1)
    for _ in range(20):  # fresh setpoints every 10 ms, but the latch is missed
        _write(w, "left", "setpoint_x", 3.0)
        _run(w, 0.01)
    assert st.axes["x"].setpoint_mm == 0.0  # never applied: the old setpoint
    assert st.alarm_code == ALARM_COMM_WATCHDOG and not st.enabled


def test_latched_setpoints_keep_the_watchdog_fed() -> None:
    w = _world(("left",))
    st = _stage(w, "left")
    _write(w, "left", "watchdog_ms", 100)
    _write(w, "left", "latch_mode", 1)
    for k in range(30):
        _write(w, "left", "setpoint_x", 0.1 * k)
        _write(w, "left", "latch", 1)
        _run(w, 0.02)
    assert st.alarm_code == 0 and st.enabled and st.latches == 30


def test_a_restart_leaves_latch_mode_and_drops_pending() -> None:
    w = _world(("left",))
    st = _stage(w, "left")
    _write(w, "left", "latch_mode", 1)
    _write(w, "left", "setpoint_x", 3.0)
    st.restart(w.time_s)
    assert st.latch_mode == 0 and st.axes["x"].pending_mm is None
    spec = st.rmap["latch_mode"]
    assert decode(spec, st.registers_of("latch_mode")) == 0


def test_the_rtu_broadcast_applies_to_every_device_at_one_instant() -> None:
    from hil_tests.sim.transports import RtuBusServer

    sc = parse_scenario({"devices": {
        "left": {"kind": "stage", "enabled": True}, "right": {"kind": "stage", "enabled": True},
        "encoders": {"kind": "encoder"}},
        "rtu": [{"name": "bus0", "devices": ["encoders", "left", "right"]}]})
    w = World(sc, clock=lambda: 0.0)
    srv = RtuBusServer.__new__(RtuBusServer)  # only what broadcast_write uses
    srv.world = w
    srv.device_ids = {1: "encoders", 2: "left", 3: "right"}
    for dev in ("left", "right"):
        _write(w, dev, "latch_mode", 1)
        _write(w, dev, "setpoint_y", -4.0)
    srv.broadcast_write(_stage(w, "left").rmap["latch"].address, [7])
    assert _stage(w, "left").latch_requested and _stage(w, "right").latch_requested
    _run(w, w.dt_s)
    assert _stage(w, "left").axes["y"].setpoint_mm == -4.0
    assert _stage(w, "right").axes["y"].setpoint_mm == -4.0


# ---------------------------------------------------------------- the bus schedule


def test_the_latch_schedule_gives_both_stages_the_latch_instant() -> None:
    s = BusSchedule(True, 0.02, latch=True)
    for _ in range(200):
        s.observe(0.008, 0.017)
    left, right = s.waits_s()
    assert left == right == pytest.approx(0.017)
    plain = BusSchedule(True, 0.02)
    for _ in range(200):
        plain.observe(0.008, 0.017)
    assert plain.waits_s()[1] - plain.waits_s()[0] == pytest.approx(0.009)


# ---------------------------------------------------------------- the RTU broadcast


def test_broadcast_goes_to_unit_0_without_waiting_for_a_reply() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)

    async def go() -> bytes:
        bus = RtuBus("b", path, 115200, timeout_s=0.05)
        try:
            await bus.broadcast_registers(25, [7])  # nobody answers: returns anyway
            st = bus.stats(0)
            assert st.transactions == 1 and st.ok == 1
        finally:
            await bus.close()
        await asyncio.sleep(0.01)
        return os.read(master, 64)

    try:
        frame = asyncio.run(asyncio.wait_for(go(), 2.0))
    finally:
        os.close(master)
        os.close(slave)
    # unit 0, FC16, address 25, 1 register, 2 bytes, value 7, CRC
    assert frame[:9] == bytes([0, 16, 0, 25, 0, 1, 2, 0, 7]) and len(frame) == 11


def test_broadcast_refused_on_tcp() -> None:
    from drivers.bus import TcpBus

    async def go() -> None:
        await TcpBus("t", "127.0.0.1", 1).broadcast_registers(25, [1])

    with pytest.raises(DriverError, match="RTU"):
        asyncio.run(go())


def test_the_next_request_waits_t35_plus_the_turnaround_after_a_broadcast() -> None:
    import time

    bus = RtuBus("b", "/dev/null", 115200, broadcast_turnaround_s=0.004)
    bus._last_rx_s = time.monotonic() + bus.broadcast_turnaround_s  # as broadcast_registers
    gap = bus._gap_s()
    assert bus.t35_s + 0.004 - 0.001 < gap <= bus.t35_s + 0.004


def test_rearming_latch_mode_keeps_the_pending_setpoints_and_switching_off_drops_them() -> None:
    w = _world(("left",))
    st = _stage(w, "left")
    _write(w, "left", "latch_mode", 1)
    _write(w, "left", "setpoint_x", 3.0)
    _write(w, "left", "latch_mode", 1)  # the daemon re-arms (after a reconnect)
    assert st.axes["x"].pending_mm == 3.0
    _write(w, "left", "latch_mode", 0)
    assert st.axes["x"].pending_mm is None and st.axes["x"].setpoint_mm == 0.0
