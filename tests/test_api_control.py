"""GET /health, GET /status, PUT /mode, POST /enable /stop /reset, PUT /recording on the
simulator bench: happy paths move the real (simulated) stages; refused requests answer 409/422
with the reason and leave the state unchanged."""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

import pytest

from api.schemas import StatusAnswer
from service.snapshot import STATES, Snapshot
from tests import api_support
from tests.api_support import AUTH, ApiBench, at_rest, enter_mode, move_wheels, trip_fault, wait_for

bench_module = api_support.bench_module  # fixtures
bench = api_support.bench


def _state(b: ApiBench) -> tuple[Any, ...]:
    """What a refused request must not change."""
    s = b.ctl.snapshot()
    return (s.state, s.mode, s.mode_params, tuple(n for n, _ in s.known), s.orientation_id,
            s.enabled, s.fault, s.recording.mode, s.recording.active)


def test_health(bench: ApiBench) -> None:
    r = bench.client.get("/health")
    assert r.status_code == 200
    h = r.json()
    assert h["status"] == "ok" and h["loop_running"] is True and h["state"] == "disabled"
    assert h["seq"] > 0


def test_status_model_covers_the_snapshot() -> None:
    assert set(StatusAnswer.model_fields) == {f.name for f in dataclasses.fields(Snapshot)}
    assert set(typing.get_args(StatusAnswer.model_fields["state"].annotation)) == set(STATES)


def test_status_is_the_latest_snapshot(bench: ApiBench) -> None:
    before = bench.ctl.snapshot().seq
    st = bench.status()
    after = bench.ctl.snapshot()
    assert before <= st["seq"] <= after.seq
    assert st["state"] == after.state == "disabled"
    assert st["orientation_id"] == bench.ctl.orientation_id
    assert [d["name"] for d in st["devices"]] == ["encoders", "left_stage", "right_stage"]
    assert all(d["ok"] for d in st["devices"])
    assert st["loop"]["nominal_period_ms"] == pytest.approx(10.0)
    # TCP, one bus per device: no broadcast latch; the feed-forward ("auto") in the ds-stage
    # motion block on every layout (issue 14, sixth pass)
    assert (st["loop"]["broadcast_latch"], st["loop"]["feed_forward"]) == (False, True)
    assert (st["loop"]["latches"], st["loop"]["latch_errors"]) == (0, 0)
    # the stage positions are the simulator's
    sim = {dev: bench.sim.control.stage(dev)["axes"] for dev in ("left", "right")}
    assert st["actual"]["xl_mm"] == pytest.approx(sim["left"]["x"]["pos_mm"], abs=1e-3)
    assert st["actual"]["yr_mm"] == pytest.approx(sim["right"]["y"]["pos_mm"], abs=1e-3)
    wait_for(lambda: bench.status()["loop"]["cycles"] > 0, "loop statistics")


def test_contour_mode_moves_to_z_and_follows_the_wheels(bench: ApiBench) -> None:
    z0 = bench.status()["model"]["z_m"]
    zc = round(z0, 1) - 3.0
    st = enter_mode(bench, {"mode": "contour", "z_c_m": zc, "pairing": "left"})
    assert st["mode"] == "contour"
    assert st["mode_params"]["z_c_m"] == zc and st["mode_params"]["pairing"] == "left"
    assert set(st["known"]) == {"xl_mm", "yl_mm"}
    assert st["model"]["z_m"] == pytest.approx(zc, abs=1e-9)
    st2 = move_wheels(bench, 1500, -700)
    assert st2["model"]["z_m"] == pytest.approx(zc, abs=1e-9)
    assert st2["model"]["x_m"] != st["model"]["x_m"]


def test_profile_by_azimuth_and_offset(bench: ApiBench) -> None:
    m = bench.status()["model"]
    b = math.radians(30.0)
    offset = math.cos(b) * m["x_m"] - math.sin(b) * m["y_m"]  # the plane through the mark
    st = enter_mode(bench, {"mode": "profile", "azimuth": {"value": 30.0, "unit": "deg"},
                            "offset_m": offset, "rule": "handover"})
    assert st["mode"] == "profile" and st["mode_params"]["rule"] == "handover"
    mm = st["model"]
    assert math.cos(b) * mm["x_m"] - math.sin(b) * mm["y_m"] == pytest.approx(offset, abs=1e-6)


def test_profile_through_two_points_in_gon(bench: ApiBench) -> None:
    m = bench.status()["model"]
    through = [{"x_m": m["x_m"], "y_m": m["y_m"] - 50.0}, {"x_m": m["x_m"],
                                                           "y_m": m["y_m"] + 50.0}]
    st = enter_mode(bench, {"mode": "profile", "through": through})
    assert st["model"]["x_m"] == pytest.approx(m["x_m"], abs=1e-6)
    assert 0.0 < st["ground_m_per_um"] < 0.1
    assert set(st["sensitivity"]) == {"xl_mm" if st["known_set"] == "left" else "xr_mm",
                                      "yl_mm"}


