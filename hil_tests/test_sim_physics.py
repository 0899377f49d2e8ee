"""Stage dynamics and the comm watchdog, on simulated time (World.advance), no wall clock."""

from __future__ import annotations

import itertools
import math

import pytest

from drivers.profiles import (
    ALARM_COMM_WATCHDOG,
    CONTROL_ALARM_RESET,
    CONTROL_ENABLE,
    CONTROL_STOP,
    STATUS_ALARM,
    STATUS_ENABLED,
    STATUS_IN_POSITION,
    STATUS_LIMIT_POS,
    STATUS_MOVING,
)
from drivers.registers import decode, encode
from hil_tests.sim.devices import StageModel
from hil_tests.sim.physics import AxisPhysics
from hil_tests.sim.scenario import parse_scenario
from hil_tests.sim.world import World


def _world(**stage: object) -> World:
    sc = parse_scenario({"devices": {
        "left": {"kind": "stage", "tcp_port": 0, **stage},
        "encoders": {"kind": "encoder", "tcp_port": 0},
    }})
    return World(sc, clock=lambda: 0.0)


def _write(world: World, field: str, value: float) -> None:
    st = world.devices["left"]
    spec = st.rmap[field]
    regs = encode(spec, value)
    code = st.write(16, spec.address, regs, world.time_s, transport="test", log=world.log_write)
    assert code is None


def _read(world: World, field: str) -> float:
    st = world.devices["left"]
    spec = st.rmap[field]
    return decode(spec, st.registers_of(field))


def _trace(world: World, seconds: float) -> list[tuple[float, float, float]]:
    """(t, pos, vel) of axis x at every physics step for ``seconds`` of simulated time."""
    st = world.devices["left"]
    assert isinstance(st, StageModel)
    out = []
    n = round(seconds / world.dt_s)
    for _ in range(n):
        world.advance(world.time_s + world.dt_s)
        ax = st.axes["x"].phys
        out.append((world.time_s, ax.pos_mm, ax.vel_mm_s))
    return out


@pytest.mark.parametrize("target_mm", [40.0, 0.37, -12.5, 0.0004])
def test_axis_respects_velocity_and_acceleration_limits(target_mm: float) -> None:
    ax = AxisPhysics(v_max_mm_s=50.0, a_max_mm_s2=500.0)
    dt = 1e-3
    v_prev, peak_v, peak_a = 0.0, 0.0, 0.0
    for _ in range(5000):
        ax.step(target_mm, dt)
        peak_v = max(peak_v, abs(ax.vel_mm_s))
        peak_a = max(peak_a, abs(ax.vel_mm_s - v_prev) / dt)
        v_prev = ax.vel_mm_s
        # never beyond the target (no overshoot past it, in the direction of travel)
        assert (ax.pos_mm - target_mm) * (1 if target_mm > 0 else -1) <= 1e-12
    assert peak_v <= 50.0 * (1 + 1e-12)
    assert peak_a <= 500.0 * (1 + 1e-9)
    assert ax.pos_mm == target_mm and ax.vel_mm_s == 0.0


def test_long_move_reaches_cruise_speed_and_takes_trapezoid_time() -> None:
    ax = AxisPhysics(v_max_mm_s=50.0, a_max_mm_s2=500.0)
    dt, steps = 1e-3, 0
    while not (ax.pos_mm == 100.0 and ax.vel_mm_s == 0.0):
        ax.step(100.0, dt)
        steps += 1
        assert steps < 10000
    # trapezoid: 0.1 s ramp up + 1.9 s cruise + 0.1 s ramp down = 2.1 s of simulated time
    assert steps * dt == pytest.approx(2.1, abs=0.01)


def test_travel_limit_refuses_to_move_past_and_flags() -> None:
    w = _world(axes={"x": {"max_mm": 5.0, "min_mm": -5.0}}, enabled=True)
    _write(w, "setpoint_x", 20.0)
    _trace(w, 1.0)
    st = w.devices["left"]
    assert isinstance(st, StageModel)
    assert st.axes["x"].phys.pos_mm == 5.0
    status = int(_read(w, "status_x"))
    assert status & STATUS_LIMIT_POS
    assert not status & STATUS_IN_POSITION
    assert _read(w, "actual_x") == pytest.approx(5.0)


