"""End to end, faults, on the shipped defaults: a device silent for ever latches a fault and STOP
reaches the other stages within comm_loss_trip_ms plus one cycle (TCP and shared RTU), latched
until reset; a drive alarm found at start latches (never cleared unseen), a comm-watchdog alarm
after SIGKILL is cleared and logged; a SIGKILLed daemon leaves the stages stopping by their comm
watchdog; SIGKILL while recording loses no acknowledged point; SIGTERM stops the stages,
flushes the store and exits 0 (systemd notify)."""

from __future__ import annotations

import json
import math
import socket
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil_tests.conftest import SimProcess
from hil_tests.daemon_support import DaemonProcess
from hil_tests.daemon_support import daemon_factory as daemon_factory
from hil_tests.test_e2e_modes import orientation, scenario

pytestmark = pytest.mark.hil

STOP_BIT, ENABLE_BIT = 0x0004, 0x0001
ALARM_COMM_WATCHDOG = 1


def _running(sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
             tmp_path: Path, transport: str = "tcp", env: dict[str, str] | None = None,
             **sections: Any) -> tuple[SimProcess, DaemonProcess]:
    sim = sim_factory(scenario())
    ori = tmp_path / "orientation.json"
    ori.write_text(json.dumps(orientation()))
    d = daemon_factory(sim, transport, env=env,
                       loop={"initial_mode": "point", "auto_enable": True},
                       orientation={"initial_file": str(ori)}, **sections)
    d.wait_status(lambda s: s["state"] == "running" and s["mode"] == "point", "running")
    return sim, d


def _last_write_seq(sim: SimProcess) -> int:
    return int(sim.control.get("/writes?since=1000000000")["last_seq"])


def _turn(sim: SimProcess, channel: str, delta: int) -> None:
    now = int(sim.control.device("encoders")["channels"][channel]["counts"])
    sim.control.set_counts("encoders", channel, now + delta)


def _stopped(sim: SimProcess) -> bool:
    st = sim.control.state()["devices"]
    return all(not st[n]["axes"][a]["moving"] for n in ("left", "right") for a in ("x", "y"))


@pytest.mark.parametrize(("transport", "device", "survivor"),
                         [("tcp", "encoders", "left"), ("tcp", "left", "right"),
                          ("rtu", "encoders", "right"), ("rtu", "right", "left")])
