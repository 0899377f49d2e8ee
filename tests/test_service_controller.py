"""The control loop against an in-memory instrument: bumpless start, modes, faults, recording."""

from __future__ import annotations

import asyncio
import itertools
import math
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest

from drivers.profiles import CONTROL_ENABLE, CONTROL_STOP
from service.commands import (
    ApplyOrientation,
    CommandRejected,
    Enable,
    RecordPoint,
    Reset,
    SetMode,
    SetRecording,
    Stop,
)
from service.controller import Controller
from service.fake_instrument import FakeInstrument
from service.motion import FF_HOLD_S
from service.orientation_schema import ComparatorSpec, ContourSpec, OrientationModel
from service.store import PointStore, read_points_file
from solver.photo import Stereo
from tests.service_support import make_config, orientation_doc

TIMEOUT_S = 20.0


def _stereo() -> Stereo:
    return OrientationModel.model_validate(orientation_doc()).to_solver()


async def _until(pred: Callable[[], bool], what: str, timeout_s: float = TIMEOUT_S) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"timed out waiting for: {what}")


def cfg_trip_ms(ctl: Controller) -> float:
    return ctl.config.comm_loss_trip_s * 1000.0


def _place(inst: FakeInstrument, stereo: Stereo, x: float, y: float, z: float) -> None:
    inst.left.x_mm, inst.left.y_mm = stereo.left.project(x, y, z)
    inst.right.x_mm, inst.right.y_mm = stereo.right.project(x, y, z)


@pytest.fixture(params=[True, False], ids=["lookahead", "classic"])
async def rig(tmp_path: Path, request: pytest.FixtureRequest
              ) -> AsyncIterator[tuple[Controller, FakeInstrument, Stereo]]:
    """The controller on the fake instrument, with the limited moves in real time
    (loop.lookahead_ff, the default) and without (each step the limiter's own, dt capped at
    the nominal period)."""
    stereo = _stereo()
    inst = FakeInstrument()
    _place(inst, stereo, 460.0, 5.0, 100.0)
    store = PointStore(tmp_path / "s.sqlite")
    oid = store.save_orientation_sync(orientation_doc())
    cfg = make_config(tmp_path, rate_hz=500.0, initial_mode="point", auto_enable=True,
                      lookahead_ff=request.param)
    ctl = Controller(cfg, inst, store, stereo=stereo, orientation_id=oid)
    ctl.start()
    assert await asyncio.to_thread(ctl.wait_ready, TIMEOUT_S)
    try:
        yield ctl, inst, stereo
    finally:
        ctl.request_stop()
        await asyncio.to_thread(ctl.join, TIMEOUT_S)
        store.close()


