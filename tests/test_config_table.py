"""`check-config` == what `run` accepts (issue 15): a table of broken configs, each through both
commands (in-process, same argv as the console script). Both must refuse with the config exit
code and the same problem lines; each problem is one line naming the key as the user wrote it;
`run` ends with a `{"event": "failed"}` line; nothing prints a traceback or a secret."""

from __future__ import annotations

import copy
import json
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from service import exit_codes, run_cli
from service.tomlout import dumps

SECRET = "short77"


def base() -> dict[str, Any]:
    """A valid config: three TCP buses (nothing needs to listen: no case gets that far)."""
    def tcp(port: int) -> dict[str, Any]:
        return {"kind": "tcp", "host": "127.0.0.1", "port": port, "timeout_s": 0.05}

    return {
        "state_dir": "/var/lib/dsplotter",
        "buses": {"encoders": tcp(15020), "left": tcp(15021), "right": tcp(15022)},
        "devices": {
            "encoders": {"bus": "encoders", "device_id": 1},
            "left_stage": {"bus": "left", "device_id": 2, "fc23": True, "watchdog_ms": 200},
            "right_stage": {"bus": "right", "device_id": 3, "fc23": True, "watchdog_ms": 200},
        },
        "loop": {"rate_hz": 250.0},
        "api": {"host": "127.0.0.1", "port": 8000, "token": "a-long-enough-token"},
    }


def rtu(port: str = "/dev/ttyUSB0", **kw: Any) -> dict[str, Any]:
    return {"kind": "rtu", "port": port, **kw}


