"""Time-aligned setpoints: each stage's setpoints solved for the instant its write takes effect.

Pure and clock-free (times are passed in, monotonic seconds). On one shared RS-485 bus the right
stage's write reaches it one stage transaction after the left one's; both carry the point of the
same encoder reading, so while the wheels turn the two stages describe two different model points
(x-parallax = speed x skew). Here each stage's known coordinates are moved forward along the
encoder velocity to the instant its own write takes effect, and the mode is solved once per stage:

    known_stage = known + rate(counts/s) x gear(units/count) x horizon_stage
    horizon_stage = (issue of the stage exchanges - issue of the encoder read)
                    + the time the stage's request waits on its bus behind the other stage's

The second term comes from the bus transaction schedule: stages sharing a bus are served in the
order of `DaemonConfig.deadline_offsets_s` (left, then right), so the right stage's write waits
for the left exchange; the wait is measured as the smoothed difference of the two stage
exchanges' round trips (the right one's includes the left one's and the inter-frame gap). Stages
on buses of their own do not wait.

Bumpless by construction (property-tested in tests/test_service_motion.py):
- no velocity (a reading without increments) gives exactly the unpredicted setpoints;
- the prediction offset of every axis is clamped to vmax x min(horizon, dt): after a sudden
  stop the setpoints return to the stopped point, having passed it by at most one limiter step;
- predicted targets outside the soft limits (or a failed solve) fall back to the unpredicted
  targets of that stage.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from service.coordinated import CoordinatedLimiter
from service.safety import AxisLimiter, AxisLimits, StageSafety
from solver.errors import SolverError
from solver.modes import intersect_rays

#: Smoothing of the measured queueing wait (exponential average, weight of the newest sample).
WAIT_ALPHA = 0.2
#: Modes whose `step` keeps state (profile switches its known set): not predicted.
STATEFUL_MODES = frozenset({"profile"})
#: Modes whose four stage coordinates are the projections of one model point (the coordinated
#: limiter applies); parallax keeps a y-parallax, comparator has no model point.
POINT_MODES = frozenset({"ap", "point", "contour", "profile"})


@dataclass(frozen=True, slots=True)
class AxisBound:
    """What a predicted axis target must respect: soft range (mm) and speed (mm/s)."""

    min_mm: float
    max_mm: float
    vmax_mm_s: float


#: The rates are counted over at least this span of readings (s): at 250 Hz one cycle is 4 ms,
#: and the jitter of the reading instants (~1 ms on a busy machine) and the whole-count
#: quantisation made a two-reading rate noisy by tens of percent, a jerky prediction that
#: made the stages' ripple (and the TCP parallax) worse, not better.
RATE_WINDOW_S = 0.04
#: Readings kept for the window (more than the window holds at the highest loop rate).
RATE_HISTORY = 16


class EncoderRates:
    """Count rates (counts/s) of the three channels: the least-squares slope of the readings
    of the last `RATE_WINDOW_S` (at least the last two).

    A reading without increments gives zero rates at once (no prediction when the wheels
    stop); the first reading, a gap (`reset`) or a non-increasing time gives zero as well."""

    __slots__ = ("_hist", "rates")

    def __init__(self) -> None:
        self._hist: deque[tuple[float, tuple[int, int, int]]] = deque(maxlen=RATE_HISTORY)
        self.rates: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Forget the history (after a missed reading, a mode change, ...)."""
        self._hist.clear()
        self.rates = (0.0, 0.0, 0.0)

    def update(self, t_s: float, counts: tuple[int, int, int]) -> tuple[float, float, float]:
        """Take a reading sampled at `t_s`; returns the new rates (counts/s)."""
        hist = self._hist
        if not math.isfinite(t_s) or (hist and not t_s > hist[-1][0]):
            hist.clear()  # time went backwards (or not on): start over
        prev = hist[-1][1] if hist else None
        hist.append((t_s, counts))
        if prev is None or counts == prev:
            self.rates = (0.0, 0.0, 0.0)
            return self.rates
        # the least-squares slope of the readings back to the newest one at least
        # RATE_WINDOW_S older than this one (else all kept): every reading of the window
        # counts, so one reading's timing jitter moves the rate less than in a difference
        first = 0
        for i in range(len(hist) - 2, -1, -1):
            if t_s - hist[i][0] >= RATE_WINDOW_S:
                first = i
                break
        pts = [hist[i] for i in range(first, len(hist))]
        n = len(pts)
        tm = sum(p[0] for p in pts) / n
        stt = sum((p[0] - tm) ** 2 for p in pts)
        if not stt > 0.0:
            self.rates = (0.0, 0.0, 0.0)
            return self.rates
        out = []
        for ch in range(3):
            cm = sum(p[1][ch] for p in pts) / n
            out.append(sum((p[0] - tm) * (p[1][ch] - cm) for p in pts) / stt)
        self.rates = (out[0], out[1], out[2])
        return self.rates

    @property
    def moving(self) -> bool:
        """Any channel with a non-zero rate."""
        r = self.rates
        return r[0] != 0.0 or r[1] != 0.0 or r[2] != 0.0


