"""The look-ahead feed-forward in real time (issue 14, `loop.lookahead_ff`): a limited move's
setpoints continue the drives' references at the feed-forward they were given, over the real
interval between writes (or latches), its accelerations keep each feed-forward step within
`limits.ff_step_mm_s`, and a latch too late for it is held back (service/motion.py
`SetpointPlanner`, service/coordinated.py `CoordinatedLimiter.advance`, the controller's
`_then_latch`). No timing: intervals and latch instants are drawn, the controller's clock is
injected."""

from __future__ import annotations

import asyncio
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from hypothesis import example, given, note, settings
from hypothesis import strategies as st

from service.controller import Controller
from service.coordinated import CoordinatedLimiter, project4
from service.cycle.state import Readings
from service.fake_instrument import FakeInstrument
from service.motion import (
    FF_HOLD_S,
    LATCH_LATE_S,
    TYPICAL_ALPHA,
    ZERO4,
    SetpointPlanner,
    TimeAligner,
)
from service.safety import AxisLimits, StageSafety
from service.store import PointStore
from solver.modes import intersect_rays
from tests.test_service_motion import (
    AXIS_LIMITS,
    BOUNDS,
    GEAR,
    MODE,
    STEREO,
    _centre_known,
    _targets,
)
from tests.test_status_latch_counters import _config

Quad = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]
FF_STEP = 2.0  # limits.ff_step_mm_s, the default
#: cycles a drawn move may take to come to rest on its target (at the slowest plan, 2 mm/s
#: per 60 ms write = 33 mm/s², a 60 mm move takes ~3.5 s = ~120 writes of 30 ms)
MAX_CYCLES = 1500
REST_CYCLES = 3  # at rest on the start before the target jumps


@dataclass
class Write:
    """One `planner.step` and what became of its latch."""

    t_issue: float
    out: Quad
    ff: Quad
    #: the expected interval to the next write the feed-forward was computed over (the
    #: planner's smoothed interval between issues, capped at FF_HOLD_S)
    expect: float
    latch_by: float | None = None
    latched: float = 0.0  # when its latch went out (0: held back, or no latch)
    held: bool = False
    #: under the latch, the expected latch of this write used by the planner (issue + the
    #: smoothed issue-to-latch offset; 0: not yet known)
    expect_latch: float = 0.0
    #: the write whose reference this one continues
    reference: Write | None = field(default=None, repr=False)
    since: float = 0.0  # the real time of that continuation (s)


def _model(q: Quad) -> Vec3:
    x, y, z, _ = intersect_rays(STEREO, *q)
    return x, y, z