@pytest.mark.parametrize("drive", ["profile", "position-loop"])
def test_stage_follows_setpoint_through_registers_with_configured_limits(drive: str) -> None:
    w = _world(axes={"x": {"v_max_mm_s": 20.0, "a_max_mm_s2": 100.0, "drive": drive}})
    _write(w, "setpoint_x", 10.0)
    _write(w, "control", CONTROL_ENABLE)
    # the profile is at rest after 1.2 s; the linear loop overshoots this jump by ~1.5 mm
    # (20²/200 - 20/40) under its torque limit and is back at rest after ~1.55 s
    trace = _trace(w, 2.0)
    vels = [v for _, _, v in trace]
    assert max(vels) == pytest.approx(20.0)
    accs = [abs(b - a) / w.dt_s for a, b in zip([0.0, *vels], vels, strict=False)]
    assert max(accs) <= 100.0 * (1 + 1e-9)
    assert _read(w, "actual_x") == pytest.approx(10.0)
    status = int(_read(w, "status_x"))
    assert status & STATUS_IN_POSITION and status & STATUS_ENABLED
    assert not status & STATUS_MOVING


def test_disabled_stage_does_not_move() -> None:
    w = _world()
    _write(w, "setpoint_x", 10.0)
    _trace(w, 0.5)
    assert _read(w, "actual_x") == 0.0
    assert not int(_read(w, "status_x")) & STATUS_ENABLED


def test_stop_bit_brakes_at_max_deceleration_and_holds() -> None:
    w = _world(enabled=True)
    _write(w, "setpoint_x", 100.0)
    _trace(w, 0.5)  # cruising at 50 mm/s
    _write(w, "control", CONTROL_ENABLE | CONTROL_STOP)
    trace = _trace(w, 0.5)
    vels = [v for _, _, v in trace]
    assert vels[-1] == 0.0
    # braking from 50 mm/s at 500 mm/s² takes 0.1 s (100 steps)
    stopped_at = next(i for i, v in enumerate(vels) if v == 0.0)
    assert stopped_at == pytest.approx(100, abs=2)
    assert trace[-1][1] < 100.0


def test_comm_watchdog_stops_the_stage_and_raises_alarm_1() -> None:
    w = _world(enabled=True)
    _write(w, "watchdog_ms", 100)
    _write(w, "setpoint_x", 50.0)
    for _ in range(5):  # keep-alive every 50 ms: no alarm
        _trace(w, 0.05)
        _write(w, "setpoint_x", 50.0)
    assert _read(w, "alarm_code") == 0
    assert int(_read(w, "status_x")) & STATUS_MOVING
    t_last = w.time_s
    trace = _trace(w, 0.5)  # the daemon goes silent
    assert _read(w, "alarm_code") == ALARM_COMM_WATCHDOG
    status = int(_read(w, "status_x"))
    assert status & STATUS_ALARM and not status & STATUS_ENABLED and not status & STATUS_MOVING
    # the alarm trips after watchdog_ms, then the axis decelerates (never faster than a_max)
    moving_until = max(t for t, _, v in trace if v != 0.0)
    assert t_last + 0.1 < moving_until < t_last + 0.1 + 0.1 + 2 * w.dt_s
    vels = [v for _, _, v in trace]
    assert max(abs(b - a) for a, b in itertools.pairwise(vels)) <= 500.0 * w.dt_s + 1e-9
    pos = _read(w, "actual_x")
    _trace(w, 0.5)
    assert _read(w, "actual_x") == pos  # stays stopped, although the setpoint is 50 mm


def test_alarm_reset_rising_edge_clears_and_reenables() -> None:
    w = _world(enabled=True)
    _write(w, "watchdog_ms", 50)
    _trace(w, 0.2)
    assert _read(w, "alarm_code") == ALARM_COMM_WATCHDOG
    _write(w, "control", CONTROL_ENABLE)  # no rising edge of bit 1: still in alarm
    assert _read(w, "alarm_code") == ALARM_COMM_WATCHDOG
    _write(w, "control", CONTROL_ENABLE | CONTROL_ALARM_RESET)
    _write(w, "control", CONTROL_ENABLE)
    assert _read(w, "alarm_code") == 0
    assert int(_read(w, "status_x")) & STATUS_ENABLED
    _write(w, "setpoint_x", 1.0)
    _trace(w, 0.03)  # within the watchdog: moving
    assert 0.0 < _read(w, "actual_x") < 1.0


def test_watchdog_zero_is_off() -> None:
    w = _world(enabled=True)
    _write(w, "setpoint_x", 1.0)
    _trace(w, 2.0)
    assert _read(w, "alarm_code") == 0
    assert _read(w, "actual_x") == pytest.approx(1.0)