def test_a_device_silent_for_ever_latches_and_stop_reaches_the_others(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path, transport: str, device: str, survivor: str,
) -> None:
    """On the shipped defaults: a device silent for ever is ridden through (the setpoints
    held) until comm_loss_trip_ms, then latches a fault naming it (on the shared RTU bus a silent
    stage is blamed, not the encoders whose time it used), and STOP reaches the other stages
    within comm_loss_trip_ms plus one cycle: asserted from the simulator's write log as an
    order of events and a count of cycles, never by timing."""
    sim, d = _running(sim_factory, daemon_factory, tmp_path, transport)
    # the operator turns the wheel: before the fault every cycle writes new setpoints
    sim.control.set_operator("encoders", "wheel_x", {"kind": "constant", "rate_counts_s": 2000})
    sim.control.wait_until(lambda s: s["devices"]["left"]["axes"]["x"]["moving"], 20.0,
                           "moving")
    seq0 = _last_write_seq(sim)
    fault = sim.control.inject(kind="no_response", device=device)
    st = d.wait_status(lambda s: s["state"] == "fault", "latched fault")
    dev_name = {"encoders": "encoders", "left": "left_stage", "right": "right_stage"}[device]
    assert f"lost contact with {dev_name}" in st["fault"], st["fault"]
    assert st["enabled"] is False
    # it tripped on time: the silence it reports is at least comm_loss_trip_ms
    trip_ms = st["loop"]["comm_loss_trip_ms"]
    silence_ms = float(st["fault"].split("no answer for ")[1].split(" ms")[0])
    assert silence_ms >= trip_ms - 0.5
    silent = next(x for x in st["devices"] if x["name"] == dev_name)
    assert silent["missed"] >= 1
    if transport == "rtu" and device != "encoders":
        enc = next(x for x in st["devices"] if x["name"] == "encoders")
        assert "lost contact with encoders" not in st["fault"] and enc["missed"] <= 2
    sim.control.set_operator("encoders", "wheel_x", {"kind": "hold"})
    sim.control.wait_until(lambda _s: any(
        w["field"] == "control" and int(w["value"]) & STOP_BIT
        for w in sim.control.writes(seq0, survivor)), 20.0, "STOP written")
    writes = sim.control.writes(seq0, survivor)
    first_stop = next(i for i, w in enumerate(writes)
                      if w["field"] == "control" and int(w["value"]) & STOP_BIT)
    # the silence began at the fault's start on the simulator's clock, not when the inject
    # request returned (a busy machine runs several cycles in between, each moving)
    start_s = next(f["start_s"] for f in sim.control.faults()["active"] if f["id"] == fault["id"])
    setpoints = [w["value"] for w in writes[:first_stop]
                 if w["field"] == "setpoint_x" and w["t_s"] >= start_s]
    # the survivor's exchanges between the silence and the STOP: one per cycle. The first two
    # may still carry moving setpoints (in flight, or read before the fault took effect); then
    # the setpoints stand (held) until the STOP
    assert len(set(setpoints[2:])) <= 1, setpoints
    # within comm_loss_trip_ms plus one cycle: cycles never start closer than the nominal
    # period, so that time holds at most trip / period + 1 cycles (+ the two above)
    period_ms = st["loop"]["nominal_period_ms"]
    assert len(setpoints) <= math.ceil(trip_ms / period_ms) + 1 + 2, (len(setpoints), trip_ms)
    later_control = [int(w["value"]) for w in writes[first_stop:] if w["field"] == "control"]
    assert all(c & STOP_BIT for c in later_control)
    assert all(w["t_s"] >= start_s for w in writes[first_stop:])  # after the silence began
    sim.control.wait_until(lambda _s: _stopped(sim), 20.0, "stages at rest")
    # latched: commands refused while faulted, and a reset with the link still down is refused
    status, body = d.request("PUT", "/mode", {"mode": "ap"})
    assert status == 409 and "reset first" in body["detail"]
    status, body = d.request("POST", "/reset")
    assert status == 409 and "not answering" in body["detail"]
    sim.control.clear_faults()
    time.sleep(0.3)
    assert d.status()["state"] == "fault"  # still latched without an explicit reset
    d.wait_status(lambda s: all(x["ok"] for x in s["devices"]), "devices answer again")
    d.post("/reset")
    d.wait_status(lambda s: s["state"] == "disabled" and not s["fault"], "reset")
    d.post("/enable")
    d.wait_status(lambda s: s["state"] == "running", "running again")
    x0 = sim.control.stage("left")["axes"]["x"]["pos_mm"]
    _turn(sim, "wheel_x", 1000)  # 1 mm of left image x
    sim.control.wait_until(lambda s: abs(s["devices"]["left"]["axes"]["x"]["pos_mm"] - x0 - 1.0)
                           < 1e-3 and _stopped(sim), 20.0, "left stage follows the wheel again")


