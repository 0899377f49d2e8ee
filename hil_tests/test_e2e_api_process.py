"""End to end, the REST API in its own process (`api.process = "separate"`, the default) and in
the daemon's main thread (`"inline"`): both serve the same API; a killed API process is restarted
on the same URL while the loop goes on; a killed daemon takes its API process with it; a port in
use is a start-up failure naming the address."""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from hil_tests.conftest import SimProcess
from hil_tests.daemon_support import DaemonError, DaemonProcess, start_daemon
from hil_tests.daemon_support import daemon_factory as daemon_factory
from hil_tests.test_e2e_modes import scenario

pytestmark = pytest.mark.hil

WAIT_S = 40.0  # generous bound for a condition (not a timing assertion)


def _gone(pid: int) -> bool:
    """The process no longer runs (absent, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _wait(pred: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"not within {WAIT_S} s: {what}")


def _answers(d: DaemonProcess) -> bool:
    try:
        return d.request("GET", "/health", timeout_s=2.0)[0] == 200
    except OSError:
        return False


def _late_head_gets_408(d: DaemonProcess) -> bool:
    """A request head left incomplete is answered 408 and closed (`api.header_timeout_s`)."""
    host, port = d.api_url.removeprefix("http://").rsplit(":", 1)
    with socket.create_connection((host.strip("[]"), int(port)), timeout=WAIT_S) as s:
        s.sendall(b"GET /health HTTP/1.1\r\nHost: " + host.encode() + b"\r\nX-Slow: ")
        got = b""
        while chunk := s.recv(4096):
            got += chunk
    return got.startswith(b"HTTP/1.1 408 ") and b"api.header_timeout_s 0.5 s" in got


def test_separate_api_process_serves_and_is_restarted_when_killed(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
) -> None:
    d = daemon_factory(sim_factory(scenario()), "tcp", api={"header_timeout_s": 0.5})
    assert _late_head_gets_408(d)
    api_pid = d.ready["api_pid"]
    assert api_pid != d.proc.pid and not _gone(api_pid)
    d.put("/recording", {"mode": "time", "interval_s": 5.0, "label": "sep"})
    st = d.status()
    assert st["recording"]["mode"] == "time" and st["recording"]["label"] == "sep"
    seq = st["seq"]

    os.kill(api_pid, signal.SIGKILL)
    _wait(lambda: _gone(api_pid), "the API process gone")
    _wait(lambda: _answers(d), "the API answers again on the same URL")
    st = d.status()
    # the loop went on meanwhile, with its state: only the API was restarted
    assert st["seq"] > seq and st["recording"]["label"] == "sep"
    assert d.proc.poll() is None
    assert "restarting it" in d.log()
    assert d.terminate() == 0


def test_inline_api_serves_the_same_routes(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
) -> None:
    d = daemon_factory(sim_factory(scenario()), "tcp",
                       api={"process": "inline", "header_timeout_s": 0.5})
    assert d.ready["api_pid"] == d.proc.pid
    assert _late_head_gets_408(d)
    d.put("/recording", {"mode": "distance", "distance_m": 2.0, "label": "inl"})
    st = d.status()
    assert st["recording"]["mode"] == "distance" and st["recording"]["label"] == "inl"
    assert d.terminate() == 0


def test_killed_daemon_takes_its_api_process_along(
    sim_factory: Callable[..., SimProcess], daemon_factory: Callable[..., DaemonProcess],
) -> None:
    d = daemon_factory(sim_factory(scenario()), "tcp")
    api_pid = d.ready["api_pid"]
    d.kill()
    _wait(lambda: _gone(api_pid), "the API process ended after the daemon was killed")
    assert not _answers(d)


def test_port_in_use_fails_start_up_naming_the_address(
    sim_factory: Callable[..., SimProcess], tmp_path: Path,
) -> None:
    sim = sim_factory(scenario())
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(DaemonError, match=f"cannot listen on 127.0.0.1:{port}"):
            start_daemon(sim, tmp_path / "d", "tcp", api_port=port)
