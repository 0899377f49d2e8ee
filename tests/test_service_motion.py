"""Time-aligned setpoints (service/motion.py): properties of the predictor."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.config import GearConfig, LimitsConfig
from service.demo import DEMO_ORIENTATION
from service.gearing import gearing_for
from service.motion import (
    AxisBound,
    BusSchedule,
    EncoderRates,
    TimeAligner,
    aligned_targets,
    horizons_s,
)
from service.orientation_schema import OrientationModel
from service.safety import AxisLimits, StageSafety
from solver.modes import PointMode
from tests.service_support import make_config

STEREO = OrientationModel.model_validate_json(DEMO_ORIENTATION.read_text()).to_solver()
MODE = PointMode()
GEAR = gearing_for(MODE.known_names, "point", GearConfig())
LIMITS = LimitsConfig()
AXES = ("xl_mm", "yl_mm", "xr_mm", "yr_mm")
BOUNDS = tuple(AxisBound(*LIMITS.axis(a)[:3]) for a in AXES)
AXIS_LIMITS = tuple(AxisLimits(*LIMITS.axis(a)) for a in AXES)


def _centre_known() -> tuple[float, float, float]:
    sl, sr = STEREO.left.centre, STEREO.right.centre
    x, y, z = (sl[0] + sr[0]) / 2, (sl[1] + sr[1]) / 2, 100.0
    xl, yl = STEREO.left.project(x, y, z)
    return xl, yl, z


def _targets(known: tuple[float, ...]) -> tuple[float, float, float, float]:
    s = MODE.step(STEREO, known)
    return s.xl_mm, s.yl_mm, s.xr_mm, s.yr_mm


known_st = st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-50, 150)).map(
    lambda d: (_centre_known()[0] + d[0], _centre_known()[1] + d[1], d[2]))
rate_st = st.tuples(st.floats(-20000, 20000), st.floats(-20000, 20000), st.floats(-3000, 3000))
dt_st = st.floats(0.002, 0.03)


def test_rates_from_the_last_two_readings_and_zero_without_increments() -> None:
    r = EncoderRates()
    assert r.update(1.0, (0, 0, 0)) == (0.0, 0.0, 0.0)  # the first reading: no history
    assert r.update(1.01, (50, -20, 3)) == pytest.approx((5000.0, -2000.0, 300.0))
    assert r.moving
    assert r.update(1.02, (50, -20, 3)) == (0.0, 0.0, 0.0)  # the wheels stopped: no prediction
    assert not r.moving
    r.update(1.03, (60, -20, 3))
    r.reset()
    assert r.rates == (0.0, 0.0, 0.0)
    assert r.update(1.04, (70, -20, 3)) == (0.0, 0.0, 0.0)


def test_schedule_waits_on_a_shared_bus_only() -> None:
    own = BusSchedule(shared=False, max_wait_s=0.1)
    own.observe(0.005, 0.0052)
    lead, right = own.waits_s()  # a common lead only: half the left round trip, smoothed
    assert lead == right and 0.0 < lead <= 0.0025
    shared = BusSchedule(shared=True, max_wait_s=0.1)
    assert shared.waits_s() == (0.0, 0.0)  # nothing measured yet
    shared.observe(0.005, 0.0115)  # the right exchange waited for the left one (+ the gap)
    lead, right = shared.waits_s()
    assert right - lead == pytest.approx(0.0065)
    for _ in range(80):
        shared.observe(0.005, 0.0105)
    lead, right = shared.waits_s()
    assert lead == pytest.approx(0.0025, abs=1e-6)
    assert right - lead == pytest.approx(0.0055, abs=1e-6)
    shared.observe(0.005, 5.0)  # a stall is clamped to the right stage's slot
    assert shared.waits_s()[1] - shared.waits_s()[0] <= 0.1


def test_horizons_count_from_the_encoder_read_and_stay_within_the_cycle() -> None:
    assert horizons_s(10.0, 10.004, (0.0, 0.005), 0.02) == pytest.approx((0.004, 0.009))
    assert horizons_s(10.0, 10.004, (0.0, 0.05), 0.02) == pytest.approx((0.004, 0.02))
    assert horizons_s(10.0, 9.0, (0.0, 0.0), 0.02) == (0.0, 0.0)
    assert horizons_s(10.0, math.nan, (0.0, 0.0), 0.02) == (0.0, 0.0)


@settings(max_examples=150, deadline=None)
@given(known=known_st, h=st.tuples(st.floats(0, 0.03), st.floats(0, 0.03)))
def test_zero_velocity_gives_exactly_todays_setpoints(
        known: tuple[float, float, float], h: tuple[float, float]) -> None:
    base = _targets(known)
    assert aligned_targets(MODE, STEREO, known, GEAR.channels, GEAR.per_count, (0.0, 0.0, 0.0),
                           h, base, BOUNDS) is base
    al = TimeAligner(True, True, 0.02)
    al.rates.update(1.0, (5, 5, 5))
    al.rates.update(1.01, (5, 5, 5))  # a reading without increments
    assert al.targets("point", MODE, STEREO, known, GEAR, 1.01, 1.015, 0.01, base,
                      BOUNDS) is base


@settings(max_examples=150, deadline=None)
@given(known=known_st, rates=rate_st, h=st.tuples(st.floats(0, 0.02), st.floats(0, 0.02)))
def test_each_stage_is_solved_for_its_own_instant(
        known: tuple[float, float, float], rates: tuple[float, float, float],
        h: tuple[float, float]) -> None:
    base = _targets(known)
    got = aligned_targets(MODE, STEREO, known, GEAR.channels, GEAR.per_count, rates, h, base,
                          BOUNDS)

    def at(t: float) -> tuple[float, float, float, float]:
        return _targets(tuple(k + rates[c] * g * t
                              for k, c, g in zip(known, GEAR.channels, GEAR.per_count,
                                                 strict=True)))

    left, right = at(h[0]), at(h[1])
    for i, want in enumerate((left[0], left[1], right[2], right[3])):
        step = BOUNDS[i].vmax_mm_s * h[i // 2]
        if abs(want - base[i]) <= step and BOUNDS[i].min_mm <= want <= BOUNDS[i].max_mm:
            assert got[i] == pytest.approx(want, abs=1e-9)
        assert abs(got[i] - base[i]) <= step + 1e-12  # never more than vmax x horizon ahead


@settings(max_examples=200, deadline=None)
@given(known=known_st, rates=rate_st, h=st.tuples(st.floats(0, 0.03), st.floats(0, 0.03)),
       edge=st.sampled_from([0, 1, 2, 3]), side=st.sampled_from([-1.0, 1.0]))
def test_predicted_targets_stay_within_the_soft_limits(
        known: tuple[float, float, float], rates: tuple[float, float, float],
        h: tuple[float, float], edge: int, side: float) -> None:
    base = _targets(known)
    # soft limits right at one axis' base target: the prediction must not cross them
    lo_hi = [(b.min_mm, b.max_mm) for b in BOUNDS]
    lo, hi = lo_hi[edge]
    lo_hi[edge] = (lo, base[edge]) if side > 0 else (base[edge], hi)
    bounds = tuple(AxisBound(a, b, bd.vmax_mm_s) for (a, b), bd in zip(lo_hi, BOUNDS,
                                                                      strict=True))
    got = aligned_targets(MODE, STEREO, known, GEAR.channels, GEAR.per_count, rates, h, base,
                          bounds)  # type: ignore[arg-type]
    for v, b in zip(got, bounds, strict=True):
        assert b.min_mm <= v <= b.max_mm


def _start(align: bool, dt: float) -> tuple[tuple[float, float, float],
                                            tuple[float, float, float, float], StageSafety,
                                            TimeAligner]:
    """The wheels' start: the centre's known coordinates, their setpoints, the safety layer on
    them and a time aligner (alignment `align`, a shared stage bus, cycles of `dt` s) that has
    seen the counts at 0 at t = 0."""
    known = _centre_known()
    start = _targets(known)
    safety = StageSafety(AXIS_LIMITS, start)  # type: ignore[arg-type]
    al = TimeAligner(align, True, dt)
    al.rates.update(0.0, (0, 0, 0))
    return known, start, safety, al


def _wheels(rates: tuple[float, float, float], moving: int, cycles: int, dt: float
            ) -> Iterator[tuple[int, tuple[int, int, int], tuple[int, int, int]]]:
    """Cycles k = 1 .. cycles - 1 of `dt` s, the wheels turning at `rates` (counts/s) in the
    first `moving` and stopped after: (k, the cycle's whole-count increments, the counts so
    far)."""
    counts = [0, 0, 0]
    frac = [0.0, 0.0, 0.0]
    for k in range(1, cycles):
        deltas = [0, 0, 0]
        if k <= moving:
            for i in range(3):
                frac[i] += rates[i] * dt
                deltas[i] = int(frac[i])
                frac[i] -= deltas[i]
                counts[i] += deltas[i]
        yield k, (deltas[0], deltas[1], deltas[2]), (counts[0], counts[1], counts[2])


def _run(align: bool, rates: tuple[float, float, float], moving: int, dt: float,
         h: tuple[float, float]) -> tuple[list[tuple[float, ...]], tuple[float, ...],
                                          tuple[float, ...]]:
    """The cycle's pipeline (gearing -> solve -> time alignment -> limiter) with the wheels
    turning at `rates` for `moving` cycles, then stopped for 80: the setpoints, the stopped
    wheels' point and the start."""
    known, start, safety, al = _start(align, dt)
    out = []
    target = start
    for k, deltas, counts in _wheels(rates, moving, moving + 80, dt):
        known = GEAR.apply(known, deltas)
        target = _targets(known)
        al.rates.update(k * dt, counts)
        aligned = al.targets("point", MODE, STEREO, known, GEAR, k * dt, k * dt + h[0], dt,
                             target, BOUNDS)  # type: ignore[arg-type]
        if al.schedule.shared:
            al.schedule.observe(0.004, 0.004 + h[1] - h[0])
        out.append(safety.step(aligned, dt))
    return out, target, start


