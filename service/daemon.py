"""`dsplotter run`: the control loop (own thread) and the REST API.

The API runs in a process of its own by default (`api.process = "separate"`, service.api_process:
it pulls snapshots and sends commands over service.api_link, so API load never takes this
process's interpreter lock); `"inline"` serves it from this process's main thread. A dead API
process is restarted on the same port while the loop goes on.

Start-up: open the point store, restore the newest applied orientation (else load
`orientation.initial_file`), build the buses and devices, start the control loop, start the
API; once the devices answered, cycles run and the API listens, print one JSON line on stdout
(`{"event": "ready", "api_url": ..., "pid": ..., "api_pid": ...}`) and send READY=1 to systemd.

SIGTERM / SIGINT: STOPPING=1, the loop brings the stages to rest and writes STOP, the store
commits what is queued, uvicorn stops, exit 0. A loop that dies on its own exits 1.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Generator
from pathlib import Path
from typing import Any

import uvicorn

from service import exit_codes
from service.api_process import ApiProcess
from service.config import ConfigFileError, DaemonConfig
from service.controller import Controller
from service.logs import quiet_third_party
from service.notify import Notifier
from service.store import PointStore

log = logging.getLogger("dsplotter")

#: The GIL switch interval while the daemon runs. CPython's default (5 ms) lets a busy API
#: thread hold the GIL for longer than a whole 4 ms cycle; 0.5 ms bounds that wait (measured with
#: bench/service_threading.py, docs/service.md). At 1 kHz the loop takes the GIL several times a
#: cycle (once per reply), so 0.1 ms: under a GET /status flood + 10 WS clients the period p99
#: fell from 9.8 to 6.1 ms and 11.5 to 7.5 ms in two A/B pairs (bench/jitter.py,
#: docs/PERFORMANCE.md).
SWITCH_INTERVAL_S = 0.0001
READY_TIMEOUT_S = 60.0  # the default of loop.start_timeout_s


class _Server(uvicorn.Server):
    """uvicorn without its own signal handling (the daemon installs its own)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        yield


def load_orientation_file(path: Path) -> tuple[Any, dict[str, Any]]:
    """(Stereo, document) of an orientation JSON file; ConfigFileError naming the problem."""
    from pydantic import ValidationError

    from service.orientation_schema import OrientationModel, format_validation_error
    from solver.errors import SolverError

    try:
        model = OrientationModel.model_validate_json(Path(path).read_text())
        return model.to_solver(), model.model_dump(mode="json")
    except OSError as e:
        raise ConfigFileError(str(path), [f"orientation.initial_file: cannot read: {e}"]) from None
    except ValidationError as e:
        raise ConfigFileError(str(path), [f"orientation.initial_file: "
                                          f"{format_validation_error(e)}"]) from None
    except SolverError as e:
        raise ConfigFileError(str(path), [f"orientation.initial_file: {e}"]) from None


def restore_orientation(cfg: DaemonConfig, store: PointStore) -> tuple[Any, int | None]:
    """(Stereo, id) of the newest applied stored orientation, else of `initial_file` (stored as
    a new version), else (None, None). A bad initial file raises ConfigFileError."""
    from pydantic import ValidationError

    from service.orientation_schema import OrientationModel
    from solver.errors import SolverError

    latest = store.latest_orientation()
    if latest is not None:
        oid, doc = latest
        try:
            return OrientationModel.model_validate(doc).to_solver(), oid
        except (ValidationError, SolverError) as e:
            log.error("stored orientation %s cannot be used: %s", oid, e)
    path = cfg.orientation.initial_file
    if path is None:
        return None, None
    stereo, doc = load_orientation_file(path)
    oid = store.save_orientation_sync(doc)
    store.mark_applied(oid)
    return stereo, oid


def status_line(ctl: Controller) -> str:
    """The systemd STATUS= text: state, mode and measured loop rate."""
    s = ctl.snapshot()
    extra = ""
    if s.fault:
        safe = ("safe: stages stopped, watchdog pings go on" if s.fault_safe
                else "not yet safe: stopping the stages")
        extra = f", fault ({safe}): {s.fault}"
    return f"{s.state}, mode {s.mode}, {rounded_rate_hz(s.loop.rate_hz)} Hz{extra}"


def rounded_rate_hz(rate_hz: float) -> int:
    """The loop rate as STATUS= shows it: to 10 Hz from 100 Hz up, 5 Hz from 20 Hz, else 1 Hz
    (248.7 -> 250, 97.3 -> 95), so jitter does not change the line (and re-send STATUS=) every
    second."""
    if not math.isfinite(rate_hz) or rate_hz <= 0:
        return 0
    step = 10 if rate_hz >= 100 else 5 if rate_hz >= 20 else 1
    return int(round(rate_hz / step) * step)


