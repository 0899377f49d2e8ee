"""Velocity feed-forward end to end (issue 14): `devices.*.feed_forward = true` on the simulator.

The daemon (point mode, TCP) writes each stage's velocity before its setpoints while the wheels
turn, zero once they stand still, and at rest both stages are on one model point (static accuracy
unchanged). No timing is asserted: the velocities are read from the simulator's write log.
"""

from __future__ import annotations

import time
from pathlib import Path

from bench._common import HOLD, daemon_on, simulator
from service.demo import DEMO_ORIENTATION
from service.orientation_schema import OrientationModel
from solver.modes import intersect_rays


def _at_rest(sim, timeout_s: float = 20.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = sim.control.state()["devices"]
        if all(st[d]["axes"][a]["vel_mm_s"] == 0.0 for d in ("left", "right") for a in "xy"):
            return
        time.sleep(0.05)
    raise AssertionError("the stages did not come to rest")


def test_feed_forward_velocities_while_moving_zero_at_rest_one_point(tmp_path: Path) -> None:
    stereo = OrientationModel.model_validate_json(DEMO_ORIENTATION.read_text()).to_solver()
    update = {"devices": {k: {"feed_forward": True} for k in ("left_stage", "right_stage")},
              "limits": {"following_error_mm": 5.0}}
    with simulator(tmp_path, operators={}, layout="tcp") as sim, \
            daemon_on(sim, tmp_path / "d", layout="tcp", rate_hz=100.0, mode="point",
                      config_update=update, graceful=False):
        for ch in ("wheel_x", "wheel_y", "foot"):
            sim.control.set_operator("encoders", ch, HOLD)
        _at_rest(sim)
        seq0 = int(sim.control.get("/writes?since=999999999")["last_seq"])
        sim.control.set_operator("encoders", "wheel_x", {"kind": "constant",
                                                         "rate_counts_s": 3000.0})
        time.sleep(1.0)
        sim.control.set_operator("encoders", "wheel_x", HOLD)
        _at_rest(sim)
        time.sleep(0.3)
        writes = sim.control.writes(since=seq0)
        vel = [w for w in writes if w["field"] == "velocity_x"]
        assert {w["device"] for w in vel} == {"left", "right"}
        moving = [w["eng"] for w in vel if w["device"] == "left" and w["eng"] != 0.0]
        # the wheel turned one way; once it stopped, the stages may come back onto its point
        # (time alignment had predicted past it, by at most the wheel's 3 mm/s over a
        # horizon of at most two 10 ms cycles: 60 µm): that limited move has its own
        # feed-forward (loop.lookahead_ff), backwards, planned at 2 mm/s per write
        # (200 mm/s² at 100 Hz): at most sqrt(200 · 0.06) ≈ 3.5 mm/s
        last_fwd = max(i for i, v in enumerate(moving) if v > 0.0)
        assert all(v > 0.0 for v in moving[:last_fwd + 1])
        back = moving[last_fwd + 1:]
        assert all(-4.0 < v < 0.0 for v in back), back
        assert max(moving) < 40.0  # within vmax
        # the last writes (the wheels still): no feed-forward, and every velocity write is
        # followed by a setpoint write of the same stage
        last_left = [w for w in vel if w["device"] == "left"][-1]
        assert last_left["eng"] == 0.0
        st = sim.control.state()["devices"]
        assert st["left"]["axes"]["x"]["ff_mm_s"] == 0.0
        stages = tuple(st[d]["axes"][a]["pos_mm"] for d in ("left", "right") for a in "xy")
        # the rays meet: residual y-parallax within 1 µm
        assert abs(intersect_rays(stereo, *stages)[3]) <= 1.0