def _simulate(jump: Vec3, base: float, factors: list[float], latch: bool,
              offsets: list[float], late: list[bool], ff_step: float = FF_STEP,
              failed: frozenset[int] = frozenset()) -> tuple[list[Write], Quad, Quad, bool]:
    """The planner (time-aligned, feed-forward, look-ahead on) at rest on the start for
    REST_CYCLES writes, then the target jumps by `jump` (known mm, mm, m) with the wheels
    still: (every write, the start and target setpoints, reached at rest). Cycle k comes
    base·factors[k] after the last; under the latch write k's latch goes out offsets[k] after
    its issue (+ 5 ms if late[k]; at the latest before the next cycle's collect) and is held
    back, as the controller does, when that is past its `latch_by_s`; the latches of the
    writes in `failed` fail (reported as not sent, not held). The oracle's
    bookkeeping (the smoothed interval and latch offset, the reference of each write) is the
    documented contract, kept here independently."""
    known = _centre_known()
    start = _targets(known)
    safety = StageSafety(AXIS_LIMITS, start)  # type: ignore[arg-type]
    al = TimeAligner(True, True, 0.02, latch)
    al.feed_forward = True
    planner = SetpointPlanner(AXIS_LIMITS, al)
    planner.lookahead_ff = True
    planner.ff_step_mm_s = ff_step
    new = (known[0] + jump[0], known[1] + jump[1], known[2] + jump[2])
    writes: list[Write] = []
    interval = 0.0  # the smoothed interval between issues (the planner's expected interval)
    off = 0.0  # the smoothed issue-to-latch offset
    last_latched: Write | None = None
    t = 1.0
    for k in range(MAX_CYCLES):
        kn = known if k < REST_CYCLES else new
        sol = MODE.step(STEREO, kn)
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        t += base * factors[k % len(factors)]
        t_issue = t + 0.002
        al.period_s = planner.period_s = base
        al.rates.update(t, (0, 0, 0))  # the wheels stand still
        al.schedule.observe(0.006, 0.014)
        if latch and writes:
            w = writes[-1]
            planner.observe_latch(w.latched, w.held)
            if w.latched > 0.0:
                o = w.latched - w.t_issue
                if 0.0 < o < FF_HOLD_S:  # (a latch offset the planner believes)
                    off = o if off <= 0.0 else off + TYPICAL_ALPHA * (o - off)
                last_latched = w
        if writes:
            since = t_issue - writes[-1].t_issue
            interval = since if interval <= 0.0 else interval + TYPICAL_ALPHA * (
                min(since, FF_HOLD_S) - interval)
        out = planner.step(safety, "point", MODE, STEREO, kn, GEAR, sol, target, t, t_issue,
                           base, BOUNDS)  # type: ignore[arg-type]
        w = Write(t_issue, out, planner.velocity, interval or base, planner.latch_by_s)
        if writes:
            if latch and off > 0.0 and last_latched is not None:
                w.expect_latch = t_issue + off
                w.reference = last_latched
                w.since = min(w.expect_latch - last_latched.latched, FF_HOLD_S)
            else:
                w.reference = writes[-1]
                w.since = min(t_issue - writes[-1].t_issue, FF_HOLD_S)
        if latch:
            # (before the next cycle's collect: its issue is 2 ms after its sample)
            nxt = t + base * factors[(k + 1) % len(factors)] + 0.0015
            at = min(t_issue + offsets[k % len(offsets)]
                     + (0.005 if late[k % len(late)] else 0.0), nxt)
            if w.latch_by is not None and at > w.latch_by:
                w.held = True  # the controller's `_then_latch`: too late, held back
            elif k not in failed:  # (a failed latch: not sent, not held, `latched_s` 0)
                w.latched = at
        writes.append(w)
        if k >= REST_CYCLES and out == target and w.ff == ZERO4 and safety.at_rest:
            return writes, start, target, True
    return writes, start, target, False


jump_st = st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-50, 50))
base_st = st.floats(0.01, 0.04)
factors_st = st.lists(st.floats(0.5, 1.5), min_size=1, max_size=40)
offsets_st = st.lists(st.floats(0.001, 0.012), min_size=1, max_size=20)
late_st = st.lists(st.booleans(), min_size=1, max_size=20)


def _continued(w: Write) -> Quad:
    """Where the drives' references are at write `w` by the exact rule of the code: its
    reference write's model point moved on at the model velocity of that write's feed-forward
    (the way from it to the limiter's next step, its setpoints + ff · expect) for `w.since`."""
    r = w.reference
    assert r is not None
    p = _model(r.out)
    a = _model((r.out[0] + r.ff[0] * r.expect, r.out[1] + r.ff[1] * r.expect,
                r.out[2] + r.ff[2] * r.expect, r.out[3] + r.ff[3] * r.expect))
    g = w.since / r.expect
    return project4(STEREO, (p[0] + (a[0] - p[0]) * g, p[1] + (a[1] - p[1]) * g,
                             p[2] + (a[2] - p[2]) * g))


def _passes(w: Write, target: Quad) -> bool:
    """The reference's way passes the target within `w.since` (advance's stopping rule)."""
    r = w.reference
    assert r is not None
    p, tm = _model(r.out), _model(target)
    a = _model(tuple(r.out[i] + r.ff[i] * r.expect for i in range(4)))  # type: ignore[arg-type]
    vw = tuple((a[i] - p[i]) / r.expect for i in range(3))
    ww = sum(c * c for c in vw)
    if ww == 0.0:
        return p == tm
    s = sum((tm[i] - p[i]) * vw[i] for i in range(3)) / ww
    return 0.0 <= s <= w.since * (1.0 + 1e-6)


def _near(a: Quad, b: Quad) -> bool:
    return max(abs(x - y) for x, y in zip(a, b, strict=True)) <= 1e-9