class _InlineApi:
    """The API as a uvicorn server on the daemon's main thread (`api.process = "inline"`)."""

    def __init__(self, app: Any, host: str, port: int, header_timeout_s: float) -> None:
        self.app = app
        self.host, self.port = host, port
        self.header_timeout_s = header_timeout_s
        self.url = ""
        self.pid = os.getpid()
        self.task: asyncio.Task[None] | None = None
        self.server = self._new_server()

    async def _serve(self) -> None:
        try:
            await self.server.serve()
        except SystemExit:  # uvicorn exits on a bind failure
            raise RuntimeError(f"the API cannot listen on {self.host}:{self.port} "
                               "(address in use?)") from None

    def _new_server(self) -> _Server:
        from api.header_deadline import header_deadline_protocol
        from api.stream import UVICORN_WS_OPTIONS

        return _Server(uvicorn.Config(self.app, host=self.host, port=self.port,
                                      log_level="warning", lifespan="off", access_log=False,
                                      http=header_deadline_protocol(self.header_timeout_s),
                                      **UVICORN_WS_OPTIONS))

    async def start(self) -> None:
        """Serve (a fresh server each time: a restart after the last one ended); returns once
        listening, raises with the reason otherwise."""
        if self.task is not None:
            self.server = self._new_server()
        self.task = asyncio.create_task(self._serve())
        while not self.server.started and not self.task.done():
            await asyncio.sleep(0.01)
        if self.task.done():
            exc = self.task.exception()
            raise RuntimeError(str(exc) if exc else "the API did not start")
        bound = self.server.servers[0].sockets[0].getsockname()
        self.port = bound[1]  # a restart binds the same port
        self.url = f"http://{bound[0]}:{bound[1]}"

    def alive(self) -> bool:
        return self.task is not None and not self.task.done()

    async def stop(self) -> None:
        self.server.should_exit = True
        if self.task is not None:
            with contextlib.suppress(Exception):
                await self.task


class _SeparateApi:
    """The API in its own process (`api.process = "separate"`, service.api_process)."""

    def __init__(self, cfg: DaemonConfig, ctl: Controller, token: str | None, port: int,
                 log_level: str) -> None:
        self.cfg, self.ctl, self.token, self.port = cfg, ctl, token, port
        self.log_level = log_level
        self.proc: ApiProcess | None = None
        self.url = ""
        self.pid = 0

    async def start(self) -> None:
        """Spawn the API process; returns once it listens, raises with the reason otherwise."""
        self.proc = await ApiProcess.start(self.ctl, config=self.cfg, token=self.token,
                                           host=self.cfg.api.host, port=self.port,
                                           log_level=self.log_level)
        self.port = self.proc.port  # a restart binds the same port
        self.url = self.proc.url
        self.pid = self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.alive()

    async def stop(self) -> None:
        if self.proc is not None:
            await self.proc.stop()


#: Shortest time between two restarts of a dead API process (s).
API_RESTART_S = 5.0


