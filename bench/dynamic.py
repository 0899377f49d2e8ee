"""Dynamic accuracy (issue 14): is the floating mark one point while the operator turns the wheels?

The simulator's probe (hil_tests/sim/probe.py, `POST /probe`) samples the four stage positions at
one instant inside every physics step (1 kHz) and computes from the demo orientation:

- x- / y-parallax (µm): the right stage's distance from where the left stage's ray meets the
  known Z (the foot disk's Z as the daemon reads it), projected into the right photo;
- lag (µm): the left stage's distance from the operator's wheel position.

The daemon runs point mode on the demo orientation. Per layout (one shared RTU bus at 115200, three
RTU buses at 115200, TCP one bus per device at 250 Hz) and per setting of `loop.time_align`
(false = today's behaviour, true = the new default), side by side, in one run:

- wheel_x at a constant rate giving 1, 5 and 10 mm/s of left-stage speed (the first 0.4 s of
  each run, the acceleration, is not counted);
- the contour operator: both wheels on a circle (5 mm/s along it) with the foot disk following a
  terrain under the mark (the simulator's terrain follower);
- a 60 mm step of wheel_x (the limiter active): parallax only, the lag is the step itself;
- the skew of the setpoint writes, left -> right, from the simulator's write log.

On the shared RTU bus also with the broadcast latch forced (`loop.broadcast_latch = true`;
variants latch and latch_ff, the config refuses it on the other layouts). Variant default: the
shipped defaults, nothing forced (`broadcast_latch` and `feed_forward` "auto": latch + feed-
forward on the shared bus, time alignment + feed-forward elsewhere, issue 14 sixth pass).

    .venv/bin/python -m bench.dynamic [--quick] [--layouts rtu-shared,rtu-three,tcp]
                                      [--variants off,align,on,latch,latch_ff,default]
                                      [--drive position-loop|profile] [--kp 40] [--kv-hz 40]
                                      [--braking 0] [--json FILE]

The simulator's stages follow their setpoints by the drive model `--drive` (default the
simulator's: a position loop with velocity feed-forward, Kp 40/s, velocity loop 40 Hz; `profile`:
the time-optimal tracker of the figures before issue 14's fifth pass), in the live run and in the
models (`--model`, `--model-step`). For each layout and variant it prints the issue's goal check
(x-par p99 <= 2 µm, y-par p99 <= 1 µm) at 5 mm/s and during the 60 mm step.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from bench._common import HOLD, bench_scenario, daemon_on, machine, pct
from hil_tests.conftest import SimProcess, start_sim
from hil_tests.sim.scenario import DEFAULT_KP_PER_S, DEFAULT_KV_HZ
from service.demo import DEMO_ORIENTATION

LAYOUTS = ("rtu-shared", "rtu-three", "tcp")
LAYOUT_NAMES = {"rtu-shared": "one shared RTU bus, 115200", "rtu-three": "three RTU buses, 115200",
                "tcp": "TCP, one bus per device, 250 Hz"}
RATE_HZ = {"rtu-shared": 100.0, "rtu-three": 100.0, "tcp": 250.0}
SPEEDS_MM_S = (1.0, 5.0, 10.0)
#: The daemon's gear in this bench: 1 µm of image per wheel count (the default), 1 mm of Z per
#: foot count (finer than the default 1 cm, so the foot's own quantisation does not dominate
#: the contour row).
IMAGE_MM_PER_COUNT = 0.001
FOOT_Z_M_PER_COUNT = 0.001
RAMP_S = 0.4
SETTLE_S = 0.6
CONTOUR_RADIUS_MM = 4.0
CONTOUR_SPEED_MM_S = 5.0
STEP_MM = 60.0
#: The terrain under the contour operator: a slope and a sine (model metres).
TERRAIN = {"slope_x": 0.02, "sines": [{"amplitude_m": 3.0, "wavelength_m": 150.0,
                                       "azimuth_deg": 30.0}]}


#: The simulator's stage drive model (the axis spec keys of hil_tests/sim/scenario.py, the
#: models of hil_tests/sim/physics.py; `--drive`, `--kp`, `--kv-hz`): by default the
#: simulator's own default, the position loop with factory-default gains.
DEFAULT_DRIVE: dict[str, Any] = {"drive": "position-loop", "kp_per_s": DEFAULT_KP_PER_S,
                                 "kv_hz": DEFAULT_KV_HZ, "braking_mm_s2": 0.0}
PROFILE_DRIVE: dict[str, Any] = {"drive": "profile"}


def drive_spec(kind: str = "position-loop", kp_per_s: float = DEFAULT_KP_PER_S,
               kv_hz: float = DEFAULT_KV_HZ, braking_mm_s2: float = 0.0,
               a_max_mm_s2: float = 0.0) -> dict[str, Any]:
    """The axis spec keys of a drive model (`kind`: "profile" or "position-loop");
    `a_max_mm_s2` > 0: the drive's torque limit as an acceleration (the simulator's axis
    `a_max_mm_s2`; 0: its default, 500), a sensitivity of the drive, not of the daemon."""
    amax = {"a_max_mm_s2": a_max_mm_s2} if a_max_mm_s2 > 0.0 else {}
    if kind == "profile":
        return dict(PROFILE_DRIVE) | amax
    return {"drive": "position-loop", "kp_per_s": kp_per_s, "kv_hz": kv_hz,
            "braking_mm_s2": braking_mm_s2} | amax


def drive_label(drive: dict[str, Any]) -> str:
    """The drive model in words (the tables' headings)."""
    amax = (f", torque limit a_max {drive['a_max_mm_s2']:g} mm/s²"
            if drive.get("a_max_mm_s2") else "")
    if drive.get("drive") == "profile":
        return f"profile drive (time-optimal tracker of each setpoint{amax})"
    b = drive.get("braking_mm_s2", 0.0)
    return (f"position-loop drive (Kp {drive['kp_per_s']:g}/s, velocity loop "
            f"{drive['kv_hz']:g} Hz, feed-forward, "
            + (f"sqrt_controller braking {b:g} mm/s²" if b else "linear loop") + f"{amax})")


def drive_opts(drive: dict[str, Any]) -> str:
    """The command-line options that select `drive`."""
    amax = f" --sim-amax {drive['a_max_mm_s2']:g}" if drive.get("a_max_mm_s2") else ""
    if drive.get("drive") == "profile":
        return " --drive profile" + amax
    b = drive.get("braking_mm_s2", 0.0)
    return (f" --drive position-loop --kp {drive['kp_per_s']:g} --kv-hz {drive['kv_hz']:g}"
            + (f" --braking {b:g}" if b else "") + amax)


def _physics_kw(drive: dict[str, Any] | None) -> dict[str, Any]:
    return dict(DEFAULT_DRIVE if drive is None else drive)


def drive_scenario(directory: Path, layout: str,
                   drive: dict[str, Any] | None = None) -> dict[str, Any]:
    """The bench scenario (`bench._common.bench_scenario`, no operators) with `drive` (default
    `DEFAULT_DRIVE`) on every stage axis."""
    sc = bench_scenario(directory, operators={}, layout=layout)
    for dev in ("left", "right"):
        axes = sc["devices"][dev].setdefault("axes", {})
        for ax in ("x", "y"):
            axes.setdefault(ax, {}).update(_physics_kw(drive))
    return sc


@contextlib.contextmanager
def drive_simulator(directory: Path, layout: str,
                    drive: dict[str, Any] | None = None) -> Iterator[SimProcess]:
    """The bench simulator on `drive_scenario`; stopped on exit."""
    sim = start_sim(drive_scenario(directory, layout, drive), directory)
    try:
        yield sim
    finally:
        sim.stop()


def _ctl(sim: SimProcess, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
    return sim.control.request(method, path, body)


def _sim_now(sim: SimProcess) -> float:
    return float(_ctl(sim, "GET", "/probe?samples=0")["t_s_now"])


def _set_op(sim: SimProcess, channel: str, op: dict[str, Any]) -> None:
    sim.control.set_operator("encoders", channel, op)


def _hold_all(sim: SimProcess) -> None:
    for ch in ("wheel_x", "wheel_y", "foot"):
        _set_op(sim, ch, HOLD)


#: Stages at rest stand still this long, their positions unchanged (s). One reading of zero
#: velocity is not the end of a move: when the loop runs slower than nominal (25-40 Hz on the
#: shared bus under load against its 100 Hz), the limiter's step per cycle (vmax x the nominal
#: dt) is one the simulated drive covers before the next setpoint arrives, and it waits at
#: rest in between. Taken for the end, that cut the 60 mm step short (the "travelled 21.4 mm"
#: of the feed-forward row) and the walk home after it, so the next daemon started tens of mm
#: from home and its step's target lay beyond the soft limits ("travelled 0.0 mm").
REST_SPAN_S = 0.25
REST_POLL_S = 0.05
#: The limited moves (the 60 mm step, the walk home): 60 mm at the limiter's 40 mm/s scaled
#: by the slowest loop seen against its nominal rate (25 of 100 Hz: 6 s), with room.
MOVE_TIMEOUT_S = 20.0


def _stage_rest(sim: SimProcess) -> tuple[tuple[float, ...], bool]:
    """The four stage positions (mm) and whether all four stand still."""
    st = sim.control.state()["devices"]
    axes = [st[d]["axes"][a] for d in ("left", "right") for a in "xy"]
    return tuple(float(a["pos_mm"]) for a in axes), all(a["vel_mm_s"] == 0.0 for a in axes)


def _wait_rest(sim: SimProcess, timeout_s: float = 5.0) -> bool:
    """Until both stages stand still at the same positions for `REST_SPAN_S` (True), or the
    timeout (False)."""
    end = time.monotonic() + timeout_s
    ref: tuple[float, ...] | None = None
    since = 0.0
    while True:
        now = time.monotonic()
        pos, still = _stage_rest(sim)
        if not still:
            ref = None
        elif pos != ref:
            ref, since = pos, now
        elif now - since >= REST_SPAN_S:
            return True
        if now >= end:
            return False
        time.sleep(REST_POLL_S)


def summarise(window: dict[str, list[float]], lag: bool = True) -> dict[str, float]:
    """|x-parallax| median / p99 / max, |y-parallax| p99 / max, lag median / p99 / max (µm)."""
    xp = [abs(v) for v in window["xpar_um"]]
    yp = [abs(v) for v in window["ypar_um"]]
    out = {"n": float(len(xp)), "xpar_med": statistics.median(xp) if xp else math.nan,
           "xpar_p99": pct(xp, 0.99), "xpar_max": max(xp, default=math.nan),
           "ypar_p99": pct(yp, 0.99), "ypar_max": max(yp, default=math.nan)}
    if lag:
        lg = window["lag_um"]
        out.update({"lag_med": statistics.median(lg) if lg else math.nan,
                    "lag_p99": pct(lg, 0.99), "lag_max": max(lg, default=math.nan)})
    return out


def write_skew_ms(sim: SimProcess, since: int, t0: float, t1: float) -> dict[str, float]:
    """Left -> right skew of the setpoint writes (ms): each left setpoint_x write paired with
    the first right one after it (before the next left one)."""
    rows = sim.control.writes(since=since)
    left = [w["t_s"] for w in rows if w["device"] == "left" and w["field"] == "setpoint_x"
            and t0 <= w["t_s"] <= t1]
    right = [w["t_s"] for w in rows if w["device"] == "right" and w["field"] == "setpoint_x"
             and t0 <= w["t_s"] <= t1]
    skews = []
    j = 0
    for i, t in enumerate(left):
        nxt = left[i + 1] if i + 1 < len(left) else math.inf
        while j < len(right) and right[j] < t:
            j += 1
        if j < len(right) and right[j] < nxt:
            skews.append((right[j] - t) * 1000.0)
    return {"skew_med_ms": statistics.median(skews) if skews else math.nan,
            "skew_p99_ms": pct(skews, 0.99)}


def _window(sim: SimProcess, t0: float, t1: float) -> dict[str, list[float]]:
    return _ctl(sim, "GET", f"/probe?from_t_s={t0}&until_t_s={t1}")  # type: ignore[no-any-return]


#: The daemon settings compared, side by side on one simulator: today's behaviour, time
#: alignment alone, and the default of a drive with velocity feed-forward (time alignment plus
#: the feed-forward velocity, `devices.*.feed_forward = true`).
VARIANTS: dict[str, tuple[bool, bool]] = {"off": (False, False), "align": (True, False),
                                          "on": (True, True)}
VARIANT_NAMES = {"off": "time_align = false", "align": "time_align = true",
                 "on": "time_align = true + feed_forward",
                 "latch": "time_align = true + broadcast_latch",
                 "latch_ff": "time_align = true + feed_forward + broadcast_latch"}
#: The broadcast latch (`loop.broadcast_latch = true`, issue 14): on one shared RTU bus only
#: (the config refuses it elsewhere); (time_align, feed_forward) as `VARIANTS`.
LATCH_VARIANTS: dict[str, tuple[bool, bool]] = {"latch": (True, False),
                                                "latch_ff": (True, True)}
LATCH_LAYOUTS = ("rtu-shared",)
#: The shipped defaults, nothing forced: `loop.broadcast_latch` and `devices.*.feed_forward`
#: "auto" (on the shared RTU bus: latch + feed-forward; elsewhere: time alignment +
#: feed-forward, the ds-stage motion block; before the sixth pass time alignment alone).
DEFAULT_VARIANT = "default"
VARIANT_NAMES[DEFAULT_VARIANT] = "the shipped defaults (auto)"
ALL_VARIANTS = (*VARIANTS, *LATCH_VARIANTS, DEFAULT_VARIANT)


def run_daemon(sim: SimProcess, directory: Path, layout: str, time_align: bool, quick: bool,
               smoke: bool = False, feed_forward: bool | None = False,
               latch: bool | None = False,
               loop_extra: dict[str, Any] | None = None,
               dump: Path | None = None) -> dict[str, Any]:
    """One daemon on `sim` with `loop.time_align`: every motion of the table, measured
    (`smoke`: 5 mm/s only, 0.5 s, for `bench.all --quick`). `feed_forward` / `latch` None:
    the key left out (the config's default, "auto")."""
    window_s = 0.5 if smoke else 1.0 if quick else 2.0
    rows: dict[str, Any] = {}
    # following error 5 mm: during the 60 mm step the drives get no feed-forward (the
    # limiter's steps are standing setpoints): the profile drive follows each as a
    # time-optimal step, the position loop lags v/Kp (the sqrt section beyond a/Kp: ~1.7 mm at
    # 40 mm/s and Kp 40/s); at the 30-70 Hz of an RTU bus on a loaded machine either exceeds
    # 1 mm, and that trip would end the run rather than measure it
    update: dict[str, Any] = {
        "loop": {"time_align": time_align} | (
            {} if latch is None else {"broadcast_latch": latch}) | (loop_extra or {}),
        "limits": {"following_error_mm": 5.0},
        "gear": {"image_mm_per_count": {"wheel_x": IMAGE_MM_PER_COUNT,
                                        "wheel_y": IMAGE_MM_PER_COUNT},
                 "foot_z_m_per_count": FOOT_Z_M_PER_COUNT}}
    if feed_forward is not None:
        update["devices"] = {k: {"feed_forward": feed_forward}
                             for k in ("left_stage", "right_stage")}
    with daemon_on(sim, directory, layout=layout, rate_hz=RATE_HZ[layout], mode="point",
                   config_update=update, graceful=False) as rig:
        _hold_all(sim)
        _wait_rest(sim)
        time.sleep(0.3)
        home = _counts(sim)
        ref = _ctl(sim, "POST", "/probe", {
            "orientation": str(DEMO_ORIENTATION),
            "image_mm_per_count": [IMAGE_MM_PER_COUNT, IMAGE_MM_PER_COUNT],
            "z_m_per_count": FOOT_Z_M_PER_COUNT})
        seq0 = int(_ctl(sim, "GET", "/writes?since=999999999")["last_seq"])
        sign = 1.0
        for v in (5.0,) if smoke else SPEEDS_MM_S:
            _set_op(sim, "wheel_x", {"kind": "constant",
                                     "rate_counts_s": sign * v / IMAGE_MM_PER_COUNT})
            time.sleep(RAMP_S)
            t0 = _sim_now(sim)
            time.sleep(window_s)
            t1 = _sim_now(sim)
            _set_op(sim, "wheel_x", HOLD)
            win = _window(sim, t0, t1)
            if dump is not None:
                _dump(dump.with_name(f"{dump.stem}-{v:g}mm_s.json"), sim, win, t0, t1, seq0)
            rows[f"{v:g} mm/s"] = (summarise(win)
                                   | write_skew_ms(sim, seq0, t0, t1) | _state(rig))
            sign = -sign
            time.sleep(SETTLE_S)
        if smoke:
            return rows | {"_daemon": _daemon_row(rig)}
        # the contour operator: a circle with the wheels, the foot disk on the terrain
        period = 2 * math.pi * CONTOUR_RADIUS_MM / CONTOUR_SPEED_MM_S
        n = 72
        r_counts = CONTOUR_RADIUS_MM / IMAGE_MM_PER_COUNT
        px = [[period * k / n, r_counts * (math.cos(2 * math.pi * k / n) - 1.0)]
              for k in range(n + 1)]
        py = [[period * k / n, r_counts * math.sin(2 * math.pi * k / n)] for k in range(n + 1)]
        c0_foot = ref["counts0"][2]
        terrain = {"x0_m": ref["x0_m"], "y0_m": ref["y0_m"], "z0_m": ref["z0_m"], **TERRAIN}
        _set_op(sim, "foot", {"kind": "terrain", "orientation": str(DEMO_ORIENTATION),
                              "stage": "left", "counts_per_m": 1.0 / FOOT_Z_M_PER_COUNT,
                              "z_ref_m": ref["z0_m"] - c0_foot * FOOT_Z_M_PER_COUNT,
                              "max_rate_counts_s": 50000.0, "terrain": terrain})
        _set_op(sim, "wheel_x", {"kind": "path", "points": px, "repeat": True})
        _set_op(sim, "wheel_y", {"kind": "path", "points": py, "repeat": True})
        time.sleep(RAMP_S)
        t0 = _sim_now(sim)
        time.sleep(window_s * (1.5 if quick else 2.0))
        t1 = _sim_now(sim)
        _hold_all(sim)
        rows["contour"] = (summarise(_window(sim, t0, t1)) | write_skew_ms(sim, seq0, t0, t1)
                           | _state(rig))
        time.sleep(SETTLE_S)
        _wait_rest(sim)
        # back where the motions started (the speed runs and the contour leave the wheels
        # elsewhere, run after run), then a 60 mm step of wheel_x: the limiter travels it
        # (parallax only)
        _go_home(sim, home)
        counts = _counts(sim)[0]
        x_before = sim.control.stage("left")["axes"]["x"]["pos_mm"]
        t0 = _sim_now(sim)
        sim.control.set_counts("encoders", "wheel_x",
                               round(counts + STEP_MM / IMAGE_MM_PER_COUNT))
        time.sleep(0.3)
        rest = _wait_rest(sim, timeout_s=MOVE_TIMEOUT_S)
        t1 = _sim_now(sim)
        travel = abs(sim.control.stage("left")["axes"]["x"]["pos_mm"] - x_before)
        refused = str(rig.status().get("solver_error", ""))
        win = _window(sim, t0, t1)
        if dump is not None:  # the step's samples and writes, for a closer look
            _dump(dump, sim, win, t0, t1, seq0)
        step = summarise(win, lag=False) | {
            "duration_s": t1 - t0, "travel_mm": travel, "at_rest": rest} | _state(rig)
        if travel < 0.9 * STEP_MM and step["state"] == "running":
            # void: the stages did not go (the daemon's refusal named, if it refused)
            step["state"] = f"travelled {travel:.1f} mm" + (f", {refused}" if refused else "")
        rows["60 mm step"] = step
        # home at rest before this daemon ends: the next one starts where this one stops
        # (bumpless), and its own home and step are counted from there
        home_ok = _go_home(sim, home)
        rows["_daemon"] = _daemon_row(rig) | {"home_at_rest": home_ok}
        _ctl(sim, "DELETE", "/probe")
    return rows


def _counts(sim: SimProcess) -> tuple[int, int, int]:
    ch = sim.control.device("encoders")["channels"]
    return (round(ch["wheel_x"]["counts"]), round(ch["wheel_y"]["counts"]),
            round(ch["foot"]["counts"]))


def _go_home(sim: SimProcess, home: tuple[int, int, int]) -> bool:
    """The wheels and the foot disk back to `home` (counts; the limiter travels there);
    whether the stages came to rest there (`_wait_rest`)."""
    _hold_all(sim)
    for ch, c in zip(("wheel_x", "wheel_y", "foot"), home, strict=True):
        sim.control.set_counts("encoders", ch, c)
    time.sleep(0.3)
    return _wait_rest(sim, timeout_s=MOVE_TIMEOUT_S)


def _state(rig: Any) -> dict[str, Any]:
    """The daemon's state right after a motion (a fault meanwhile voids the row)."""
    st = rig.status()
    return {"state": st["state"], "fault": st["fault"]}


def _daemon_row(rig: Any) -> dict[str, Any]:
    st = rig.status()
    return {"state": st["state"], "rate_hz": st["loop"]["rate_hz"],
            "overruns": st["loop"]["overruns"], "fault": st["fault"]}


def run(layouts: Sequence[str] = LAYOUTS, quick: bool = False, smoke: bool = False,
        variants: Sequence[str] | None = None,
        drive: dict[str, Any] | None = None,
        loop_extra: dict[str, Any] | None = None,
        dump_dir: Path | None = None) -> dict[str, Any]:
    """Every layout, each variant (`VARIANTS`; default all, `smoke`: off and on) in turn, one
    simulator per layout, its stages on the drive model `drive` (default `DEFAULT_DRIVE`)."""
    if variants is None:
        variants = ("off", DEFAULT_VARIANT) if smoke else ALL_VARIANTS
    drive = _physics_kw(drive)
    out: dict[str, Any] = {"machine": machine(), "quick": quick, "smoke": smoke,
                           "variants": list(variants), "drive": drive, "layouts": {}}
    with tempfile.TemporaryDirectory(prefix="dsdyn-") as tmp:
        for layout in layouts:
            d = Path(tmp) / layout
            d.mkdir()
            res: dict[str, Any] = {}
            with drive_simulator(d, layout, drive) as sim:
                for key in variants:
                    if key == DEFAULT_VARIANT:
                        res[key] = run_daemon(sim, d / key, layout, True, quick, smoke,
                                              feed_forward=None, latch=None,
                                              loop_extra=loop_extra,
                                              dump=_dump_path(dump_dir, layout, key))
                        print(f"# {layout} {VARIANT_NAMES[key]}: done", file=sys.stderr,
                              flush=True)
                        continue
                    latch = key in LATCH_VARIANTS
                    if latch and layout not in LATCH_LAYOUTS:
                        continue  # refused by the config there (TCP, several buses)
                    ta, ff = (LATCH_VARIANTS if latch else VARIANTS)[key]
                    res[key] = run_daemon(sim, d / key, layout, ta, quick, smoke,
                                          feed_forward=ff, latch=latch,
                                          loop_extra=loop_extra,
                                          dump=_dump_path(dump_dir, layout, key))
                    print(f"# {layout} {VARIANT_NAMES[key]}: done", file=sys.stderr,
                          flush=True)
            out["layouts"][layout] = res
    return out


def _dump(path: Path, sim: SimProcess, win: dict[str, list[float]], t0: float, t1: float,
          seq0: int) -> None:
    """A window's probe samples and the simulator's writes in it, as JSON."""
    path.write_text(json.dumps({"probe": win, "t0_s": t0, "t1_s": t1,
                                "writes": [w for w in sim.control.writes(since=seq0)
                                           if t0 <= w["t_s"] <= t1]}))


def _dump_path(dump_dir: Path | None, layout: str, variant: str) -> Path | None:
    if dump_dir is None:
        return None
    dump_dir.mkdir(parents=True, exist_ok=True)
    return dump_dir / f"step-{layout}-{variant}.json"


def _f(v: float) -> str:
    if not math.isfinite(v):
        return "–"
    return f"{v:.2f}" if v < 10 else f"{v:.0f}" if v >= 100 else f"{v:.1f}"


def markdown(res: dict[str, Any], heading: bool = False) -> str:
    """The table: every layout and motion, time_align off | on side by side (`heading`: as
    the section of docs/PERFORMANCE.md)."""
    lines = [] if not heading else [
        "## 7. Dynamic accuracy: the floating mark while the wheels turn (issue 14)", "",
        "`bench/dynamic.py`: point mode on the demo orientation; the simulator's probe samples "
        "the four stage positions at one instant inside every 1 ms physics step. x-/y-parallax: "
        "the right stage's distance from where the left stage's ray meets the known Z (the "
        "foot disk's), in the right photo; lag: the left stage's distance from the operator's "
        "wheel position. Each cell: off (`loop.time_align = false`, the old behaviour) → align "
        "(`true`, the default) → on (`true` and `devices.*.feed_forward = true`: the stages "
        "get the mark's velocity with the setpoints, in the same FC23: the ds-stage motion "
        "block), the "
        "same simulator, one run. Motions: wheel_x at a constant rate (1, 5, "
        "10 mm/s of left-stage speed, the first 0.4 s not counted); the contour operator "
        "(both wheels on a 4 mm circle at 5 mm/s, the foot disk following a terrain); a 60 mm "
        "step of wheel_x (the limiter travels it; parallax only). On one shared RTU bus also "
        "latch (`true` and `loop.broadcast_latch = true`: each stage's setpoints are pending "
        "until one FC16 broadcast to unit 0 after both stage exchanges latches both at one "
        "instant) and latch_ff (latch and feed-forward); the write skew column is the time "
        "between the two setpoint writes, not when they take effect (with the latch: at once); "
        "default: the shipped defaults (`broadcast_latch` and `feed_forward` \"auto\": "
        "latch + feed-forward on the shared bus, time alignment + feed-forward elsewhere)."
        "", ""]
    keys = [k for k in res.get("variants", ("off", "on")) if k in VARIANT_NAMES]
    arrow = " → ".join(keys)
    lines += [f"| layout | motion | x-par median µm ({arrow}) | x-par p99 | x-par max | "
              "y-par p99 | y-par max | lag median µm | lag p99 | write skew L→R median / p99 "
              f"ms ({arrow}) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for layout, by in res["layouts"].items():
        lkeys = [k for k in keys if k in by]
        rows = [by[k] for k in lkeys]
        for motion in (k for k in rows[0] if not k.startswith("_")):
            cells = [r[motion] for r in rows]

            def seq(key: str, cells: list[dict[str, Any]] = cells) -> str:
                return " → ".join(_f(c.get(key, math.nan)) for c in cells)

            skew = (" → ".join(f"{_f(c.get('skew_med_ms', math.nan))} / "
                               f"{_f(c.get('skew_p99_ms', math.nan))}" for c in cells)
                    if "skew_med_ms" in cells[0] else "–")
            void = " ".join(f"({k}: {r['state']})" for k, r in zip(lkeys, cells, strict=True)
                            if r.get("state", "running") != "running")
            name = LAYOUT_NAMES[layout] + (f" ({' → '.join(lkeys)})" if lkeys != keys else "")
            lines.append(f"| {name} | {motion}{' ' + void if void else ''} | "
                         f"{seq('xpar_med')} | {seq('xpar_p99')} | {seq('xpar_max')} | "
                         f"{seq('ypar_p99')} | {seq('ypar_max')} | {seq('lag_med')} | "
                         f"{seq('lag_p99')} | {skew} |")
    lines.append("")
    for layout, by in res["layouts"].items():
        for key in (k for k in keys if k in by):
            d = by[key]["_daemon"]
            lines.append(f"- {LAYOUT_NAMES[layout]}, {VARIANT_NAMES[key]}: daemon "
                         f"{d['state']}, {d['rate_hz']:.0f} Hz, {d['overruns']} overruns"
                         + (f", fault: {d['fault']}" if d["fault"] else ""))
    lines.append(f"- stages: the simulator's {drive_label(_physics_kw(res.get('drive')))}")
    lines += [f"- {line}" for line in goal_lines(res)]
    if heading:
        g = goal(res)
        lines += ["", "Goal: x-parallax p99 <= 2 µm and y-parallax p99 <= 1 µm at 5 mm/s on one "
                  f"shared RTU bus ({VARIANT_NAMES[g.get('variant', 'on')]}): " + (
                      "not measured in this run" if g["met"] is None else
                      f"{'met' if g['met'] else '**missed**'} (x {g['xpar_p99']:.1f} µm, "
                      f"y {g['ypar_p99']:.2f} µm).")]
        for k in LATCH_VARIANTS:
            gk = goal(res, k)
            if gk["met"] is not None:
                lines.append(f"With {VARIANT_NAMES[k]}: {'met' if gk['met'] else '**missed**'} "
                             f"(x {gk['xpar_p99']:.2f} µm, y {gk['ypar_p99']:.2f} µm).")
        lines += ["",
                  "Free of the machine's load (the same figures from the daemon's own planner "
                  "on a modelled timeline, and the simulator's axis model alone):", "",
                  closed_loop_markdown(drive=res.get("drive")),
                  closed_loop_markdown(0.003, drive=res.get("drive")),
                  model_markdown(drive=res.get("drive"))]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ kinematic model


def model_row(speed_mm_s: float, period_s: float, skew_s: float, aligned: bool,
              feed_forward: bool, jitter: float = 0.2, seconds: float = 5.0,
              seed: int = 1, drive: dict[str, Any] | None = None) -> dict[str, float]:
    """The two stages' x alone, in the simulator's own axis model (hil_tests.sim.physics,
    1 kHz): both follow a ramp at `speed_mm_s` through setpoints written every `period_s`
    (± `jitter` of it), the right one `skew_s` after the left; `aligned`: each setpoint is the
    ramp at its own write instant (else at the encoder instant, 5 ms before the left write);
    `feed_forward`: the stage's target moves on at the ramp's speed after each write (a drive
    with velocity feed-forward). Returns |left - right| median / p99 / max in µm (the
    x-parallax of a vertical pair) and the left stage's lag median in µm."""
    import random

    from hil_tests.sim.physics import AxisPhysics

    rnd = random.Random(seed)
    left, right = AxisPhysics(**_physics_kw(drive)), AxisPhysics(**_physics_kw(drive))
    writes: list[tuple[float, int, float]] = []
    t = 0.0
    while t < seconds + 1.0:
        t_left = t + 0.005
        for side, tw in ((0, t_left), (1, t_left + skew_s)):
            writes.append((tw, side, speed_mm_s * (tw if aligned else t)))
        t += period_s * (1.0 + jitter * rnd.uniform(-1.0, 1.0))
    writes.sort()
    sp = [(0.0, 0.0), (0.0, 0.0)]  # (setpoint, write time) per stage
    diffs: list[float] = []
    lags: list[float] = []
    j, dt = 0, 0.001
    for i in range(1, int(seconds / dt)):
        now = i * dt
        while j < len(writes) and writes[j][0] <= now:
            sp[writes[j][1]] = (writes[j][2], writes[j][0])
            j += 1
        for ax, (p, tw) in zip((left, right), sp, strict=True):
            ax.step(p + (speed_mm_s * (now - tw) if feed_forward else 0.0), dt,
                    speed_mm_s if feed_forward else 0.0)
        if now > 1.0:
            diffs.append(abs(left.pos_mm - right.pos_mm) * 1000.0)
            lags.append((speed_mm_s * now - left.pos_mm) * 1000.0)
    return {"xpar_med": statistics.median(diffs), "xpar_p99": pct(diffs, 0.99),
            "xpar_max": max(diffs), "lag_med": statistics.median(lags)}


def model_markdown(period_s: float = 0.028, skew_s: float = 0.008,
                   drive: dict[str, Any] | None = None) -> str:
    """The model's table: today, time-aligned, time-aligned + feed-forward."""
    lines = [f"Kinematic model (`python -m bench.dynamic --model{drive_opts(_physics_kw(drive))}`"
             f"): setpoints every "
             f"{period_s * 1e3:.0f} ms ± 20 %, the right stage's {skew_s * 1e3:.0f} ms after "
             f"the left's, the simulator's axis model ({drive_label(_physics_kw(drive))}, "
             "50 mm/s, 500 mm/s², 1 kHz).", "",
             "| speed | setpoints | x-par median µm | x-par p99 | lag median µm |",
             "|---|---|---|---|---|"]
    for v in SPEEDS_MM_S:
        for name, al, ff in (("encoder instant (today)", False, False),
                             ("time-aligned", True, False),
                             ("time-aligned + velocity feed-forward", True, True)):
            r = model_row(v, period_s, skew_s, al, ff, drive=drive)
            lines.append(f"| {v:g} mm/s | {name} | {_f(r['xpar_med'])} | {_f(r['xpar_p99'])} | "
                         f"{_f(r['lag_med'])} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ closed-loop model
#
# The daemon's own planner (service.motion.SetpointPlanner: time alignment, the coordinated
# limiter, the feed-forward) against the simulator's own drive model (AxisPhysics with
# feed-forward), on a modelled bus timeline with seeded jitter instead of processes: the same
# figures as the live table, free of the machine's load (the live bench on a loaded 2-core
# machine runs the daemon at a fraction of its rate).

#: One byte on the wire at 115200 8N1 (s) and the frames of a cycle (bytes, with CRC).
BYTE_S = 10.0 / 115200.0
GAP_S = 3.5 * BYTE_S
# fc23ff: the ds-stage motion block (velocities in the FC23's write); latch: the broadcast
FRAMES = {"enc": (8, 19), "fc23": (19, 19), "fc16v": (17, 8),
          "fc23ff": (27, 19), "latch": (11, 0)}


def closed_loop_row(layout: str, speed_mm_s: float, variant: str, seconds: float = 3.0,
                    seed: int = 1, jitter_s: float = 0.0005, turnaround_s: float = 0.0005,
                    step_mm: float = 0.0, latch: bool = False, linear_drive_s: float = 0.0,
                    lookahead_ff: bool = True,
                    drive: dict[str, Any] | None = None) -> dict[str, float]:
    """|x-parallax| median / p99 / max, |y-parallax| p99 and the lag median (µm) of wheel_x
    at `speed_mm_s` of left-stage speed in point mode on the demo orientation, the daemon's
    planner with `variant` (`VARIANTS`) on `layout`: RTU frames at 115200 with a device
    turnaround of `turnaround_s` + U(0, `jitter_s`) and the loop's compute U(0.3, 0.3 +
    jitter) ms; TCP exchanges of 0.15 ms + U(0, jitter) each, a 250 Hz loop. The cycle's dt
    is the controller's (`service.controller.cycle_dt`: on RTU the smoothed bus-bound period).
    `latch` (rtu-shared): the broadcast latch after the right exchange (one FC16 frame, no
    reply), both stages take their setpoints at its end (the variant `default` of the live
    bench with `on`). `linear_drive_s` > 0: an experiment, not the simulator's model: each
    drive a linear first-order position loop with that time constant (plus the feed-forward)
    instead of the simulator's drive model. `lookahead_ff`: the planner's limited move in real
    time (`service.motion.SetpointPlanner.lookahead_ff`, `loop.lookahead_ff`, on by default;
    off: zero feed-forward during a limited move, the sixth pass's default). `drive`: the
    simulator's drive model (`DEFAULT_DRIVE` when None; `drive_spec`)."""
    import random

    from hil_tests.sim.devices import FF_HOLD_S
    from hil_tests.sim.physics import AxisPhysics
    from hil_tests.sim.probe import ProbeReference
    from service.config import GearConfig, LimitsConfig, LoopConfig
    from service.controller import cycle_dt
    from service.gearing import gearing_for
    from service.motion import AxisBound, SetpointPlanner, TimeAligner
    from service.orientation_schema import OrientationModel
    from service.safety import AxisLimits, StageSafety
    from solver.modes import PointMode

    align, ff = VARIANTS[variant]
    rnd = random.Random(seed)
    stereo = OrientationModel.model_validate_json(DEMO_ORIENTATION.read_text()).to_solver()
    mode = PointMode()
    gear = gearing_for(mode.known_names, "point", GearConfig())
    lim_cfg = LimitsConfig()
    axes = ("xl_mm", "yl_mm", "xr_mm", "yr_mm")
    limits = tuple(AxisLimits(*lim_cfg.axis(a)) for a in axes)
    bounds = tuple(AxisBound(*lim_cfg.axis(a)[:3]) for a in axes)
    sl, sr = stereo.left.centre, stereo.right.centre
    x0, y0, z0 = (sl[0] + sr[0]) / 2, (sl[1] + sr[1]) / 2, 100.0
    known0 = (*stereo.left.project(x0, y0, z0), z0)
    start = mode.step(stereo, known0)
    q0 = (start.xl_mm, start.yl_mm, start.xr_mm, start.yr_mm)
    ref = ProbeReference.at_rest(stereo, q0, (0.0, 0.0, 0.0), gear.per_count[0],
                                 gear.per_count[1], gear.per_count[2])
    phys = [AxisPhysics(pos_mm=q, **_physics_kw(drive)) for q in q0]
    drive = [[q, 0.0, 0.0] for q in q0]  # setpoint, feed-forward, its arrival time
    safety = StageSafety(limits, q0)  # type: ignore[arg-type]
    shared = layout == "rtu-shared"
    tcp = layout == "tcp"
    period = 1.0 / RATE_HZ[layout]
    latch = latch and shared
    aligner = TimeAligner(align, shared, 0.05, latch)
    aligner.feed_forward = ff
    free_running = not tcp
    typical = period
    max_free = LoopConfig().rtu_max_period_s
    first = True
    planner = SetpointPlanner(limits, aligner)
    planner.lookahead_ff = lookahead_ff
    planner.ff_step_mm_s = lim_cfg.ff_step_mm_s
    rate = speed_mm_s / gear.per_count[0]  # counts/s of wheel_x

    def frame(nbytes: int) -> float:
        return nbytes * BYTE_S + GAP_S

    def dev() -> float:
        return turnaround_s + rnd.uniform(0.0, jitter_s)

    def exchange(t: float, frames: Sequence[str]) -> tuple[float, float]:
        """(when the last request ended, when the exchange ended): RTU frames in turn."""
        eff = t
        for f in frames:
            req, resp = FRAMES[f]
            eff = t + frame(req)
            t = eff + dev() + frame(resp)
        return eff, t

    events: list[tuple[float, int, float, float]] = []  # (t, stage, ...) writes to apply
    known = known0
    t = 0.0
    last_start = -period
    stage_frames = ("fc23ff",) if ff else ("fc23",)
    last_latch = (0.0, False)  # the last write's latch: when, held back
    while t < seconds + 1.0:
        # the encoder reading (its counts latched when the request has arrived)
        if tcp:
            t_req = t + 0.5 * dev()
            t_enc_done = t_req + 0.5 * dev() + 0.3 * turnaround_s
        else:
            t_req, t_enc_done = exchange(t, ("enc",))
        if step_mm:  # a step of wheel_x at 0.2 s (the limiter travels it)
            counts = round(step_mm / gear.per_count[0]) if t_req >= 0.2 else 0
        else:
            counts = math.floor(max(t_req - 0.2, 0.0) * rate)  # wheel_x turns from 0.2 s
        t_read = t_enc_done + rnd.uniform(0.0003, 0.0003 + jitter_s)  # the loop's compute
        if first:
            dt, first = period, False
        else:
            dt, typical = cycle_dt(t - last_start, typical, period, free_running, max_free)
        aligner.period_s = planner.period_s = t - last_start
        last_start = t
        planner.observe_latch(last_latch[0], last_latch[1])
        aligner.rates.update(0.5 * (t + t_enc_done), (counts, 0, 0))
        known = gear.apply(known0, (counts, 0, 0))
        sol = mode.step(stereo, known)
        target = (sol.xl_mm, sol.yl_mm, sol.xr_mm, sol.yr_mm)
        out = planner.step(safety, "point", mode, stereo, known, gear, sol, target,
                           0.5 * (t + t_enc_done), t_read, dt, bounds)  # type: ignore[arg-type]
        vel = planner.velocity if ff else (0.0, 0.0, 0.0, 0.0)
        t_issue = t_read
        # the stage exchanges: on a shared bus in turn, else concurrently
        if tcp:
            eff_l = t_issue + 0.5 * dev()
            eff_r = t_issue + 0.5 * dev()
            done_l, done_r = eff_l + 0.5 * dev(), eff_r + 0.5 * dev()
        else:
            eff_l, done_l = exchange(t_issue, stage_frames)
            eff_r, done_r = exchange(done_l if shared else t_issue, stage_frames)
            if latch:  # the broadcast: both take their setpoints at its end (next 1 ms step)
                by = planner.latch_by_s
                if by is not None and done_r > by:  # held back (too late): nothing applies
                    eff_l = eff_r = math.inf
                    last_latch = (0.0, True)
                else:
                    done_r = done_r + frame(FRAMES["latch"][0])
                    eff_l = eff_r = done_r
                    last_latch = (done_r, False)
        if math.isfinite(eff_l):
            events.append((eff_l, 0, out[0], vel[0]))
            events.append((eff_l, 1, out[1], vel[1]))
            events.append((eff_r, 2, out[2], vel[2]))
            events.append((eff_r, 3, out[3], vel[3]))
        aligner.schedule.observe(done_l - t_issue, done_r - t_issue)
        # the next cycle: after the period, and on RTU after the stage exchanges are done
        t = max(t + period, max(done_l, done_r) if not tcp else t_issue)
    events.sort()
    xs: list[float] = []
    ys: list[float] = []
    lags: list[float] = []
    j, step = 0, 0.001
    for i in range(1, int(seconds / step)):
        now = i * step
        while j < len(events) and events[j][0] <= now:
            _, k, sp, v = events[j]
            drive[k] = [sp, v, events[j][0]]
            j += 1
        for k in range(4):
            sp, v, ta = drive[k]
            age = min(now - ta, FF_HOLD_S)
            ref_mm = sp + v * age
            if linear_drive_s > 0.0:  # the experiment: a linear position loop + feed-forward
                p = phys[k]
                vf = v if now - ta < FF_HOLD_S else 0.0
                p.vel_mm_s = vf + (ref_mm - p.pos_mm) / linear_drive_s
                p.pos_mm += p.vel_mm_s * step
            else:
                phys[k].step(ref_mm, step, v if now - ta < FF_HOLD_S else 0.0)
        if now < (0.2 if step_mm else 0.2 + RAMP_S + 0.2):
            continue
        c = (round(step_mm / gear.per_count[0]) if step_mm else math.floor((now - 0.2) * rate))
        m = ref.measure(tuple(p.pos_mm for p in phys), (float(c), 0.0, 0.0))  # type: ignore[arg-type]
        if m is not None:
            xs.append(abs(m[0]))
            ys.append(abs(m[1]))
            lags.append(m[2])
    return {"xpar_med": statistics.median(xs), "xpar_p99": pct(xs, 0.99),
            "xpar_max": max(xs), "ypar_p99": pct(ys, 0.99), "lag_med": statistics.median(lags)}


def closed_loop_markdown(jitter_s: float = 0.0005, drive: dict[str, Any] | None = None) -> str:
    """The closed-loop model's table: every layout and speed, the three variants."""
    keys = list(VARIANTS)
    arrow = " → ".join(keys)
    lines = [f"Closed-loop model (`python -m bench.dynamic --model"
             f"{drive_opts(_physics_kw(drive))}`): the daemon's planner "
             f"(service.motion) and the simulator's drive model (hil_tests.sim.physics: "
             f"{drive_label(_physics_kw(drive))}) on a modelled bus timeline: RTU frames at "
             f"115200, device turnaround 0.5 ms + U(0, {jitter_s * 1e3:g}) ms, the loop's "
             f"compute 0.3 ms + U(0, {jitter_s * 1e3:g}) ms, RTU loops bus-bound (ceiling "
             "100 Hz), TCP 250 Hz; "
             f"point mode on the demo orientation, wheel_x at a constant rate.", "",
             f"| layout | speed | x-par median µm ({arrow}) | x-par p99 | x-par max | "
             "y-par p99 | lag median µm |", "|---|---|---|---|---|---|---|"]
    for layout in LAYOUTS:
        for v in SPEEDS_MM_S:
            rows = [closed_loop_row(layout, v, k, jitter_s=jitter_s, drive=drive) for k in keys]

            def seq(key: str, rows: list[dict[str, float]] = rows) -> str:
                return " → ".join(_f(r[key]) for r in rows)

            lines.append(f"| {LAYOUT_NAMES[layout]} | {v:g} mm/s | {seq('xpar_med')} | "
                         f"{seq('xpar_p99')} | {seq('xpar_max')} | {seq('ypar_p99')} | "
                         f"{seq('lag_med')} |")
        rows = [closed_loop_row(layout, 1.0, k, jitter_s=jitter_s, step_mm=STEP_MM,
                                seconds=3.5, drive=drive) for k in keys]
        cells = [" → ".join(_f(r[key]) for r in rows)
                 for key in ("xpar_med", "xpar_p99", "xpar_max", "ypar_p99")]
        lines.append(f"| {LAYOUT_NAMES[layout]} | {STEP_MM:g} mm step | {' | '.join(cells)} | "
                     "– |")
    return "\n".join(lines) + "\n"


def step_model_markdown(jitter_s: float = 0.0005, linear_drive_s: float = 0.0,
                        lookahead_ff: bool = True, turnaround_s: float = 0.0005,
                        drive: dict[str, Any] | None = None) -> str:
    """The closed-loop model's 60 mm step rows: every layout, the variants off / align / on
    and the shipped defaults (`default`: on one shared RTU bus latch + feed-forward, elsewhere
    feed-forward, "on"); `linear_drive_s` > 0 the experiment's linear drive instead of the
    simulator's."""
    keys = (*VARIANTS, DEFAULT_VARIANT)
    what = (f"a linear position loop (time constant {linear_drive_s * 1e3:g} ms) + "
            "feed-forward (an experiment, not the simulator's model)" if linear_drive_s
            else f"the simulator's {drive_label(_physics_kw(drive))} (hil_tests.sim.physics)")
    opts = (f"{f' --linear-drive-ms {linear_drive_s * 1e3:g}' if linear_drive_s else ''}"
            f"{'' if linear_drive_s else drive_opts(_physics_kw(drive))}"
            f"{'' if lookahead_ff else ' --no-lookahead-ff'}"
            f" --jitter-ms {jitter_s * 1e3:g} --turnaround-ms {turnaround_s * 1e3:g}")
    lines = [f"Closed-loop model, 60 mm step of wheel_x (`python -m bench.dynamic --model-step"
             f"{opts}`): the daemon's planner"
             f"{'' if lookahead_ff else ' (lookahead_ff off)'} and {what}, RTU turnaround "
             f"{turnaround_s * 1e3:g} ms + U(0, {jitter_s * 1e3:g}) ms, the controller's dt "
             "(`cycle_dt`).", "",
             f"| layout | x-par median µm ({' → '.join(keys)}) | x-par p99 | x-par max | "
             "y-par p99 |", "|---|---|---|---|---|"]
    for layout in LAYOUTS:
        rows = []
        for k in keys:
            latch = k == DEFAULT_VARIANT and layout in LATCH_LAYOUTS
            # the shipped "auto": the feed-forward on every layout (the motion block), the
            # latch on the shared bus
            var = "on" if k == DEFAULT_VARIANT else k
            rows.append(closed_loop_row(layout, 1.0, var, jitter_s=jitter_s, step_mm=STEP_MM,
                                        seconds=3.5, latch=latch, turnaround_s=turnaround_s,
                                        linear_drive_s=linear_drive_s,
                                        lookahead_ff=lookahead_ff, drive=drive))
        cells = [" → ".join(_f(r[key]) for r in rows)
                 for key in ("xpar_med", "xpar_p99", "xpar_max", "ypar_p99")]
        lines.append(f"| {LAYOUT_NAMES[layout]} | {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


GOAL = {"xpar_p99": 2.0, "ypar_p99": 1.0}


def goal(res: dict[str, Any], variant: str | None = None) -> dict[str, Any]:
    """The issue's goal at 5 mm/s on one shared RTU bus (`variant`; default: the shipped
    defaults where measured, else time_align + feed-forward)."""
    shared = res["layouts"].get("rtu-shared", {})
    if variant is None:
        variant = DEFAULT_VARIANT if DEFAULT_VARIANT in shared else "on"
    row = shared.get(variant, {}).get("5 mm/s")
    if row is None:
        return {"met": None, "variant": variant}
    return {"met": row["xpar_p99"] <= GOAL["xpar_p99"] and row["ypar_p99"] <= GOAL["ypar_p99"],
            "xpar_p99": row["xpar_p99"], "ypar_p99": row["ypar_p99"], "variant": variant}


GOAL_MOTIONS = ("5 mm/s", "60 mm step")


def goal_checks(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's limits (x-par p99 <= 2 µm, y-par p99 <= 1 µm) for every layout and variant
    measured, at 5 mm/s and during the 60 mm step: one entry each (`met` None: not measured,
    or the row void because the daemon faulted or the stages did not go)."""
    out = []
    for layout, by in res["layouts"].items():
        for variant, rows in by.items():
            for motion in GOAL_MOTIONS:
                row = rows.get(motion)
                entry: dict[str, Any] = {"layout": layout, "variant": variant,
                                         "motion": motion, "met": None}
                if row is not None:
                    entry |= {"xpar_p99": row["xpar_p99"], "ypar_p99": row["ypar_p99"],
                              "state": row.get("state", "running")}
                    if entry["state"] == "running":
                        entry["met"] = bool(row["xpar_p99"] <= GOAL["xpar_p99"]
                                            and row["ypar_p99"] <= GOAL["ypar_p99"])
                out.append(entry)
    return out


def goal_lines(res: dict[str, Any]) -> list[str]:
    """`goal_checks` as one line per layout and variant."""
    lines = []
    checks = res.get("goal_checks") or goal_checks(res)
    seen: dict[tuple[str, str], list[str]] = {}
    for c in checks:
        cell = (f"{c['motion']} " + ("not measured" if "xpar_p99" not in c else
                                     f"x {_f(c['xpar_p99'])} / y {_f(c['ypar_p99'])} µm "
                                     + ("met" if c["met"] else "MISSED" if c["met"] is False
                                        else f"void ({c['state']})")))
        seen.setdefault((c["layout"], c["variant"]), []).append(cell)
    for (layout, variant), cells in seen.items():
        lines.append(f"goal (x-par p99 <= {GOAL['xpar_p99']:g} µm, y-par p99 <= "
                     f"{GOAL['ypar_p99']:g} µm), {LAYOUT_NAMES[layout]}, "
                     f"{VARIANT_NAMES.get(variant, variant)}: {'; '.join(cells)}")
    return lines


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 s windows")
    ap.add_argument("--layouts", default=",".join(LAYOUTS),
                    help=f"comma-separated subset of {','.join(LAYOUTS)}")
    ap.add_argument("--json", help="write the results as JSON here")
    ap.add_argument("--variants", default=",".join(ALL_VARIANTS),
                    help=f"comma-separated subset of "
                         f"{','.join(ALL_VARIANTS)} (off: "
                         "time_align = false; align: time_align = true; on: time_align = true "
                         "and the stages' velocity feed-forward; latch / latch_ff: align / "
                         "on plus loop.broadcast_latch = true, on rtu-shared only; default: "
                         "the shipped defaults, latch and feed-forward \"auto\")")
    ap.add_argument("--model", action="store_true",
                    help="only the kinematic model (no simulator, no daemon; a second)")
    ap.add_argument("--model-step", action="store_true",
                    help="only the closed-loop model's 60 mm step rows (no simulator)")
    ap.add_argument("--linear-drive-ms", type=float, default=0.0,
                    help="with --model-step: a linear drive of this time constant instead of "
                         "the simulator's (an experiment)")
    ap.add_argument("--no-lookahead-ff", dest="lookahead_ff", action="store_false",
                    help="the planner's look-ahead feed-forward during a limited move "
                         "off (loop.lookahead_ff = false, the sixth pass's default: zero "
                         "feed-forward in a limited move; live and with --model-step)")
    ap.add_argument("--drive", choices=("position-loop", "profile"), default="position-loop",
                    help="the simulator's stage drive model, live and in the models "
                         "(hil_tests/sim/physics.py; default position-loop, the simulator's "
                         "default; profile: the time-optimal tracker of the earlier figures)")
    ap.add_argument("--kp", type=float, default=DEFAULT_KP_PER_S,
                    help="position-loop gain (1/s) of --drive position-loop")
    ap.add_argument("--kv-hz", type=float, default=DEFAULT_KV_HZ,
                    help="velocity-loop bandwidth (Hz) of --drive position-loop")
    ap.add_argument("--braking", type=float, default=0.0,
                    help="mm/s²: --drive position-loop with ArduPilot's sqrt_controller shaping "
                         "(0: the drive's plain linear loop)")
    ap.add_argument("--sim-amax", type=float, default=0.0,
                    help="mm/s²: the simulated drives' torque limit as an acceleration (the "
                         "axis' a_max; 0: the simulator's 500), live and in the models; the "
                         "daemon's limits.amax_mm_s2 stays as configured (400)")
    ap.add_argument("--dump-step", default="",
                    help="a directory: each daemon's speed rows and 60 mm step as JSON (the "
                         "probe's samples and the simulator's write log)")
    ap.add_argument("--jitter-ms", type=float, default=0.5,
                    help="with --model-step: the device turnaround's and compute's jitter")
    ap.add_argument("--turnaround-ms", type=float, default=0.5,
                    help="with --model-step: the device turnaround")
    args = ap.parse_args(argv)
    drive = drive_spec(args.drive, args.kp, args.kv_hz, args.braking, args.sim_amax)
    if args.model_step:
        print(step_model_markdown(args.jitter_ms * 1e-3, args.linear_drive_ms * 1e-3,
                                  args.lookahead_ff, args.turnaround_ms * 1e-3, drive=drive))
        return {}
    if args.model:
        print(model_markdown(drive=drive))
        print(closed_loop_markdown(drive=drive))
        print(closed_loop_markdown(0.003, drive=drive))
        return {}
    layouts = [x for x in args.layouts.split(",") if x]
    bad = [x for x in layouts if x not in LAYOUTS]
    if bad:
        ap.error(f"unknown layout {bad[0]!r} (layouts: {', '.join(LAYOUTS)})")
    t = time.monotonic()
    variants = [x for x in args.variants.split(",") if x]
    every = ALL_VARIANTS
    badv = [x for x in variants if x not in every]
    if badv:
        ap.error(f"unknown variant {badv[0]!r} (variants: {', '.join(every)})")
    res = run(layouts, args.quick, variants=variants, drive=drive,
              loop_extra=None if args.lookahead_ff else {"lookahead_ff": False},
              dump_dir=Path(args.dump_step) if args.dump_step else None)
    res["goal"] = goal(res)
    res["goal_checks"] = goal_checks(res)
    for k in LATCH_VARIANTS:
        if k in variants:
            res[f"goal_{k}"] = goal(res, k)
    res["command"] = "python -m bench.dynamic" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    res["wall_s"] = time.monotonic() - t
    print(markdown(res))
    print(f"stages: the simulator's {drive_label(drive)}")
    for line in goal_lines(res):
        print(line)
    print(f"goal (x-par p99 <= 2 µm, y-par p99 <= 1 µm at 5 mm/s, shared RTU, time_align on): "
          f"{res['goal']}; {res['wall_s']:.0f} s")
    for k in LATCH_VARIANTS:
        if f"goal_{k}" in res:
            print(f"goal with {VARIANT_NAMES[k]}: {res[f'goal_{k}']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
