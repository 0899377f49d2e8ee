"""End to end: orienting the instrument on the bench (issue 9), the real daemon against the
simulator over Modbus TCP and over one shared RTU bus on a pty, starting with NO orientation at all.

1. Interior orientation of both photos: in comparator mode each stage is driven onto each
   fiducial (the secret true interior orientation applied to the calibrated fiducials; the
   comparator's hold position places the held stage exactly) and the fiducial is measured
   (`measure`: the stage positions the daemon read back); a mis-pointed remeasurement is
   flagged, measured again on the mark; compute.
2. Relative + absolute orientation in one session, interiors from those two sessions: both
   stages driven onto the conjugate images of 9 ground points (true collinearity), each measured,
   5 of them with their ground coordinates as control; compute, inspect, accept -> the first
   orientation version, active.
3. The resulting mapping: in `ap` mode at two model points the simulator's four stage positions
   are checked against an independent numpy forward projection (hil_tests/e2e_geometry.py, not
   the project's solver) of the daemon's model point through the TRUE orientation: both stages on
   that model point within 1 µm, and the true rays through them meet (y-parallax within 1 µm).
4. The sessions survive a restart of the daemon.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil_tests.conftest import SimProcess, start_sim
from hil_tests.daemon_support import DaemonProcess, start_daemon
from hil_tests.e2e_geometry import Pair, at_rest
from hil_tests.e2e_geometry import orientation as true_orientation  # the secret truth

pytestmark = pytest.mark.hil

TOL_MM = 1e-3  # 1 µm on the stages
MODEL_M = 0.01  # default.toml: ap wheels 1 cm of model per count
F_MM = 153.0
FIDUCIALS = {"1": (-106.0, -106.0), "2": (106.0, 106.0), "3": (-106.0, 106.0),
             "4": (106.0, -106.0)}
GROUND = {  # 9 points in the overlap (von Gruber-like), 60 m of relief
    "g1": (130.0, 650.0, 95.0), "g2": (460.0, 700.0, 120.0), "g3": (790.0, 640.0, 88.0),
    "g4": (120.0, 10.0, 110.0), "g5": (470.0, -20.0, 100.0), "g6": (800.0, 15.0, 131.0),
    "g7": (140.0, -660.0, 92.0), "g8": (450.0, -700.0, 105.0), "g9": (780.0, -640.0, 75.0)}
CONTROL = ("g1", "g3", "g5", "g7", "g9")


TRUE = Pair(true_orientation())


def fiducial_stage(photo: str, name: str) -> np.ndarray:
    """True instrument position (mm) of a calibrated fiducial: E (x, y) + d."""
    cam = TRUE.left if photo == "left" else TRUE.right
    return cam.E @ np.array(FIDUCIALS[name]) + cam.d


def scenario() -> dict[str, Any]:
    """Fast stages (the orientation needs many long moves), starting near the centre."""

    def stage(x: float, y: float) -> dict[str, Any]:
        ax = {"v_max_mm_s": 400.0, "a_max_mm_s2": 4000.0}
        return {"kind": "stage", "tcp_port": 0,
                "axes": {"x": {**ax, "initial_mm": x}, "y": {**ax, "initial_mm": y}}}

    return {"sim": {"seed": 9},
            "devices": {"encoders": {"kind": "encoder", "tcp_port": 0},
                        "left": stage(10.0, 5.0), "right": stage(-10.0, 5.0)},
            "rtu": [{"name": "bus0", "baudrate": 115200,
                     "devices": ["encoders", "left", "right"]}]}


DAEMON_SECTIONS: dict[str, Any] = {
    # long comparator moves at speed: a lag of a few cycles is not a following error here
    "limits": {"vmax_mm_s": 200.0, "amax_mm_s2": 2000.0, "following_error_mm": 10.0}}


@pytest.fixture(scope="module", params=["tcp", "rtu"])
def bench(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
          ) -> Iterator[tuple[SimProcess, DaemonProcess, Path]]:
    """The simulator and the daemon on it, over TCP (one port per device) or over one shared
    RTU bus on a pty (115200 baud, wire time emulated)."""
    tmp: Path = tmp_path_factory.mktemp(f"e2e-orientation-{request.param}")
    sim = start_sim(scenario(), tmp)
    d: DaemonProcess | None = None
    try:
        d = start_daemon(sim, tmp / "daemon", request.param, **DAEMON_SECTIONS)
        yield sim, d, tmp
    finally:
        try:
            if d is not None:
                d.end()  # the daemon and its API process
        finally:
            sim.stop()


def sim_stages(sim: SimProcess) -> np.ndarray:
    s = sim.control.state()["devices"]
    return np.array([s["left"]["axes"]["x"]["pos_mm"], s["left"]["axes"]["y"]["pos_mm"],
                     s["right"]["axes"]["x"]["pos_mm"], s["right"]["axes"]["y"]["pos_mm"]])


def sim_axes(sim: SimProcess) -> str:
    """Each simulated stage axis' setpoint, feed-forward, position, velocity (full precision)."""
    try:
        devs = sim.control.state()["devices"]
    except Exception as e:  # a diagnostic must not hide the failure it explains
        return f"(no state: {e!r})"
    out = []
    for n in ("left", "right"):
        dev = devs[n]
        out.append(f"{n}: " + " ".join(f"{k}={dev.get(k)!r}" for k in SIM_DEVICE_KEYS))
        out += [f"{n}.{a}: " + " ".join(f"{k}={ax.get(k)!r}" for k in SIM_AXIS_KEYS)
                for a, ax in dev["axes"].items()]
    return "; ".join(out)


