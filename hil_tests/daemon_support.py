"""Start the real daemon (`dsplotter run`) as a subprocess against a running simulator.

- `daemon_factory` fixture: `start(sim, transport="tcp", config=None, **sections) -> DaemonProcess`
  writes a config (the embedded default wired to the simulator's TCP ports or its RTU pty, with
  `sections` merged over it), starts the daemon with `--api-port 0` and waits for its ready line.
  Every daemon it started is killed at teardown with its API process (its process group),
  also when the test fails.
- `DaemonProcess`: `.request(method, path, body, auth=True) -> (status, json)`, `.get/.put/.post`
  (raise on an unexpected status, naming it), `.status()`, `.wait_status(pred, what)`,
  `.terminate() -> exit code`, `.kill()` (a crash: the daemon alone), `.end()` (teardown:
  the daemon and its children), `.db_path`, `.log()` (stderr so far).
- Geometry for the checks lives in the tests (numpy), not here.
"""

from __future__ import annotations

import contextlib
import copy
import json
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from hil_tests.conftest import SimProcess, tree_env
from hil_tests.processes import die_with_parent, end_process, stop_all
from service.demo import sim_daemon_config
from service.tomlout import dumps

REPO = Path(__file__).resolve().parent.parent
TOKEN = "e2e-test-token-0123456789"
WAIT_S = 40.0  # generous overall bound for a condition (not a timing assertion)


class DaemonError(RuntimeError):
    """The daemon did not start, or answered with an unexpected status."""