def _check_run(writes: list[Write], start: Quad, target: Quad, reached: bool,
               latch: bool) -> dict[str, float]:
    """The properties of one simulated move; the figures beside them (the worst stage-space
    residual of the continuity, the largest speeding-up feed-forward step)."""
    assert reached, "the target was not reached at rest"
    worst = {"stage_residual_mm": 0.0, "ff_up_mm_s": 0.0}
    for k, w in enumerate(writes):
        assert abs(intersect_rays(STEREO, *w.out)[3]) <= 0.1  # one model point (µm)
        for i, lim in enumerate(AXIS_LIMITS):
            assert abs(w.ff[i]) <= lim.vmax_mm_s * (1.0 + 1e-9)
        if k < REST_CYCLES:  # zero motion: exactly today's setpoints, no feed-forward
            assert w.out == start and w.ff == ZERO4
            continue
        for i in range(4):  # no axis passes its target in the direction of travel
            sign = 1.0 if target[i] >= start[i] else -1.0
            assert (w.out[i] - target[i]) * sign <= 1e-6, (k, i)
        r = w.reference
        assert r is not None and 0.0 < w.since <= FF_HOLD_S
        if w.out == target:
            # the write that reaches the target (or rests on it): the target exactly, zero
            # feed-forward, and only where the reference's way passes it by then
            assert w.ff == ZERO4
            assert _passes(w, target) or _near(r.out, target), k
            continue
        exact = _continued(w)
        for i in range(4):
            assert w.out[i] == pytest.approx(exact[i], abs=1e-6), (k, i)
            linear = r.out[i] + r.ff[i] * w.since  # the drive's own extrapolation
            worst["stage_residual_mm"] = max(worst["stage_residual_mm"], abs(w.out[i] - linear))
            # the feed-forward step when speeding up: at most ff_step from the velocity the
            # setpoints moved at since the reference (the limiter's), and from the last
            # feed-forward but for the projection's curvature over the interval
            u = (w.out[i] - r.out[i]) / w.since
            if w.ff[i] * u > 0.0 and abs(w.ff[i]) > abs(u):
                assert abs(w.ff[i]) - abs(u) <= FF_STEP * (1.0 + 1e-6) + 1e-9, (k, i)
            # slowing down: by up to amax over the expected interval
            amax = AXIS_LIMITS[i].amax_mm_s2
            assert abs(w.ff[i] - u) <= amax * w.expect * (1.0 + 1e-6) + 1e-9, (k, i)
            if w.ff[i] * r.ff[i] >= 0.0 and abs(w.ff[i]) > abs(r.ff[i]):
                worst["ff_up_mm_s"] = max(worst["ff_up_mm_s"], abs(w.ff[i]) - abs(r.ff[i]))
        if latch:
            prev = writes[k - 1]
            if prev.held:
                assert r is writes[k - 2]  # continued from the last latched write
                assert w.latch_by is None  # never two holds in a row
            if w.latch_by is not None:
                assert w.latch_by == pytest.approx(w.expect_latch + LATCH_LATE_S, abs=1e-12)
    last = writes[-1]
    assert last.out == target and last.ff == ZERO4
    if max(abs(a - b) for a, b in zip(start, target, strict=True)) > 1.0:
        assert sum(1 for w in writes if any(w.ff)) >= 5  # a move fed forward
    return worst


# the residual of the drives' linear extrapolation against the setpoints: the model point
# moves on a straight line, each stage coordinate is its projection (a curve): with the
# interval equal to the expected one the chord is exact, else it is off by
# ~ q''/2 · since · (since - expect): seen up to ~2 µm at +-50 % jitter, ~7 µm under the
# latch (a held latch doubles the interval)
STAGE_RESIDUAL_MM = 0.02
#: the feed-forward step from one write to the next when speeding up, beyond ff_step: the
#: curvature residual over the interval (mm/s)
FF_UP_TOL = 0.15


