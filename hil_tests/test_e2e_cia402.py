"""End to end on the CiA 402 topology: four single-axis CiA 402 drives (profile kinco-fd,
behaviour cia402, simulator model hil_tests/sim/cia402.py) and two ADAM-6051 counter modules on
ONE shared RTU bus (hil_tests/scenarios/cia402_drives.toml, daemon config from
deploy/examples/rtu-cia402-drives.toml with the pty as the port).

- Enabling walks every drive's state machine Switch On Disabled -> Ready to Switch On ->
  Switched On -> Operation Enabled (one controlword per exchange), in profile position mode.
- Point mode drives the stages to the model point the wheels and the foot disk define (the
  independent forward projection, 1 um).
- A drive fault latches a daemon fault with the drive's error code and text; the operator's
  reset gives the fault-reset edge (bit 7) and the enable walks back to Operation Enabled.
- A drive fault raised before the daemon starts is not cleared at start: it latches, and only
  the operator's reset clears it.
- A silent drive latches (lost contact) and the others get the quick stop; a switch from point
  to ap mode while running is bumpless and leaves the drives in Operation Enabled.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil_tests.conftest import SimProcess, start_sim
from hil_tests.daemon_support import DaemonProcess, start_daemon
from hil_tests.e2e_geometry import orientation
from hil_tests.e2e_steps import (
    drive_xl_follows_the_wheel,
    enter,
    point_mode_follows_the_wheels,
    settle,
    turn,
)
from hil_tests.four_drives import DRIVES, drives_on_p0, example_config
from hil_tests.test_e2e_modes import (
    FOOT_Z_M,
    MODEL_M,
    PAIR,
    assert_one_point,
    assert_stages,
)
from service.config import parse_config

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "hil_tests" / "scenarios" / "cia402_drives.toml"
EXAMPLE = REPO / "deploy" / "examples" / "rtu-cia402-drives.toml"
WALK = ["switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled"]
FAULT_CODE = 0x8611  # CiA 402 following error


def scenario() -> dict[str, Any]:
    """The shipped scenario with the drives starting on P0."""
    return drives_on_p0(SCENARIO)


def daemon_config(sim: SimProcess, state_dir: Path) -> dict[str, Any]:
    """default.toml (gear, loop) with the example's bus, devices and trip bounds, wired to the
    sim's pty. Bus timeout 0.15 s, one retry (the example: 0.05 s, none): the simulator on a
    shared 2-core machine sometimes answers later than 50 ms (a late reply garbles the next).

    Test-only period trip (these tests are not about it; the period trip is tested on the
    setpoint stages): with those timeouts the cycle's six slots on the one bus are 0.15 s each
    (0.9 s of transactions a cycle may take while every device answers), and the example's
    400 ms (for its 50 ms slots, 0.3 s) tripped "cycle period 444 ms exceeds loop.max_period_ms
    400" on a loaded machine while every drive answered. Here: the slots plus one period."""
    ex = tomllib.loads(EXAMPLE.read_text())
    cfg = example_config(sim, state_dir, EXAMPLE, bus={"timeout_s": 0.15, "retries": 1},
                         loop={k: ex["loop"][k] for k in ("comm_loss_trip_ms",
                                                          "rtu_max_period_s", "max_period_ms")})
    parsed = parse_config(cfg)
    cfg["loop"]["max_period_ms"] = round(
        1000.0 * (max(parsed.deadline_offsets_s().values()) + parsed.period_s))
    return cfg


def cia(sim: SimProcess, name: str) -> dict[str, Any]:
    return sim.control.device(name)


def states(sim: SimProcess) -> dict[str, str]:
    devs = sim.control.state()["devices"]
    return {n: devs[n]["cia402_state"] for n in DRIVES}