def test_a_drive_alarm_raised_while_the_daemon_is_down_latches_until_reset(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path,
) -> None:
    """A drive fault (code 4) found at start is never cleared unseen: the daemon reads the
    alarm codes before any reset pulse and latches a fault naming the device, the axis and
    the code; nothing moves and the alarm stays until an authenticated POST /reset."""
    sim, d = _running(sim_factory, daemon_factory, tmp_path)
    assert d.terminate() == 0
    # no writes any more: the stages' comm watchdogs run out (code 1), then the left drive
    # faults (code 4) while the daemon is down
    sim.control.wait_until(lambda s: all(s["devices"][n]["alarm_code"] == ALARM_COMM_WATCHDOG
                                         for n in ("left", "right")), 20.0, "watchdog alarms")
    sim.control.alarm("left", code=4)
    pos0 = {n: sim.control.stage(n)["axes"]["x"]["pos_mm"] for n in ("left", "right")}
    seq0 = _last_write_seq(sim)
    # the same config comes up running without an alarm (initial mode point, auto-enable)
    restart = {"state_dir": str(d.state_dir), "loop": {"initial_mode": "point",
                                                       "auto_enable": True}}
    d2 = daemon_factory(sim, "tcp", **restart)
    st = d2.wait_status(lambda s: s["loop"]["cycles"] > 50, "restarted daemon cycling")
    assert st["state"] == "fault" and not st["fault_restored"] and st["enabled"] is False
    assert "left_stage alarm at start (axis x and y, code 4" in st["fault"], st["fault"]
    # recorded like every latched fault: a restart comes up in it
    assert sim.control.stage("left")["alarm_code"] == 4  # not cleared
    controls = [int(w["value"]) for n in ("left", "right")
                for w in sim.control.writes(seq0, n) if w["field"] == "control"]
    assert controls and all(c == STOP_BIT for c in controls), controls  # no reset, no enable
    status, body = d2.request("POST", "/enable")
    assert status == 409 and "reset first" in body["detail"]
    status, _ = d2.request("POST", "/reset", auth=False)
    assert status == 401
    assert sim.control.stage("left")["alarm_code"] == 4
    assert {n: sim.control.stage(n)["axes"]["x"]["pos_mm"] for n in ("left", "right")} == pos0
    d2.kill()
    d3 = daemon_factory(sim, "tcp", **restart)
    st3 = d3.wait_status(lambda s: s["loop"]["cycles"] > 50, "second restart cycling")
    assert st3["state"] == "fault" and st3["fault"] == st["fault"] and st3["fault_restored"]
    assert sim.control.stage("left")["alarm_code"] == 4
    d3.post("/reset")  # the operator's reset gives the alarm-reset pulse
    d3.wait_status(lambda s: s["state"] == "disabled" and not s["fault"], "reset")
    sim.control.wait_until(lambda s: all(s["devices"][n]["alarm_code"] == 0
                                         for n in ("left", "right")), 20.0, "alarms cleared")
    d3.put("/mode", {"mode": "point"})
    d3.post("/enable")
    d3.wait_status(lambda s: s["state"] == "running", "running after the reset")


def test_a_latched_fault_survives_sigkill_and_restart_until_reset(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path,
) -> None:
    """systemd restarts a faulted daemon whose pings stopped; the restart must not clear the
    latch: the fault is recorded in the state directory and only POST /reset clears it."""
    sim, d = _running(sim_factory, daemon_factory, tmp_path)
    sim.control.inject(kind="no_response", device="left")
    st = d.wait_status(lambda s: s["state"] == "fault" and s["fault_safe"],
                       "latched fault, recorded and safe")
    reason = st["fault"]
    assert "lost contact with left_stage" in reason and not st["fault_restored"]
    d.kill()
    sim.control.clear_faults()
    seq0 = _last_write_seq(sim)
    # the same config would come up running (initial mode point, auto-enable) without the latch
    restart = {"state_dir": str(d.state_dir),
               "loop": {"initial_mode": "point", "auto_enable": True}}
    d2 = daemon_factory(sim, "tcp", **restart)
    st2 = d2.wait_status(lambda s: s["loop"]["cycles"] > 50, "restarted daemon cycling")
    assert st2["state"] == "fault" and st2["fault"] == reason and st2["fault_restored"]
    assert st2["fault_t_wall_s"] == st["fault_t_wall_s"] and st2["fault_seq"] == st["fault_seq"]
    assert st2["enabled"] is False and st2["mode"] == "disabled"
    controls = [int(w["value"]) for name in ("left", "right")
                for w in sim.control.writes(seq0, name) if w["field"] == "control"]
    assert controls and all(c & STOP_BIT and not c & ENABLE_BIT for c in controls), controls
    assert not any(sim.control.stage(name)["enabled"] for name in ("left", "right"))
    status, body = d2.request("POST", "/enable")
    assert status == 409 and "reset first" in body["detail"]
    d2.post("/reset")
    d2.wait_status(lambda s: s["state"] == "disabled" and not s["fault"], "reset")
    d2.put("/mode", {"mode": "point"})
    d2.post("/enable")
    d2.wait_status(lambda s: s["state"] == "running", "running after the reset")
    # once reset, a restart comes up clean (and runs, as configured)
    d2.kill()
    d3 = daemon_factory(sim, "tcp", **restart)
    st3 = d3.wait_status(lambda s: s["state"] == "running", "clean restart running")
    assert st3["fault"] == "" and not st3["fault_restored"]


