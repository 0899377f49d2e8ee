"""Encoder increments -> the mode's solver step -> the limiter (stage mm, model m)."""

from __future__ import annotations

import math

from service.config import AXIS_NAMES, DaemonConfig
from service.cycle.state import CycleState, Quad, Readings
from service.motion import AxisBound, SetpointPlanner, TimeAligner
from service.precision import precision_problem
from service.safety import AxisLimits, StageSafety
from solver.errors import SolverError
from solver.modes import Solution, intersect_rays
from solver.photo import Stereo

_ALL_COMPUTED = frozenset(("x_m", "y_m", "z_m"))


def solution_from_stages(stereo: Stereo | None, xl: float, yl: float, xr: float,
                         yr: float) -> Solution:
    """The model point closest to both rays through the four stage coordinates (bumpless start);
    without an orientation (or degenerate rays) a Solution with model_valid False."""
    if stereo is not None:
        try:
            x, y, z, _ = intersect_rays(stereo, xl, yl, xr, yr)
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
                return Solution(x, y, z, xl, yl, xr, yr, _ALL_COMPUTED)
        except (SolverError, ArithmeticError):
            pass
    return Solution(0.0, 0.0, 0.0, xl, yl, xr, yr, frozenset(), model_valid=False)


def active_set(mode: object) -> str | None:
    """The profile mode's known set (the one `CycleState.known` refers to), None otherwise."""
    return getattr(mode, "active_set", None)


def keep_set(mode: object, which: str | None) -> None:
    """Put a profile mode back into set `which` (from `active_set` before a step): a profile
    step that switches sets commits the switch in the mode, so a step whose result is not
    taken (refused, or a time-alignment prediction) must undo it, or the next known
    coordinates, still in the old set, would be read in the new one (a wrong point)."""
    if which is not None and active_set(mode) != which:
        mode.start(which)  # type: ignore[attr-defined]