def test_limit_alarm_option_raises_alarm_3() -> None:
    w = _world(axes={"y": {"max_mm": 1.0}}, enabled=True, limit_alarm=True)
    _write(w, "setpoint_y", 3.0)
    _trace(w, 0.5)
    assert _read(w, "alarm_code") == 3
    assert int(_read(w, "status_y")) & STATUS_ALARM


def _faulty_world(*faults: dict[str, object]) -> World:
    sc = parse_scenario({"devices": {"left": {"kind": "stage", "tcp_port": 0, "enabled": True}},
                         "faults": list(faults)})
    return World(sc, clock=lambda: 0.0)


def test_scripted_stage_alarm_one_shot_latches_until_reset() -> None:
    w = _faulty_world({"kind": "stage_alarm", "device": "left", "t_s": 1.0, "code": 4})
    w.advance(0.99)
    assert _read(w, "alarm_code") == 0
    w.advance(1.01)
    assert _read(w, "alarm_code") == 4
    w.advance(3.0)
    assert _read(w, "alarm_code") == 4  # latched
    _write(w, "control", CONTROL_ENABLE | CONTROL_ALARM_RESET)
    w.advance(3.5)
    assert _read(w, "alarm_code") == 0
    assert int(_read(w, "status_x")) & STATUS_ENABLED


def test_scripted_stage_alarm_with_duration_is_held_until_it_ends() -> None:
    w = _faulty_world({"kind": "stage_alarm", "device": "left", "t_s": 0.5, "duration_s": 1.0,
                       "code": 2, "axis": "x"})
    w.advance(0.7)
    _write(w, "control", CONTROL_ENABLE | CONTROL_ALARM_RESET)
    w.advance(0.8)
    assert _read(w, "alarm_code") == 2  # re-raised while the fault lasts
    assert int(_read(w, "status_x")) & STATUS_ALARM
    assert not int(_read(w, "status_y")) & STATUS_ALARM
    w.advance(1.6)
    _write(w, "control", CONTROL_ENABLE)
    _write(w, "control", CONTROL_ENABLE | CONTROL_ALARM_RESET)
    w.advance(2.0)
    assert _read(w, "alarm_code") == 0


def test_velocity_feed_forward_tracks_a_moving_target_without_lag() -> None:
    """A position loop with feed-forward: setpoints 25 ms apart on a 5 mm/s ramp, each with the
    ramp's velocity: after the start the axis is on the ramp (within 0.1 µm) between the
    writes too, where without feed-forward it lags and stops between them."""
    def run(ff: bool) -> list[float]:
        w = _world()
        _write(w, "control", CONTROL_ENABLE)
        errs = []
        for k in range(40):
            if ff:
                _write(w, "velocity_x", 5.0)
            _write(w, "setpoint_x", 5.0 * w.time_s)
            for t, pos, _ in _trace(w, 0.025):
                if k >= 8:
                    errs.append(abs(pos - 5.0 * t) * 1000.0)
        return errs

    assert max(run(True)) < 0.1
    assert max(run(False)) > 20.0


def test_feed_forward_is_taken_over_with_the_setpoint_and_runs_out() -> None:
    w = _world()
    _write(w, "control", CONTROL_ENABLE)
    _write(w, "velocity_x", 2.0)  # pending: nothing moves before a setpoint arrives
    _trace(w, 0.05)
    assert w.devices["left"].axes["x"].phys.pos_mm == 0.0
    _write(w, "setpoint_x", 0.0)
    _trace(w, 1.0)  # the target moved on for FF_HOLD_S only (a host that stops writing)
    from hil_tests.sim.devices import FF_HOLD_S
    assert w.devices["left"].axes["x"].phys.pos_mm == pytest.approx(2.0 * FF_HOLD_S, abs=1e-6)
    assert w.devices["left"].axes["x"].phys.vel_mm_s == 0.0
    _write(w, "velocity_x", 0.0)
    _write(w, "setpoint_x", 0.0)  # a zero feed-forward: a plain position setpoint again
    _trace(w, 1.0)
    assert w.devices["left"].axes["x"].phys.pos_mm == 0.0


# ------------------------------------------------------------------ the position-loop drive

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from hil_tests.sim.physics import SNAP_MM  # noqa: E402

_DT = 1e-3
#: (Kp 1/s, velocity loop Hz): a damped cascade, the velocity loop at least 4 x as fast as the
#: position loop (the scenario's rule; the manuals' factory and reference values are 1:1 in
#: 1/s and Hz, i.e. 2π x)
_GAINS = st.tuples(st.floats(10.0, 200.0), st.floats(1.0, 4.0)).map(
    lambda g: (g[0], g[0] * g[1] * 4.0 / (2.0 * math.pi)))
