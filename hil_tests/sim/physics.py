"""Stage axis dynamics: a point mass driven toward its target under velocity and acceleration
limits, by one of two drive models (``AxisPhysics.drive``).

Fixed-step, time passed in: ``AxisPhysics.step(target_mm, dt_s, v_ff_mm_s)`` advances one step.

- ``"profile"``: a drive with its own profile generator (CiA 402 profile position mode, IAI
  direct-data moves): a time-optimal trapezoidal move onto each standing target (accelerate at
  ``a_max``, cruise at ``v_max``, brake at ``a_max`` so as to stop at the target), planned in the
  frame of a target moving at ``v_ff``. Its lag behind a target stepped on at a constant rate grows
  with the square of the speed (it brakes for each standing target: ~v²/2a).
- ``"position-loop"``: a cyclic-synchronous-position drive (CiA 402 CSP style, the cascade of a
  servo drive's manual: position loop -> speed loop -> torque): the reference is the target
  (the host's setpoint moved on by its feed-forward, devices.Axis.target_mm), the position loop
  of gain ``kp_per_s`` with velocity feed-forward, ``v_cmd = v_ff + Kp·e`` (``e`` the error at
  the step's start), a velocity loop of bandwidth ``kv_hz`` (first order: the closed-loop
  response of a PI speed loop whose gain in Hz is its bandwidth; the integral term is left out,
  the model has no load torque to reject), the torque limit as the acceleration bound ``a_max``,
  and ``v_max``. Large errors: a drive's own position loop is linear, and under the torque limit
  it overshoots when the reference stops faster than ``a_max`` allows (the host's trajectory is
  meant to prevent that); ``braking_mm_s2`` > 0 instead shapes the loop's output with ArduPilot's
  ``sqrt_controller`` (libraries/AP_Math/control.cpp, ``second_ord_lim`` = ``braking_mm_s2``):
  linear for ``|e| <= b/Kp²``, the braking curve ``sqrt(2·b·(|e| - b/(2·Kp²)))`` beyond, at most
  ``|e|/dt`` (with 0, ArduPilot's own convention: the plain ``Kp·e``).
  So (linear loop): a reference at constant velocity with its feed-forward is tracked with zero
  steady lag; without feed-forward the steady lag is ``v/Kp - v·dt`` (the loop samples the
  target at the step's end); a small step (``|e| <= a_max/(Kp·2π·kv_hz)``: no limit reached)
  is answered linearly. At rest it settles exactly on the target (``SNAP_MM``).

Both: every step changes the velocity by at most ``a_max * dt_s`` and never exceeds ``v_max``;
``target_mm`` None brakes to a stop at ``a_max``. Travel limits: the axis never moves past
``[min_mm, max_mm]``; a target beyond a limit is clamped to it.
Units: mm, mm/s, mm/s², seconds; the frame is the stage's own axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: The axis settles on its target (position := target, velocity := 0) when it can stop within one
#: step: |v| <= a_max*dt and the distance is at most a_max*dt²/2 (0.25 µm at 500 mm/s², 1 kHz).
SETTLE_MM = 1e-9
#: The position loop settles on its reference (position := reference, velocity := its
#: feed-forward) once the error is at most this (mm, 10 nm: a tenth of a ds-stage count) and the
#: relative velocity would not carry it further than that within the step.
SNAP_MM = 1e-5
DRIVES = ("profile", "position-loop")


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt_s: float) -> float:
    """ArduPilot's ``sqrt_controller`` (libraries/AP_Math/control.cpp), the P controller with a
    piecewise sqrt section that bounds the second derivative: the correction rate for
    ``error`` with gain ``p`` (1/s) and acceleration limit ``second_ord_lim`` (<= 0: the plain
    ``error * p``), at most ``|error|/dt_s`` (no overshoot of the error within the last step)."""
    if second_ord_lim <= 0.0:
        return error * p
    linear_dist = second_ord_lim / (p * p)
    if error > linear_dist:
        rate = math.sqrt(2.0 * second_ord_lim * (error - 0.5 * linear_dist))
    elif error < -linear_dist:
        rate = -math.sqrt(2.0 * second_ord_lim * (-error - 0.5 * linear_dist))
    else:
        rate = error * p
    lim = abs(error) / dt_s
    return min(max(rate, -lim), lim)


@dataclass(slots=True)
class AxisPhysics:
    """One axis' kinematic state and limits."""

    v_max_mm_s: float = 50.0
    a_max_mm_s2: float = 500.0
    min_mm: float = -125.0
    max_mm: float = 125.0
    pos_mm: float = 0.0
    vel_mm_s: float = 0.0
    #: the drive model (`DRIVES`): "profile" (time-optimal per target) or "position-loop"
    drive: str = "profile"
    #: position-loop gain (1/s) and velocity-loop bandwidth (Hz) of "position-loop"
    kp_per_s: float = 40.0
    kv_hz: float = 40.0
    #: > 0: the position loop's output shaped by ``sqrt_controller`` with this acceleration
    #: (mm/s²); 0: the drive's plain linear loop
    braking_mm_s2: float = 0.0

    def braking_distance_mm(self) -> float:
        """Distance needed to stop from the current velocity at ``a_max``."""
        return self.vel_mm_s * self.vel_mm_s / (2.0 * self.a_max_mm_s2)

    def step(self, target_mm: float | None, dt_s: float, v_ff_mm_s: float = 0.0) -> None:
        """Advance one fixed step of ``dt_s`` toward ``target_mm`` (``None``: brake to a stop).

        ``v_ff_mm_s``: the target's own velocity (a position loop with velocity feed-forward:
        the target moves on at that speed, the profile is planned in the target's frame, so a
        target moving at a constant speed is tracked without lag). 0 = a fixed target. The
        drive model: ``drive`` (the module docstring)."""
        if self.drive == "position-loop" and target_mm is not None:
            self._step_loop(target_mm, dt_s, v_ff_mm_s)
            return
        a, dv_max = self.a_max_mm_s2, self.a_max_mm_s2 * dt_s
        v = self.vel_mm_s
        if target_mm is None:
            v_des = 0.0
        else:
            target = min(max(target_mm, self.min_mm), self.max_mm)
            if target != target_mm:
                v_ff_mm_s = 0.0  # a target clamped at a travel limit stands still there
            vf = min(max(v_ff_mm_s, -self.v_max_mm_s), self.v_max_mm_s)
            # the gap in the target's frame: the target (at the step's end) moved vf*dt
            # during the step
            d = target - vf * dt_s - self.pos_mm
            vr = v - vf  # relative to the (moving) target
            if abs(vr) <= dv_max and abs(d) <= max(SETTLE_MM, 0.5 * dv_max * dt_s):
                self.pos_mm, self.vel_mm_s = target, vf
                return
            # Largest end-of-step speed (relative to the target) from which braking at a_max
            # still stops at the target, given this step's own travel (trapezoidal):
            # v²/(2a) + v·dt/2 <= |d| - v0·dt/2.
            sgn = 1.0 if d > 0.0 else -1.0
            room = abs(d) - 0.5 * sgn * vr * dt_s
            half = 0.5 * a * dt_s
            v_stop = -half + math.sqrt(half * half + 2.0 * a * room) if room > 0.0 else 0.0
            v_des = vf + sgn * min(self.v_max_mm_s, v_stop)
            v_des = min(max(v_des, -self.v_max_mm_s), self.v_max_mm_s)
        dv = min(max(v_des - v, -dv_max), dv_max)
        v_new = v + dv
        if abs(v_new) > self.v_max_mm_s:
            v_new = math.copysign(self.v_max_mm_s, v_new)
        self._advance(v, v_new, dt_s)

    def _advance(self, v: float, v_new: float, dt_s: float) -> None:
        """Move on with the velocity going from ``v`` to ``v_new`` over the step (trapezoidal),
        stopped at a travel limit."""
        pos = self.pos_mm + 0.5 * (v + v_new) * dt_s
        if pos >= self.max_mm and v_new > 0.0:
            pos, v_new = self.max_mm, 0.0
        elif pos <= self.min_mm and v_new < 0.0:
            pos, v_new = self.min_mm, 0.0
        self.pos_mm, self.vel_mm_s = pos, v_new

    def _step_loop(self, target_mm: float, dt_s: float, v_ff_mm_s: float) -> None:
        """One step of the "position-loop" drive (module docstring)."""
        a, vmax = self.a_max_mm_s2, self.v_max_mm_s
        ref = min(max(target_mm, self.min_mm), self.max_mm)
        if ref != target_mm:
            v_ff_mm_s = 0.0  # a reference clamped at a travel limit stands still there
        vf = min(max(v_ff_mm_s, -vmax), vmax)
        v = self.vel_mm_s
        e = ref - vf * dt_s - self.pos_mm  # the error at the step's start
        v_fb = sqrt_controller(e, self.kp_per_s, self.braking_mm_s2, dt_s)
        v_cmd = min(max(vf + v_fb, -vmax), vmax)
        # the velocity loop (first order, bandwidth kv_hz) under the torque limit
        gain = 1.0 - math.exp(-2.0 * math.pi * self.kv_hz * dt_s)
        dv = min(max((v_cmd - v) * gain, -a * dt_s), a * dt_s)
        v_new = min(max(v + dv, -vmax), vmax)
        self._advance(v, v_new, dt_s)
        if abs(ref - self.pos_mm) <= SNAP_MM and abs(self.vel_mm_s - vf) * dt_s <= SNAP_MM:
            self.pos_mm, self.vel_mm_s = ref, vf

    @property
    def at_max(self) -> bool:
        """At (or past) the + travel limit."""
        return self.pos_mm >= self.max_mm

    @property
    def at_min(self) -> bool:
        """At (or past) the − travel limit."""
        return self.pos_mm <= self.min_mm