async def _serve(cfg: DaemonConfig, ctl: Controller, api: _InlineApi | _SeparateApi) -> int:
    notifier = Notifier.from_env()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    api_start = asyncio.create_task(api.start())
    ready = False
    end = loop.time() + cfg.loop.start_timeout_s
    while not ready and not stop.is_set() and loop.time() < end and ctl.running:
        ready = await asyncio.to_thread(ctl.wait_ready, 0.2)
    if ready and not stop.is_set() and not api_start.done():
        # the devices answer, the API is still starting: a SIGTERM meanwhile also ends it
        stop_wait = asyncio.create_task(stop.wait())
        await asyncio.wait({api_start, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
        stop_wait.cancel()
    if stop.is_set() and not (ready and api_start.done()):  # SIGTERM while starting
        # a clean exit, at once, without waiting for the API to finish starting (that can take
        # many seconds on a busy machine: a SIGTERM waited for it, issue 13); a cancelled API
        # process is killed
        api_start.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await api_start
        ctl.request_stop()
        await asyncio.to_thread(ctl.join, 10.0)
        await api.stop()
        return 0
    api_error = ""
    try:
        await api_start
    except Exception as e:
        api_error = str(e) or type(e).__name__
    if not ready or api_error:
        why = ctl.exit_error or api_error or "devices did not answer"
        if ctl.exit_error:
            code = exit_codes.FAILED
        elif api_error:
            code = (exit_codes.PORT_IN_USE if "in use" in api_error.lower()
                    else exit_codes.FAILED)
        else:
            code = exit_codes.DEVICES
            down = "; ".join(f"{d.name} on bus {d.bus!r}: {d.last_error or 'no answer'}"
                             for d in ctl.snapshot().devices if not d.ok)
            if down:
                why = f"devices did not answer: {down}"
        log.error("start-up failed: %s", why)
        print(json.dumps({"event": "failed", "error": why}), flush=True)
        ctl.request_stop()
        await asyncio.to_thread(ctl.join, 10.0)
        await api.stop()
        return code
    print(json.dumps({"event": "ready", "api_url": api.url, "pid": os.getpid(),
                      "api_pid": api.pid, "state": ctl.snapshot().state}), flush=True)
    notifier.ready(status_line(ctl))
    ctl.arm_period_trip()  # start-up is over: from now a stalled loop is a fault
    log.info("ready: API on %s (%s)", api.url, cfg.api.process)
    wd = notifier.watchdog_interval_s
    tick = min(1.0, wd) if wd else 1.0
    code = 0
    last_status = ""
    last_restart = loop.time()
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), tick)
        if not ctl.running:
            log.error("control loop ended: %s", ctl.exit_error)
            code = 1
            break
        if wd and ctl.healthy():
            notifier.watchdog()
        line = status_line(ctl)
        if line != last_status:
            notifier.status(line)
            last_status = line
        if not stop.is_set() and not api.alive() and loop.time() - last_restart >= API_RESTART_S:
            # the loop keeps the stages following the hand-wheels; only the API is restarted
            log.error("the API (pid %s) ended; restarting it on %s", api.pid, api.url)
            last_restart = loop.time()
            await api.stop()
            try:
                await api.start()
            except Exception as e:
                log.error("the API did not restart: %s", e)
    notifier.stopping()
    ctl.request_stop()
    await asyncio.to_thread(ctl.join, 10.0)
    await api.stop()
    notifier.close()
    return code


def run_daemon(cfg: DaemonConfig, *, state_dir: str | None = None, api_port: int | None = None,
               log_level: str = "INFO") -> int:
    """Run until SIGTERM/SIGINT; returns the exit code."""
    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO),
                        stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    quiet_third_party()
    if state_dir is not None:
        cfg = cfg.model_copy(update={"state_dir": Path(state_dir).resolve()})
    try:
        token = cfg.api.resolve_token()
    except (ConfigFileError, OSError) as e:
        print(str(e), file=sys.stderr)
        print(json.dumps({"event": "failed", "error": str(e)}), flush=True)
        return exit_codes.CONFIG
    if token is None:
        log.warning("no API token configured: every state-changing request will get 401")
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    store = PointStore(cfg.db_path)
    try:
        try:
            stereo, oid = restore_orientation(cfg, store)
        except ConfigFileError as e:
            print(str(e), file=sys.stderr)
            print(json.dumps({"event": "failed", "error": str(e)}), flush=True)
            return exit_codes.CONFIG
        from service.hardware import DriverInstrument

        ctl = Controller(cfg, DriverInstrument(cfg), store, stereo=stereo, orientation_id=oid)
        port = cfg.api.port if api_port is None else api_port
        api: _InlineApi | _SeparateApi
        if cfg.api.process == "inline":
            from api.app import create_app

            # built before the loop starts: no GIL fight then
            api = _InlineApi(create_app(ctl, token=token), cfg.api.host, port,
                             cfg.api.header_timeout_s)
        else:
            api = _SeparateApi(cfg, ctl, token, port, log_level)
        # everything built at start-up (modules, config, the instrument, the inline API) lives
        # as long as the process: frozen out of the collector's generations, a full collection
        # no longer walks it. Measured: a full collection over the control process's ~42 000
        # start-up objects took 18 ms (18 periods at 1 kHz, under the GIL), 4 µs after
        # gc.freeze() (docs/service.md). Done before the loop starts its cycles: at "ready" it
        # stalled the loop's setpoint writes by 42-281 ms on a busy machine (issue 13)
        gc.collect()
        gc.freeze()
        try:
            ctl.start()
            code = asyncio.run(_serve(cfg, ctl, api))
        except BaseException:  # e.g. SIGTERM before the event loop took the signals over
            ctl.request_stop()
            ctl.join(10.0)
            raise
        if threading.current_thread() is threading.main_thread():
            log.info("stopped (exit %d)", code)
        return code
    finally:
        store.close()