def test_sigkill_leaves_stages_stopping_by_their_watchdog(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path,
) -> None:
    sim, d = _running(sim_factory, daemon_factory, tmp_path)
    for name, key in (("left", "left_stage"), ("right", "right_stage")):
        wd = d.config["devices"][key]["watchdog_ms"]
        assert wd > 0 and sim.control.stage(name)["watchdog_ms"] == wd  # configured at start
    # keep the wheel turning so the setpoints change all the time
    sim.control.set_operator("encoders", "wheel_x", {"kind": "constant", "rate_counts_s": 8000})
    sim.control.wait_until(lambda s: s["devices"]["left"]["axes"]["x"]["moving"], 20.0, "moving")
    d.kill()
    st = sim.control.wait_until(
        lambda s: all(s["devices"][n]["alarm_code"] == ALARM_COMM_WATCHDOG
                      for n in ("left", "right")), 20.0, "comm watchdog alarm on both stages")
    assert not st["devices"]["left"]["enabled"] or st["devices"]["left"]["alarm_code"]
    sim.control.wait_until(lambda _s: _stopped(sim), 20.0, "stages stopped")
    x1 = sim.control.stage("left")["axes"]["x"]["pos_mm"]
    time.sleep(0.2)
    assert sim.control.stage("left")["axes"]["x"]["pos_mm"] == x1  # stays stopped
    # a restarted daemon (systemd Restart=) clears the watchdog alarm at start, restores the
    # orientation from its store (no initial file) and resumes bumplessly where the stages stopped
    sim.control.set_operator("encoders", "wheel_x", {"kind": "hold"})
    d2 = daemon_factory(sim, "tcp", state_dir=str(d.state_dir),
                        loop={"initial_mode": "point", "auto_enable": True})
    st2 = d2.wait_status(lambda s: s["state"] == "running" and s["loop"]["cycles"] > 50,
                         "restarted daemon running")
    assert st2["fault"] == "" and st2["orientation_id"] == 1
    for name, key in (("left", "left_stage"), ("right", "right_stage")):
        assert sim.control.stage(name)["alarm_code"] == 0
        # cleared, and said so: the device and the code
        assert f"{key}: comm-watchdog alarm (code 1) found at start, cleared" in d2.log()
    assert sim.control.stage("left")["axes"]["x"]["pos_mm"] == pytest.approx(x1, abs=1e-4)