def _axes_text(st: dict[str, Any]) -> str:
    """The last status' commanded, target and actual per axis, at full float precision (repr),
    with commanded - target and actual - commanded in um: which of at_rest's two conditions
    failed (setpoints short of the target, or the stage not within tolerance of them)."""
    c, t, a = (st.get(k) or {} for k in ("commanded", "target", "actual"))
    parts = []
    for k in c.keys() | t.keys() | a.keys():
        ck, tk, ak = c.get(k), t.get(k), a.get(k)
        text = f"{k}: commanded={ck!r} target={tk!r} actual={ak!r}"
        if isinstance(ck, (int, float)) and isinstance(tk, (int, float)):
            text += f" c-t={(ck - tk) * 1000.0:.6g}um"
        if isinstance(ck, (int, float)) and isinstance(ak, (int, float)):
            text += f" a-c={(ak - ck) * 1000.0:.6g}um"
        parts.append(text)
    devs = ", ".join(
        f"{d.get('name')}: ok={d.get('ok')} errors={d.get('errors')} "
        f"status=0x{int(d.get('status_x') or 0):04x}/0x{int(d.get('status_y') or 0):04x} "
        f"alarm={d.get('alarm_code')}"
        for d in st.get("devices") or () if isinstance(d, dict))
    return ("axes={" + "; ".join(sorted(parts)) + f"}}; enabled={st.get('enabled')!r}; "
            f"devices={{{devs}}}")


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclass
class DaemonProcess:
    """A running `dsplotter run` subprocess."""

    proc: subprocess.Popen[str]
    api_url: str
    state_dir: Path
    config_path: Path
    stderr_path: Path
    config: dict[str, Any] = field(default_factory=dict)
    ready: dict[str, Any] = field(default_factory=dict)  # the daemon's ready line

    @property
    def db_path(self) -> Path:
        """The daemon's SQLite store."""
        return self.state_dir / "dsplotter.sqlite"

    def log(self) -> str:
        """The daemon's stderr so far."""
        return self.stderr_path.read_text(errors="replace")

    def request(self, method: str, path: str, body: Any = None, *, auth: bool = True,
                timeout_s: float = 15.0) -> tuple[int, Any]:
        """One HTTP request; returns (status, decoded JSON body)."""
        data = None if body is None else json.dumps(body).encode()
        headers = {"Content-Type": "application/json"}
        if auth:
            headers["Authorization"] = f"Bearer {TOKEN}"
        req = urllib.request.Request(self.api_url + path, data=data, method=method,
                                     headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as resp:
                return resp.status, json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                return e.code, json.loads(raw or b"null")
            except json.JSONDecodeError:
                return e.code, raw.decode(errors="replace")

    def _ok(self, method: str, path: str, body: Any = None, expect: int = 200) -> Any:
        status, payload = self.request(method, path, body)
        if status != expect:
            raise DaemonError(f"{method} {path} answered {status} (expected {expect}): "
                              f"{payload}")
        return payload

    def get(self, path: str) -> Any:
        """GET expecting 200."""
        return self._ok("GET", path)

    def put(self, path: str, body: Any) -> Any:
        """PUT expecting 200."""
        return self._ok("PUT", path, body)

    def post(self, path: str, body: Any = None) -> Any:
        """POST expecting 200."""
        return self._ok("POST", path, body)

    def status(self) -> dict[str, Any]:
        """GET /status."""
        return self.get("/status")  # type: ignore[no-any-return]

    def wait_status(self, pred: Callable[[dict[str, Any]], bool], what: str,
                    timeout_s: float = WAIT_S) -> dict[str, Any]:
        """Poll /status until `pred` holds; a timeout fails naming `what` and the last status."""
        end = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise DaemonError(f"daemon exited ({self.proc.returncode}) while waiting for "
                                  f"{what}:\n{self.log()[-3000:]}")
            last = self.status()
            if pred(last):
                return last
            time.sleep(0.02)
        # the daemon's log tail too: a CI run keeps no temporary directory, and a fault's
        # cause (a latched "lost contact" at start-up, a period trip) is in its stderr
        raise AssertionError(f"timed out waiting for {what}; last status: "
                             f"state={last.get('state')} mode={last.get('mode')} "
                             f"fault={last.get('fault')!r} solver_error="
                             f"{last.get('solver_error')!r}; loop={last.get('loop')!r}; "
                             f"{_axes_text(last)}\n"
                             f"daemon log (tail):\n{self.log()[-2000:]}")

    def terminate(self, timeout_s: float = 20.0) -> int:
        """SIGTERM and wait; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout_s)
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL the daemon alone (a crash: no clean-up at all; its API process is left to
        notice on its own) and reap."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def end(self) -> None:
        """Teardown: SIGKILL the daemon and everything it started (its API process, in the
        daemon's own process group), reap, wait for them to vanish."""
        end_process(self.proc, signal.SIGKILL)


def daemon_config(sim: SimProcess, transport: str, state_dir: Path,
                  **sections: Any) -> dict[str, Any]:
    """The config dict for a daemon on `sim`: defaults for tests (no initial mode, not enabled,
    token set) with `sections` merged over it."""
    # the shipped defaults (timeouts, stage watchdogs, the time-based trips): what a user gets;
    # a test that relaxes one says why
    cfg = sim_daemon_config(sim.info, transport, state_dir)
    cfg["loop"].update({"initial_mode": "disabled", "auto_enable": False})
    cfg["api"].update({"port": 0, "token": TOKEN})
    return _merge(cfg, sections)


def start_daemon(sim: SimProcess, directory: Path, transport: str = "tcp",
                 config: dict[str, Any] | None = None, ready_timeout_s: float = 180.0,
                 env: dict[str, str] | None = None, api_port: int = 0,
                 command_prefix: tuple[str, ...] = (), tree: Path | None = None,
                 **sections: Any) -> DaemonProcess:
    """Start `dsplotter run` on `sim` and wait for its ready line (`env`: extra variables;
    `state_dir=` reuses a store, e.g. to restart a daemon; `api_port`: 0 = any free port;
    `command_prefix`: e.g. `("chrt", "--fifo", "40")`; `tree`: run the daemon of another
    source tree, see `hil_tests.conftest.tree_env`). `ready_timeout_s` is longer than the
    daemon's own start-up bounds (loop.start_timeout_s and the API process's, 60 s each): a
    daemon that cannot start says why in its "failed" line before this gives up on it."""
    directory.mkdir(parents=True, exist_ok=True)
    state = Path(sections.pop("state_dir", directory / "state"))
    cfg = config if config is not None else daemon_config(sim, transport, state, **sections)
    cfg_path = directory / "daemon.toml"
    cfg_path.write_text(dumps(cfg))
    err_path = directory / "daemon.stderr"
    err = err_path.open("w")
    proc = subprocess.Popen(
        [*command_prefix, sys.executable, "-m", "service.cli", "run", "--config", str(cfg_path),
         "--api-port", str(api_port)],
        stdout=subprocess.PIPE, stderr=err, text=True, cwd=tree or REPO,
        env={**tree_env(tree), **(env or {})}, start_new_session=True,
        preexec_fn=die_with_parent)
    err.close()
    assert proc.stdout is not None
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    end = time.monotonic() + ready_timeout_s
    try:
        while time.monotonic() < end:
            if proc.poll() is not None:
                raise DaemonError(f"daemon exited ({proc.returncode}) before ready:\n"
                                  f"{err_path.read_text()[-3000:]}")
            if not sel.select(0.2):
                continue
            line = proc.stdout.readline()
            with contextlib.suppress(json.JSONDecodeError):
                msg = json.loads(line)
                if msg.get("event") == "ready":
                    return DaemonProcess(proc, msg["api_url"], Path(cfg["state_dir"]), cfg_path,
                                         err_path, cfg, msg)
                if msg.get("event") == "failed":
                    raise DaemonError(f"daemon failed: {msg.get('error')}")
        raise DaemonError(f"daemon not ready within {ready_timeout_s} s:\n"
                          f"{err_path.read_text()[-3000:]}")
    except BaseException:
        end_process(proc, signal.SIGKILL)
        raise


@pytest.fixture
def daemon_factory(tmp_path: Path) -> Iterator[Callable[..., DaemonProcess]]:
    """Start daemons on simulators; all are killed at teardown."""
    started: list[DaemonProcess] = []
    counter = iter(range(1000))

    def start(sim: SimProcess, transport: str = "tcp", **kwargs: Any) -> DaemonProcess:
        d = start_daemon(sim, tmp_path / f"daemon-{next(counter)}", transport, **kwargs)
        started.append(d)
        return d

    try:
        yield start
    finally:
        stop_all((d.proc for d in started), signal.SIGKILL)