class BusSchedule:
    """When each stage's write takes effect after the stage exchanges are issued (s).

    `shared`: the two stages share one bus (the left exchange is served first, the right one
    waits for it). The wait is the smoothed (`WAIT_ALPHA`) difference of the measured round
    trips, right minus left, clamped to [0, `max_wait_s`] (the right stage's slot)."""

    __slots__ = ("latch", "latch_s", "lead_s", "max_wait_s", "shared", "wait_s")

    def __init__(self, shared: bool, max_wait_s: float, latch: bool = False) -> None:
        self.shared = shared
        self.max_wait_s = max(0.0, max_wait_s)
        self.wait_s: float | None = None
        #: the broadcast latch (loop.broadcast_latch): both stages take their setpoints at the
        #: latch, which goes out when the right exchange is done: both waits are the smoothed
        #: round trip of the right exchange (latch included), the right one's shift is zero
        self.latch = latch
        self.latch_s: float | None = None
        #: half the smoothed round trip of the left exchange (s): its request is on the wire
        #: (and its setpoint in the stage) about half-way through it; both stages' common lead
        self.lead_s = 0.0

    def observe(self, left_round_trip_s: float, right_round_trip_s: float) -> None:
        """Book the round trips of one cycle's two stage exchanges (both succeeded)."""
        half = 0.5 * min(max(left_round_trip_s, 0.0), self.max_wait_s)
        if math.isfinite(half):
            self.lead_s += WAIT_ALPHA * (half - self.lead_s)
        if self.latch:
            t = max(right_round_trip_s, left_round_trip_s, 0.0)
            if math.isfinite(t):
                self.latch_s = t if self.latch_s is None else (
                    self.latch_s + WAIT_ALPHA * (t - self.latch_s))
            return
        if not self.shared:
            return
        w = min(max(right_round_trip_s - left_round_trip_s, 0.0), self.max_wait_s)
        if not math.isfinite(w):
            return
        self.wait_s = w if self.wait_s is None else self.wait_s + WAIT_ALPHA * (w - self.wait_s)

    def waits_s(self) -> tuple[float, float]:
        """(left, right) time from the issue of the exchanges to their write taking effect:
        the common lead, and on a shared bus the right one's wait behind the left one."""
        if self.latch and self.latch_s is not None:
            return self.latch_s, self.latch_s
        lead = self.lead_s
        if not self.shared or self.wait_s is None:
            return lead, lead
        return lead, lead + self.wait_s


def horizons_s(t_sample_s: float, t_issue_s: float, waits_s: tuple[float, float],
               dt_s: float) -> tuple[float, float]:
    """(left, right) prediction horizon (s): from the encoder reading's issue to each stage's
    write, each clamped to [0, dt_s] (a write always takes effect within its cycle)."""
    base = t_issue_s - t_sample_s
    cap = dt_s if (dt_s > 0.0 and math.isfinite(dt_s)) else 0.0

    def clamp(h: float) -> float:
        return min(max(h, 0.0), cap) if math.isfinite(h) else 0.0

    return clamp(base + waits_s[0]), clamp(base + waits_s[1])


def predict_known(known: Sequence[float], channels: Sequence[int], per_count: Sequence[float],
                  rates_counts_s: Sequence[float], horizon_s: float) -> tuple[float, ...]:
    """The known coordinates `horizon_s` ahead: each moved by its channel's rate x gear."""
    return tuple(k + rates_counts_s[c] * g * horizon_s
                 for k, c, g in zip(known, channels, per_count, strict=True))


#: The step (s) of the finite difference that gives each stage's feed-forward velocity.
VELOCITY_EPS_S = 0.005
ZERO4 = (0.0, 0.0, 0.0, 0.0)


def aligned_motion(mode: Any, stereo: Any, known: Sequence[float], channels: Sequence[int],
                   per_count: Sequence[float], rates_counts_s: Sequence[float],
                   horizons: tuple[float, float],
                   base: tuple[float, float, float, float],
                   bounds: tuple[AxisBound, AxisBound, AxisBound, AxisBound],
                   with_velocity: bool = True
                   ) -> tuple[tuple[float, float, float, float],
                              tuple[float, float, float, float]]:
    """(targets, velocities): the four stage targets (mm), left (xl, yl) solved for the left
    horizon, right (xr, yr) for the right one, and each axis' velocity there (mm/s, the
    feed-forward; the difference of the solves `VELOCITY_EPS_S` apart, within +-vmax);
    `base` = the unpredicted targets (the solution of `known`).

    Without velocity returns `base` itself and zero velocities. With a zero horizon a stage
    keeps its `base` target and gets the velocity there. Each axis' offset from `base` is
    clamped to its vmax x horizon; a stage whose solve fails or whose predicted target leaves
    the soft limits keeps its `base` targets and gets zero velocity."""
    if not any(rates_counts_s):
        return base, ZERO4
    out = list(base)
    vel = [0.0, 0.0, 0.0, 0.0]
    for side, h in ((0, max(horizons[0], 0.0)), (2, max(horizons[1], 0.0))):
        try:
            if h > 0.0:
                sol = mode.step(stereo, predict_known(known, channels, per_count,
                                                      rates_counts_s, h))
                pair = (sol.xl_mm, sol.yl_mm) if side == 0 else (sol.xr_mm, sol.yr_mm)
            else:
                pair = (base[side], base[side + 1])
            ahead = (mode.step(stereo, predict_known(known, channels, per_count,
                                                     rates_counts_s, h + VELOCITY_EPS_S))
                     if with_velocity else None)
        except Exception:  # a failed prediction: this stage keeps the unpredicted target
            continue
        ahead_pair = (pair if ahead is None else
                      (ahead.xl_mm, ahead.yl_mm) if side == 0 else (ahead.xr_mm, ahead.yr_mm))
        new = []
        for i, v in enumerate(pair):
            b = bounds[side + i]
            ref = base[side + i]
            if not math.isfinite(v):
                break
            step = b.vmax_mm_s * h
            v = min(max(v, ref - step), ref + step)
            if not b.min_mm <= v <= b.max_mm:
                break
            new.append(v)
        vs = [(a - p) / VELOCITY_EPS_S for a, p in zip(ahead_pair, pair, strict=True)]
        if len(new) == 2 and all(math.isfinite(x) for x in vs):
            out[side], out[side + 1] = new[0], new[1]
            for i in range(2):
                vm = bounds[side + i].vmax_mm_s
                vel[side + i] = min(max(vs[i], -vm), vm)
    return (out[0], out[1], out[2], out[3]), (vel[0], vel[1], vel[2], vel[3])