def test_sigkill_while_recording_loses_no_acknowledged_point(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path,
) -> None:
    sim, d = _running(sim_factory, daemon_factory, tmp_path)
    sim.control.set_operator("encoders", "wheel_x", {"kind": "constant", "rate_counts_s": 3000})
    d.put("/recording", {"mode": "time", "interval_s": 0.01, "active": True, "label": "stream"})
    acked: list[tuple[int, str]] = []
    stop = threading.Event()

    def record(worker: int) -> None:
        k = 0
        while not stop.is_set():
            label = f"w{worker}-{k}"
            try:
                status, body = d.request("POST", "/points", {"label": label}, timeout_s=5.0)
            except OSError:
                return  # the daemon is gone
            if status == 200:
                acked.append((body["data"]["point_id"], label))
            k += 1

    threads = [threading.Thread(target=record, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    st = d.wait_status(lambda s: s["recording"]["points_committed"] >= 60
                       and len(acked) >= 10, "points streaming")
    d.kill()
    stop.set()
    for t in threads:
        t.join(10)
    assert len(acked) >= 5
    conn = sqlite3.connect(f"file:{d.db_path}?mode=ro", uri=True)
    rows = dict(conn.execute("SELECT id, label FROM points").fetchall())
    conn.close()
    missing = [(pid, label) for pid, label in acked if rows.get(pid) != label]
    assert not missing, f"acknowledged points lost after SIGKILL: {missing[:10]}"
    assert len(rows) >= st["recording"]["points_committed"]  # every commit the loop saw
    assert any(v == "stream" for v in rows.values())  # the time-triggered run recorded too


def test_sigterm_stops_flushes_and_exits_0_with_systemd_notify(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path,
) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"dsplotter-test-{time.monotonic_ns()}"
    sock.bind("\0" + name)
    sock.settimeout(0.1)
    msgs: list[tuple[float, str]] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                msgs.append((time.monotonic(), sock.recv(4096).decode()))
            except TimeoutError:
                continue
            except OSError:
                return

    th = threading.Thread(target=listen)
    th.start()
    try:
        sim, d = _running(sim_factory, daemon_factory, tmp_path,
                          env={"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "200000"})
        pid = d.post("/points", {"label": "before-term"})["data"]["point_id"]
        _turn(sim, "wheel_x", 4000)
        end = time.monotonic() + 20
        while time.monotonic() < end and sum("WATCHDOG=1" in m for _, m in msgs) < 3:
            time.sleep(0.05)
        # an encoder fault with both stages answering: safe at once (recorded, STOP reached
        # both stages), so the keep-alive goes on while it stays latched (docs/service.md)
        sim.control.inject(kind="no_response", device="encoders")
        d.wait_status(lambda s: s["state"] == "fault", "fault")

        def pinged_while_faulted() -> bool:
            texts = [m for _, m in msgs]
            i0 = next((i for i, m in enumerate(texts) if m.startswith("STATUS=fault")), None)
            return i0 is not None and any("WATCHDOG=1" in m for m in texts[i0:])

        # until a keep-alive came during the latched fault (was a fixed 0.6 s: a starved daemon
        # may not ping within it); a generous bound, not a timing
        end = time.monotonic() + 60
        while not pinged_while_faulted() and time.monotonic() < end:
            time.sleep(0.05)
        sim.control.clear_faults()
        d.wait_status(lambda s: all(x["ok"] for x in s["devices"]), "devices back")
        marker = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        marker.sendto(b"TEST=before-reset", "\0" + name)  # orders the reset among the datagrams
        marker.close()
        d.post("/reset")
        code = d.terminate()
        assert code == 0, d.log()[-2000:]
    finally:
        done.set()
        th.join(5)
        sock.close()
    texts = [m for _, m in msgs]
    assert any("READY=1" in m for m in texts)
    assert sum("WATCHDOG=1" in m for m in texts) >= 3
    assert any(m.startswith("STATUS=running, mode point") for m in texts)
    assert any("STATUS=fault" in m for m in texts)
    assert "STOPPING=1" in texts[-1] or any("STOPPING=1" in m for m in texts[-3:])
    # the keep-alive went on through the safe latched fault (waited for above, at 0.1 s a ping):
    # datagrams keep their order, so WATCHDOG=1 lies between STATUS=fault and the test's marker
    # (hil_tests/test_notify.py checks that an unsafe fault stops it)
    i0 = next(i for i, m in enumerate(texts) if m.startswith("STATUS=fault"))
    i1 = texts.index("TEST=before-reset")
    assert i0 < i1
    assert [m for m in texts[i0:i1] if "WATCHDOG=1" in m], texts[i0 - 2:i1 + 2]
    # stages: STOP written last, enable off
    last_ctrl = [int(w["value"]) for w in sim.control.writes(0, "left") if w["field"] == "control"]
    assert last_ctrl and last_ctrl[-1] & STOP_BIT and not last_ctrl[-1] & ENABLE_BIT
    conn = sqlite3.connect(f"file:{d.db_path}?mode=ro", uri=True)
    assert conn.execute("SELECT label FROM points WHERE id = ?", (pid,)).fetchone() == (
        "before-term",)
    conn.close()


def test_stage_alarm_and_following_error_are_faults(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
    tmp_path: Path,
) -> None:
    sc = scenario()
    sc["devices"]["left"]["axes"]["x"]["v_max_mm_s"] = 2.0  # a sluggish axis: it cannot follow
    sim = sim_factory(sc)
    ori = tmp_path / "orientation.json"
    ori.write_text(json.dumps(orientation()))
    d = daemon_factory(sim, "tcp", loop={"initial_mode": "point", "auto_enable": True},
                       orientation={"initial_file": str(ori)})
    d.wait_status(lambda s: s["state"] == "running", "running")
    # an alarm raised by the drive itself
    sim.control.alarm("right", code=4)
    st = d.wait_status(lambda s: s["state"] == "fault", "alarm fault")
    assert "right_stage alarm (code 4" in st["fault"]
    d.post("/reset")  # the alarm-reset pulse clears the drive's alarm
    d.wait_status(lambda s: s["state"] == "disabled" and not s["fault"], "reset")
    d.post("/enable")
    d.wait_status(lambda s: s["state"] == "running", "running again")
    assert sim.control.stage("right")["alarm_code"] == 0
    # the setpoints run away from the sluggish axis: following error beyond 1 mm
    _turn(sim, "wheel_x", 20000)
    st = d.wait_status(lambda s: s["state"] == "fault", "following error fault")
    assert "following error" in st["fault"]
    assert "ms (limits.following_error_ms 200)" in st["fault"], st["fault"]  # time, not cycles
    sim.control.wait_until(lambda _s: _stopped(sim), 30.0, "stages stopped")