@settings(max_examples=35, deadline=None)
@given(jump=jump_st, base=base_st, factors=factors_st)
@example(jump=(-20.3, 6.5, 47.2), base=0.03, factors=[0.5, 1.5, 1.0, 1.4, 0.6])
@example(jump=(40.0, -40.0, -50.0), base=0.01, factors=[1.5, 0.5, 0.5, 1.5, 0.9])
def test_a_limited_move_continues_the_drives_references_in_jittered_real_time(
        jump: Vec3, base: float, factors: list[float]) -> None:
    """Without the latch: each write is the last write's model point moved on at its
    feed-forward's model velocity for the real interval between their issues (exactly; in
    stage space up to the projection's curvature), one model point within vmax, its
    feed-forward stepping up by at most ff_step, stopping on the target without overshoot."""
    note(f"jump={jump!r} base={base!r} factors={factors!r}")
    writes, start, target, reached = _simulate(jump, base, factors, False, [0.0], [False])
    worst = _check_run(writes, start, target, reached, False)
    assert worst["stage_residual_mm"] <= STAGE_RESIDUAL_MM
    assert worst["ff_up_mm_s"] <= FF_STEP + FF_UP_TOL
    assert all(w.latch_by is None for w in writes)


@settings(max_examples=35, deadline=None)
@given(jump=jump_st, base=base_st, factors=factors_st, offsets=offsets_st, late=late_st)
@example(jump=(-20.3, 6.5, 47.2), base=0.03, factors=[0.5, 1.5, 1.0, 1.4, 0.6],
         offsets=[0.002, 0.011, 0.006], late=[False, False, True, False])
@example(jump=(40.0, -40.0, -50.0), base=0.04, factors=[1.5, 0.5, 0.5, 1.5, 0.9],
         offsets=[0.001, 0.012], late=[True, False, False])
def test_under_the_latch_a_limited_move_continues_from_the_last_latch(
        jump: Vec3, base: float, factors: list[float], offsets: list[float],
        late: list[bool]) -> None:
    """Under the broadcast latch: each write continues the last latched write's reference
    from its latch to this write's expected latch; a write whose latch comes past its
    `latch_by_s` is held back, the next one continues from the last latched write, and is
    never held itself."""
    note(f"jump={jump!r} base={base!r} factors={factors!r} offsets={offsets!r} late={late!r}")
    writes, start, target, reached = _simulate(jump, base, factors, True, offsets, late)
    worst = _check_run(writes, start, target, reached, True)
    assert worst["stage_residual_mm"] <= STAGE_RESIDUAL_MM
    assert worst["ff_up_mm_s"] <= FF_STEP + FF_UP_TOL
    for a, b in itertools.pairwise(writes):
        assert not (a.held and b.held)


@pytest.mark.parametrize("latch", [False, True])
def test_at_a_constant_interval_the_drives_extrapolation_is_exact(latch: bool) -> None:
    """With every interval the expected one the feed-forward's chord is the way: each write
    is the last one's setpoints + feed-forward × the interval within 1e-6 mm (the old
    constant-dt property, kept)."""
    writes, start, target, reached = _simulate((-20.0, 6.5, 47.0), 0.03, [1.0], latch,
                                               [0.005], [False])
    _check_run(writes, start, target, reached, latch)
    moving = 0
    for w in writes[REST_CYCLES + 1:]:
        r = w.reference
        assert r is not None
        if w.out == target:
            continue
        moving += 1
        for i in range(4):
            assert w.out[i] == pytest.approx(r.out[i] + r.ff[i] * w.since, abs=1e-6)
    assert moving > 20


def test_a_held_latch_is_continued_from_the_last_latched_write() -> None:
    """One late latch in the middle of a move: held back; the next write continues the
    write before it (its setpoints + feed-forward over this write's expected latch minus that
    one's latch) and has no `latch_by_s`; the move still ends at rest on the target."""
    late = [False] * 12 + [True] + [False] * 40
    writes, start, target, reached = _simulate((15.0, -10.0, 30.0), 0.025, [1.0, 0.7, 1.3],
                                               True, [0.004, 0.006], late)
    _check_run(writes, start, target, reached, True)
    held = [k for k, w in enumerate(writes) if w.held]
    assert held == [12]
    nxt = writes[13]
    assert nxt.reference is writes[11] and nxt.latch_by is None
    assert nxt.since == pytest.approx(nxt.expect_latch - writes[11].latched)
    assert writes[14].latch_by is not None  # latching resumes