@settings(max_examples=60, deadline=None)
@given(rates=rate_st, moving=st.integers(2, 60), dt=st.floats(0.004, 0.025),
       h=st.tuples(st.floats(0, 0.01), st.floats(0, 0.01)).map(lambda t: (t[0], t[0] + t[1])))
def test_a_sudden_stop_overshoots_by_no_more_than_one_limiter_step(
        rates: tuple[float, float, float], moving: int, dt: float,
        h: tuple[float, float]) -> None:
    on, stop, start = _run(True, rates, moving, dt, h)
    off, stop_off, _ = _run(False, rates, moving, dt, h)
    assert stop == stop_off
    for i in range(4):
        sign = 1.0 if stop[i] >= start[i] else -1.0
        over_on = max(sign * (sp[i] - stop[i]) for sp in on[moving - 1:])
        over_off = max(sign * (sp[i] - stop[i]) for sp in off[moving - 1:])
        # today's limiter may pass the stopped point while braking at amax; the prediction
        # adds at most one limiter step (vmax x dt) to that
        assert over_on <= max(over_off, 0.0) + AXIS_LIMITS[i].vmax_mm_s * dt + 1e-9
    # and once stopped the setpoints come to rest exactly on the stopped wheels' point
    assert on[-1] == pytest.approx(stop, abs=1e-9)
    assert off[-1] == pytest.approx(stop, abs=1e-9)