def aligned_targets(mode: Any, stereo: Any, known: Sequence[float], channels: Sequence[int],
                    per_count: Sequence[float], rates_counts_s: Sequence[float],
                    horizons: tuple[float, float],
                    base: tuple[float, float, float, float],
                    bounds: tuple[AxisBound, AxisBound, AxisBound, AxisBound]
                    ) -> tuple[float, float, float, float]:
    """The targets of `aligned_motion` (`base` itself without velocity or horizons)."""
    if not any(rates_counts_s) or (horizons[0] <= 0.0 and horizons[1] <= 0.0):
        return base
    return aligned_motion(mode, stereo, known, channels, per_count, rates_counts_s, horizons,
                          base, bounds)[0]


class TimeAligner:
    """The per-cycle state of time alignment: the encoder rates and the bus schedule."""

    __slots__ = ("enabled", "feed_forward", "period_s", "rates", "schedule")

    def __init__(self, enabled: bool, shared_stage_bus: bool, right_slot_s: float,
                 latch: bool = False) -> None:
        self.enabled = enabled
        self.rates = EncoderRates()
        self.schedule = BusSchedule(shared_stage_bus, right_slot_s, latch)
        #: the measured cycle period (s; 0 = unknown): a write takes effect within it, even
        #: when the loop runs slower than nominal (the limiter's dt is capped at nominal)
        self.period_s = 0.0
        #: a stage takes the velocity feed-forward (devices.*.feed_forward): only then are
        #: the stage velocities computed (else they stay zero: a few solves less per cycle)
        self.feed_forward = False

    def _cap_s(self, dt_s: float) -> float:
        return self.period_s if self.period_s > dt_s else dt_s

    def targets(self, mode_name: str, mode: Any, stereo: Any, known: Sequence[float],
                gearing: Any, t_sample_s: float, t_issue_s: float, dt_s: float,
                base: tuple[float, float, float, float],
                bounds: tuple[AxisBound, AxisBound, AxisBound, AxisBound]
                ) -> tuple[float, float, float, float]:
        """This cycle's stage targets: `base` when off, not moving or the mode is stateful."""
        return self.motion(mode_name, mode, stereo, known, gearing, t_sample_s, t_issue_s,
                           dt_s, base, bounds)[0]

    def motion(self, mode_name: str, mode: Any, stereo: Any, known: Sequence[float],
               gearing: Any, t_sample_s: float, t_issue_s: float, dt_s: float,
               base: tuple[float, float, float, float],
               bounds: tuple[AxisBound, AxisBound, AxisBound, AxisBound]
               ) -> tuple[tuple[float, float, float, float], tuple[float, float, float, float]]:
        """(targets, feed-forward velocities): (`base`, zeros) when off, not moving or the
        mode is stateful."""
        if (not self.enabled or mode is None or gearing is None or not self.rates.moving
                or mode_name in STATEFUL_MODES):
            return base, ZERO4
        hs = horizons_s(t_sample_s, t_issue_s, self.schedule.waits_s(), self._cap_s(dt_s))
        return aligned_motion(mode, stereo, known, gearing.channels, gearing.per_count,
                              self.rates.rates, hs, base, bounds, self.feed_forward)

    def lead(self, mode_name: str, mode: Any, stereo: Any, known: Sequence[float],
             gearing: Any, t_sample_s: float, t_issue_s: float, dt_s: float) -> ModelLead | None:
        """The time-aligned model point (`model_lead`); None when off, not moving, the mode
        is stateful or the prediction fails."""
        if (not self.enabled or mode is None or gearing is None or not self.rates.moving
                or mode_name in STATEFUL_MODES):
            return None
        hs = horizons_s(t_sample_s, t_issue_s, self.schedule.waits_s(), self._cap_s(dt_s))
        return model_lead(mode, stereo, known, gearing.channels, gearing.per_count,
                          self.rates.rates, hs, self.feed_forward or hs[1] > hs[0])