def test_after_a_failed_latch_the_next_write_continues_the_stages_references() -> None:
    """The latch of write 11 fails (`_send_latch` raises: the controller reports latched_s 0,
    not held). The stages follow write 10 (the last latched) extrapolated at its
    feed-forward, or, had the broadcast reached them after all, write 11 from its expected
    latch: write 12 continues one of these (within the feed-forward step over one interval,
    0.1 mm). (It once landed ~0.5 mm ahead of both at ~18 mm/s with 25 ms cycles: the planner
    kept write 10's latch instant but advanced from write 11's state.)"""
    writes, _, _, _ = _simulate((15.0, -10.0, 30.0), 0.025, [1.0], True, [0.005], [False],
                                failed=frozenset({11}))
    w10, w11, w12 = writes[10], writes[11], writes[12]
    assert w10.latched > 0.0 and w11.latched == 0.0 and not w11.held
    assert max(abs(f) for f in w11.ff) > 10.0  # mid-move
    exp12 = w12.expect_latch
    exp11 = w11.t_issue + (exp12 - w12.t_issue)  # (a constant offset: the same)
    from_10 = max(abs(w12.out[i] - (w10.out[i] + w10.ff[i] * (exp12 - w10.latched)))
                  for i in range(4))
    from_11 = max(abs(w12.out[i] - (w11.out[i] + w11.ff[i] * (exp12 - exp11)))
                  for i in range(4))
    assert min(from_10, from_11) <= 0.1, (from_10, from_11)


def test_after_a_repeated_write_the_next_differs_by_at_most_one_limiter_step() -> None:
    """Without the latch, a cycle whose encoder read is missed does not call the planner:
    the update writes the last setpoints again with zero feed-forward (the drives' references
    stand on them), so "consecutive writes never differ by more than one limiter step"
    (update.py), which tells the planner (`hold`): the next write is the limiter's own step
    from the repeated setpoints. (Without `hold` it advanced the last point at the last
    feed-forward over two intervals: at ~40 mm/s, 30 ms cycles, 2.4 mm, twice vmax·dt.)"""
    known = _centre_known()
    safety = StageSafety(AXIS_LIMITS, _targets(known))  # type: ignore[arg-type]
    al = TimeAligner(True, True, 0.02)
    al.feed_forward = True
    planner = SetpointPlanner(AXIS_LIMITS, al)
    planner.lookahead_ff = True
    planner.ff_step_mm_s = 8.0  # (to vmax sooner)
    new = (known[0] + 40.0, known[1] - 40.0, known[2] - 50.0)
    sol = MODE.step(STEREO, new)
    target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
    dt = 0.03
    repeated: Quad | None = None
    skipped = False
    for k in range(1, 400):
        t = 1.0 + k * dt
        al.period_s = planner.period_s = dt
        al.rates.update(t, (0, 0, 0))
        al.schedule.observe(0.006, 0.014)
        if not skipped and max(abs(f) for f in planner.velocity) >= 35.0:
            skipped = True  # this cycle's read is missed: the last setpoints are repeated
            planner.hold()  # (service/cycle/update.py: the drives' references stop there)
            continue
        out = planner.step(safety, "point", MODE, STEREO, new, GEAR, sol, target, t,
                           t + 0.002, dt, BOUNDS)  # type: ignore[arg-type]
        if skipped:
            break
        repeated = out
    assert skipped and repeated is not None
    vmax_dt = AXIS_LIMITS[0].vmax_mm_s * dt
    assert max(abs(a - b) for a, b in zip(out, repeated, strict=True)) <= vmax_dt * 1.000001


# ---------------------------------------------------------------- CoordinatedLimiter.advance
LIMITS4 = tuple(AxisLimits(-120.0, 120.0, 40.0, 400.0) for _ in range(4))


def _point(dxl: float, dyl: float, z: float) -> Vec3:
    """The model point seen at the left photo's centre + (dxl, dyl) mm at height z."""
    known = _centre_known()
    s = MODE.step(STEREO, (known[0] + dxl, known[1] + dyl, z))
    return s.x_m, s.y_m, s.z_m


def _state(lim: CoordinatedLimiter) -> tuple[Any, ...]:
    return (lim.point_m, lim.velocity_m_s, lim.setpoints_mm, lim.velocities_mm_s, lim.held)