class Motion:
    """The solver step and the limiter of one cycle. `solve` returns a reason to latch a fault
    (a solver bug), or ""."""

    def __init__(self, config: DaemonConfig) -> None:
        self.config = config
        lim = tuple(AxisLimits(*config.limits.axis(a)) for a in AXIS_NAMES)
        self.safety = StageSafety(lim, (0.0, 0.0, 0.0, 0.0))  # type: ignore[arg-type]
        # time-aligned setpoints (loop.time_align) and the coordinated limiter of the model
        # point (service.motion): on a shared bus the stages' writes take effect one stage
        # exchange apart, each is solved for its own instant
        devs = config.devices
        shared = devs.group_bus("left_stage") == devs.group_bus("right_stage")
        self.planner = SetpointPlanner(lim, TimeAligner(
            config.loop.time_align, shared, config.deadline_offsets_s()["right_stage"],
            latch=config.latch_on))
        self.planner.aligner.feed_forward = config.any_feed_forward
        self.planner.lookahead_ff = config.loop.lookahead_ff
        self.planner.ff_step_mm_s = config.limits.ff_step_mm_s
        self.bounds = tuple(AxisBound(*config.limits.axis(a)[:3]) for a in AXIS_NAMES)
        #: (min_mm, max_mm) per axis, for the per-cycle soft-limit check
        self.soft_limits = tuple(config.limits.axis(a)[:2] for a in AXIS_NAMES)

    def outside_limits(self, target: Quad) -> str:
        """Why `target` is outside the soft limits (or not finite); "" if inside."""
        for name, v in zip(AXIS_NAMES, target, strict=True):
            lo, hi, _, _ = self.config.limits.axis(name)
            if not math.isfinite(v):
                return f"the solved {name} is not finite"
            if not lo <= v <= hi:
                return (f"the solved {name} = {v:.3f} mm is outside the soft limits "
                        f"[{lo}, {hi}] mm")
        return ""

    def solve(self, st: CycleState, deltas: tuple[int, int, int]) -> str:
        """The mode's step from the known coordinates moved by `deltas` (counts); a refused step
        (solver error, outside the soft limits) leaves the known coordinates where they were."""
        if st.mode is None or st.gearing is None:
            return ""
        if deltas == (0, 0, 0) and st.solution is not None:
            return ""  # nothing moved: the last solution stands
        known = st.gearing.apply(st.known, deltas)
        kept = active_set(st.mode)
        try:
            sol = st.mode.step(st.stereo, known)
        except SolverError as e:
            st.solver_errors += 1
            st.solver_error = str(e)
            return ""
        except (ArithmeticError, ValueError, TypeError) as e:  # a solver bug: stop safely
            return f"mode {st.mode_name} step failed: {e!r}"
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        (lo0, hi0), (lo1, hi1), (lo2, hi2), (lo3, hi3) = self.soft_limits
        if not (lo0 <= target[0] <= hi0 and lo1 <= target[1] <= hi1
                and lo2 <= target[2] <= hi2 and lo3 <= target[3] <= hi3):
            # outside, or not finite (NaN fails every comparison): the reason, named
            bad = self.outside_limits(target)
            if bad:
                st.solver_errors += 1
                st.solver_error = bad
                keep_set(st.mode, kept)  # the known coordinates stay in their set
                return ""
        bad = precision_problem(sol, self.config.limits.max_ground_m_per_um)
        if bad:  # refused like a target outside the soft limits (issue 16)
            st.solver_errors += 1
            st.solver_error = bad
            keep_set(st.mode, kept)
            return ""
        st.solver_error = ""
        st.known = tuple(sol.rebase) if sol.rebase is not None else known
        st.solution = sol
        st.target = target
        return ""

    def observe(self, r: Readings) -> None:
        """Book the encoder reading (count rates) and the stage round trips (bus schedule)
        for the time alignment."""
        al = self.planner.aligner
        self.planner.period_s = al.period_s = r.period_s
        self.planner.observe_latch(r.latched_s, r.latch_skipped)
        if r.enc is not None:
            # the counts were latched about half-way through the exchange (the request's
            # arrival), not at its issue
            al.rates.update(self.sample_time_s(r), (r.enc.wheel_x, r.enc.wheel_y, r.enc.foot))
        else:
            al.rates.reset()
        if r.stages_in and r.left is not None and r.right is not None:
            al.schedule.observe(r.left_done_s - r.stage_issue_s,
                                r.right_done_s - r.stage_issue_s)

    @staticmethod
    def sample_time_s(r: Readings) -> float:
        """When the encoder counts of `r` were sampled: the middle of their exchange."""
        if r.enc_done_s > r.enc_issue_s:
            return 0.5 * (r.enc_issue_s + r.enc_done_s)
        return r.enc_issue_s

    def limit(self, st: CycleState, dt: float, t_sample_s: float = 0.0,
              t_issue_s: float = 0.0) -> None:
        """This cycle's setpoints from the target under vmax / amax, or the brake ramp; a brake
        that reached rest disables the stages. `t_sample_s` / `t_issue_s`: when the encoder
        read and the stage exchanges were issued (monotonic s; time alignment)."""
        safety = self.safety
        if st.braking:
            st.commanded = safety.brake(dt)
            st.velocity = (0.0, 0.0, 0.0, 0.0)
            if safety.at_rest:
                st.braking = False
                st.enabled = False
                st.state = "disabled"
        else:
            # time alignment (each stage's target for the instant its write takes effect)
            # over the per-axis limiter; the coordinated limiter when the target jumps
            kept = active_set(st.mode)
            st.commanded = self.planner.step(
                safety, st.mode_name, st.mode, st.stereo, st.known, st.gearing, st.solution,
                st.target, t_sample_s, t_issue_s, dt, self.bounds)  # type: ignore[arg-type]
            keep_set(st.mode, kept)  # a predicted step must not switch the profile set
            st.velocity = self.planner.velocity
            if safety.clipped:
                st.limit_clips += 1

    def hold_actual(self, st: CycleState) -> None:
        """Disabled / fault: the setpoints follow the actual positions, nothing moves."""
        self.safety.reset(st.actual)
        self.planner.reset()
        st.commanded = st.actual
        st.velocity = (0.0, 0.0, 0.0, 0.0)
        st.target = st.actual
        st.solution = solution_from_stages(st.stereo, *st.actual)