#: ds-stage: a feed-forward velocity moves the target on for at most this long after its
#: setpoint took effect (docs/simulator.md, `velocity_x`); the following error's reference
#: and the look-ahead's real-time step count on it.
FF_HOLD_S = 0.1
#: Smoothing of a typical interval, per sample: the controller's typical period
#: (`service.controller.cycle_dt`), the expected interval between writes and latch offset.
TYPICAL_ALPHA = 0.05

#: A look-ahead write's latch later than expected by more than this is held back (s): at
#: 40 mm/s the drives' references would jump back by 120 µm, beyond what a position loop of
#: 40/s follows without reaching a 500 mm/s² torque limit (`limits.ff_step_mm_s`).
LATCH_LATE_S = 0.003


@dataclass(frozen=True, slots=True)
class _RtRecord:
    """The coordinated limiter's state after a look-ahead write (model m, m/s; stage mm,
    mm/s) and the model velocity its feed-forward gave the drives (m/s)."""

    point_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    setpoints_mm: tuple[float, float, float, float]
    velocities_mm_s: tuple[float, float, float, float]
    committed_m_s: tuple[float, float, float]


#: The limited model velocity tracks the wheels' when within this fraction of it.
TRACKING_TOL = 0.25


def _near(w: tuple[float, float, float], ref: tuple[float, float, float]) -> bool:
    """`w` within `TRACKING_TOL` of `ref` (relative to |ref|)."""
    d2 = (w[0] - ref[0]) ** 2 + (w[1] - ref[1]) ** 2 + (w[2] - ref[2]) ** 2
    r2 = ref[0] ** 2 + ref[1] ** 2 + ref[2] ** 2
    return d2 <= TRACKING_TOL * TRACKING_TOL * r2


@dataclass(frozen=True, slots=True)
class ModelLead:
    """The time-aligned model point of one cycle: where the mark is when the left write takes
    effect (`point_m`), its velocity (`velocity_m_s`, m/s), and how much later the right write
    takes effect (`right_after_s`, the bus wait)."""

    point_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    right_after_s: float


def model_lead(mode: Any, stereo: Any, known: Sequence[float], channels: Sequence[int],
               per_count: Sequence[float], rates_counts_s: Sequence[float],
               horizons: tuple[float, float], with_velocity: bool = True) -> ModelLead | None:
    """The model point `horizons[0]` ahead and its velocity (a difference of two solves
    `VELOCITY_EPS_S` apart; zero without `with_velocity`, one solve less: nothing uses it on
    separate buses without feed-forward); None if a solve fails or gives no model point."""
    h = max(horizons[0], 0.0)
    try:
        a = mode.step(stereo, predict_known(known, channels, per_count, rates_counts_s, h))
        b = (mode.step(stereo, predict_known(known, channels, per_count, rates_counts_s,
                                             h + VELOCITY_EPS_S)) if with_velocity else a)
    except Exception:  # a failed prediction: not aligned
        return None
    if not (getattr(a, "model_valid", True) and getattr(b, "model_valid", True)):
        return None
    p = (a.x_m, a.y_m, a.z_m)
    w = ((b.x_m - a.x_m) / VELOCITY_EPS_S, (b.y_m - a.y_m) / VELOCITY_EPS_S,
         (b.z_m - a.z_m) / VELOCITY_EPS_S)
    if not all(math.isfinite(v) for v in (*p, *w)):
        return None
    return ModelLead(p, w, max(horizons[1] - h, 0.0))


def _per_axis_lookahead(safety: StageSafety, targets: Sequence[float],
                        out: tuple[float, float, float, float], dt_s: float, real_s: float
                        ) -> tuple[float, float, float, float]:
    """Each axis' velocity (mm/s) from setpoint `out` to the per-axis limiter's next step
    toward `targets` (its state untouched) over `real_s`; zero where not finite."""
    res = []
    for ax, t, o in zip(safety.axes, targets, out, strict=True):
        nxt = AxisLimiter(ax.limits, ax.position_mm)
        nxt.velocity_mm_s = ax.velocity_mm_s
        v = (nxt.step(t, dt_s) - o) / real_s
        res.append(v if math.isfinite(v) else 0.0)
    return res[0], res[1], res[2], res[3]


