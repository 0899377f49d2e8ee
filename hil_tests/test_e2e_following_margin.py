"""The following-error margin at full speed, end to end (issue 14, sixth pass).

The real daemon on the simulator (its ds-stage drives: the position loop, Kp 40/s, the torque
limit 500 mm/s²) with the SHIPPED limits (`limits.following_error_mm` 1.0, `following_error_ms`
200, vmax 40 mm/s) and the shipped feed-forward default, on TCP, three RTU buses and one shared
RTU bus: the wheels turned fast enough that the limiter runs at vmax for more than a second,
then a 60 mm jump of wheel_x (the coordinated limiter travels it at vmax). Without the
velocity feed-forward such a drive lags its setpoint by v/Kp = 1 mm at 40 mm/s, at the bound:
before the supervisor allowed each axis its setpoint's own step on top of the bound (main
ca41408) and the feed-forward went on every layout (the sixth pass), the fast wheels tripped
the following error on three RTU buses and the jump on every RTU layout. Neither trips, the
stages get the feed-forward on every layout ("auto"), and at rest both stages are on one
model point within 1 µm (static accuracy).

No timing is asserted: the waits only give the motions their time; what is checked is the
daemon's state and the stages' positions at rest.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bench._common import HOLD, daemon_on
from bench.dynamic import drive_simulator
from service.demo import DEMO_ORIENTATION
from service.orientation_schema import OrientationModel
from solver.modes import intersect_rays

pytestmark = pytest.mark.hil

RATE_HZ = {"tcp": 250.0, "rtu-three": 100.0, "rtu-shared": 100.0}
#: 60 mm/s of image on wheel_x (1 µm per count): the limiter's 40 mm/s on the fastest axis
FAST_COUNTS_S = 60000.0
JUMP_COUNTS = 60000  # 60 mm of image


def _at_rest(sim, timeout_s: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = sim.control.state()["devices"]
        if all(not st[d]["axes"][a]["moving"] for d in ("left", "right") for a in "xy"):
            return
        time.sleep(0.05)
    raise AssertionError("the stages did not come to rest")


def _running(rig, what: str) -> None:  # type: ignore[no-untyped-def]
    st = rig.status()
    assert st["state"] == "running" and not st["fault"], f"{what}: {st['state']} {st['fault']}"


@pytest.mark.parametrize("layout", ["tcp", "rtu-three", "rtu-shared"])
def test_a_long_move_at_vmax_does_not_trip_the_shipped_following_error(
        tmp_path: Path, layout: str) -> None:
    stereo = OrientationModel.model_validate_json(DEMO_ORIENTATION.read_text()).to_solver()
    with drive_simulator(tmp_path, layout) as sim, \
            daemon_on(sim, tmp_path / "d", layout=layout, rate_hz=RATE_HZ[layout], mode="point",
                      graceful=False) as rig:
        for ch in ("wheel_x", "wheel_y", "foot"):
            sim.control.set_operator("encoders", ch, HOLD)
        _at_rest(sim)
        # the fast wheels: the limiter at vmax, far behind them
        sim.control.set_operator("encoders", "wheel_x", {"kind": "constant",
                                                         "rate_counts_s": FAST_COUNTS_S})
        fastest, end = 0.0, time.monotonic() + 1.5
        while time.monotonic() < end:  # the peak stage speed of the move
            st = sim.control.state()["devices"]
            fastest = max([fastest] + [abs(st[d]["axes"]["x"]["vel_mm_s"])
                                       for d in ("left", "right")])
            time.sleep(0.05)
        sim.control.set_operator("encoders", "wheel_x", HOLD)
        _running(rig, "the fast wheels")
        # the move was a fast one (40 mm/s on a free machine; on a loaded one a TCP loop below
        # its rate moves slower: the limiter's dt is capped at the nominal period)
        assert fastest > 10.0
        _at_rest(sim)
        _running(rig, "after the fast wheels")
        # a 60 mm jump of the target: the coordinated limiter travels it at vmax
        now = int(sim.control.device("encoders")["channels"]["wheel_x"]["counts"])
        sim.control.set_counts("encoders", "wheel_x", now - JUMP_COUNTS)
        time.sleep(0.5)
        _at_rest(sim)
        _running(rig, "the 60 mm jump")
        time.sleep(0.3)
        st = sim.control.state()["devices"]
        stages = tuple(st[d]["axes"][a]["pos_mm"] for d in ("left", "right") for a in "xy")
        assert abs(intersect_rays(stereo, *stages)[3]) <= 1.0  # one model point within 1 µm
        assert rig.status()["loop"]["feed_forward"] is True  # the shipped "auto", this layout