def test_advance_moves_the_point_on_at_the_velocity_for_the_time() -> None:
    p0, target = _point(0.0, 0.0, 100.0), _point(20.0, -10.0, 80.0)
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    w = tuple((b - a) * 0.5 for a, b in zip(p0, target, strict=True))  # 2 s to the target
    q0 = lim.setpoints_mm
    got = lim.advance(w, 0.03, target)  # type: ignore[arg-type]
    assert got is not None
    q, reached = got
    pn = tuple(a + b * 0.03 for a, b in zip(p0, w, strict=True))
    assert not reached
    assert q == project4(STEREO, pn) and lim.setpoints_mm == q  # type: ignore[arg-type]
    assert lim.point_m == pytest.approx(pn, abs=1e-15)
    assert lim.velocity_m_s == pytest.approx(w, rel=1e-9)
    assert lim.velocities_mm_s == pytest.approx(
        tuple((a - b) / 0.03 for a, b in zip(q, q0, strict=True)), rel=1e-12)
    assert not lim.held


@pytest.mark.parametrize("dt", [2.0, 2.5, 10.0])
def test_advance_stops_on_the_target_when_the_way_passes_it(dt: float) -> None:
    p0, target = _point(0.0, 0.0, 100.0), _point(20.0, -10.0, 80.0)
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    w = tuple((b - a) * 0.5 for a, b in zip(p0, target, strict=True))  # there in 2 s
    got = lim.advance(w, dt, target)  # type: ignore[arg-type]
    assert got is not None
    q, reached = got
    assert reached and lim.point_m == target
    assert q == project4(STEREO, target) and lim.setpoints_mm == q
    # its velocity is the way actually travelled over dt (toward the target, not beyond)
    assert lim.velocity_m_s == pytest.approx(
        tuple((b - a) / dt for a, b in zip(p0, target, strict=True)), rel=1e-9)


def test_advance_does_not_stop_on_a_target_the_way_misses_or_has_passed() -> None:
    p0, target = _point(0.0, 0.0, 100.0), _point(20.0, -10.0, 80.0)
    away = tuple((a - b) * 0.5 for a, b in zip(p0, target, strict=True))  # away from it
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    got = lim.advance(away, 0.03, target)  # type: ignore[arg-type]
    assert got is not None and not got[1]
    side = _point(20.0, -9.0, 80.0)  # a way passing 1 mm (in the photo) beside the target
    w = tuple((b - a) * 0.5 for a, b in zip(p0, side, strict=True))
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    got = lim.advance(w, 3.0, target)  # type: ignore[arg-type]
    assert got is not None and not got[1] and lim.point_m != target


def test_advance_at_rest_stays_and_is_reached_only_on_the_target() -> None:
    p0 = _point(0.0, 0.0, 100.0)
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    q0 = lim.setpoints_mm
    assert lim.advance((0.0, 0.0, 0.0), 0.02, p0) == (q0, True)
    assert lim.advance((0.0, 0.0, 0.0), 0.02, _point(1.0, 0.0, 100.0)) == (q0, False)
    assert lim.at_rest


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf])
def test_advance_with_a_bad_interval_returns_none_and_keeps_the_state(dt: float) -> None:
    p0, target = _point(0.0, 0.0, 100.0), _point(20.0, -10.0, 80.0)
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    lim.step(target, 0.02)
    before = _state(lim)
    assert lim.advance((1e-3, 0.0, 0.0), dt, target) is None
    assert _state(lim) == before


def test_advance_past_a_soft_limit_returns_none_and_keeps_the_state() -> None:
    p0, target = _point(0.0, 0.0, 100.0), _point(20.0, -10.0, 80.0)
    q0 = project4(STEREO, p0)
    # soft limits just around the start: the way leaves xl's at once
    tight = tuple(AxisLimits(q - 0.5, q + 0.5, 40.0, 400.0) for q in q0)
    lim = CoordinatedLimiter(STEREO, tight, p0)
    before = _state(lim)
    w = tuple((b - a) * 0.5 for a, b in zip(p0, target, strict=True))
    assert lim.advance(w, 0.5, target) is None  # type: ignore[arg-type]
    assert _state(lim) == before
    got = lim.advance(w, 0.001, target)  # type: ignore[arg-type]
    assert got is not None  # a short way stays within them