def test_stateful_modes_and_off_are_not_predicted() -> None:
    known = _centre_known()
    base = _targets(known)
    for enabled, mode_name in ((False, "point"), (True, "profile")):
        al = TimeAligner(enabled, False, 0.02)
        al.rates.update(0.0, (0, 0, 0))
        al.rates.update(0.01, (100, 100, 10))
        assert al.targets(mode_name, MODE, STEREO, known, GEAR, 0.01, 0.015, 0.01, base,
                          BOUNDS) is base  # type: ignore[arg-type]


def test_the_planner_moves_a_jump_as_one_model_point_and_tracks_the_wheels_time_aligned() -> None:
    from service.motion import SetpointPlanner
    from solver.modes import intersect_rays

    known = _centre_known()
    start = _targets(known)
    safety = StageSafety(AXIS_LIMITS, start)  # type: ignore[arg-type]
    al = TimeAligner(True, True, 0.02)
    al.feed_forward = True  # the stages take the velocity
    planner = SetpointPlanner(AXIS_LIMITS, al)
    dt = 0.01
    # a 60 mm jump of the left x: limited, every step one model point, then at rest on it
    jump = (known[0] + 60.0, known[1], known[2])
    sol = MODE.step(STEREO, jump)
    tgt = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
    prev = start
    for _ in range(400):
        out = planner.step(safety, "point", MODE, STEREO, jump, GEAR, sol, tgt, 0.0, 0.0, dt,
                           BOUNDS)  # type: ignore[arg-type]
        assert abs(intersect_rays(STEREO, *out)[3]) <= 0.1
        assert max(abs(a - b) for a, b in zip(out, prev, strict=True)) <= 40.0 * dt * 1.000001
        prev = out
    assert out == tgt and safety.at_rest
    # the wheels turning at 0.5 mm/s (within one step from rest): the left stage is predicted
    # 4 ms + the lead (half the left round trip) ahead, the right one 5 ms more (within dt)
    al.rates.update(1.0, (0, 0, 0))
    al.rates.update(1.01, (5, 0, 0))
    for _ in range(20):
        al.schedule.observe(0.004, 0.009)
    known2 = GEAR.apply(jump, (5, 0, 0))
    sol2 = MODE.step(STEREO, known2)
    tgt2 = (sol2.xl_mm, sol2.yl_mm, sol2.xr_mm, sol2.yr_mm)
    out = planner.step(safety, "point", MODE, STEREO, known2, GEAR, sol2, tgt2, 1.01, 1.014, dt,
                       BOUNDS)  # type: ignore[arg-type]
    lead, right_h = al.schedule.waits_s()  # the common lead, the right one's later
    left = _targets((known2[0] + 0.5 * (0.004 + lead), known2[1], known2[2]))
    right = _targets((known2[0] + 0.5 * min(0.004 + right_h, dt), known2[1], known2[2]))
    assert out == pytest.approx((left[0], left[1], right[2], right[3]), abs=1e-8)
    # the feed-forward: each stage's velocity of the mark moving at 0.5 mm/s of left x
    ahead = _targets((known2[0] + 0.5 * (0.004 + lead + 0.01), known2[1], known2[2]))
    assert planner.velocity[0] == pytest.approx((ahead[0] - left[0]) / 0.01, rel=1e-3)
    assert planner.velocity[2] == pytest.approx((ahead[2] - left[2]) / 0.01, rel=1e-2)


