"""The dynamic-accuracy probe: parallax and lag of the stages, sampled inside the physics step."""

from __future__ import annotations

import pytest

from hil_tests.conftest import REPO
from hil_tests.sim.control import ControlApi, ControlError
from hil_tests.sim.devices import EncoderModel, StageModel
from hil_tests.sim.probe import ProbeReference
from hil_tests.sim.scenario import parse_scenario
from hil_tests.sim.terrain import load_stereo
from hil_tests.sim.world import World

ORIENTATION = REPO / "service" / "data" / "demo_orientation.json"


def _point_stages(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    st = load_stereo(ORIENTATION)
    xl, yl = st.left.project(x, y, z)
    xr, yr = st.right.project(x, y, z)
    return xl, yl, xr, yr


def _model_centre() -> tuple[float, float, float]:
    st = load_stereo(ORIENTATION)
    sl, sr = st.left.centre, st.right.centre
    return (sl[0] + sr[0]) / 2, (sl[1] + sr[1]) / 2, 100.0


def test_one_point_has_no_parallax_and_a_shifted_right_stage_has_it() -> None:
    st = load_stereo(ORIENTATION)
    x, y, z = _model_centre()
    stages = _point_stages(x, y, z)
    ref = ProbeReference.at_rest(st, stages, (10.0, 20.0, 30.0), 0.001, 0.001, 0.01)
    assert ref.z0_m == pytest.approx(z, abs=1e-6)
    m = ref.measure(stages, (10.0, 20.0, 30.0))
    assert m is not None
    assert m == pytest.approx((0.0, 0.0, 0.0), abs=1e-4)
    xl, yl, xr, yr = stages
    xp, yp, lag = ref.measure((xl, yl, xr + 0.010, yr - 0.003), (10.0, 20.0, 30.0))  # type: ignore[misc]
    assert (xp, yp) == pytest.approx((10.0, -3.0), abs=1e-3)
    assert lag == pytest.approx(0.0, abs=1e-6)


def test_lag_is_the_distance_from_the_wheel_position_and_z_follows_the_foot() -> None:
    st = load_stereo(ORIENTATION)
    x, y, z = _model_centre()
    stages = _point_stages(x, y, z)
    ref = ProbeReference.at_rest(st, stages, (0.0, 0.0, 0.0), 0.001, 0.001, 0.01)
    # wheels turned by 30 and 40 counts (30 and 40 µm), the stages not yet moved: lag 50 µm
    m = ref.measure(stages, (30.0, 40.0, 0.0))
    assert m is not None and m[2] == pytest.approx(50.0, abs=1e-6)
    # the foot disk raised Z by 5 m and both stages on the new point: no parallax
    moved = _point_stages(x + 1.0, y - 2.0, z + 5.0)
    m = ref.measure(moved, (0.0, 0.0, 500.0))
    assert m is not None and abs(m[0]) < 1e-3 and abs(m[1]) < 1e-3
    # ... but with the foot still at the old Z the same stages show x-parallax
    m = ref.measure(moved, (0.0, 0.0, 0.0))
    assert m is not None and abs(m[0]) > 100.0


def _world() -> World:
    x, y, z = _model_centre()
    xl, yl, xr, yr = _point_stages(x, y, z)
    sc = parse_scenario({"devices": {
        "encoders": {"kind": "encoder", "tcp_port": 0,
                     "channels": {"wheel_x": {"operator": {"kind": "constant",
                                                          "rate_counts_s": 0.0}}}},
        "left": {"kind": "stage", "tcp_port": 0, "enabled": True,
                 "axes": {"x": {"initial_mm": xl}, "y": {"initial_mm": yl}}},
        "right": {"kind": "stage", "tcp_port": 0, "enabled": True,
                  "axes": {"x": {"initial_mm": xr}, "y": {"initial_mm": yr}}},
    }})
    return World(sc, clock=lambda: 0.0)


def test_world_samples_every_physics_step_through_the_control_api() -> None:
    w = _world()
    api = ControlApi(w, info=dict, rtu_stats=dict, shutdown=lambda: None)
    with pytest.raises(ControlError, match="not armed"):
        api.handle("GET", "/probe", {}, None)
    out = api.handle("POST", "/probe", {}, {"orientation": str(ORIENTATION)})
    assert out["armed"] and out["samples"] == 0
    right = w.devices["right"]
    assert isinstance(right, StageModel)
    # the right stage drifts 2 µm in x (put there at rest: the probe's figure, not how fast
    # the drive model gets there)
    right.set_position("x", right.axes["x"].phys.pos_mm + 0.002)
    w.advance(0.1)
    got = api.handle("GET", "/probe", {"from_t_s": ["0.05"]}, None)
    assert got["samples"] == 100  # one per 1 ms step
    assert len(got["t_s"]) == 51 and got["t_s"][0] >= 0.05
    assert got["xpar_um"][-1] == pytest.approx(2.0, abs=1e-3)
    assert max(abs(v) for v in got["ypar_um"]) < 1e-3
    enc = w.devices["encoders"]
    assert isinstance(enc, EncoderModel)
    enc.channels["wheel_x"].counts += 7.0  # the operator turns 7 counts ahead of the stage
    w.advance(0.101)
    got = api.handle("GET", "/probe", {"samples": ["0"]}, None)
    assert "t_s" not in got and got["samples"] == 101
    last = api.handle("GET", "/probe", {"from_t_s": ["0.101"]}, None)
    assert last["lag_um"][-1] == pytest.approx(7.0, abs=1e-6)
    assert api.handle("DELETE", "/probe", {}, None) == {"armed": False}
    assert w.probe is None


@pytest.mark.parametrize("body, match", [
    ({}, "orientation"),
    ({"orientation": str(ORIENTATION), "left": "encoders"}, "left"),
    ({"orientation": str(ORIENTATION), "image_mm_per_count": [1]}, "image_mm_per_count"),
    ({"orientation": str(ORIENTATION), "bogus": 1}, "bogus"),
    ({"orientation": "/nonexistent.json"}, "cannot read"),
])
def test_arming_errors_name_what_is_wrong(body: dict[str, object], match: str) -> None:
    api = ControlApi(_world(), info=dict, rtu_stats=dict, shutdown=lambda: None)
    with pytest.raises(ControlError, match=match):
        api.handle("POST", "/probe", {}, body)