# ---------------------------------------------------------------- plan_mm_s2 / _dv_bounds
def test_a_plan_below_amax_bounds_the_speeding_up_and_stops_on_the_target() -> None:
    """From rest with a plan of 50 mm/s² (amax 400): every step speeding an axis up changes
    its velocity by at most plan·dt (slowing down by at most amax·dt), and the move stops on
    the target without overshoot."""
    p0, target = _point(0.0, 0.0, 100.0), _point(30.0, -20.0, 60.0)
    dt, plan = 0.02, 50.0
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    lim.plan_mm_s2 = (plan,) * 4
    q0, qt = project4(STEREO, p0), project4(STEREO, target)
    prev_v = (0.0,) * 4
    for _ in range(2000):
        q, reached = lim.step(target, dt)
        v = lim.velocities_mm_s
        for i in range(4):
            dv = abs(v[i] - prev_v[i])
            if abs(v[i]) > abs(prev_v[i]) and v[i] * prev_v[i] >= 0.0:
                assert dv <= plan * dt * (1 + 1e-6) + 1e-6, i  # speeding up: the plan
            # slowing down: up to amax (the coordinated axes brake a few % beyond the plan
            # where the projection's curvature changes their share of the way)
            assert dv <= LIMITS4[i].amax_mm_s2 * dt * (1 + 1e-6) + 1e-6, i
            sign = 1.0 if qt[i] >= q0[i] else -1.0
            assert (q[i] - qt[i]) * sign <= 1e-6
        prev_v = v
        if reached:
            break
    assert reached and lim.point_m == target


def test_too_fast_for_the_plan_near_the_target_it_slows_harder_and_stops_on_it() -> None:
    """At 30 mm/s toward a target 3 mm away with a plan of 20 mm/s² (it would need 150): the
    limiter slows down by up to amax per step (more than the plan) and stops on the target
    without overshoot; speeding up stays within the plan."""
    p0, target = _point(0.0, 0.0, 100.0), _point(3.0, 0.0, 100.0)
    dt, plan = 0.02, 20.0
    q0, qt = project4(STEREO, p0), project4(STEREO, target)
    lim = CoordinatedLimiter(STEREO, LIMITS4, p0)
    # moving at 30 mm/s on xl toward the target (the model velocity of that)
    k = 30.0 / (qt[0] - q0[0])
    w = tuple((b - a) * k for a, b in zip(p0, target, strict=True))
    qv = tuple((b - a) * k for a, b in zip(q0, qt, strict=True))
    lim.sync(p0, q0, qv, w)  # type: ignore[arg-type]
    lim.plan_mm_s2 = (plan,) * 4
    prev_v = lim.velocities_mm_s
    harder = False
    for _ in range(500):
        q, reached = lim.step(target, dt)
        v = lim.velocities_mm_s
        for i in range(4):
            dv = v[i] - prev_v[i]
            amax = LIMITS4[i].amax_mm_s2
            assert abs(dv) <= amax * dt * (1 + 1e-6) + 1e-6
            if abs(v[i]) > abs(prev_v[i]) and v[i] * prev_v[i] >= 0.0:
                assert abs(dv) <= plan * dt * (1 + 1e-6) + 1e-6  # speeding up: the plan
            if abs(dv) > plan * dt * 1.01:
                harder = True
            sign = 1.0 if qt[i] >= q0[i] else -1.0
            assert (q[i] - qt[i]) * sign <= 1e-6, i
        prev_v = v
        if reached:
            break
    assert reached and lim.point_m == target
    assert harder  # it did slow down beyond the plan (up to amax)


# ---------------------------------------------------------------- the controller's latch
class _Clock:
    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


@dataclass
class _LatchFake(FakeInstrument):
    """The fake instrument with a broadcast latch that records when it was sent."""

    sent: list[float] = field(default_factory=list)
    clock: _Clock | None = None

    async def latch(self, deadline_s: float | None) -> None:
        assert self.clock is not None
        self.sent.append(self.clock())


def _latch_controller(tmp_path: Path) -> tuple[Controller, _LatchFake, _Clock, PointStore]:
    clock = _Clock(100.0)
    inst = _LatchFake(clock=clock)
    store = PointStore(tmp_path / "dsplotter.sqlite")
    # every stage on one RTU bus: "auto" resolves to the latch with feed-forward
    ctl = Controller(_config(tmp_path), inst, store, clock=clock)
    assert ctl._latch is not None
    return ctl, inst, clock, store