def test_the_cycles_motion_books_rates_and_the_bus_schedule_from_the_readings(
        tmp_path: Path) -> None:
    from service.cycle.motion import Motion
    from service.cycle.state import CycleState, Readings
    from service.devices import EncoderSample, StageSample

    cfg = make_config(tmp_path)
    shared = cfg.devices.left_stage.bus == cfg.devices.right_stage.bus
    motion = Motion(cfg)
    assert motion.planner.aligner.enabled  # on by default
    r = Readings(enc=EncoderSample(0, 0, 0), enc_issue_s=1.0)
    motion.observe(r)
    r = Readings(enc=EncoderSample(100, 0, 0), enc_issue_s=1.02, stages_in=True,
                 left=StageSample(0.0, 0.0), right=StageSample(0.0, 0.0),
                 stage_issue_s=1.005, left_done_s=1.009, right_done_s=1.015)
    motion.observe(r)
    al = motion.planner.aligner
    assert al.rates.rates == pytest.approx((5000.0, 0.0, 0.0))
    lead, right = al.schedule.waits_s()
    assert lead == pytest.approx(0.2 * 0.5 * 0.004)  # half the left round trip, smoothed
    assert right - lead == (pytest.approx(0.006) if shared else 0.0)
    motion.observe(Readings(enc=None))  # a missed encoder read: no velocity
    assert not al.rates.moving
    # at rest the limiter's step is today's (the per-axis safety on the solved target)
    known = _centre_known()
    sol = MODE.step(STEREO, known)
    st = CycleState(state="running", mode_name="point", mode=MODE, known=known, gearing=GEAR,
                    solution=sol, stereo=STEREO,
                    target=(sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm))
    motion.safety.reset(st.target)
    motion.limit(st, 0.01, 1.02, 1.025)
    assert st.commanded == st.target
    off = Motion(make_config(tmp_path, time_align=False))
    assert not off.planner.aligner.enabled


def _run_planner(align: bool, rates: tuple[float, float, float], moving: int, dt: float,
                 wait: float) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]],
                                       tuple[float, ...]]:
    """The cycle's whole planner (solve -> time alignment -> coordinated limiter) with the
    wheels turning at `rates` for `moving` cycles, then stopped for 120, the right write `wait`
    s after the left one: (setpoints, feed-forward velocities, the stopped wheels' point)."""
    from service.motion import SetpointPlanner

    known, start, safety, al = _start(align, dt)
    al.feed_forward = True
    planner = SetpointPlanner(AXIS_LIMITS, al)
    out, vel = [], []
    target = start
    for k, deltas, counts in _wheels(rates, moving, moving + 120, dt):
        known = GEAR.apply(known, deltas)
        sol = MODE.step(STEREO, known)
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        al.rates.update(k * dt, counts)
        al.schedule.observe(0.004, 0.004 + wait)
        out.append(planner.step(safety, "point", MODE, STEREO, known, GEAR, sol, target,
                                k * dt, k * dt + 0.002, dt, BOUNDS))  # type: ignore[arg-type]
        vel.append(planner.velocity)
    return out, vel, target


