"""End to end, device health in /status: the drivers' counters per device (Modbus transactions,
errors by kind, retries, reconnects, last / p50 / p99 latency) and, on RTU, the theoretical wire
time per cycle beside the measured latency."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from drivers.bus import rtu_bits_per_char, rtu_wire_time_s
from hil_tests.conftest import SimProcess
from hil_tests.daemon_support import DaemonProcess
from hil_tests.daemon_support import daemon_factory as daemon_factory
from hil_tests.test_e2e_modes import scenario

pytestmark = pytest.mark.hil

#: one cycle's frames: FC04 of 7 input registers (request 8 bytes, reply 5 + 14) for the
#: encoders; FC23 writing 4 and reading 7 registers (request 13 + 8, reply 5 + 14) per stage
FRAME_BYTES = {"encoders": 8 + 19, "left_stage": 21 + 19, "right_stage": 21 + 19}


def _devices(st: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {d["name"]: d for d in st["devices"]}


def test_rtu_status_shows_driver_counters_and_wire_time_per_cycle(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
) -> None:
    sim = sim_factory(scenario())
    d = daemon_factory(sim, "rtu")
    bus = next(iter(sim.info["rtu"].values()))
    bits = rtu_bits_per_char(bus["bytesize"], bus["parity"], bus["stopbits"])
    expected_ms = {name: rtu_wire_time_s(n, bus["baudrate"], bits) * 1000.0
                   for name, n in FRAME_BYTES.items()}

    # a stage's comm watchdog is read back (one FC03 of one register: 8 + 7 bytes) once per
    # 128 exchanges (drivers/stage.py): in any window of whole cycles that adds at most one
    # such transaction per cycle on average, and on most windows a small fraction of it
    readback_ms = rtu_wire_time_s(8 + 7, bus["baudrate"], bits) * 1000.0

    def steady(st: dict[str, Any]) -> bool:  # disabled: the same frames every cycle
        devs = _devices(st)
        # (each device's driver counters are copied once per 150 cycles, in turn)
        if st["loop"]["cycles"] <= 200 or any(devs[n]["wire_ms_per_cycle"] is None
                                              or devs[n]["bus_transactions"] < 200
                                              for n in expected_ms):
            return False
        enc = devs["encoders"]["wire_ms_per_cycle"]
        return enc == pytest.approx(expected_ms["encoders"], rel=1e-6) and all(
            expected_ms[n] * (1 - 1e-6) <= devs[n]["wire_ms_per_cycle"]
            <= expected_ms[n] + readback_ms for n in ("left_stage", "right_stage"))

    st = d.wait_status(steady, "wire time per cycle of one exchange per device")
    for name, dev in _devices(st).items():
        assert dev["bus_transactions"] >= 200, (name, dev)
        assert dev["last_latency_ms"] > 0 and dev["p99_latency_ms"] >= dev["p50_latency_ms"] > 0
        # measured round trip >= the line time of the frames (the pty adds its own delays)
        assert dev["p50_latency_ms"] >= 0.5 * expected_ms[name], (name, dev)
        assert dev["reconnects"] >= 1 and isinstance(dev["errors_by_kind"], dict)


def test_tcp_status_counts_errors_by_kind_and_has_no_wire_time(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
) -> None:
    sim = sim_factory(scenario())
    d = daemon_factory(sim, "tcp")
    st = d.wait_status(lambda s: s["loop"]["cycles"] > 100
                       and all(x["p50_latency_ms"] is not None for x in s["devices"]),
                       "latencies")
    assert all(x["wire_ms_per_cycle"] is None for x in st["devices"])
    # one "device busy" exception reply: retried within the cycle's budget, no fault
    sim.control.inject(kind="exception", device="right", code=6, count=1)
    st = d.wait_status(lambda s: _devices(s)["right_stage"]["retries"] >= 1
                       and _devices(s)["right_stage"]["errors_by_kind"].get("exception", 0) >= 1,
                       "the busy reply counted and retried")
    assert st["state"] != "fault" and _devices(st)["right_stage"]["consecutive_errors"] == 0
    left0 = _devices(d.status())["left_stage"]["errors_by_kind"].get("timeout", 0)
    sim.control.inject(kind="no_response", device="right")
    st = d.wait_status(lambda s: s["state"] == "fault"
                       and _devices(s)["right_stage"]["errors_by_kind"].get("timeout", 0) >= 5,
                       "timeouts of the right stage counted")
    # the silence is booked on the silent device (the fault names it), not on the left stage on
    # its own bus; a loaded machine may make the simulator miss the left's 50 ms once meanwhile
    # (ridden through: 2 timeouts seen at 4 hogs), so a count, never "no timeout at all"
    assert "lost contact with right_stage" in st["fault"], st["fault"]
    left = _devices(st)["left_stage"]["errors_by_kind"].get("timeout", 0) - left0
    assert left < _devices(st)["right_stage"]["errors_by_kind"]["timeout"], (left, st["devices"])
