"""The operator's commands, applied at a cycle boundary (atomic with respect to the solver step).

Each handler changes the update's state and returns a `CommandResult`, or raises
`CommandRejected`; store writes go out as events.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from service.commands import (
    ApplyOrientation,
    CommandRejected,
    CommandResult,
    Enable,
    RecordPoint,
    Reset,
    SetMode,
    SetRecording,
    Stop,
)
from service.config import MODE_NAMES
from service.cycle.events import ClearFault, MarkApplied, Pending
from service.cycle.motion import active_set, keep_set, solution_from_stages
from service.features import FEATURE_COMMANDS, here_of, settle_pending
from service.gearing import gearing_for
from service.precision import configure_mode, precision_problem
from service.volume import volume_problem
from solver.errors import SolverError
from solver.modes import MODES, ComparatorMode, Solution

if TYPE_CHECKING:
    from service.cycle.update import Update


class CommandHandler:
    """Applies one command to `update`'s state."""

    def __init__(self, update: Update) -> None:
        self.u = update

    def apply(self, p: Pending, wall_s: float) -> CommandResult | None:
        """The command's result; None when it is answered later (RecordPoint: after the commit)."""
        cmd = p.cmd
        if isinstance(cmd, SetMode):
            return self.set_mode(cmd)
        if isinstance(cmd, Enable):
            return self.enable()
        if isinstance(cmd, Stop):
            return self.stop()
        if isinstance(cmd, Reset):
            return self.reset()
        if isinstance(cmd, ApplyOrientation):
            return self.orientation(cmd)
        if isinstance(cmd, SetRecording):
            return self.recording(cmd)
        if isinstance(cmd, RecordPoint):
            u = self.u
            u.recorder.record(u.st, wall_s, cmd.label or u.recorder.label, cmd.code, "rest",
                              u.fault.reason, u.events, u.replies, pending=p)
            return None
        if isinstance(cmd, FEATURE_COMMANDS):  # service/features.py: answered after the commit
            u = self.u
            u.features.apply(cmd, here_of(u.st, wall_s), settle_pending(p, u.st.seq + 1))
            return None
        raise CommandRejected(f"unknown command {type(cmd).__name__}", 422)

    def _result(self, message: str, **data: Any) -> CommandResult:
        # the answer is sent after this cycle's snapshot (seq + 1) is published
        return CommandResult(message=message, seq=self.u.st.seq + 1, data=data)

    def _refuse_if_faulted(self) -> None:
        if self.u.st.state == "fault":
            raise CommandRejected(f"faulted ({self.u.fault.reason}); reset first", 409)

    def _current_solution(self) -> Solution:
        """Where the instrument is now: the last accepted solution when running, else the model
        point of the stages' actual positions."""
        st = self.u.st
        if st.state == "running" and st.solution is not None:
            return st.solution
        return solution_from_stages(st.stereo, *st.actual)

    def stop_now(self) -> None:
        st = self.u.st
        if st.state == "running":
            st.braking = True
        self.u.recorder.active = False

    def set_mode(self, cmd: SetMode) -> CommandResult:
        self._refuse_if_faulted()
        u, st = self.u, self.u.st
        name = cmd.mode
        if name not in MODE_NAMES:
            raise CommandRejected(f"unknown mode {name!r} (modes: {', '.join(MODE_NAMES)})", 422)
        if name == "disabled":
            self.stop_now()
            st.mode, st.gearing, st.known = None, None, ()
            st.mode_name, st.mode_params = "disabled", ()
            return self._result("mode disabled; stages stopping")
        if st.stereo is None and name != "comparator":
            raise CommandRejected(f"mode {name} needs an orientation; load one first", 409)
        current = self._current_solution()
        try:
            fields_set = getattr(cmd.spec, "model_fields_set", set())
            if (name == "comparator" and cmd.spec is not None
                    and not {"hold_x_mm", "hold_y_mm"} & fields_set):
                # no hold position given: the other stage stays where it is
                mode = ComparatorMode.holding(getattr(cmd.spec, "photo", "left"), current)
            elif cmd.spec is not None:
                mode = cmd.spec.build(st.stereo)
            elif name == "comparator":
                mode = ComparatorMode.holding("left", current)
            else:
                mode = MODES[name]()
            configure_mode(mode, u.config.limits.max_ground_m_per_um)
            known = tuple(mode.known_from(st.stereo, current))
            sol = mode.step(st.stereo, known)
        except SolverError as e:
            raise CommandRejected(f"mode {name} is not possible here: {e}", 422) from None
        except (TypeError, ValueError, ArithmeticError) as e:
            raise CommandRejected(f"mode {name}: bad parameters: {e}", 422) from None
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        bad = u.motion.outside_limits(target)
        if not bad and sol.model_valid and st.stereo is not None:
            bad = volume_problem(st.stereo, sol.x_m, sol.y_m, sol.z_m)
        bad = bad or precision_problem(sol, u.config.limits.max_ground_m_per_um)
        if bad:
            raise CommandRejected(f"mode {name} is not possible here: {bad}", 422)
        st.mode = mode
        st.mode_name = name
        st.mode_params = cmd.params
        st.known = tuple(sol.rebase) if sol.rebase is not None else known
        st.gearing = gearing_for(tuple(mode.known_names), name, u.config.gear)
        st.solution = sol
        st.solver_error = ""
        if st.state == "running":
            st.target = target  # the limiter travels there under vmax / amax
        return self._result(f"mode {name}", known=dict(zip(mode.known_names, st.known,
                                                           strict=True)))

    def enable(self) -> CommandResult:
        self._refuse_if_faulted()
        u, st = self.u, self.u.st
        if st.mode is None:
            raise CommandRejected("no mode selected (mode is disabled); PUT /mode first", 409)
        if st.state == "running" and not st.braking:
            return self._result("already running")
        current = solution_from_stages(st.stereo, *st.actual)
        kept = active_set(st.mode)  # a refused enable leaves the profile set as it was
        try:
            known = tuple(st.mode.known_from(st.stereo, current))
            sol = st.mode.step(st.stereo, known)
        except (SolverError, ArithmeticError, ValueError) as e:
            keep_set(st.mode, kept)
            raise CommandRejected(f"cannot enable here: {e}", 409) from None
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        bad = u.motion.outside_limits(target)
        if bad:
            keep_set(st.mode, kept)
            raise CommandRejected(f"cannot enable here: {bad}", 409)
        if not st.braking:
            u.motion.safety.reset(st.actual)
            st.commanded = st.actual
        st.braking = False
        st.known = tuple(sol.rebase) if sol.rebase is not None else known
        st.solution = sol
        st.target = target
        st.state = "running"
        st.enabled = True
        u.following.reset()
        return self._result("enabled")

    def stop(self) -> CommandResult:
        if self.u.st.state == "fault":
            return self._result("faulted: stages already stopped")
        self.stop_now()
        return self._result("stopping")

    def reset(self) -> CommandResult:
        u, st = self.u, self.u.st
        if st.state != "fault":
            return self._result("no fault to reset")
        down = u.comm.down()
        if down:
            raise CommandRejected(f"cannot reset: {', '.join(down)} not answering", 409)
        st.state = "disabled"
        u.fault.clear()
        u.events.append(ClearFault())
        u.alarms.pulse()
        u.following.reset()
        u.periods.consecutive = 0
        u.motion.safety.reset(st.actual)
        return self._result("fault reset; stages disabled (enable to resume)")

    def orientation(self, cmd: ApplyOrientation) -> CommandResult:
        u, st = self.u, self.u.st
        # where the stages are commanded now, seen through the new orientation
        sol_now = solution_from_stages(cmd.stereo, *st.commanded)
        new_known: tuple[float, ...] = st.known
        sol: Solution | None = None
        if st.mode is not None:
            kept = active_set(st.mode)  # a refused orientation leaves the profile set as it was
            try:
                new_known = tuple(st.mode.known_from(cmd.stereo, sol_now))
                sol = st.mode.step(cmd.stereo, new_known)
            except (SolverError, ArithmeticError, ValueError) as e:
                keep_set(st.mode, kept)
                raise CommandRejected(f"the orientation does not fit the current mode "
                                      f"{st.mode_name}: {e}", 422) from None
            target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
            bad = u.motion.outside_limits(target)
            if bad:
                keep_set(st.mode, kept)
                raise CommandRejected(f"with this orientation {bad}", 422)
            if sol.rebase is not None:
                new_known = tuple(sol.rebase)
        st.stereo = cmd.stereo
        st.orientation_id = cmd.orientation_id
        if sol is not None:
            st.known = new_known
            st.solution = sol
            if st.state == "running":
                st.target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        u.events.append(MarkApplied(cmd.orientation_id))
        return self._result(f"orientation {cmd.orientation_id} active",
                            orientation_id=cmd.orientation_id)

    def recording(self, cmd: SetRecording) -> CommandResult:
        if cmd.mode not in ("single", "time", "distance"):
            raise CommandRejected(f"unknown recording mode {cmd.mode!r}", 422)
        if not (cmd.interval_s > 0 and cmd.distance_m > 0):
            raise CommandRejected("interval_s and distance_m must be positive", 422)
        if cmd.active and cmd.mode == "single":
            raise CommandRejected("single recording has no run to start; POST /points", 422)
        if cmd.active:
            self._refuse_if_faulted()
        r = self.u.recorder
        r.mode, r.interval_s, r.distance_m, r.label = (cmd.mode, cmd.interval_s, cmd.distance_m,
                                                       cmd.label)
        r.code = cmd.code
        r.active = cmd.active
        r.last_t_s = -math.inf
        r.last_xyz = None
        return self._result(f"recording {cmd.mode}" + (" started" if cmd.active else ""))