slow_rate_st = st.tuples(st.floats(-8000, 8000), st.floats(-8000, 8000), st.floats(-300, 300))


@settings(max_examples=60, deadline=None)
@given(rates=slow_rate_st, moving=st.integers(3, 40), dt=st.floats(0.005, 0.025),
       wait=st.floats(0.0, 0.008))
def test_the_planner_stops_suddenly_without_feed_forward_or_overshoot_beyond_one_step(
        rates: tuple[float, float, float], moving: int, dt: float, wait: float) -> None:
    on, vel, stop = _run_planner(True, rates, moving, dt, wait)
    off, vel_off, stop_off = _run_planner(False, rates, moving, dt, wait)
    assert stop == stop_off
    assert all(v == (0.0, 0.0, 0.0, 0.0) for v in vel_off)  # today: no feed-forward
    # the wheels stopped (the first reading without increments): no feed-forward from then on
    assert all(v == (0.0, 0.0, 0.0, 0.0) for v in vel[moving:])
    start = _targets(_centre_known())
    prev = start
    for sp, v in zip(on, vel, strict=True):
        for i in range(4):
            lim = AXIS_LIMITS[i]
            assert abs(sp[i] - prev[i]) <= lim.vmax_mm_s * dt * (1 + 1e-6) + 1e-9
            assert abs(v[i]) <= lim.vmax_mm_s
        prev = sp
    for i in range(4):
        sign = 1.0 if stop[i] >= start[i] else -1.0
        over_on = max(sign * (sp[i] - stop[i]) for sp in on[moving - 1:])
        over_off = max(sign * (sp[i] - stop[i]) for sp in off[moving - 1:])
        assert over_on <= max(over_off, 0.0) + AXIS_LIMITS[i].vmax_mm_s * dt + 1e-9
    assert on[-1] == pytest.approx(stop, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(jump=st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-40, 40)),
       dt=st.floats(0.005, 0.025))
def test_the_planner_without_wheel_velocity_writes_todays_setpoints(
        jump: tuple[float, float, float], dt: float) -> None:
    """A jump of the target with the wheels still (a mode change, a set position): aligned
    or not, the same setpoints, every one a model point, and no feed-forward."""
    from service.motion import SetpointPlanner
    from solver.modes import intersect_rays

    known = _centre_known()
    start = _targets(known)
    goal = (known[0] + jump[0], known[1] + jump[1], known[2] + jump[2])
    sol = MODE.step(STEREO, goal)
    tgt = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
    runs = []
    for align in (False, True):
        safety = StageSafety(AXIS_LIMITS, start)  # type: ignore[arg-type]
        al = TimeAligner(align, False, dt)
        planner = SetpointPlanner(AXIS_LIMITS, al)
        seq = []
        for _ in range(60):
            seq.append(planner.step(safety, "point", MODE, STEREO, goal, GEAR, sol, tgt, 0.0,
                                    0.0, dt, BOUNDS))  # type: ignore[arg-type]
            assert planner.velocity == (0.0, 0.0, 0.0, 0.0)
            assert abs(intersect_rays(STEREO, *seq[-1])[3]) <= 0.1
        runs.append(seq)
    assert runs[0] == runs[1]