def enter_enabled(sim: SimProcess, d: DaemonProcess, mode: str = "point") -> None:
    """The mode running and every drive walked to Operation Enabled (the daemon's "running"
    comes with the enable; the walk takes the next exchanges, one step each)."""
    enter(d, mode)
    sim.control.wait_until(lambda s: all(s["devices"][n]["cia402_state"] == "operation_enabled"
                                         for n in DRIVES), 30.0, "all drives enabled")


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[SimProcess, Any]]:
    sim = start_sim(scenario(), tmp_path)
    daemons: list[DaemonProcess] = []

    def start() -> DaemonProcess:
        d = start_daemon(sim, tmp_path / "daemon", config=daemon_config(sim, tmp_path / "state"))
        daemons.append(d)
        d.put("/orientation", orientation())
        return d

    try:
        yield sim, start
    finally:
        for d in daemons:
            d.kill()
        sim.stop()


def test_enable_walks_the_state_machine_and_point_mode_drives_the_stages(
        rig: tuple[SimProcess, Any]) -> None:
    sim, start = rig
    assert set(states(sim).values()) == {"switch_on_disabled"}  # as the drives power up
    d = start()
    assert set(states(sim).values()) == {"switch_on_disabled"}  # nothing enabled at start
    for n in DRIVES:
        assert cia(sim, n)["mode"] == 1  # profile position, written at start
    enter(d, "point")
    sim.control.wait_until(lambda s: all(s["devices"][n]["cia402_state"] == "operation_enabled"
                                         for n in DRIVES), 30.0, "all drives enabled")
    for n in DRIVES:
        dev = cia(sim, n)
        assert dev["history"] == WALK, (n, dev["history"])
        cws = [int(w["value"]) for w in sim.control.writes(0, n) if w["field"] == "control"]
        assert cws[:3] == [0x06, 0x07, 0x0F], (n, cws)  # one step per exchange
    point_mode_follows_the_wheels(sim, d)
    for n in DRIVES:  # targets taken on the new-setpoint edge (bit 4), change set immediately
        cws = {int(w["value"]) for w in sim.control.writes(0, n) if w["field"] == "control"}
        assert {0x2F, 0x3F} <= cws, (n, sorted(cws))


def test_a_drive_fault_latches_with_its_code_and_the_reset_walks_back(
        rig: tuple[SimProcess, Any]) -> None:
    sim, start = rig
    d = start()
    enter_enabled(sim, d)
    settle(sim, d, "point start")
    sim.control.alarm("drive_xr", FAULT_CODE)
    st = d.wait_status(lambda s: s["state"] == "fault", "latched fault")
    assert f"right_stage alarm (code {FAULT_CODE}" in st["fault"], st["fault"]
    assert "error code 0x8611 (following error)" in st["fault"], st["fault"]
    # the other drives got STOP (quick stop) and leave Operation Enabled; the faulted one stays
    # in Fault: nothing resets it without the operator
    sim.control.wait_until(lambda s: all(
        s["devices"][n]["cia402_state"] == "switch_on_disabled" for n in DRIVES
        if n != "drive_xr"), 30.0, "the others stopped")
    assert cia(sim, "drive_xr")["cia402_state"] == "fault"
    assert cia(sim, "drive_xr")["resets"] == 0
    seq0 = int(sim.control.get("/writes?since=1000000000")["last_seq"])
    d.post("/reset")
    d.wait_status(lambda s: s["state"] == "disabled" and not s["fault"], "reset")
    sim.control.wait_until(lambda s: s["devices"]["drive_xr"]["cia402_state"]
                           == "switch_on_disabled", 20.0, "fault reset")
    dev = cia(sim, "drive_xr")
    assert dev["resets"] == 1 and dev["error_code"] == 0
    cws = [int(w["value"]) for w in sim.control.writes(seq0, "drive_xr")
           if w["field"] == "control"]
    assert cws[:2] == [0x00, 0x80], cws  # bit 7 low, then the rising edge
    for n in DRIVES:
        if n != "drive_xr":  # a drive not in fault gets no fault reset
            assert not any(int(w["value"]) & 0x80 for w in sim.control.writes(seq0, n)
                           if w["field"] == "control"), n
    enter(d, "point")
    sim.control.wait_until(lambda s: all(s["devices"][n]["cia402_state"] == "operation_enabled"
                                         for n in DRIVES), 30.0, "enabled again")
    assert cia(sim, "drive_xr")["history"][-4:] == WALK
    settle(sim, d, "point again")
    drive_xl_follows_the_wheel(sim, d, 1e-3)