def test_profile_along_the_base_is_refused_as_too_imprecise(bench: ApiBench) -> None:
    """Issue 16: a profile through the mark along the base (near the base line) knows y'0 on a
    plane nearly parallel to the profile: metres of ground per um. limits.max_ground_m_per_um
    (1 m per um by default) refuses it, naming the figure."""
    m = bench.status()["model"]
    through = [{"x_m": m["x_m"] - 50.0, "y_m": m["y_m"]}, {"x_m": m["x_m"] + 50.0,
                                                           "y_m": m["y_m"]}]
    r = bench.client.put("/mode", json={"mode": "profile", "through": through}, headers=AUTH)
    assert r.status_code == 422, r.text
    assert "too imprecise" in r.json()["detail"]
    assert "limits.max_ground_m_per_um" in r.json()["detail"]


@pytest.mark.parametrize("spec", [{"mode": "ap"}, {"mode": "point"}, {"mode": "parallax"}])
def test_other_modes(bench: ApiBench, spec: dict[str, Any]) -> None:
    st = enter_mode(bench, spec)
    assert st["mode"] == spec["mode"] and st["state"] == "running"


def test_comparator_holds_the_other_stage(bench: ApiBench) -> None:
    a = bench.status()["actual"]
    hold = (round(a["xl_mm"] - 2.0, 3), round(a["yl_mm"] + 1.0, 3))
    st = enter_mode(bench, {"mode": "comparator", "photo": "right", "hold_x_mm": hold[0],
                            "hold_y_mm": hold[1]})
    assert st["model"]["valid"] is False
    assert (st["actual"]["xl_mm"], st["actual"]["yl_mm"]) == pytest.approx(hold, abs=1e-3)
    assert set(st["known"]) == {"xr_mm", "yr_mm"}


def test_disabled_mode_and_stop(bench: ApiBench) -> None:
    enter_mode(bench, {"mode": "ap"})
    r = bench.client.post("/stop", headers=AUTH)
    assert r.status_code == 200 and r.json()["message"] == "stopping"
    wait_for(lambda: bench.status()["state"] == "disabled", "disabled after stop")
    enter_mode(bench, {"mode": "ap"})
    r = bench.client.put("/mode", json={"mode": "disabled"}, headers=AUTH)
    assert r.status_code == 200
    st = wait_for(lambda: (s := bench.status())["state"] == "disabled" and s,
                  "disabled after mode disabled")
    assert st["mode"] == "disabled"


def test_enable_without_a_mode_is_409(bench: ApiBench) -> None:
    before = _state(bench)
    r = bench.client.post("/enable", headers=AUTH)
    assert r.status_code == 409 and "PUT /mode" in r.json()["detail"]
    assert _state(bench) == before


@pytest.mark.parametrize(("spec", "needle"), [
    ({"mode": "contour", "z_c_m": 5e4}, "behind"),
    ({"mode": "contour", "z_c_m": 1e6},
     "body.contour.z_c_m: Input should be less than or equal to 100000"),
    ({"mode": "contour", "z_c_m": -1e5}, "outside the stereo model"),
    ({"mode": "contour", "z_c_m": 1500.0}, "soft limits"),
    ({"mode": "profile", "azimuth": {"value": 0.0, "unit": "gon"}, "offset_m": 1e6},
     "outside the stereo model"),
    ({"mode": "profile", "azimuth": {"value": 30.0, "unit": "deg"}, "offset_m": 0.0},
     "soft limits"),
])
def test_impossible_mode_is_422_and_changes_nothing(bench: ApiBench, spec: dict[str, Any],
                                                    needle: str) -> None:
    enter_mode(bench, {"mode": "ap"})
    before = _state(bench)
    r = bench.client.put("/mode", json=spec, headers=AUTH)
    assert r.status_code == 422, r.text
    assert needle in r.json()["detail"]
    assert _state(bench) == before


@pytest.mark.parametrize(("raw", "field"), [
    ({"mode": "contour"}, "body.contour.z_c_m"),
    ({"mode": "contour", "z_c_m": "high"}, "body.contour.z_c_m"),
    ({"mode": "contour", "z_c_m": 100.0, "pairing": "right"}, "body.contour.pairing"),
    ({"mode": "contour", "z_c_m": 100.0, "zc": 1}, "body.contour.zc"),
    ({"mode": "profile", "azimuth": {"value": 30.0}, "offset_m": 0.0},
     "body.profile.azimuth.unit"),
    ({"mode": "profile", "azimuth": {"value": 30.0, "unit": "deg"}}, "body.profile"),
    ({"mode": "profile", "through": [{"x_m": 1.0, "y_m": 2.0}]}, "body.profile.through"),
    ({"mode": "profile", "azimuth": {"value": 1, "unit": "deg"}, "offset_m": 0, "rule": "x"},
     "body.profile.rule"),
    ({"mode": "warp"}, "body"),
    ({"z_c_m": 100.0}, "body"),
])
def test_bad_mode_body_is_422_naming_the_field(bench: ApiBench, raw: dict[str, Any],
                                               field: str) -> None:
    before = _state(bench)
    r = bench.client.put("/mode", json=raw, headers=AUTH)
    assert r.status_code == 422
    ans = r.json()
    assert field in [e["field"] for e in ans["errors"]], ans
    assert ans["detail"].startswith(field) or f"; {field}" in ans["detail"]
    assert _state(bench) == before