class SetpointPlanner:
    """The setpoints of one cycle: time alignment plus the coordinated limiter over the per-axis
    safety layer (service.safety.StageSafety, which keeps its own guarantees and its brake).

    In the modes of one model point (`POINT_MODES`) the coordinated limiter moves the model
    point, whether it tracks the wheels or travels a jump of the target, so every step is one
    stereo point. Time-aligned:
    - its target is the model point at the instant the left write takes effect (`ModelLead`),
      so while the wheels turn it heads for where the mark will be, not where it was read;
    - the right stage gets the limited point moved on along the limited model velocity by the
      bus wait behind the left write (never past a still target, and within the right axes'
      own vmax / amax steps from their last setpoints): both stages describe the same model
      point at the instants their writes take effect, also while the limiter travels a step;
    - the feed-forward velocity (`velocity`, for drives with `feed_forward`) is the limited model
      velocity projected into each stage, while the wheels turn; zero when they stand still
      (a limited move, a stop: the last setpoints are where the stages stop), unless
      `lookahead_ff` (`loop.lookahead_ff`, on in the daemon): then a limited move runs in real
      time: each setpoint is where the last write's feed-forward has taken the drives'
      references by the instant it takes effect (`CoordinatedLimiter.advance`; under the latch
      counted from the last latch, `observe_latch`), its feed-forward the velocity onto the
      limiter's next step over the expected interval (`CoordinatedLimiter.peek`), planned so
      that the feed-forward speeds up by at most `ff_step_mm_s` per write and brakes on a
      schedule of that rate; a latch too late for such a write (or failed) is held back
      (`latch_by_s`) and the next continues from the last one latched. So the references are
      continuous whatever the cycle's length, and the velocity steps stay near what the drive
      follows linearly (docs/PERFORMANCE.md, issue 14, seventh pass).
    Elsewhere (parallax, comparator, no model point, or the last setpoints not one stereo point)
    the time-aligned targets go through the per-axis limiter. The per-axis limiter's state is
    kept on what is written, so either can take over.
    """

    __slots__ = ("_coord", "_coord_reached", "_issue_s", "_last_point", "_last_w",
                 "_latch_off_s", "_latched_s", "_own", "_rt_applied", "_rt_held",
                 "_rt_interval", "_rt_rec", "_rt_t", "_rt_w", "aligner", "coordinated",
                 "ff_step_mm_s", "latch_by_s", "limits", "lookahead_ff", "period_s", "velocity")

    def __init__(self, limits: Sequence[AxisLimits], aligner: TimeAligner,
                 coordinated: bool = True) -> None:
        self.limits = tuple(limits)
        self.aligner = aligner
        self.coordinated = coordinated
        self._coord: CoordinatedLimiter | None = None
        self._last_point: tuple[float, float, float] | None = None
        self._last_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._coord_reached = False
        #: the coordinated limiter's own (unshifted) state continues from the last step: the
        #: setpoints written then, the right stage's time shift included
        self._own: tuple[float, float, float, float] | None = None
        #: the feed-forward velocity of the last step's setpoints (mm/s)
        self.velocity: tuple[float, float, float, float] = ZERO4
        #: the measured period of the cycle (start to start, s; 0 = unknown): a step's real time
        self.period_s = 0.0
        #: a limited move in real time with the look-ahead feed-forward (the class docstring;
        #: `loop.lookahead_ff`, on in the daemon; False: zero feed-forward in such a move)
        self.lookahead_ff = False
        #: real time (look-ahead): the model velocity the last write's feed-forward gave the
        #: drives (m/s; None: the last write was not a look-ahead step), that write's issue
        #: instant (monotonic s) and the smoothed interval between writes (s, 0 = unknown)
        self._rt_w: tuple[float, float, float] | None = None
        #: with `lookahead_ff`: the largest change of an axis' feed-forward from one write to
        #: the next in a limited move (mm/s; 0 = amax alone), `limits.ff_step_mm_s`
        self.ff_step_mm_s = 0.0
        #: under the broadcast latch (`observe_latch`): the issue instant of the last write,
        #: when the last latch went out, the smoothed time from a write's issue to its latch
        #: (s); the limiter's state after the last look-ahead write (`_RtRecord`) and after
        #: the last one latched; the last latch was held back (`latch_by_s`)
        self._issue_s = 0.0
        self._latched_s = 0.0
        self._latch_off_s = 0.0
        self._rt_rec: _RtRecord | None = None
        self._rt_applied: _RtRecord | None = None
        self._rt_held = False
        #: the latest instant this write's latch may go out (monotonic s; None: any): a
        #: look-ahead write continues the drives' references at its expected latch; a latch
        #: later than that by `LATCH_LATE_S` would make them jump back by their motion
        #: meanwhile, so it is held back (never two in a row) and the next write continues
        #: from the last latched one
        self.latch_by_s: float | None = None
        self._rt_t = 0.0
        self._rt_interval = 0.0

    def reset(self) -> None:
        """Forget the model-point history (after a stop, a fault, a new orientation)."""
        self._last_point = None
        self._last_w = (0.0, 0.0, 0.0)
        self._own = None
        self._rt_w = None
        self._rt_rec = self._rt_applied = None
        self._rt_held = False
        self.latch_by_s = None
        self.velocity = ZERO4

    def hold(self) -> None:
        """This cycle repeats the last setpoints without feed-forward (a missed reading): the
        drives' references stop there, so the next step is the limiter's own from them, not a
        continuation at the last feed-forward."""
        self._rt_w = None
        self._rt_rec = None

    def observe_latch(self, latched_s: float, held: bool) -> None:
        """The broadcast latch of the last write: when it went out (monotonic s, 0: it did
        not: held back (`held`, `latch_by_s`) or failed) and whether it was held back. Call
        once per cycle before `step` (the collected exchanges are the last write's)."""
        rec, self._rt_rec = self._rt_rec, None
        self._rt_held = False
        self.latch_by_s = None
        if latched_s > 0.0:
            off = latched_s - self._issue_s
            if self._issue_s > 0.0 and 0.0 < off < FF_HOLD_S:
                self._latch_off_s = off if self._latch_off_s <= 0.0 else (
                    self._latch_off_s + TYPICAL_ALPHA * (off - self._latch_off_s))
            self._latched_s = latched_s
            self._rt_applied = rec
        elif self._rt_applied is not None:
            # held back, or failed (a broadcast has no answer: counted as not applied): the
            # stages follow the last latched write, and the next step continues from it
            self._rt_held = True
        self._issue_s = 0.0

    def _interval_s(self, t_issue_s: float, dt_s: float) -> tuple[float, float]:
        """(the real time since the last write's issue, capped at `FF_HOLD_S`: how far the
        drives' references moved on since; the expected interval to the next write), s. The
        expected interval is smoothed like the controller's typical period."""
        since = t_issue_s - self._rt_t if self._rt_t > 0.0 else 0.0
        self._rt_t = t_issue_s
        if not (0.0 < since < 1.0):
            since = 0.0
        if since > 0.0:
            base = self._rt_interval if self._rt_interval > 0.0 else since
            self._rt_interval = base + TYPICAL_ALPHA * (min(since, FF_HOLD_S) - base)
        expect = self._rt_interval if self._rt_interval > 0.0 else dt_s
        return min(since, FF_HOLD_S), expect

    def step(self, safety: StageSafety, mode_name: str, mode: Any, stereo: Any,
             known: Sequence[float], gearing: Any, solution: Any,
             target: tuple[float, float, float, float], t_sample_s: float, t_issue_s: float,
             dt_s: float, bounds: tuple[AxisBound, AxisBound, AxisBound, AxisBound]
             ) -> tuple[float, float, float, float]:
        """This cycle's four setpoints (mm); `velocity` their feed-forward (mm/s)."""
        coordinated = (self.coordinated and stereo is not None and solution is not None
                       and solution.model_valid and mode_name in POINT_MODES and dt_s > 0.0)
        since_s, expect_s = self._interval_s(t_issue_s, dt_s)
        self._issue_s = t_issue_s
        self.latch_by_s = None
        latched = self.aligner.schedule.latch and self._latch_off_s > 0.0 and self._latched_s
        if latched:
            # under the latch the drives' references run from the last latch on: this write
            # takes effect at its own latch, expected the usual time after its issue
            since_s = min(t_issue_s + self._latch_off_s - self._latched_s, FF_HOLD_S)
        if coordinated:
            lead = self.aligner.lead(mode_name, mode, stereo, known, gearing, t_sample_s,
                                     t_issue_s, dt_s)
            got = self._coordinated(safety, stereo, solution, target, lead, dt_s,
                                    since_s, expect_s)
            if got is not None:
                out, self.velocity = got
                self._remember(stereo, out, dt_s)
                return out
        self._own = None
        self._rt_w = None
        self._rt_rec = None
        aligned, vel = self.aligner.motion(mode_name, mode, stereo, known, gearing,
                                           t_sample_s, t_issue_s, dt_s, target, bounds)
        out = safety.step(aligned, dt_s)
        if safety.clipped:
            vel = ZERO4  # a target beyond the soft limits: no feed-forward
        elif any(abs(o - a) > 1e-9 for o, a in zip(out, aligned, strict=True)):
            # the per-axis limiter moves the stages (a long move, e.g. the comparator's): the
            # feed-forward takes each stage from this setpoint to the limiter's next one (its
            # plan one step ahead, toward the same targets) in real time (the step takes the
            # measured period), so the stages follow its ramp without the lag of a stepped
            # target (at vmax on a shared RTU bus that lag exceeded the following-error bound)
            real = self.period_s if self.period_s > dt_s else dt_s
            vel = (_per_axis_lookahead(safety, aligned, out, dt_s, real)
                   if self.aligner.feed_forward and real > 0.0 else ZERO4)
        self.velocity = vel
        self._remember(stereo, out, dt_s)
        return out

    @staticmethod
    def _write_into(safety: StageSafety, out: Sequence[float], dt_s: float) -> None:
        """Keep the per-axis limiters' state (setpoint, velocity) on what is written."""
        for ax, p_mm in zip(safety.axes, out, strict=True):
            ax.velocity_mm_s = (p_mm - ax.position_mm) / dt_s
            ax.position_mm = p_mm
            ax.clipped = False

    def _remember(self, stereo: Any, out: tuple[float, float, float, float],
                  dt_s: float) -> None:
        """The model point of this write and its velocity since the last one (m, m/s)."""
        last = self._last_point
        self._last_point = None
        self._last_w = (0.0, 0.0, 0.0)
        if stereo is None:
            return
        try:
            x, y, z, _ = intersect_rays(stereo, *out)
        except (SolverError, ArithmeticError):
            return
        self._last_point = (x, y, z)
        if last is not None and dt_s > 0.0:
            self._last_w = ((x - last[0]) / dt_s, (y - last[1]) / dt_s, (z - last[2]) / dt_s)

    def _coordinated(self, safety: StageSafety, stereo: Any, solution: Any,
                     target_mm: tuple[float, float, float, float],
                     lead: ModelLead | None, dt_s: float, since_s: float = 0.0,
                     expect_s: float = 0.0
                     ) -> tuple[tuple[float, float, float, float],
                                tuple[float, float, float, float]] | None:
        """(setpoints, feed-forward) of the coordinated step toward the time-aligned model
        point, or None when the coordinated limiter cannot move the last setpoints (they are
        not one stereo point: the per-axis limiter then moves them)."""
        coord = self._coord
        target = (solution.x_m, solution.y_m, solution.z_m)
        if coord is None or coord.stereo is not stereo:
            coord = self._coord = CoordinatedLimiter(stereo, self.limits, target)
            self._own = None
            self._rt_w = self._rt_applied = None  # (the records are of the old orientation)
            self._rt_held = False
        self._coord_reached = False
        if self._own is None:
            # continue from what was written (by the per-axis limiter, or at a start)
            prev = safety.setpoints_mm
            if self._last_point is None:
                try:
                    px, py, pz, _ = intersect_rays(stereo, *prev)
                except (SolverError, ArithmeticError):
                    return None
                self._last_point = (px, py, pz)
            w = (0.0, 0.0, 0.0) if safety.at_rest else self._last_w
            vel = tuple(ax.velocity_mm_s for ax in safety.axes)
            coord.sync(self._last_point, prev, vel, w)  # type: ignore[arg-type]
        aim = lead.point_m if lead is not None else target
        look = self.lookahead_ff and self.aligner.enabled and self.aligner.feed_forward
        committed = self._rt_w
        self._rt_w = None
        advanced = None
        held = self._rt_held and self._rt_applied is not None
        if held:
            # the last write's latch was held back: the stages follow the one before, and so
            # does the limiter (its state then, and the velocity it gave the drives)
            rec = self._rt_applied
            assert rec is not None
            coord.sync(rec.point_m, rec.setpoints_mm, rec.velocities_mm_s, rec.velocity_m_s)
            committed = rec.committed_m_s
            for ax, q_mm, v_mm_s in zip(safety.axes, rec.setpoints_mm, rec.velocities_mm_s,
                                        strict=True):
                ax.position_mm, ax.velocity_mm_s = q_mm, v_mm_s
        # a limited move: the wheels stand still (no lead: none is predicted then), or a jump
        # of the counts read as one huge rate; not a lead missing for another reason (a
        # stateful mode is never predicted, the wheels may turn: its steps are the limiter's)
        limited = look and (not self.aligner.rates.moving if lead is None
                            else self._beyond_vmax(stereo, coord.point_m, lead))
        # a limited move plans its accelerations for feed-forward steps of `ff_step_mm_s` from
        # one write to the next (slowing down harder only if it must)
        step_s = expect_s or dt_s
        coord.plan_mm_s2 = (tuple(min(lim.amax_mm_s2, self.ff_step_mm_s / step_s)
                                  for lim in self.limits)  # type: ignore[assignment]
                            if limited and self.ff_step_mm_s > 0.0 else None)
        if (limited and (self._own is not None or held) and since_s > 0.0
                and (committed is not None or coord.at_rest)):
            # real time: the drives' references moved on at the last feed-forward since the
            # last write; this setpoint is where they got to (no jump at the write, whatever
            # the cycle's length), stopping on the target
            advanced = coord.advance(committed or (0.0, 0.0, 0.0), since_s, aim)
        if advanced is not None:
            q, reached = advanced
        else:
            q, reached = coord.step(aim, dt_s)
        if coord.held:
            # the last setpoints are not one stereo point (the comparator's held stage, any
            # parallax): no model point is within one step of them, the coordinated limiter
            # would hold them for ever; the per-axis limiter moves them to the target instead
            self._own = None
            return None
        self._coord_reached = reached
        self._own = q
        p, w = coord.point_m, coord.velocity_m_s
        # the limiter steps once per cycle with dt capped at the nominal period: in real time
        # (a loop slower than nominal) its step takes the measured period
        real = self.period_s if self.period_s > dt_s else dt_s
        if advanced is None:
            w = (w[0] * dt_s / real, w[1] * dt_s / real, w[2] * dt_s / real)
        tracking = lead is not None and any(lead.velocity_m_s) and (
            reached or _near(w, lead.velocity_m_s))
        if tracking:
            # the wheels turn and the limiter tracks them: the mark's own velocity (from the
            # encoder rates over RATE_WINDOW_S) for the right stage's shift and the
            # feed-forward; the limiter's step-to-step velocity is noisier (the cycle's jitter
            # moves every target), and the right write takes the velocity over a bus wait
            # later than the left one. A limiter well behind the wheels (at vmax, accelerating)
            # keeps its own velocity: that is how the setpoints move.
            w = lead.velocity_m_s
        # a still target reached: written as solved (the projection could land an ulp beside
        # it, and the per-axis limiter's state with it)
        out = list(target_mm if reached and lead is None else q)
        if lead is not None and self.aligner.enabled and lead.right_after_s > 0.0 and any(w):
            # the wheels turn: the right write takes effect the bus wait after the left one,
            # so it gets the point the mark has reached by then. (Not during a limited move
            # toward a still target: shifting along the limiter's changing velocity made the
            # parallax of a 60 mm step worse, p99 158 -> 326 µm in the closed-loop model.)
            out[2], out[3] = self._shifted_right(stereo, safety, p, w, lead.right_after_s,
                                                 q=q, dt_s=dt_s)
        ff = ZERO4
        if self.aligner.feed_forward:
            if lead is not None and (tracking or lead.right_after_s > 0.0 or not look):
                ff = self._feed_forward(stereo, p, w, lead.right_after_s)
            elif look and not reached:
                # a limited move (toward a still target, or far behind the wheels): the
                # velocity that takes each drive from this setpoint to the limiter's next one
                # in the expected interval to the next write (its plan one step ahead), so
                # the drive's own extrapolation (setpoint + v·t) follows the planned path,
                # every axis in proportion; the next step continues from where that took them
                ff, self._rt_w = self._lookahead(coord, aim, q, step_s)
            elif look and lead is None:
                self._rt_w = (0.0, 0.0, 0.0)  # at rest on the target: nothing moves on
        outq = (out[0], out[1], out[2], out[3])
        if self._rt_w is not None and advanced is not None:
            self._rt_rec = _RtRecord(coord.point_m, coord.velocity_m_s, outq,
                                     coord.velocities_mm_s, self._rt_w)
            moving = any(self._rt_w) or any(committed or ())
            if (moving and self.aligner.schedule.latch and self._latch_off_s > 0.0
                    and not held and self._rt_applied is not None):
                self.latch_by_s = self._issue_s + self._latch_off_s + LATCH_LATE_S
        self._write_into(safety, outq, since_s if advanced is not None else dt_s)
        return outq, ff

    def _beyond_vmax(self, stereo: Any, p: tuple[float, float, float], lead: ModelLead) -> bool:
        """The wheels move the mark faster than some axis' vmax at `p` (a jump of the counts
        reads as a huge rate for one reading): a limited move, not a motion to track."""
        v = self._feed_forward(stereo, p, lead.velocity_m_s, 0.0, clip=False)
        return any(abs(a) > lim.vmax_mm_s for a, lim in zip(v, self.limits, strict=True))

    def _shifted_right(self, stereo: Any, safety: StageSafety, p: tuple[float, float, float],
                       w: tuple[float, float, float], shift: float,
                       q: tuple[float, float, float, float], dt_s: float
                       ) -> tuple[float, float]:
        """The right stage's setpoints: the limited point `shift` s on along `w`, each axis
        within its vmax / amax step from the last setpoint and inside its soft limits."""
        ps = (p[0] + w[0] * shift, p[1] + w[1] * shift, p[2] + w[2] * shift)
        try:
            xr, yr = stereo.right.project(*ps)
        except (SolverError, ArithmeticError, ValueError):
            return q[2], q[3]
        res = []
        for i, v in ((2, xr), (3, yr)):
            if not math.isfinite(v):
                return q[2], q[3]
            ax, lim = safety.axes[i], self.limits[i]
            u = ax.velocity_mm_s
            lo = max(-lim.vmax_mm_s, u - lim.amax_mm_s2 * dt_s)
            hi = min(lim.vmax_mm_s, u + lim.amax_mm_s2 * dt_s)
            base = ax.position_mm
            v = min(max(v, base + lo * dt_s), base + hi * dt_s)
            if lim.min_mm <= base <= lim.max_mm:
                v = min(max(v, lim.min_mm), lim.max_mm)
            res.append(v)
        return res[0], res[1]

    def _lookahead(self, coord: CoordinatedLimiter, aim: tuple[float, float, float],
                   q: tuple[float, float, float, float], dt_s: float
                   ) -> tuple[tuple[float, float, float, float],
                              tuple[float, float, float] | None]:
        """(each axis' velocity (mm/s) from setpoints `q` to the limiter's next step toward
        `aim` in `dt_s`, the expected interval to the next write, within +-vmax; the model
        velocity of that step, m/s): zeros and None if that step holds."""
        got = coord.peek(aim, dt_s)
        if got is None:
            return ZERO4, None
        nxt, _, w = got
        res = []
        for a, b, lim in zip(q, nxt, self.limits, strict=True):
            v = (b - a) / dt_s
            if not math.isfinite(v) or abs(v) > lim.vmax_mm_s * (1.0 + 1e-9):
                return ZERO4, None
            res.append(v)
        if not all(math.isfinite(c) for c in w):
            return ZERO4, None
        return (res[0], res[1], res[2], res[3]), w

    def _feed_forward(self, stereo: Any, p: tuple[float, float, float],
                      w: tuple[float, float, float], shift: float, clip: bool = True
                      ) -> tuple[float, float, float, float]:
        """Each axis' velocity (mm/s) of the model point `p` moving at `w`, the right stage's
        at its shifted instant, within +-vmax (unless not `clip`)."""
        eps = VELOCITY_EPS_S
        out = []
        try:
            for cam, t0 in ((stereo.left, 0.0), (stereo.right, shift)):
                a = cam.project(p[0] + w[0] * t0, p[1] + w[1] * t0, p[2] + w[2] * t0)
                t1 = t0 + eps
                b = cam.project(p[0] + w[0] * t1, p[1] + w[1] * t1, p[2] + w[2] * t1)
                out += [(b[0] - a[0]) / eps, (b[1] - a[1]) / eps]
        except (SolverError, ArithmeticError, ValueError):
            return ZERO4
        res = []
        for v, lim in zip(out, self.limits, strict=True):
            if not math.isfinite(v):
                return ZERO4
            res.append(min(max(v, -lim.vmax_mm_s), lim.vmax_mm_s) if clip else v)
        return res[0], res[1], res[2], res[3]