_BRAKING = st.sampled_from([0.0, 500.0])


def _loop(kp: float = 40.0, kv: float = 40.0, braking: float = 0.0, **kw: float) -> AxisPhysics:
    return AxisPhysics(drive="position-loop", kp_per_s=kp, kv_hz=kv, braking_mm_s2=braking,
                       **kw)


@settings(max_examples=60, deadline=None, database=None)
@given(v=st.floats(-40.0, 40.0), gains=_GAINS, braking=_BRAKING)
def test_position_loop_tracks_a_constant_velocity_reference_with_feed_forward_without_lag(
        v: float, gains: tuple[float, float], braking: float) -> None:
    """The reference moves at v and the drive gets v as its feed-forward: after the start
    transient the axis is on the reference (the steady lag is zero), on either large-error
    shaping."""
    ax = _loop(*gains, braking=braking)
    for i in range(1, 3001):
        ax.step(v * i * _DT, _DT, v)
    assert abs(v * 3000 * _DT - ax.pos_mm) <= 1e-9
    assert ax.vel_mm_s == pytest.approx(v, abs=1e-9)


@settings(max_examples=60, deadline=None, database=None)
@given(v=st.floats(0.1, 40.0) | st.floats(-40.0, -0.1) | st.just(0.0), gains=_GAINS)
def test_position_loop_without_feed_forward_lags_v_over_kp(
        v: float, gains: tuple[float, float]) -> None:
    """The same reference without feed-forward: the linear loop's steady lag is v/Kp (less the
    one physics step by which the loop's sample of the target leads its position). Below
    ~0.05 mm/s the reference moves less than the at-rest snap (`SNAP_MM`) per step and the
    axis snaps onto it (a lag of a fraction of a µm becomes 0): not this test's case."""
    kp, kv = gains
    ax = _loop(kp, kv)
    for i in range(1, 3001):  # 3 s: within the travel at 40 mm/s
        ax.step(v * i * _DT, _DT)
    lag = v * 3000 * _DT - ax.pos_mm
    assert lag == pytest.approx(v / kp - v * _DT, abs=1e-6)
    if abs(v) > 1.0:  # and it is a lag, not zero: this is not the feed-forward case
        assert abs(lag) >= 0.9 * abs(v) / kp - abs(v) * _DT


@settings(max_examples=40, deadline=None, database=None)
@given(step=st.floats(0.0005, 0.02), k=st.floats(1.5, 4.0), gains=_GAINS)
def test_position_loop_small_step_response_is_linear(
        step: float, k: float, gains: tuple[float, float]) -> None:
    """Below both limits (a step of at most a_max/(Kp·2π·kv) answered by neither the torque
    nor the speed limit) scaling the step scales the whole response, step by step, until the
    smaller one settles on its target."""
    kp, kv = gains
    step = min(step, 500.0 / (kp * 2 * math.pi * kv) / k)
    a, b = _loop(kp, kv), _loop(kp, kv)
    checked = 0
    for _ in range(2000):
        a.step(step, _DT)
        b.step(k * step, _DT)
        if a.pos_mm == step:  # snapped at rest
            break
        assert b.pos_mm == pytest.approx(k * a.pos_mm, rel=1e-9, abs=1e-15)
        assert b.vel_mm_s == pytest.approx(k * a.vel_mm_s, rel=1e-9, abs=1e-12)
        checked += 1
    assert checked >= 5


@settings(max_examples=60, deadline=None, database=None)
@given(targets=st.lists(st.tuples(st.floats(-120.0, 120.0), st.floats(-60.0, 60.0)),
                        min_size=1, max_size=6),
       gains=_GAINS, braking=_BRAKING, v_max=st.floats(5.0, 80.0), a_max=st.floats(50.0, 3000.0))
def test_position_loop_never_exceeds_its_velocity_and_acceleration_limits(
        targets: list[tuple[float, float]], gains: tuple[float, float], braking: float,
        v_max: float, a_max: float) -> None:
    """Jumps of the target anywhere in the travel, with any feed-forward (beyond v_max too):
    |v| <= v_max and |Δv| <= a_max·dt in every step."""
    ax = _loop(*gains, braking=braking, v_max_mm_s=v_max, a_max_mm_s2=a_max)
    v_prev = 0.0
    for target, vff in targets:
        for i in range(300):
            ax.step(target + vff * i * _DT, _DT, vff)
            assert abs(ax.vel_mm_s) <= v_max * (1 + 1e-12)
            assert abs(ax.vel_mm_s - v_prev) <= a_max * _DT * (1 + 1e-9) + 1e-12
            assert ax.min_mm <= ax.pos_mm <= ax.max_mm
            v_prev = ax.vel_mm_s