SIM_DEVICE_KEYS = ("enabled", "control", "alarm_code", "latch_mode", "latches", "stale_latches")
SIM_AXIS_KEYS = ("setpoint_mm", "pending_mm", "ff_mm_s", "pos_mm", "vel_mm_s", "moving",
                 "status")


def settle(sim: SimProcess, d: DaemonProcess, what: str) -> np.ndarray:
    """Wait until the setpoints reached their target and the simulated stages stopped."""
    try:
        d.wait_status(at_rest, f"at rest ({what})")
    except AssertionError as e:  # the simulator's side too: setpoint, feed-forward, motion
        raise AssertionError(f"{e}\nsimulator axes: {sim_axes(sim)}") from None
    sim.control.wait_until(
        lambda s: all(not s["devices"][n]["axes"][a]["moving"]
                      for n in ("left", "right") for a in ("x", "y")), 30.0, "stages stopped")
    return sim_stages(sim)


def hold(sim: SimProcess, d: DaemonProcess, photo: str, xy: np.ndarray) -> np.ndarray:
    """Place `photo`'s stage exactly at xy (mm) with the comparator's hold position: the
    comparator drives the other stage and holds this one."""
    other = "right" if photo == "left" else "left"
    d.put("/mode", {"mode": "comparator", "photo": other,
                    "hold_x_mm": float(xy[0]), "hold_y_mm": float(xy[1])})
    if d.status()["state"] != "running":
        d.post("/enable")
    s = settle(sim, d, f"{photo} stage on ({xy[0]:.3f}, {xy[1]:.3f})")
    i = 0 if photo == "left" else 2
    assert np.abs(s[i:i + 2] - xy).max() <= 1e-4 + 1e-9  # the stage's own resolution
    return s


def session(d: DaemonProcess, body: dict[str, Any]) -> int:
    return int(d.post("/orientation/sessions", body)["session_id"])