def test_rates_are_the_slope_of_the_window_not_of_two_jittered_readings() -> None:
    """Readings every 4 ms at 5000 counts/s whose sample instants jitter by +-1 ms (the
    counts are those of the true instants): the least-squares slope over RATE_WINDOW_S stays
    within a few percent where a two-reading difference is off by up to half."""
    import random

    from service.motion import RATE_WINDOW_S

    rnd = random.Random(3)
    r = EncoderRates()
    worst = 0.0
    for k in range(200):
        t_true = k * 0.004
        t_seen = t_true + rnd.uniform(-0.001, 0.001)
        r.update(t_seen, (int(5000 * t_true), 0, 0))
        if k * 0.004 > RATE_WINDOW_S:
            worst = max(worst, abs(r.rates[0] - 5000.0) / 5000.0)
    assert worst < 0.12


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("feed_forward", [False, True])
def test_a_60_mm_wheel_step_in_one_reading_travels_time_aligned(shared: bool,
                                                                 feed_forward: bool) -> None:
    """The bench's 60 mm step as the encoder delivers it: 60000 counts between two readings
    (a rate near a million counts/s for one reading, the aligned point far past the target), then
    still. Time-aligned on a shared bus (and on separate ones), with and without feed-forward,
    the planner travels the whole step as model points and comes to rest on the target (the
    bench's void "travelled 0.0 mm" was the bench's, not this)."""
    from service.motion import SetpointPlanner
    from solver.modes import intersect_rays

    known = _centre_known()
    start = _targets(known)
    safety = StageSafety(AXIS_LIMITS, start)  # type: ignore[arg-type]
    al = TimeAligner(True, shared, 0.02)
    al.feed_forward = feed_forward
    planner = SetpointPlanner(AXIS_LIMITS, al)
    dt = 0.01
    sol = MODE.step(STEREO, known)
    target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
    out = start
    counts = 0
    for k in range(1, 400):
        deltas = (60000, 0, 0) if k == 5 else (0, 0, 0)
        counts += deltas[0]
        t = k * 0.035  # the loop at 29 Hz against the nominal 100 Hz (dt capped at nominal)
        al.period_s = planner.period_s = 0.035
        al.rates.update(t, (counts, 0, 0))
        al.schedule.observe(0.006, 0.014)
        if deltas != (0, 0, 0):
            known = GEAR.apply(known, deltas)
            sol = MODE.step(STEREO, known)
            target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        if k == 5:
            assert al.rates.rates[0] > 5e5  # the jump's one-reading rate
        out = planner.step(safety, "point", MODE, STEREO, known, GEAR, sol, target, t,
                           t + 0.002, dt, BOUNDS)  # type: ignore[arg-type]
        if k != 5:  # (in the jump's cycle the wheels "turn": the right stage is shifted by
            # the bus wait along the limited velocity, on purpose not the left one's point)
            assert abs(intersect_rays(STEREO, *out)[3]) <= 0.1
        if k == 6:
            assert out[0] > start[0]  # moving off at once
    assert target[0] == pytest.approx(start[0] + 60.0, abs=1e-6)
    assert out == pytest.approx(target, abs=1e-9) and safety.at_rest


@pytest.mark.parametrize("period_s", [0.025, 0.05])
def test_a_per_axis_limiter_move_feeds_its_next_step_forward(period_s: float) -> None:
    """The comparator's long move (the per-axis limiter, no coordinated point): with
    feed-forward each stage gets the velocity from its setpoint to the limiter's next one, in
    real time (a loop slower than the limiter's dt: its step takes the measured period), so
    the drive's extrapolation never passes the next setpoint; zero once the target is reached;
    without feed-forward none."""
    from service.motion import SetpointPlanner

    dt = 0.025
    for ff in (True, False):
        known, start, safety, al = _start(True, dt)
        al.feed_forward = ff
        planner = SetpointPlanner(AXIS_LIMITS, al)
        planner.period_s = period_s
        target = (start[0] + 30.0, start[1] - 20.0, start[2], start[3])
        sps, vels = [], []
        for k in range(1, 400):
            sps.append(planner.step(safety, "comparator", MODE, STEREO, known, GEAR, None,
                                    target, k * dt, k * dt + 0.002, dt,
                                    BOUNDS))  # type: ignore[arg-type]
            vels.append(planner.velocity)
        assert sps[-1] == pytest.approx(target, abs=1e-9)
        assert vels[-1] == (0.0, 0.0, 0.0, 0.0)
        for k in range(len(sps) - 1):
            moved = any(abs(a - b) > 1e-9 for a, b in zip(sps[k], target, strict=True))
            for i in range(4):  # the step that reaches the target is written as solved
                expect = (sps[k + 1][i] - sps[k][i]) / period_s if ff and moved else 0.0
                assert vels[k][i] == pytest.approx(expect, abs=1e-9), (k, i)
        if ff:  # at vmax in real time for a while
            vmax = AXIS_LIMITS[0].vmax_mm_s
            assert max(abs(v[0]) for v in vels) == pytest.approx(vmax * dt / period_s)
