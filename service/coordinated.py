"""Coordinated limiter: limit the motion of the model point, so every setpoint is one stereo point.

Pure and clock-free (the cycle period `dt_s` is passed in). Limiting each stage axis on its own
(service.safety.AxisLimiter) lets the four setpoints of a limited move describe four different
model points: the axis with the longest way lags the others, the stages show parallax. Here the
*model point* P is limited instead, the way a trajectory planner keeps the joints on the path:

1. the desired step heads straight for the target T, scaled so that no axis (the projections
   of the point into both photos, in each stage's frame) exceeds vmax, and every axis can still
   stop on its own target with decelerations of amax (the per-axis trapezoid's stopping speed);
2. the model velocity moves from the last one toward the desired one by the largest fraction
   that keeps every axis' velocity change within amax·dt and every axis inside its soft limits
   (found exactly, on the projected points, by bisection);
3. the setpoints are the projections of the new model point into both photos.

So every limited step is one model point (the rays of the four setpoints meet), no axis exceeds
its vmax or amax (up to the projection's curvature within one step, far below the limits' own
resolution), and a target is reached at rest in about the time the slowest axis needs alone.
Units: model metres (and m/s), stage millimetres (and mm/s, mm/s²), seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from service.safety import AxisLimits, stopping_speed
from solver.errors import SolverError
from solver.photo import Stereo

Vec3 = tuple[float, float, float]
Quad = tuple[float, float, float, float]

#: Bisection steps for the largest feasible fraction (2^-30 of the step).
BISECT_STEPS = 30
#: Relative tolerance of the limit checks (float round-off of the projections).
REL_TOL = 1e-9
#: `advance` stops on the target when its way passes within this fraction of the distance
ON_WAY_REL = 1e-6


def project4(stereo: Stereo, p: Vec3) -> Quad:
    """The four stage coordinates (xl, yl, xr, yr) mm of model point `p` (m)."""
    xl, yl = stereo.left.project(p[0], p[1], p[2])
    xr, yr = stereo.right.project(p[0], p[1], p[2])
    return xl, yl, xr, yr


class CoordinatedLimiter:
    """The limited model point, its model velocity and the four axes' setpoints and velocities.

    `limits`: the four axes in the order xl, yl, xr, yr (service.safety.AXES)."""

    __slots__ = ("held", "limits", "plan_mm_s2", "point_m", "setpoints_mm", "stereo",
                 "velocities_mm_s", "velocity_m_s")

    def __init__(self, stereo: Stereo, limits: Sequence[AxisLimits], point_m: Vec3) -> None:
        if len(limits) != 4:
            raise ValueError(f"four axis limits expected, got {len(limits)}")
        self.stereo = stereo
        self.limits = tuple(limits)
        self.point_m: Vec3 = point_m
        self.velocity_m_s: Vec3 = (0.0, 0.0, 0.0)
        self.setpoints_mm: Quad = project4(stereo, point_m)
        self.velocities_mm_s: Quad = (0.0, 0.0, 0.0, 0.0)
        #: the last step found no feasible model point and held the setpoints: the setpoints it
        #: continued from are not one stereo point (their rays do not meet, e.g. after the
        #: comparator), so no model point is within one step of them; the caller must move them
        #: another way (the per-axis limiter), a coordinated hold would last for ever
        self.held = False
        #: the acceleration each axis plans with (mm/s², at most its amax; None: amax):
        #: speeding up and braking on schedule at it, slowing down faster (up to amax) only
        #: when already too fast to stop on the target at it, so a lower plan never overshoots
        self.plan_mm_s2: Quad | None = None

    def reset(self, point_m: Vec3, velocities_mm_s: Quad = (0.0, 0.0, 0.0, 0.0),
              velocity_m_s: Vec3 = (0.0, 0.0, 0.0)) -> None:
        """Restart at `point_m` (at rest unless the current velocities are given)."""
        self.point_m = point_m
        self.velocity_m_s = velocity_m_s
        self.setpoints_mm = project4(self.stereo, point_m)
        self.velocities_mm_s = velocities_mm_s

    def sync(self, point_m: Vec3, setpoints_mm: Quad, velocities_mm_s: Quad,
             velocity_m_s: Vec3) -> None:
        """Continue from what was written last by another limiter: the setpoints and axis
        velocities as written (the next step's limits count from them), `point_m` the model
        point they describe and `velocity_m_s` its velocity."""
        self.point_m = point_m
        self.velocity_m_s = velocity_m_s
        self.setpoints_mm = setpoints_mm
        self.velocities_mm_s = velocities_mm_s

    @property
    def at_rest(self) -> bool:
        """True when the last step left every axis at zero velocity."""
        return not any(self.velocities_mm_s)

    def peek(self, target_m: Vec3, dt_s: float) -> tuple[Quad, bool, Vec3] | None:
        """What the next `step(target_m, dt_s)` would give, with the model velocity of that
        step (m/s; None: it would hold), the state left unchanged (the plan one cycle ahead:
        the feed-forward of a limited move lands on it)."""
        saved = (self.point_m, self.velocity_m_s, self.setpoints_mm, self.velocities_mm_s,
                 self.held)
        try:
            q, reached = self.step(target_m, dt_s)
            if self.held:
                return None
            w = self.velocity_m_s
        finally:
            (self.point_m, self.velocity_m_s, self.setpoints_mm, self.velocities_mm_s,
             self.held) = saved
        return q, reached, w

    def advance(self, w_m_s: Vec3, dt_s: float, target_m: Vec3) -> tuple[Quad, bool] | None:
        """Move the point on at model velocity `w_m_s` (m/s) for `dt_s` of real time, stopping
        on `target_m` if the way passes it: (the four setpoints mm, whether the target was
        reached). The velocity is the one the drives were given with the last setpoints (their
        feed-forward, `peek`'s step): their references moved on that way since, so this
        setpoint continues them without a jump whatever the cycle's length. None (the state
        unchanged) if the new point does not project or leaves a soft limit."""
        p, q0 = self.point_m, self.setpoints_mm
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            return None
        d = (target_m[0] - p[0], target_m[1] - p[1], target_m[2] - p[2])
        ww = w_m_s[0] ** 2 + w_m_s[1] ** 2 + w_m_s[2] ** 2
        reached = False
        if ww == 0.0:
            pn = p
            reached = p == target_m
        else:
            # the instant the way is nearest the target, and how near it passes
            s = (d[0] * w_m_s[0] + d[1] * w_m_s[1] + d[2] * w_m_s[2]) / ww
            miss2 = ((d[0] - w_m_s[0] * s) ** 2 + (d[1] - w_m_s[1] * s) ** 2
                     + (d[2] - w_m_s[2] * s) ** 2)
            dd = d[0] ** 2 + d[1] ** 2 + d[2] ** 2
            if 0.0 <= s <= dt_s and miss2 <= ON_WAY_REL ** 2 * dd:
                pn, reached = target_m, True
            else:
                pn = (p[0] + w_m_s[0] * dt_s, p[1] + w_m_s[1] * dt_s, p[2] + w_m_s[2] * dt_s)
        try:
            q = project4(self.stereo, pn)
        except (SolverError, ArithmeticError, ValueError):
            return None
        for i in range(4):
            lim = self.limits[i]
            if not math.isfinite(q[i]):
                return None
            if lim.min_mm <= q0[i] <= lim.max_mm and not lim.min_mm <= q[i] <= lim.max_mm:
                return None
        self.held = False
        self.velocity_m_s = ((pn[0] - p[0]) / dt_s, (pn[1] - p[1]) / dt_s, (pn[2] - p[2]) / dt_s)
        self.velocities_mm_s = ((q[0] - q0[0]) / dt_s, (q[1] - q0[1]) / dt_s,
                                (q[2] - q0[2]) / dt_s, (q[3] - q0[3]) / dt_s)
        self.point_m = pn
        self.setpoints_mm = q
        return q, reached

    def _plan_a(self, i: int) -> float:
        lim = self.limits[i]
        plan = self.plan_mm_s2
        return lim.amax_mm_s2 if plan is None else min(plan[i], lim.amax_mm_s2)

    def _dv_bounds(self, i: int, dt_s: float) -> tuple[float, float]:
        """(the lowest, the highest) velocity change of axis i in one step (mm/s): speeding
        up by the planned acceleration, slowing down by up to amax."""
        u = self.velocities_mm_s[i]
        up, full = self._plan_a(i) * dt_s, self.limits[i].amax_mm_s2 * dt_s
        if u > 0.0:
            return -full, up
        if u < 0.0:
            return -up, full
        return -up, up

    def _feasible(self, q: Quad, dt_s: float) -> bool:
        q0, u = self.setpoints_mm, self.velocities_mm_s
        for i in range(4):
            lim = self.limits[i]
            v = (q[i] - q0[i]) / dt_s
            if abs(v) > lim.vmax_mm_s * (1.0 + REL_TOL):
                return False
            lo, hi = self._dv_bounds(i, dt_s)
            tol = REL_TOL * lim.amax_mm_s2 * dt_s + REL_TOL * lim.vmax_mm_s
            if not lo - tol <= v - u[i] <= hi + tol:
                return False
            if lim.min_mm <= q0[i] <= lim.max_mm and not lim.min_mm <= q[i] <= lim.max_mm:
                return False
        return True

    def _blend(self, at: Any, b0: Vec3, wt: Vec3, dt_s: float) -> tuple[Vec3, Quad]:
        """The largest fraction g of the way from model velocity b0 (feasible) to wt that is
        feasible: first the estimate from the axis velocities at both ends (they are nearly
        linear in g), checked exactly, then bisection if it does not hold."""
        start, end = at(b0), at(wt)
        q0, u = self.setpoints_mm, self.velocities_mm_s
        g_max = 1.0
        for i in range(4):
            lim = self.limits[i]
            v0 = (start[1][i] - q0[i]) / dt_s
            dv = (end[1][i] - q0[i]) / dt_s - v0
            if dv == 0.0:
                continue
            lo, hi = self._dv_bounds(i, dt_s)
            for bound, upper in ((lim.vmax_mm_s, True), (u[i] + hi, True),
                                 (-lim.vmax_mm_s, False), (u[i] + lo, False)):
                g = (bound - v0) / dv
                if (dv > 0.0) == upper and 0.0 <= g < g_max:
                    g_max = g

        def mix(g: float) -> Vec3:
            return (b0[0] + g * (wt[0] - b0[0]), b0[1] + g * (wt[1] - b0[1]),
                    b0[2] + g * (wt[2] - b0[2]))

        guess = at(mix(g_max * (1.0 - 1e-7)))
        if self._feasible(guess[1], dt_s):
            return guess
        lo, hi, best = 0.0, g_max, start
        for _ in range(BISECT_STEPS):
            mid = 0.5 * (lo + hi)
            c = at(mix(mid))
            if self._feasible(c[1], dt_s):
                lo, best = mid, c
            else:
                hi = mid
        return best

    def step(self, target_m: Vec3, dt_s: float) -> tuple[Quad, bool]:
        """One cycle toward model point `target_m`: (the four setpoints mm, whether the target
        was reached in this step). A target that does not project (or a bad dt) holds."""
        p = self.point_m
        q0 = self.setpoints_mm
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            return q0, p == target_m
        try:
            qt = project4(self.stereo, target_m)
        except (SolverError, ArithmeticError, ValueError):
            qt = q0
            target_m = p
        if not all(math.isfinite(v) for v in (*qt, *target_m)):
            qt, target_m = q0, p
        # 1. the desired fraction of the way this step (vmax, stopping on every axis' target)
        frac = 1.0
        for i in range(4):
            d = abs(qt[i] - q0[i])
            if d <= 0.0:
                continue
            lim = self.limits[i]
            speed = min(lim.vmax_mm_s, d / dt_s, stopping_speed(d, self._plan_a(i), dt_s))
            frac = min(frac, speed * dt_s / d)
        w0 = self.velocity_m_s
        wt = ((target_m[0] - p[0]) * frac / dt_s, (target_m[1] - p[1]) * frac / dt_s,
              (target_m[2] - p[2]) * frac / dt_s)

        def at(w: Vec3) -> tuple[Vec3, Quad]:
            pn = (p[0] + w[0] * dt_s, p[1] + w[1] * dt_s, p[2] + w[2] * dt_s)
            return pn, project4(self.stereo, pn)

        # 2. the largest feasible fraction of the velocity change (exact, on projections)
        chosen: tuple[Vec3, Quad] | None = None
        reached = False
        if frac >= 1.0 and self._feasible(qt, dt_s):
            chosen, reached = (target_m, qt), True
        if chosen is None:
            cand = at(wt)
            if self._feasible(cand[1], dt_s):
                chosen = cand
        if chosen is None:
            base: Vec3 | None = w0
            if not self._feasible(at(w0)[1], dt_s):
                # the last velocity itself no longer fits (the projection's curvature moved it
                # past vmax): the slightest slow-down that fits is the start of the blend
                base = None
                for k in (*range(40, 0, -1), None):
                    b = 0.0 if k is None else 1.0 - 2.0 ** -k
                    wb = (w0[0] * b, w0[1] * b, w0[2] * b)
                    if self._feasible(at(wb)[1], dt_s):
                        base = wb
                        break
            if base is not None:
                chosen = self._blend(at, base, wt, dt_s)
        self.held = chosen is None
        if chosen is None:  # nothing feasible (setpoints off the model point): hold, flagged
            chosen = (p, q0)
        pn, qn = chosen
        self.velocity_m_s = ((pn[0] - p[0]) / dt_s, (pn[1] - p[1]) / dt_s, (pn[2] - p[2]) / dt_s)
        self.velocities_mm_s = ((qn[0] - q0[0]) / dt_s, (qn[1] - q0[1]) / dt_s,
                                (qn[2] - q0[2]) / dt_s, (qn[3] - q0[3]) / dt_s)
        self.point_m = pn
        self.setpoints_mm = qn
        return qn, reached