def test_orient_on_the_bench_then_map(bench: tuple[SimProcess, DaemonProcess, Path]) -> None:
    sim, d, tmp = bench
    assert d.get("/orientation")["orientation_id"] is None  # nothing known yet
    # ---- 1. interior orientation of both photos, fiducials measured in comparator mode
    cal = {p: [{"name": n, "x_mm": x, "y_mm": y} for n, (x, y) in FIDUCIALS.items()]
           for p in ("left", "right")}
    io = {p: session(d, {"kind": "interior", "photo": p, "calibrated": cal[p],
                         "max_residual_um": 2.0}) for p in ("left", "right")}
    for name in FIDUCIALS:
        hold(sim, d, "left", fiducial_stage("left", name))
        d.post(f"/orientation/sessions/{io['left']}/points", {"name": name, "measure": True})
        hold(sim, d, "right", fiducial_stage("right", name))
        d.post(f"/orientation/sessions/{io['right']}/points", {"name": name, "measure": True})
    # a mis-pointed remeasurement of fiducial 2 (20 µm off) is flagged; measured again on the
    # mark, the fit is clean
    hold(sim, d, "left", fiducial_stage("left", "2") + np.array([0.020, 0.0]))
    d.post(f"/orientation/sessions/{io['left']}/points", {"name": "2", "measure": True})
    s = d.post(f"/orientation/sessions/{io['left']}/compute")
    assert s["result"]["flagged"] and s["result"]["max_residual_um"] > 2.0
    assert any(r["flagged"] for r in s["residuals"]["rows"])
    hold(sim, d, "left", fiducial_stage("left", "2"))
    s = d.post(f"/orientation/sessions/{io['left']}/points", {"name": "2", "measure": True})
    assert s["stale"] and next(p for p in s["points"] if p["name"] == "2")["remeasured"] == 2
    interiors = {}
    for p in ("left", "right"):
        s = d.post(f"/orientation/sessions/{io[p]}/compute")
        res = s["result"]
        interiors[p] = res["interior"]
        assert all(pt["mode"] == "comparator" for pt in s["points"])
        assert res["flagged"] == [] and res["rms_um"] < 0.2  # 0.1 µm stage resolution
        cam = TRUE.left if p == "left" else TRUE.right
        fitted = res["interior"]
        assert abs(fitted["dx_mm"] - cam.d[0]) < 2e-4 and abs(fitted["e12"] - cam.E[0, 1]) < 2e-6
    # ---- 2. relative + absolute orientation on the measured conjugate points
    ra = session(d, {"kind": "relative_absolute",
                     "left": {"interior_session_id": io["left"], "f_mm": F_MM},
                     "right": {"interior_session_id": io["right"], "f_mm": F_MM}})
    for name, g in GROUND.items():
        target = TRUE.stages(g)
        hold(sim, d, "left", target[:2])
        s = hold(sim, d, "right", target[2:])
        assert np.abs(s - target).max() <= 1e-4 + 1e-9  # both stages on the conjugate images
        body: dict[str, Any] = {"name": name, "measure": True}
        if name in CONTROL:
            body["ground"] = {"x_m": g[0], "y_m": g[1], "z_m": g[2]}
        d.post(f"/orientation/sessions/{ra}/points", body)
    s = d.post(f"/orientation/sessions/{ra}/compute")
    rel, ab = s["result"]["relative"], s["result"]["absolute"]
    assert rel["rms_um"] < 0.5 and ab["rms_m"] < 0.01 and not s["stale"]
    rows = {r["name"]: r for r in s["residuals"]["rows"]}
    assert set(rows) == set(GROUND) and not any(r["flagged"] for r in rows.values())
    assert all(rows[n]["values"]["vz_m"] is not None for n in CONTROL)
    s = d.post(f"/orientation/sessions/{ra}/accept")
    oid = s["accepted_orientation_id"]
    assert s["state"] == "accepted" and d.status()["orientation_id"] == oid
    assert d.get("/orientation")["orientation_id"] == oid
    # ---- 3. the mapping: ap mode, both stages on the daemon's model point (true geometry)
    d.put("/mode", {"mode": "ap"})
    d.wait_status(lambda st: st["mode"] == "ap" and st["model"]["valid"], "ap mode")
    check_mapping(sim, d, "ap start")
    ch = sim.control.device("encoders")["channels"]
    counts = {n: int(ch[n]["counts"]) for n in ("wheel_x", "wheel_y", "foot")}
    before = d.status()["model"]
    sim.control.set_counts("encoders", "wheel_x", counts["wheel_x"] - 2000)  # -20 m in X
    sim.control.set_counts("encoders", "wheel_y", counts["wheel_y"] + 3000)  # +30 m in Y
    d.wait_status(lambda st: abs(st["model"]["x_m"] - (before["x_m"] - 2000 * MODEL_M)) < 1e-6
                  and abs(st["model"]["y_m"] - (before["y_m"] + 3000 * MODEL_M)) < 1e-6,
                  "the model point followed the wheels")
    check_mapping(sim, d, "ap moved")
    # ---- 4. the sessions survive a restart of the daemon
    assert d.terminate() == 0
    d2 = start_daemon(sim, tmp / "daemon", "tcp", **DAEMON_SECTIONS)
    try:
        assert d2.get("/orientation")["orientation_id"] == oid
        again = d2.get(f"/orientation/sessions/{ra}")
        assert again["state"] == "accepted" and again["residuals"] == s["residuals"]
        assert d2.get(f"/orientation/sessions/{io['left']}")["result"]["interior"] == \
            interiors["left"]
        listed = d2.get("/orientation/sessions")["sessions"]
        assert {x["session_id"] for x in listed} >= {ra, io["left"], io["right"]}
    finally:
        d2.end()


def check_mapping(sim: SimProcess, d: DaemonProcess, what: str) -> None:
    """At rest: the simulator's stages against the true projection of the daemon's model point,
    and the true rays through the stages meet."""
    s = settle(sim, d, what)
    m = d.status()["model"]
    p = np.array([m["x_m"], m["y_m"], m["z_m"]])
    err_um = np.abs(s - TRUE.stages(p)) * 1000.0
    print(f"{what}: stage error vs true projection (µm) = {err_um.round(4)}")
    assert err_um.max() <= TOL_MM * 1000.0, f"{what}: stage error (µm) xl yl xr yr = " \
                                            f"{err_um.round(3)}"
    # y-parallax in the true geometry: where the left ray and the right x'' put y''
    q = TRUE.solve([lambda x: TRUE.left.project(x)[0] - s[0],
                    lambda x: TRUE.left.project(x)[1] - s[1],
                    lambda x: TRUE.right.project(x)[0] - s[2]], p)
    assert abs(TRUE.right.project(q)[1] - s[3]) <= TOL_MM, what
    assert math.dist(q, p) < 0.05  # the same model point (10 cm per 10 µm of photo at 1:10 000)