async def test_bumpless_start_in_point_mode(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _stereo = rig
    start = (inst.left.x_mm, inst.left.y_mm, inst.right.x_mm, inst.right.y_mm)
    await _until(lambda: ctl.snapshot().loop.cycles > 20, "cycles")
    s = ctl.snapshot()
    assert s.state == "running" and s.mode == "point" and s.enabled
    assert s.model.valid
    assert s.model.x_m == pytest.approx(460.0, abs=1e-6)
    assert s.model.z_m == pytest.approx(100.0, abs=1e-6)
    # nothing moved: every setpoint written equals the start position
    for st, (x0, y0), key in ((inst.left, start[:2], "left_stage"),
                              (inst.right, start[2:], "right_stage")):
        assert st.watchdog_ms == getattr(ctl.config.devices, key).watchdog_ms > 0
        for _, x, y, _ in st.writes:
            assert x == pytest.approx(x0, abs=1e-9) and y == pytest.approx(y0, abs=1e-9)


async def test_wheels_and_foot_drive_both_stages_to_one_point(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, stereo = rig
    xl0 = inst.left.x_mm
    inst.encoders.wheel_x += 2000  # 2 mm of left image x at 1 um/count
    inst.encoders.foot += 500  # +5 m of Z at 1 cm/count
    await _until(lambda: abs(ctl.snapshot().model.z_m - 105.0) < 1e-9, "target moved")
    await _until(lambda: abs(inst.left.x_mm - (xl0 + 2.0)) < 1e-9
                 and ctl.snapshot().commanded == ctl.snapshot().target, "stage at target")
    s = ctl.snapshot()
    assert s.model.z_m == pytest.approx(105.0, abs=1e-9)
    xr, yr = stereo.right.project(s.model.x_m, s.model.y_m, s.model.z_m)
    xl, yl = stereo.left.project(s.model.x_m, s.model.y_m, s.model.z_m)
    assert (inst.left.x_mm, inst.left.y_mm) == pytest.approx((xl, yl), abs=1e-6)
    assert (inst.right.x_mm, inst.right.y_mm) == pytest.approx((xr, yr), abs=1e-6)


async def test_setpoint_steps_bounded_by_vmax(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    n0 = len(inst.left.writes)
    y0 = ctl.snapshot().target.yl_mm
    inst.encoders.wheel_y += 20000  # 20 mm: many cycles at 40 mm/s
    await _until(lambda: abs(ctl.snapshot().target.yl_mm - y0 - 20.0) < 1e-6, "target moved")
    await _until(lambda: ctl.snapshot().commanded == ctl.snapshot().target
                 and abs(ctl.snapshot().target.yl_mm - inst.left.y_mm) < 1e-9, "travel done")
    vmax = ctl.config.limits.vmax_mm_s
    w = inst.left.writes[n0:]
    steps = [abs(b[2] - a[2]) for a, b in itertools.pairwise(w)]
    if not ctl.config.loop.lookahead_ff:
        assert max(steps) <= vmax * ctl.period_s * (1 + 1e-9)
        assert max(steps) > 0.5 * vmax * ctl.period_s  # it did cruise at the limit
        return
    # in real time each step is the last feed-forward over the time since the last write:
    # the feed-forward within vmax, it did cruise at the limit, and no step is longer than
    # vmax for the drives' feed-forward hold (a stalled loop's longest continuation)
    ff = [abs(v[1]) for v in inst.left.velocities[n0:]]
    assert max(ff) <= vmax * (1 + 1e-9)
    assert max(ff) > 0.5 * vmax
    assert max(steps) <= vmax * FF_HOLD_S * (1 + 1e-9)


async def test_contour_mode_travels_to_zc_and_records_zc(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    res = await ctl.submit(SetMode("contour", ContourSpec(mode="contour", z_c_m=120.0),
                                   (("z_c_m", 120.0),)))
    assert "contour" in res.message
    await _until(lambda: ctl.snapshot().commanded == ctl.snapshot().target, "at Zc")
    for _ in range(3):
        inst.encoders.wheel_x += 300
        await _until(lambda: ctl.snapshot().commanded == ctl.snapshot().target, "moved")
        r = await ctl.submit(RecordPoint(label="c120"))
        assert r.data["point_id"] > 0
    pts = read_points_file(ctl.points.path)
    assert len(pts) == 3
    assert all(p.z_m == pytest.approx(120.0, abs=1e-9) and p.mode == "contour" for p in pts)
    assert all(p.orientation_id == ctl.orientation_id for p in pts)


async def test_encoder_loss_holds_the_setpoints_then_latches_and_stops(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await _until(lambda: ctl.snapshot().state == "running", "running")
    n_before = len(inst.left.writes)
    inst.encoders.fail = True
    await _until(lambda: ctl.snapshot().state == "fault", "fault")
    assert "lost contact with encoders" in ctl.snapshot().fault
    # the fault's snapshot can be published before that cycle's STOP write is booked (a busy
    # machine): wait for the STOP itself, then a few writes after it
    await _until(lambda: any(w[3] & CONTROL_STOP for w in inst.left.writes[n_before:]),
                 "a STOP write")
    first_stop = next(i for i, w in enumerate(inst.left.writes[n_before:])
                      if w[3] & CONTROL_STOP)
    await _until(lambda: len(inst.left.writes) > n_before + first_stop + 5, "writes")
    writes = inst.left.writes[n_before:]
    # ridden through until comm_loss_trip_ms: the silent cycles held the last setpoints (the
    # cycle in flight when the flag was set may still have read the encoders)
    held = writes[1:first_stop]
    assert held and len({(w[1], w[2]) for w in held}) == 1
    assert all(w[3] & CONTROL_STOP and not w[3] & CONTROL_ENABLE for w in writes[first_stop:])
    enc = next(d for d in ctl.snapshot().devices if d.name == "encoders")
    assert enc.missed >= len(held) and enc.missed_by_kind == (("disconnected", enc.missed),)
    assert enc.longest_silence_ms >= cfg_trip_ms(ctl)
    with pytest.raises(CommandRejected) as ei:
        await ctl.submit(SetMode("ap"))
    assert ei.value.http_status == 409
    with pytest.raises(CommandRejected, match="encoders not answering"):
        await ctl.submit(Reset())
    inst.encoders.fail = False
    await asyncio.sleep(0.05)
    assert ctl.snapshot().state == "fault"  # latched: stays faulted without a reset
    res = await ctl.submit(Reset())
    s = ctl.snapshot()  # the answer comes after the snapshot showing the reset
    assert s.seq >= res.seq and s.state == "disabled" and s.fault == ""
    await ctl.submit(Enable())
    await _until(lambda: ctl.snapshot().state == "running", "running again")


async def test_stage_alarm_and_following_error_fault(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await asyncio.sleep(0.1)  # past the start-up alarm grace
    inst.right.alarm_code = 4
    await _until(lambda: ctl.snapshot().state == "fault", "alarm fault")
    assert "right_stage alarm (code 4" in ctl.snapshot().fault
    await ctl.submit(Reset())  # the reset pulse clears the (fake) alarm
    await ctl.submit(Enable())
    await _until(lambda: ctl.snapshot().state == "running", "running")
    inst.left.instant, inst.left.speed_mm_s = False, 0.0  # a stuck axis
    inst.encoders.wheel_x += 5000
    await _until(lambda: ctl.snapshot().state == "fault", "following error")
    assert "following error" in ctl.snapshot().fault
    # on time, not cycles: the bound and how long it was exceeded, in ms
    assert "ms (limits.following_error_ms 200)" in ctl.snapshot().fault


async def test_stop_enable_and_mode_rejections(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await ctl.submit(Stop())
    await _until(lambda: ctl.snapshot().state == "disabled", "disabled")
    assert not ctl.snapshot().enabled
    inst.encoders.wheel_x += 3000  # turning the wheel while disabled moves nothing
    await asyncio.sleep(0.05)
    x_before = inst.left.x_mm
    await ctl.submit(Enable())  # bumpless: starts where the stages are
    await asyncio.sleep(0.05)
    assert inst.left.x_mm == pytest.approx(x_before, abs=1e-9)
    with pytest.raises(CommandRejected) as ei:
        await ctl.submit(SetMode("contour", ContourSpec(mode="contour", z_c_m=5000.0)))
    assert ei.value.http_status == 422  # above the cameras: impossible
    assert ctl.snapshot().mode == "point"
    with pytest.raises(CommandRejected, match="outside the stereo model") as ei:
        await ctl.submit(SetMode("contour", ContourSpec(mode="contour", z_c_m=-30000.0)))
    assert ei.value.http_status == 422  # far below: the rays barely intersect there
    with pytest.raises(CommandRejected) as ei:
        await ctl.submit(SetMode("nonsense"))
    assert ei.value.http_status == 422


async def test_orientation_swap_keeps_stages(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await _until(lambda: ctl.snapshot().state == "running", "running")
    doc = orientation_doc(dx_mm=1.0)
    oid = await ctl.points.save_orientation(doc)
    new = OrientationModel.model_validate(doc).to_solver()
    left_before = (inst.left.x_mm, inst.left.y_mm)
    await ctl.submit(ApplyOrientation(oid, new))
    await asyncio.sleep(0.05)
    assert ctl.snapshot().orientation_id == oid
    assert (inst.left.x_mm, inst.left.y_mm) == pytest.approx(left_before, abs=1e-9)
    assert ctl.points.latest_orientation()[0] == oid  # type: ignore[index]


async def test_time_recording_and_foot_switch(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    inst.encoders.foot_switch = True
    await _until(lambda: ctl.snapshot().recording.points_committed >= 1, "foot point")
    inst.encoders.foot_switch = False
    await ctl.submit(SetRecording(mode="time", interval_s=0.02, active=True, label="run",
                                  code="RD"))
    assert ctl.snapshot().recording.code == "RD"
    await _until(lambda: ctl.snapshot().recording.points_committed >= 6, "time points")
    await ctl.submit(SetRecording(mode="single"))
    pts = read_points_file(ctl.points.path)
    assert pts[0].trigger == "foot" and pts[0].code == ""
    assert {p.trigger for p in pts[1:]} == {"time"}
    assert all(p.label == "run" and p.code == "RD" for p in pts[1:])
    assert all(math.isfinite(p.x_m) for p in pts)


async def test_distance_recording_every_d_metres(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await ctl.submit(SetMode("ap"))
    await ctl.submit(SetRecording(mode="distance", distance_m=5.0, active=True, label="d"))
    for _ in range(10):
        inst.encoders.wheel_x += 200  # 2 m of model X per step at 1 cm/count
        await asyncio.sleep(0.02)
    await _until(lambda: ctl.snapshot().commanded == ctl.snapshot().target, "at rest")
    await ctl.submit(SetRecording(mode="single"))
    pts = [p for p in read_points_file(ctl.points.path) if p.trigger == "distance"]
    assert len(pts) >= 4
    gaps = [math.dist((a.x_m, a.y_m, a.z_m), (b.x_m, b.y_m, b.z_m))
            for a, b in itertools.pairwise(pts)]
    assert all(g >= 5.0 - 1e-9 for g in gaps)


async def test_a_stalled_period_is_a_safe_stop_once_armed(tmp_path: Path) -> None:
    stereo = _stereo()
    inst = FakeInstrument()
    _place(inst, stereo, 460.0, 5.0, 100.0)
    store = PointStore(tmp_path / "s.sqlite")
    cfg = make_config(tmp_path, rate_hz=500.0, initial_mode="point", auto_enable=True,
                      max_period_ms=50.0)
    ctl = Controller(cfg, inst, store, stereo=stereo)
    ctl.start()
    try:
        assert await asyncio.to_thread(ctl.wait_ready, TIMEOUT_S)
        await _until(lambda: ctl.snapshot().state == "running", "running")
        slow = inst.left.exchange
        stall = {"s": 0.08}

        async def late(*a: object) -> object:
            await asyncio.sleep(stall["s"])  # every period longer than max_period_ms
            return await slow(*a)  # type: ignore[arg-type]

        inst.left.exchange = late  # type: ignore[method-assign]
        # start-up (not armed): long periods and overruns are counted, not a fault
        await _until(lambda: ctl.snapshot().loop.longest_period_ms > 50.0
                     and ctl.snapshot().loop.overruns > 3, "long periods counted")
        assert ctl.snapshot().state == "running"
        ctl.arm_period_trip()
        await _until(lambda: ctl.snapshot().state == "fault", "period fault")
        assert "cycle period" in ctl.snapshot().fault
        assert "max_period_ms 50" in ctl.snapshot().fault
        # the STOP goes out with the exchange issued by the cycle that shows the fault; once it
        # was delivered (and the fault recorded) the snapshot says the fault is safe
        await _until(lambda: ctl.snapshot().fault_safe, "STOP delivered")
        assert inst.left.writes[-1][3] & CONTROL_STOP
        assert ctl.healthy()  # safe: the systemd pings go on though the periods stay long
    finally:
        ctl.request_stop()
        await asyncio.to_thread(ctl.join, TIMEOUT_S)
        store.close()


async def test_comparator_without_hold_keeps_the_other_stage(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    right = (inst.right.x_mm, inst.right.y_mm)
    await ctl.submit(SetMode("comparator", ComparatorSpec(mode="comparator", photo="left")))
    inst.encoders.wheel_x += 1000
    await _until(lambda: ctl.snapshot().commanded == ctl.snapshot().target
                 and ctl.snapshot().mode == "comparator" and not ctl.snapshot().model.valid,
                 "comparator at rest")
    await asyncio.sleep(0.05)
    assert (inst.right.x_mm, inst.right.y_mm) == pytest.approx(right, abs=1e-9)


async def test_a_bug_in_a_mode_step_latches_a_fault_and_stops(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await _until(lambda: ctl.snapshot().state == "running", "running")

    class Broken:
        name = "point"
        known_names = ("xl_mm", "yl_mm", "z_m")

        def step(self, stereo: object, known: tuple[float, ...]) -> object:
            return 1 / 0

        def known_from(self, stereo: object, current: object) -> tuple[float, ...]:
            return (0.0, 0.0, 0.0)

    ctl._mode = Broken()  # white box: simulate a solver bug inside the running loop
    inst.encoders.wheel_x += 10
    await _until(lambda: ctl.snapshot().state == "fault", "fault")
    assert "ZeroDivisionError" in ctl.snapshot().fault
    n = len(inst.left.writes)
    await _until(lambda: len(inst.left.writes) > n + 3, "still cycling")
    assert inst.left.writes[-1][3] & CONTROL_STOP


async def test_a_missed_stage_exchange_holds_the_setpoints(
    rig: tuple[Controller, FakeInstrument, Stereo],
) -> None:
    ctl, inst, _ = rig
    await _until(lambda: ctl.snapshot().state == "running", "running")
    real = inst.right.exchange
    missed = {"n": 0}
    step = ctl.config.limits.vmax_mm_s * ctl.period_s

    async def flaky(*a: object) -> object:
        last = inst.right.writes[-1][1] if inst.right.writes else a[0]
        cruising = abs(float(a[0]) - float(last)) > 0.5 * step  # type: ignore[arg-type]
        if missed["n"] < 1 and cruising:  # one lost exchange while moving fast
            missed["n"] += 1
            from drivers.errors import ModbusTimeout

            raise ModbusTimeout("lost (fake)", device="right_stage")
        return await real(*a)  # type: ignore[arg-type]

    inst.right.exchange = flaky  # type: ignore[method-assign]
    n0 = len(inst.left.writes)
    inst.encoders.wheel_x += 20000
    await _until(lambda: missed["n"] == 1 and ctl.snapshot().commanded == ctl.snapshot().target
                 and len(inst.left.writes) > n0 + 10, "travelled with one lost exchange")
    assert ctl.snapshot().state == "running"  # one lost exchange is not a lost contact
    step_max = ctl.config.limits.vmax_mm_s * ctl.period_s * (1 + 1e-9)
    t0 = inst.left.writes[n0][0]
    if not ctl.config.loop.lookahead_ff:
        for st in (inst.left, inst.right):
            w = [x for x in st.writes if x[0] >= t0]
            assert all(abs(b[1] - a[1]) <= step_max for a, b in itertools.pairwise(w))
        return
    # in real time: the held cycle repeats the setpoints (without feed-forward; the left
    # stage, which got every write, shows the repeat), and the write after it is the limiter's
    # own step from them, not a continuation of the drives' references at the last
    # feed-forward (they stopped at the held setpoints)
    w = [x for x in inst.left.writes if x[0] >= t0]
    held = [i for i in range(2, len(w) - 1)
            if w[i][1:3] == w[i - 1][1:3] and w[i - 1][1:3] != w[i - 2][1:3]]
    assert held, "no held cycle while moving"
    assert all(abs(w[i + 1][1] - w[i][1]) <= step_max for i in held)


def test_next_cycle_start_fixed_rate_resynchronises_after_an_overrun() -> None:
    from service.controller import next_cycle_start

    p = 0.25  # binary fractions: the arithmetic is exact
    # on time: the next slot of the grid, also after a late wake-up within the slot
    assert next_cycle_start(10.0, 10.0, 10.125, p, False, 0.1) == (10.25, False)
    assert next_cycle_start(10.0, 10.0625, 10.1875, p, False, 0.1) == (10.25, False)
    # ended after the next slot: an overrun, and the grid restarts at the end (no burst)
    assert next_cycle_start(10.0, 10.0, 10.375, p, False, 0.1) == (10.375, True)
    assert next_cycle_start(10.375, 10.375, 10.5, p, False, 0.1) == (10.625, False)


def test_next_cycle_start_free_running() -> None:
    from service.controller import next_cycle_start

    # RTU: at most the ceiling's rate after the start; an overrun only past max_free_s
    assert next_cycle_start(0.0, 5.0, 5.02, 0.01, True, 0.1) == (5.01, False)
    assert next_cycle_start(0.0, 5.0, 5.2, 0.01, True, 0.1) == (5.01, True)


def test_cycle_dt_fixed_rate_is_capped_at_the_period() -> None:
    from service.controller import cycle_dt

    assert cycle_dt(0.003, 0.004, 0.004, False, 0.1) == (0.003, 0.004)
    assert cycle_dt(0.5, 0.004, 0.004, False, 0.1) == (0.004, 0.004)  # a stall: one period


def test_cycle_dt_free_running_follows_the_bus_bound_period_but_not_a_stall() -> None:
    """RTU: a loop the bus holds at 30 ms (ceiling 10 ms) gets dt = 30 ms once the typical
    period has settled (the limiter's vmax / amax in real time); one stalled cycle of 90 ms
    gets no more than the typical period; the typical period stays within [ceiling, max]."""
    from service.controller import cycle_dt

    typ = 0.01
    for _ in range(400):
        dt, typ = cycle_dt(0.03, typ, 0.01, True, 0.1)
    assert typ == pytest.approx(0.03, abs=1e-9) and dt == pytest.approx(0.03, abs=1e-9)
    dt, typ2 = cycle_dt(0.09, typ, 0.01, True, 0.1)
    assert dt == pytest.approx(typ2) and dt < 0.034  # the stall: about the typical period
    for _ in range(400):
        _, typ = cycle_dt(0.5, typ, 0.01, True, 0.1)  # a very slow loop: at most max_free_s
    assert typ == pytest.approx(0.1, abs=1e-6)
    for _ in range(400):
        dt, typ = cycle_dt(0.002, typ, 0.01, True, 0.1)  # faster than the ceiling: its period
    assert typ == pytest.approx(0.01, abs=1e-6) and dt == 0.002