def test_a_late_latch_is_held_back_counted_and_reported_and_an_early_one_sent(
        tmp_path: Path) -> None:
    """The controller's latch after both stage exchanges (`_then_latch`): past the write's
    `latch_by_s` (the injected clock) it is not sent, `latches_held` counts it, and the next
    collect reports the exchanges' latch skipped (latched_s 0); on time, or without a
    `latch_by_s`, it is sent and reported."""
    ctl, inst, clock, store = _latch_controller(tmp_path)
    sp = (1.0, 2.0, -1.0, 0.5)
    ff = (3.0, -1.0, 2.0, 0.0)

    async def cycle(latch_by: float | None, late_by: float) -> Readings:
        ctl._issue_stages(0, sp, ff, latch_by)
        clock.now += late_by  # the exchanges take this long (the clock is the test's)
        r = Readings()
        await ctl._collect_stages(r)
        return r

    async def run() -> None:
        issued = clock.now
        r = await cycle(issued + 0.010, 0.005)  # on time: sent
        assert inst.sent == [issued + 0.005] and ctl.latches == 1 and ctl.latches_held == 0
        assert r.latched_s == issued + 0.005 and not r.latch_skipped
        assert r.stages_in and r.sent_setpoints == sp
        clock.now += 0.02
        issued = clock.now
        r = await cycle(issued + 0.010, 0.015)  # late: held back, counted, reported
        assert len(inst.sent) == 1 and ctl.latches == 1 and ctl.latches_held == 1
        assert r.latch_skipped and r.latched_s == 0.0
        # the stages follow the last latched setpoints: the effect stays the first write's
        assert r.effect is not None and r.effect[2] == inst.sent[0]
        clock.now += 0.02
        r = await cycle(None, 0.5)  # no latch_by_s: always sent, however late
        assert len(inst.sent) == 2 and ctl.latches == 2 and ctl.latches_held == 1
        assert not r.latch_skipped and r.latched_s == inst.sent[-1]
        clock.now += 0.02
        issued = clock.now
        r = await cycle(issued + 0.010, 0.010)  # exactly at latch_by_s: not late
        assert len(inst.sent) == 3 and ctl.latches_held == 1 and not r.latch_skipped

    try:
        asyncio.run(run())
        ctl._update_stats()  # what the snapshot's loop statistics (and /status) carry
        assert ctl._stats.latches_held == 1 and ctl._stats.latches == 3
    finally:
        store.close()


# ---------------------------------------------------------------- not a limited move
def test_a_stateful_mode_with_the_wheels_turning_is_not_run_as_a_limited_move() -> None:
    """The profile mode is never predicted (no lead), but its wheels turn: its steps are the
    limiter's own (each within vmax·dt), not a real-time continuation over the real interval.
    (The e2e profile handover saw a 0.21 mm step at 250 Hz, beyond vmax·dt = 0.16 mm, when the
    missing lead was read as "the wheels stand still".) Intervals here are 1.5 dt."""
    known = _centre_known()
    safety = StageSafety(AXIS_LIMITS, _targets(known))  # type: ignore[arg-type]
    al = TimeAligner(True, False, 0.0)
    al.feed_forward = True
    planner = SetpointPlanner(AXIS_LIMITS, al)
    planner.lookahead_ff = True
    planner.ff_step_mm_s = 2.0
    dt = 0.004
    prev = safety.setpoints_mm
    counts = 0
    for k in range(1, 200):
        t = 1.0 + k * 1.5 * dt
        counts += 300  # 0.3 mm of the left image per 6 ms: 50 mm/s, the limiter at vmax
        al.period_s = planner.period_s = 1.5 * dt
        al.rates.update(t, (counts, 0, 0))
        assert al.rates.moving or k == 1
        now = (known[0] + counts * 0.001, known[1], known[2])
        sol = MODE.step(STEREO, now)
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        out = planner.step(safety, "profile", MODE, STEREO, now, GEAR, sol, target, t,
                           t + 0.001, dt, BOUNDS)  # type: ignore[arg-type]
        for i, lim in enumerate(AXIS_LIMITS):
            assert abs(out[i] - prev[i]) <= lim.vmax_mm_s * dt * (1.0 + 1e-9), (k, i)
        assert planner.latch_by_s is None
        prev = out