def test_a_drive_fault_from_before_the_start_is_not_cleared_at_start(
        rig: tuple[SimProcess, Any]) -> None:
    sim, start = rig
    sim.control.alarm("drive_yl", FAULT_CODE)
    sim.control.wait_until(lambda s: s["devices"]["drive_yl"]["cia402_state"] == "fault",
                           10.0, "drive_yl in fault")
    d = start()
    st = d.wait_status(lambda s: s["state"] == "fault", "fault latched at start")
    assert "left_stage alarm at start" in st["fault"], st["fault"]
    assert "error code 0x8611" in st["fault"], st["fault"]
    d.wait_status(lambda s: s["seq"] > 50, "cycles run")  # well past the start
    dev = cia(sim, "drive_yl")
    assert dev["cia402_state"] == "fault" and dev["resets"] == 0
    assert not any(int(w["value"]) & 0x80 for w in sim.control.writes(0, "drive_yl")
                   if w["field"] == "control")
    d.post("/reset")  # the operator's reset clears it
    sim.control.wait_until(lambda s: s["devices"]["drive_yl"]["cia402_state"]
                           == "switch_on_disabled", 20.0, "fault reset by the operator")
    assert cia(sim, "drive_yl")["resets"] == 1


def test_a_silent_drive_latches_and_the_others_get_the_quick_stop(
        rig: tuple[SimProcess, Any]) -> None:
    sim, start = rig
    d = start()
    enter_enabled(sim, d)
    settle(sim, d, "point start")
    seq0 = int(sim.control.get("/writes?since=1000000000")["last_seq"])
    sim.control.inject(kind="no_response", device="drive_yl")
    st = d.wait_status(lambda s: s["state"] == "fault", "latched fault")
    assert "lost contact with left_stage" in st["fault"], st["fault"]
    for survivor in ("drive_xl", "drive_xr", "drive_yr"):
        sim.control.wait_until(lambda _s, n=survivor: any(
            w["field"] == "control" and int(w["value"]) == 0x02
            for w in sim.control.writes(seq0, n)), 20.0, f"quick stop written to {survivor}")
    # no comm watchdog on these drives: the silent one holds its last target, still enabled
    assert cia(sim, "drive_yl")["cia402_state"] == "operation_enabled"
    sim.control.clear_faults()
    d.wait_status(lambda s: all(x["ok"] for x in s["devices"]), "devices answer again")
    d.post("/reset")
    d.wait_status(lambda s: s["state"] == "disabled" and not s["fault"], "reset")
    sim.control.wait_until(lambda s: s["devices"]["drive_yl"]["cia402_state"]
                           == "switch_on_disabled", 20.0, "the silent drive disabled after")
    enter_enabled(sim, d)
    assert not any(int(w["value"]) & 0x80 for n in DRIVES
                   for w in sim.control.writes(seq0, n) if w["field"] == "control")


def test_ap_mode_after_point_is_bumpless_and_the_drives_stay_enabled(
        rig: tuple[SimProcess, Any]) -> None:
    sim, start = rig
    d = start()
    enter_enabled(sim, d, "point")
    s0 = settle(sim, d, "point start")
    p0 = assert_one_point(s0)
    seq0 = int(sim.control.get("/writes?since=1000000000")["last_seq"])
    enter(d, "ap")  # switched while running
    s1 = settle(sim, d, "ap start")
    assert_stages(s1, s0)  # bumpless: the stages stay where they were
    turn(sim, d, wheel_x=1500, wheel_y=-800, foot=300)
    s2 = settle(sim, d, "ap moved")
    assert_stages(s2, PAIR.stages(p0 + np.array([1500 * MODEL_M, -800 * MODEL_M,
                                                 300 * FOOT_Z_M])))
    for n in DRIVES:  # no walk, no stop: only the new-setpoint handshake after the switch
        cws = {int(w["value"]) for w in sim.control.writes(seq0, n) if w["field"] == "control"}
        assert cws <= {0x2F, 0x3F}, (n, sorted(cws))
        assert cia(sim, n)["cia402_state"] == "operation_enabled"