def _left_reg(**fields: dict[str, Any]) -> Callable[[dict[str, Any]], None]:
    def f(d: dict[str, Any]) -> None:
        d["devices"]["left_stage"]["registers"] = fields
    return f


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def f(d: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = d
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return f


def _drop(path: str) -> Callable[[dict[str, Any]], None]:
    def f(d: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = d
        for p in parents:
            node = node[p]
        del node[last]
    return f


def _all(*fs: Callable[[dict[str, Any]], None]) -> Callable[[dict[str, Any]], None]:
    def f(d: dict[str, Any]) -> None:
        for g in fs:
            g(d)
    return f


L = "devices.left_stage"
#: (case id, edit of the base config, the keys of the problem lines: exactly these, in any order)
CASES: list[tuple[str, Callable[[dict[str, Any]], None], list[str]]] = [
    # register maps: run refused these with a traceback while check-config said OK
    ("setpoints-not-contiguous", _left_reg(setpoint_y={"address": 20}),
     [f"{L}.registers.setpoint_x"]),
    ("actual-block-not-contiguous", _left_reg(alarm_code={"address": 20}),
     [f"{L}.registers.actual_x"]),
    ("status-as-input-registers",
     _left_reg(status_x={"kind": "input", "address": 12},
               status_y={"kind": "input", "address": 13}),
     [f"{L}.registers.actual_x", f"{L}.registers.status_x.kind"]),
    ("setpoints-as-input-registers",
     _left_reg(setpoint_x={"kind": "input", "address": 0},
               setpoint_y={"kind": "input", "address": 2}),
     [f"{L}.registers.setpoint_x.kind"]),
    ("control-as-input-register", _left_reg(control={"kind": "input", "address": 4}),
     [f"{L}.registers.control.kind"]),
    ("setpoint-scale-disagrees", _left_reg(setpoint_x={"address": 0, "scale": 1000.0}),
     [f"{L}.registers.setpoint_x"]),
    ("actual-sign-disagrees", _left_reg(actual_y={"address": 10, "sign": -1}),
     [f"{L}.registers.setpoint_y"]),
    ("actual-offset-disagrees", _left_reg(actual_x={"address": 8, "offset": 2.5}),
     [f"{L}.registers.setpoint_x"]),
    ("unknown-field", _left_reg(bogus={"address": 30}), [f"{L}.registers.bogus"]),
    ("unknown-dtype", _left_reg(actual_x={"address": 8, "dtype": "int24"}),
     [f"{L}.registers.actual_x"]),
    ("odd-32bit-and-overlap", _left_reg(actual_x={"address": 9}),
     [f"{L}.registers.actual_x.address", f"{L}.registers.actual_y.address"]),
    ("two-overlaps-at-once",
     _left_reg(control={"address": 0}, watchdog_ms={"address": 8}),
     [f"{L}.registers.control.address", f"{L}.registers.watchdog_ms.address"]),
    ("zero-scale", _left_reg(setpoint_x={"address": 0, "scale": 0.0}),
     [f"{L}.registers.setpoint_x.scale"]),
    ("override-without-address", _left_reg(setpoint_x={"scale": 10000.0}),
     [f"{L}.registers.setpoint_x.address"]),
    ("unknown-profile", _set(f"{L}.profile", "ds-laser"), [f"{L}.profile"]),
    ("profile-of-wrong-kind", _set(f"{L}.profile", "ds-encoder"), [f"{L}.profile"]),
    # serial buses
    ("empty-serial-port", _set("buses.left", rtu("")), ["buses.left.port"]),
    ("relative-serial-port", _set("buses.left", rtu("ttyUSB0")), ["buses.left.port"]),
    ("two-buses-one-port",
     _all(_set("buses.left", rtu("/dev/ttyUSB0")), _set("buses.right", rtu("/dev/ttyUSB0"))),
     ["buses.right.port"]),
    ("non-standard-baud", _set("buses.left", rtu(baudrate=12345)), ["buses.left.baudrate"]),
    ("bad-parity", _set("buses.left", rtu(parity="X")), ["buses.left.parity"]),
    ("stopbits-3", _set("buses.left", rtu(stopbits=3)), ["buses.left.stopbits"]),
    # strict types
    ("timeout-true", _set("buses.left.timeout_s", True), ["buses.left.timeout_s"]),
    ("fc23-yes", _set(f"{L}.fc23", "yes"), [f"{L}.fc23"]),
    ("port-true", _set("api.port", True), ["api.port"]),
    ("rate-as-string", _set("loop.rate_hz", "fast"), ["loop.rate_hz"]),
    ("device-id-as-string", _set(f"{L}.device_id", "2"), [f"{L}.device_id"]),
    ("auto-enable-as-int", _set("loop.auto_enable", 1), ["loop.auto_enable"]),
    ("stopbits-true", _set("buses.left", rtu(stopbits=True)), ["buses.left.stopbits"]),
    ("sign-true", _left_reg(actual_x={"address": 8, "sign": True}),
     [f"{L}.registers.actual_x.sign"]),
    ("direction-true", _set("devices.encoders.channels", {"wheel_x": {"direction": True}}),
     ["devices.encoders.channels.wheel_x.direction"]),
    # paths, API
    ("relative-state-dir", _set("state_dir", "state"), ["state_dir"]),
    ("api-on-every-interface-without-token-file", _set("api.host", "0.0.0.0"), ["api.host"]),
    ("empty-tcp-host", _set("buses.left.host", ""), ["buses.left.host"]),
    ("blank-tcp-host", _set("buses.left.host", "   "), ["buses.left.host"]),
    ("short-token", _set("api.token", SECRET), ["api.token"]),
    ("misspelt-token-key", _set("api.tokn", SECRET), ["api.tokn"]),
    ("token-file-missing", _all(_drop("api.token"),
                                _set("api.token_file", "/nonexistent/api-token")),
     ["api.token_file"]),
    ("orientation-file-missing", _set("orientation.initial_file", "/nonexistent/o.json"),
     ["orientation.initial_file"]),
    ("api-nice-25", _set("api.nice", 25), ["api.nice"]),
    ("api-nice-word", _set("api.nice", "lowest"), ["api.nice"]),
    # ranges, references, unknown and missing keys
    ("tcp-port-70000", _set("buses.left.port", 70000), ["buses.left.port"]),
    ("bus-kind-udp", _set("buses.left.kind", "udp"), ["buses.left"]),
    ("backoff-order", _all(_set("buses.left.reconnect_min_s", 5.0),
                           _set("buses.left.reconnect_max_s", 1.0)), ["buses.left"]),
    ("negative-rate", _set("loop.rate_hz", -5), ["loop.rate_hz"]),
    ("limits-min-above-max", _set("limits.axes.xl_mm", {"min_mm": 5.0, "max_mm": 1.0}),
     ["limits.axes.xl_mm"]),
    ("zero-gear", _set("gear.foot_z_m_per_count", 0.0), ["gear.foot_z_m_per_count"]),
    ("unknown-initial-mode", _set("loop.initial_mode", "bogus"), ["loop.initial_mode"]),
    ("device-id-300", _set(f"{L}.device_id", 300), [f"{L}.device_id"]),
    ("watchdog-70000", _set(f"{L}.watchdog_ms", 70000), [f"{L}.watchdog_ms"]),
    ("counts-per-mm-zero", _set(f"{L}.counts_per_mm", 0.0), [f"{L}.counts_per_mm"]),
    ("unknown-top-level-key", _set("colour", "red"), ["colour"]),
    ("misspelt-loop-key", _set("loop.rate_hzz", 250.0), ["loop.rate_hzz"]),
    ("missing-encoders", _drop("devices.encoders"), ["devices.encoders"]),
    ("missing-stage-bus", _drop(f"{L}.bus"), [f"{L}.bus"]),
    ("unknown-bus-reference", _set(f"{L}.bus", "nowhere"), [f"{L}.bus"]),
    ("duplicate-device-id", _set("devices.right_stage", {"bus": "left", "device_id": 2}),
     ["devices.right_stage.device_id"]),
    ("trip-and-period-above-the-watchdog",
     _all(_set("loop.comm_loss_trip_ms", 150.0), _set("loop.max_period_ms", 250.0),
          _set("state_dir", "rel")),
     ["loop.comm_loss_trip_ms", "loop.max_period_ms", "state_dir"]),
    ("retired-loop-key", _set("loop.overrun_limit", 25), ["loop.overrun_limit"]),
    ("retired-limits-key", _set("limits.following_error_cycles", 25),
     ["limits.following_error_cycles"]),
    # everything at once: field errors and cross-field errors in one pass
    ("field-and-cross-field-errors",
     _all(_set("loop.rate_hz", "fast"), _set(f"{L}.bus", "nowhere"),
          _set("state_dir", "rel"), _set("devices.right_stage.device_id", 1),
          _set("devices.right_stage.bus", "encoders"), _set("buses.right.timeout_s", True)),
     ["loop.rate_hz", f"{L}.bus", "state_dir", "devices.right_stage.device_id",
      "buses.right.timeout_s"]),
    ("three-devices-broken-at-once",
     _all(_set("devices.encoders.device_id", 0), _set(f"{L}.fc23", "yes"),
          _set("devices.right_stage.watchdog_ms", -1)),
     ["devices.encoders.device_id", f"{L}.fc23", "devices.right_stage.watchdog_ms"]),
]


@pytest.fixture
def keep_signals() -> Iterator[None]:
    """`run` installs SIGTERM/SIGINT handlers for its start-up: put pytest's back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _problem_lines(stderr: str, path: Path) -> list[str]:
    lines = stderr.splitlines()
    assert lines and lines[0] == f"{path}: invalid config:", stderr
    assert all(ln.startswith("  ") for ln in lines[1:]), stderr
    return [ln[2:] for ln in lines[1:]]


def _run_both(path: Path, capsys: pytest.CaptureFixture[str],
              monkeypatch: pytest.MonkeyPatch) -> tuple[Any, Any, Any, Any]:
    import service.daemon

    def must_not_start(*_a: Any, **_k: Any) -> int:
        raise AssertionError("run accepted a config check-config refused")

    monkeypatch.setattr(service.daemon, "run_daemon", must_not_start)
    rc_check = run_cli.main("check-config", [str(path)])
    check = capsys.readouterr()
    rc_run = run_cli.main("run", ["--config", str(path)])
    run = capsys.readouterr()
    return rc_check, check, rc_run, run


def test_the_table_is_large_enough() -> None:
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize(("edit", "keys"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_check_config_and_run_agree(edit: Callable[[dict[str, Any]], None], keys: list[str],
                                    tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    monkeypatch: pytest.MonkeyPatch, keep_signals: None) -> None:
    data = copy.deepcopy(base())
    edit(data)
    path = tmp_path / "dsplotter.toml"
    path.write_text(dumps(data))
    rc_check, check, rc_run, run = _run_both(path, capsys, monkeypatch)
    assert rc_check == rc_run == exit_codes.CONFIG, (check.err, run.err)
    assert check.out == ""
    problems = _problem_lines(check.err, path)
    assert _problem_lines(run.err, path) == problems  # the same verdict, word for word
    # one line per problem, each naming its key as written
    assert sorted(p.split(": ", 1)[0] for p in problems) == sorted(keys), problems
    assert all(len(p.split(": ", 1)) == 2 and p.split(": ", 1)[1].strip() for p in problems)
    # run's last stdout line: the failed event, naming the same keys
    failed = json.loads(run.out.strip().splitlines()[-1])
    assert failed["event"] == "failed" and all(k in failed["error"] for k in keys)
    for text in (check.err, run.err, run.out):
        assert "Traceback" not in text
        assert SECRET not in text


def test_a_valid_config_passes_with_its_warnings(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    data = base()
    data["devices"]["left_stage"]["watchdog_ms"] = 0
    data["buses"]["left"] = rtu(str(tmp_path / "no-such-adapter"))
    data["buses"]["right"] = rtu(str(tmp_path))  # a directory, not a character device
    path = tmp_path / "dsplotter.toml"
    path.write_text(dumps(data))
    assert run_cli.main("check-config", [str(path)]) == exit_codes.OK
    out = capsys.readouterr()
    assert "OK" in out.out
    warnings = out.err.splitlines()
    assert len(warnings) == 4, warnings
    # the RTU default timeout (one 200 ms slot) against the period trip of a 200 ms watchdog
    assert any(w.split(": warning: ")[1].startswith("loop.max_period_ms: a cycle in which") and
               "takes 200 ms, more than the period trip's 150 ms" in w for w in warnings)
    assert any("devices.left_stage.watchdog_ms: 0 switches the stage's comm watchdog off" in w
               for w in warnings)
    assert any("buses.left.port: cannot open" in w and "No such file" in w for w in warnings)
    assert any("buses.right.port:" in w and "not a character device" in w for w in warnings)


def test_show_maps_prints_the_effective_map(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    data = base()
    data["devices"]["left_stage"]["counts_per_mm"] = 2000.0
    data["devices"]["left_stage"]["registers"] = {"setpoint_x": {"address": 20},
                                                  "setpoint_y": {"address": 22}}
    path = tmp_path / "dsplotter.toml"
    path.write_text(dumps(data))
    assert run_cli.main("check-config", ["--show-maps", str(path)]) == exit_codes.OK
    out = capsys.readouterr().out.splitlines()
    start = out.index("devices.left_stage (ds-stage, bus 'left', id 2):")
    rows = {ln.split()[0]: ln.split() for ln in out[start + 1:start + 12]}
    # the overridden position fields keep the device's counts per mm, type and word order
    assert rows["setpoint_x"][:6] == ["setpoint_x", "holding", "20", "int32", "big", "scale"]
    assert rows["setpoint_x"][6] == rows["actual_x"][6] == "2000"
    assert rows["setpoint_y"][2] == "22" and rows["setpoint_y"][6] == "2000"
    assert "devices.encoders (ds-encoder, bus 'encoders', id 1):" in out


@pytest.mark.parametrize("command", [["check-config"], ["run", "--config"]])
def test_the_console_script_refuses_without_a_traceback(tmp_path: Path,
                                                        command: list[str]) -> None:
    """The real processes: exit code, one line per problem, the failed line for run."""
    data = base()
    data["devices"]["left_stage"]["registers"] = {"alarm_code": {"address": 20}}
    data["api"]["token"] = SECRET
    path = tmp_path / "c.toml"
    path.write_text(dumps(data))
    proc = subprocess.run([sys.executable, "-m", "service.cli", *command, str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == exit_codes.CONFIG, proc.stderr
    assert "Traceback" not in proc.stderr and SECRET not in proc.stderr + proc.stdout
    keys = [ln.split(": ", 1)[0].strip() for ln in proc.stderr.splitlines()[1:]]
    assert sorted(keys) == ["api.token", "devices.left_stage.registers.actual_x"]
    if command[0] == "run":
        assert json.loads(proc.stdout.splitlines()[-1])["event"] == "failed"