def test_nan_is_refused(bench: ApiBench) -> None:
    before = _state(bench)
    r = bench.client.put("/mode", content=b'{"mode": "contour", "z_c_m": NaN}',
                         headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422
    assert "z_c_m" in r.json()["detail"]
    assert _state(bench) == before


def test_malformed_json_is_422(bench: ApiBench) -> None:
    r = bench.client.put("/mode", content=b'{"mode": ', headers={**AUTH,
                                                                "Content-Type": "application/json"})
    assert r.status_code == 422
    assert "JSON" in r.json()["detail"]


def test_while_faulted_mode_enable_and_recording_are_409(bench: ApiBench) -> None:
    enter_mode(bench, {"mode": "ap"})
    st = trip_fault(bench)
    assert st["state"] == "fault" and st["fault"]
    before = _state(bench)
    for method, path, body in (("PUT", "/mode", {"mode": "point"}),
                               ("PUT", "/mode", {"mode": "disabled"}),
                               ("POST", "/enable", None),
                               ("PUT", "/recording", {"mode": "time", "active": True})):
        r = bench.client.request(method, path, json=body, headers=AUTH)
        assert r.status_code == 409, (path, r.text)
        assert "reset first" in r.json()["detail"]
        assert _state(bench) == before
    # stop while faulted is harmless
    r = bench.client.post("/stop", headers=AUTH)
    assert r.status_code == 200 and _state(bench) == before


def test_reset_needs_the_devices_answering(bench: ApiBench) -> None:
    enter_mode(bench, {"mode": "ap"})
    fid = bench.sim.control.inject(kind="no_response", device="right")["id"]
    wait_for(lambda: bench.ctl.snapshot().state == "fault", "a comm fault")
    before = _state(bench)
    r = bench.client.post("/reset", headers=AUTH)
    assert r.status_code == 409 and "not answering" in r.json()["detail"]
    assert _state(bench) == before
    bench.sim.control.clear_faults(fid)
    wait_for(lambda: all(d.ok for d in bench.ctl.snapshot().devices), "devices answering")
    r = bench.client.post("/reset", headers=AUTH)
    assert r.status_code == 200, r.text
    assert bench.status()["state"] == "disabled" and bench.status()["fault"] == ""
    # and it runs again
    r = bench.client.post("/enable", headers=AUTH)
    assert r.status_code == 200
    wait_for(lambda: bench.status()["state"] == "running", "running after reset")


def test_reset_without_a_fault(bench: ApiBench) -> None:
    r = bench.client.post("/reset", headers=AUTH)
    assert r.status_code == 200 and r.json()["message"] == "no fault to reset"


def test_recording_time_run(bench: ApiBench) -> None:
    st = enter_mode(bench, {"mode": "ap"})
    first = st["recording"]["points_committed"]
    r = bench.client.put("/recording", json={"mode": "time", "interval_s": 0.05,
                                             "label": "timed", "code": "RD", "active": True},
                         headers=AUTH)
    assert r.status_code == 200, r.text
    assert bench.status()["recording"]["code"] == "RD"
    wait_for(lambda: bench.status()["recording"]["points_committed"] >= first + 3,
             "three timed points")
    r = bench.client.put("/recording", json={"mode": "single"}, headers=AUTH)
    assert r.status_code == 200
    rec = bench.status()["recording"]
    assert rec["mode"] == "single" and rec["active"] is False
    pts = bench.client.get("/points", params={"label": "timed", "limit": 10000}).json()["points"]
    assert len(pts) >= 3 and {p["trigger"] for p in pts} == {"time"}
    assert {p["code"] for p in pts} == {"RD"}


@pytest.mark.parametrize(("body", "status", "needle"), [
    ({"mode": "distance", "distance_m": 0}, 422, "body.distance_m"),
    ({"mode": "time", "interval_s": -1}, 422, "body.interval_s"),
    ({"mode": "weekly"}, 422, "body.mode"),
    ({"mode": "single", "active": True}, 422, "POST /points"),
])
def test_bad_recording_is_refused(bench: ApiBench, body: dict[str, Any], status: int,
                                  needle: str) -> None:
    before = _state(bench)
    r = bench.client.put("/recording", json=body, headers=AUTH)
    assert r.status_code == status
    assert needle in r.json()["detail"]
    assert _state(bench) == before


def test_enable_is_bumpless(bench: ApiBench) -> None:
    before = bench.status()["actual"]
    st = enter_mode(bench, {"mode": "parallax"})
    assert at_rest(st)
    for k, v in before.items():
        assert st["actual"][k] == pytest.approx(v, abs=2e-3)