@pytest.mark.parametrize("braking", [0.0, 500.0])
@pytest.mark.parametrize("target_mm", [40.0, 0.37, -12.5, 0.0004])
def test_position_loop_settles_exactly_on_the_target(target_mm: float, braking: float) -> None:
    """At rest the axis is on its target, not near it: position = target, velocity 0 (the
    "moving" status ends)."""
    ax = _loop(braking=braking)
    for _ in range(5000):
        ax.step(target_mm, _DT)
    assert ax.pos_mm == target_mm and ax.vel_mm_s == 0.0
    ax.step(target_mm, _DT)  # and stays there
    assert ax.pos_mm == target_mm and ax.vel_mm_s == 0.0
    assert SNAP_MM <= 1e-4  # far inside the 1 µm of the e2e tests' rest check


def test_position_loop_large_jump_overshoots_unless_shaped() -> None:
    """A 60 mm jump (no host trajectory): the drive's plain linear loop under its torque limit
    overshoots by about v²/2a - v/Kp (the braking distance at v_max beyond the point where
    Kp·e falls below v); ArduPilot's sqrt_controller shaping brakes along the curve instead
    and overshoots by far less (what is left is the velocity loop's lag)."""
    def overshoot(braking: float) -> float:
        ax = _loop(braking=braking)
        peak = 0.0
        for _ in range(5000):
            ax.step(60.0, _DT)
            peak = max(peak, ax.pos_mm)
        assert ax.pos_mm == 60.0 and ax.vel_mm_s == 0.0
        return peak - 60.0

    linear = overshoot(0.0)
    assert linear == pytest.approx(50.0 ** 2 / (2 * 500.0) - 50.0 / 40.0, rel=0.2)
    assert overshoot(500.0) < 0.05 * linear


def test_position_loop_stops_at_the_travel_limit() -> None:
    w = _world(axes={"x": {"max_mm": 5.0, "min_mm": -5.0, "drive": "position-loop"}},
               enabled=True)
    _write(w, "setpoint_x", 20.0)
    trace = _trace(w, 1.0)
    assert max(p for _, p, _ in trace) <= 5.0
    st_ = w.devices["left"]
    assert isinstance(st_, StageModel)
    assert st_.axes["x"].phys.pos_mm == 5.0 and st_.axes["x"].phys.vel_mm_s == 0.0
    assert int(_read(w, "status_x")) & STATUS_LIMIT_POS


def test_drive_model_defaults_and_scenario_keys() -> None:
    """The ds-stage model's axes are position-loop drives unless the scenario says otherwise;
    the gains come from the scenario; the CiA 402 and IAI models keep their profile drive and
    a scenario cannot give them another."""
    from pathlib import Path

    from hil_tests.sim.scenario import ScenarioError, load_scenario

    w = _world(axes={"y": {"drive": "profile"}, "x": {"kp_per_s": 70.0, "kv_hz": 70.0}})
    st_ = w.devices["left"]
    assert isinstance(st_, StageModel)
    x, y = st_.axes["x"].phys, st_.axes["y"].phys
    assert (x.drive, x.kp_per_s, x.kv_hz, x.braking_mm_s2) == ("position-loop", 70.0, 70.0, 0.0)
    assert y.drive == "profile"
    assert st_.state()["axes"]["x"]["drive"] == "position-loop"
    scen = Path(__file__).parent / "scenarios"
    for name in ("cia402_drives.toml", "iai_drives.toml"):
        world = World(load_scenario(scen / name), clock=lambda: 0.0)
        drives = {a.phys.drive for d in world.devices.values() if isinstance(d, StageModel)
                  for a in d.axes.values()}
        assert drives == {"profile"}, name
    import tomllib

    data = tomllib.loads((scen / "cia402_drives.toml").read_text())
    dev = next(k for k, v in data["devices"].items() if v.get("kind") == "stage")
    data["devices"][dev].setdefault("axes", {})["x"] = {"drive": "position-loop"}
    with pytest.raises(ScenarioError, match=r"axes\.x\.drive.*profile"):
        parse_scenario(data, base_dir=scen)
