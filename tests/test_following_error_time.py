"""The following-error bound in time (`limits.following_error_ms`), not in cycles (issue 14):
the supervisor gets each cycle's timestamp as a number (no clock), so the same config trips
after the same time at 250 Hz and at 30 Hz, after a different number of samples; a sample
within the bound restarts it; a stall alone never trips. The retired
`limits.following_error_cycles` is refused by name, by the loader and by check-config."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from drivers.profiles import STATUS_ALARM
from service import exit_codes, run_cli
from service.config import (
    ConfigFileError,
    default_config_path,
    load_config,
    parse_config,
)
from service.cycle.supervision import AlarmSupervisor, FollowingErrorSupervisor
from service.devices import StageSample
from tests.service_support import make_config

REF = (0.0, 0.0, 0.0, 0.0)
BEYOND = (0.0, 0.0, 0.0, 1.5)  # 1.5 mm off on the right y axis (bound: 1.0 mm)
WITHIN = (0.0, 0.0, 0.0, 0.5)
T0 = 1000.0  # a monotonic clock well past 0: the spacing is not exact in binary


def _sup(tmp_path: Path, **limits: object) -> FollowingErrorSupervisor:
    cfg = make_config(tmp_path)
    if limits:
        cfg = cfg.model_copy(update={"limits": cfg.limits.model_copy(update=limits)})
    return FollowingErrorSupervisor(cfg)


def _samples_to_trip(sup: FollowingErrorSupervisor, rate_hz: float, n_max: int = 10_000,
                     actual: tuple[float, float, float, float] = BEYOND) -> tuple[int, float, str]:
    """Feed samples beyond the bound `1 / rate_hz` apart from T0 until it trips: (the number
    of samples, the time of the tripping one after the first, the reason)."""
    for k in range(n_max):
        t = T0 + k / rate_hz
        reason = sup.check(REF, actual, t)
        if reason:
            return k + 1, t - T0, reason
    raise AssertionError("never tripped")


def test_the_default_config_validates_with_the_bound_in_ms() -> None:
    data = tomllib.loads(default_config_path().read_text())
    assert "following_error_cycles" not in data["limits"]
    assert data["limits"]["following_error_ms"] == 200.0
    cfg = parse_config(data)
    assert cfg.limits.following_error_ms == 200.0
    assert cfg.limits.following_error_mm == 1.0


@pytest.mark.parametrize("rate_hz", [250.0, 30.0, 36.0, 1000.0])
def test_it_trips_at_exactly_the_ms_bound_whatever_the_rate(tmp_path: Path,
                                                            rate_hz: float) -> None:
    sup = _sup(tmp_path)
    n, after_s, reason = _samples_to_trip(sup, rate_hz)
    # the tripping sample is the first at or past 200 ms after the first sample beyond the
    # bound; the one before it was short of it
    assert n - 1 == math.ceil(0.2 * rate_hz - 1e-9)
    assert after_s >= 0.2 - 1e-9 > (n - 2) / rate_hz
    assert reason.endswith(f"for {after_s * 1000:.0f} ms (limits.following_error_ms 200)")


def test_the_same_config_trips_after_the_same_time_not_the_same_count(tmp_path: Path) -> None:
    n_fast, t_fast, _ = _samples_to_trip(_sup(tmp_path), 250.0)
    n_slow, t_slow, _ = _samples_to_trip(_sup(tmp_path), 30.0)
    assert (n_fast, n_slow) == (51, 7)  # 200 ms: 50 periods of 4 ms, 6 of 33.3 ms
    assert t_fast == pytest.approx(0.2, abs=1e-9) and t_slow == pytest.approx(0.2, abs=1e-9)
    # the retired count (25 cycles) was 100 ms at 250 Hz and 0.83 s at 30 Hz


def test_the_message_names_the_error_the_bound_and_the_time(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    for k in range(53):  # at 250 Hz, the tripping sample is the 51st
        reason = sup.check(REF, (0.0, 1.234, 0.0, 0.0), T0 + k * 0.004)
        if reason:
            break
    assert reason == ("following error 1.234 mm exceeds 1.0 mm for 200 ms "
                      "(limits.following_error_ms 200)")


def test_the_configured_bound_is_used(tmp_path: Path) -> None:
    n, after_s, reason = _samples_to_trip(_sup(tmp_path, following_error_ms=50.0), 250.0)
    assert (n, after_s) == (14, pytest.approx(0.052))  # 13 gaps of 4 ms: the first >= 50 ms
    assert reason.endswith("for 52 ms (limits.following_error_ms 50)")


def test_one_sample_within_the_bound_restarts_it(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    t = T0
    for _ in range(50):  # 49 gaps of 4 ms: 196 ms beyond the bound
        assert sup.check(REF, BEYOND, t) == ""
        t += 0.004
    assert sup.check(REF, WITHIN, t) == ""  # one within ...
    assert sup.samples == 0 and sup.beyond_s == 0.0
    t += 0.004
    for _ in range(50):  # ... and the next excess needs its whole 200 ms again
        assert sup.check(REF, BEYOND, t) == ""
        t += 0.004
    assert "following error" in sup.check(REF, BEYOND, t)


def test_exactly_at_the_bound_is_within(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    for k in range(200):
        assert sup.check(REF, (1.0, -1.0, 1.0, -1.0), T0 + k * 0.004) == ""


def test_any_axis_counts_and_the_worst_is_named(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    axes = [(1.2, 0.0, 0.0, 0.0), (0.0, -1.3, 0.0, 0.0), (0.0, 0.0, 2.5, 0.0),
            (0.0, 0.0, 0.0, -1.1)]
    reason = ""
    k = 0
    while not reason:
        reason = sup.check(REF, axes[k % 4], T0 + k * 0.004)
        k += 1
    assert k == 51
    assert reason.startswith(f"following error {max(abs(v) for v in axes[50 % 4]):.3f} mm")


def test_a_stall_alone_never_turns_one_bad_sample_into_a_trip(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    # one sample beyond, a stalled loop (10 s without a cycle), one more sample beyond
    assert sup.check(REF, BEYOND, T0) == ""
    assert sup.check(REF, BEYOND, T0 + 10.0) == ""
    # the stall counted for half the bound: another 100 ms of samples beyond it trip
    t = T0 + 10.0
    n = 0
    reason = ""
    while not reason:
        t += 0.004
        n += 1
        reason = sup.check(REF, BEYOND, t)
    assert n == 25  # 25 gaps of 4 ms + the stall's 100 ms = 200 ms
    assert "for 200 ms" in reason


def test_a_single_sample_never_trips_whatever_its_time(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    for t in (T0, T0 + 5.0, T0 + 500.0):
        assert sup.check(REF, BEYOND, t) == ""
        assert sup.check(REF, WITHIN, t + 0.001) == ""


def test_a_stall_within_the_period_trip_still_needs_three_samples(tmp_path: Path) -> None:
    """Two stalls just under the period trip (375 ms with the shipped watchdog) around a
    sample: three samples beyond, two gaps of half the bound each, 200 ms: the bound."""
    sup = _sup(tmp_path)
    assert sup.check(REF, BEYOND, T0) == ""
    assert sup.check(REF, BEYOND, T0 + 0.37) == ""
    assert "for 200 ms" in sup.check(REF, BEYOND, T0 + 0.74)


def test_time_going_backwards_adds_nothing(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    assert sup.check(REF, BEYOND, T0) == ""
    assert sup.check(REF, BEYOND, T0 - 1.0) == ""
    assert sup.beyond_s == 0.0


def test_reset_ends_an_excess(tmp_path: Path) -> None:
    sup = _sup(tmp_path)
    for k in range(50):
        assert sup.check(REF, BEYOND, T0 + k * 0.004) == ""
    sup.reset()  # a cycle that did not compare (not running, braking)
    assert sup.check(REF, BEYOND, T0 + 0.2) == ""
    assert sup.check(REF, BEYOND, T0 + 0.204) == ""


# ---------------------------------------------------------------- the retired key

RETIRED_MSG = "limits.following_error_ms"


def _with_cycles(tmp_path: Path) -> Path:
    text = default_config_path().read_text().replace(
        "following_error_ms = 200.0", "following_error_cycles = 25")
    assert "following_error_cycles = 25" in text
    text = text.replace('state_dir = "/var/lib/dsplotter"', f'state_dir = "{tmp_path}"')
    path = tmp_path / "old.toml"
    path.write_text(text)
    return path


def test_the_retired_cycles_key_is_refused_naming_its_replacement(tmp_path: Path) -> None:
    with pytest.raises(ConfigFileError) as ei:
        load_config(_with_cycles(tmp_path))
    problems = ei.value.problems
    assert len(problems) == 1, problems
    p = problems[0]
    assert p.startswith("limits.following_error_cycles: retired: ")
    assert RETIRED_MSG in p and "(value 25)" in p


def test_the_retired_key_is_refused_beside_the_new_one(tmp_path: Path) -> None:
    data = tomllib.loads(default_config_path().read_text())
    data["state_dir"] = str(tmp_path)
    data["limits"]["following_error_cycles"] = 25  # never silently ignored
    with pytest.raises(ConfigFileError, match=r"limits\.following_error_cycles: retired"):
        parse_config(data)


def test_check_config_says_the_same(tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = _with_cycles(tmp_path)
    rc = run_cli.main("check-config", [str(path)])
    err = capsys.readouterr().err
    assert rc == exit_codes.CONFIG, err
    assert "limits.following_error_cycles: retired: " in err and RETIRED_MSG in err
    assert "Traceback" not in err


# ---------------------------------------------------------------- the alarm grace (audit)

def _alarmed() -> StageSample:
    return StageSample(0.0, 0.0, STATUS_ALARM, 0, 4)


@pytest.mark.parametrize(("rate_hz", "suppressed"), [(250.0, 25), (1000.0, 100), (30.0, 4),
                                                     (5.0, 4)])
def test_the_alarm_grace_after_a_reset_is_time_with_a_minimum_of_readings(
        rate_hz: float, suppressed: int) -> None:
    """100 ms after the pulse (25 cycles at 250 Hz, as before; 100 at 1 kHz, no longer 25 ms),
    and at least 4 readings (the reset sequence's steps and their read-back) on a slow loop."""
    sup = AlarmSupervisor()
    left, right = _alarmed(), StageSample(0.0, 0.0, 0, 0, 0)
    assert "left_stage alarm (code 4" in sup.check(left, right, T0)  # no pulse: at once
    sup.pulse()
    n = 0
    while not (reason := sup.check(left, right, T0 + 1.0 + n / rate_hz)):
        n += 1
        assert n < 10_000
    assert n == suppressed
    assert "left_stage alarm (code 4" in reason


# ---------------------------------------------------------------- the setpoint's own step
def _staircase(sup: FollowingErrorSupervisor, rate_hz: float, v_mm_s: float,
               lag_of_step: float, seconds: float = 3.0) -> str:
    """A move at `v_mm_s` on a slow loop: the reference (the setpoint just written) jumps by
    v/rate each sample and the stage, read right after the write, is `lag_of_step` of that
    jump (and the 1 mm bound's worth short of nothing else) behind it. The first reason."""
    step = v_mm_s / rate_hz
    for k in range(int(seconds * rate_hz)):
        ref = (k * step, 0.0, 0.5 * k * step, 0.0)
        act = (ref[0] - lag_of_step * step, 0.0, ref[2] - lag_of_step * 0.5 * step, 0.0)
        if reason := sup.check(ref, act, T0 + k / rate_hz):
            return reason
    return ""


@pytest.mark.parametrize("lag_of_step", [0.5, 1.0])
def test_a_stage_one_setpoint_step_behind_on_a_slow_loop_is_following(
        tmp_path: Path, lag_of_step: float) -> None:
    """At 10 Hz and 40 mm/s the setpoint jumps 4 mm a cycle; a stage that is still where the
    previous setpoint sent it (the read follows the write at once) is following, not 4 mm off
    its bound of 1 mm (the CiA 402 e2e rig tripped on this with 1.43 mm)."""
    assert _staircase(_sup(tmp_path), 10.0, 40.0, lag_of_step) == ""


def test_a_stage_that_stops_following_a_moving_setpoint_still_trips(tmp_path: Path) -> None:
    """The same move with the stage stuck where it was: the error grows a step each cycle, far
    past the allowance of one step, and trips on the time bound, naming the step."""
    sup = _sup(tmp_path)
    reason, n = "", 0
    for k in range(100):
        ref = (k * 4.0, 0.0, 0.0, 0.0)
        n = k
        if reason := sup.check(ref, (0.0, 0.0, 0.0, 0.0), T0 + k * 0.1):
            break
    assert reason.startswith("following error ")
    assert "less its setpoint's own step 4.000 mm" in reason
    assert reason.endswith("for 200 ms (limits.following_error_ms 200)")
    # beyond 1 mm from the third sample on (k = 2: 8 mm less the 4 mm step), 2 gaps of
    # 100 ms later it trips
    assert n == 4


def test_a_stage_two_steps_behind_trips(tmp_path: Path) -> None:
    """Lagging two setpoint steps (4 mm at 20 mm/s, 10 Hz: one step of allowance plus 2 mm)
    is beyond the bound."""
    assert _staircase(_sup(tmp_path), 10.0, 20.0, 2.0).startswith("following error 2.000 mm")


def test_after_a_reset_the_first_sample_has_no_allowance(tmp_path: Path) -> None:
    """No previous reference (a start, an enable, a cycle that did not compare): the bound
    alone, so a stage far off a setpoint that just reappeared counts as beyond it."""
    sup = _sup(tmp_path)
    assert sup.check((10.0, 0.0, 0.0, 0.0), (8.0, 0.0, 0.0, 0.0), T0) == ""
    assert sup.samples == 1
    sup.reset()
    assert sup.prev is None and sup.samples == 0
