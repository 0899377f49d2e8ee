"""The REST API in a process of its own (`api.process = "separate"`).

Parent side: `ApiProcess.start(...)` runs `python -m service.api_process SNAP_FD CMD_FD` with one
end of two socket pairs, sends it the config and the token over the command link, and waits for
`("listening", host, port)` (or `("failed", reason)`). `LinkServer` (service.api_link) then
answers the child's snapshot pulls and commands. `stop()` sends SIGTERM (uvicorn's graceful
shutdown) and SIGKILL after a grace period.

Child side (`main`): leaves a real-time policy inherited from the control process, opens its
own read connection to the point store, builds the FastAPI app over a `RemoteController`, binds
the socket itself (so a bind failure is reported to the parent with the address), lowers its own
CPU priority by `api.nice` (only now: a start-up at nice 19 starves on a busy machine) and serves
it with uvicorn. When the
parent goes away (EOF on the links) it shuts down.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from typing import Any

from service.api_link import LinkServer

log = logging.getLogger("dsplotter")

START_TIMEOUT_S = 60.0
STOP_GRACE_S = 5.0


class ApiStartError(RuntimeError):
    """The API process did not start listening (the reason names the address or the error)."""


class ApiProcess:
    """Parent-side handle of the API process."""

    def __init__(self, proc: subprocess.Popen[bytes], link: LinkServer, host: str,
                 port: int) -> None:
        self.proc = proc
        self.link = link
        self.host = host
        self.port = port

    @property
    def url(self) -> str:
        """The API's base URL."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    @property
    def pid(self) -> int:
        """The API process's pid."""
        return self.proc.pid

    def alive(self) -> bool:
        """True while the API process runs."""
        return self.proc.poll() is None

    @classmethod
    async def start(cls, controller: Any, *, config: Any, token: str | None, host: str,
                    port: int, log_level: str,
                    loop: asyncio.AbstractEventLoop | None = None) -> ApiProcess:
        """Spawn the API process and wait until it listens; ApiStartError otherwise."""
        loop = loop or asyncio.get_running_loop()
        snap_parent, snap_child = socket.socketpair()
        cmd_parent, cmd_child = socket.socketpair()
        fds = (snap_child.fileno(), cmd_child.fileno())
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "service.api_process", str(fds[0]), str(fds[1])],
                pass_fds=fds, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                close_fds=True)
        finally:
            snap_child.close()
            cmd_child.close()
        snap = Connection(snap_parent.detach())
        cmd = Connection(cmd_parent.detach())
        try:
            cmd.send({"config": config, "token": token, "host": host, "port": port,
                      "log_level": log_level})
            ready = await asyncio.to_thread(_wait_answer, cmd, proc, START_TIMEOUT_S)
        except BaseException:
            _stop_proc(proc, 0.5)
            snap.close()
            cmd.close()
            raise
        if ready[0] != "listening":
            _stop_proc(proc, STOP_GRACE_S)
            snap.close()
            cmd.close()
            raise ApiStartError(str(ready[1]))
        link = LinkServer(controller, snap, cmd, loop)
        link.start()
        return cls(proc, link, str(ready[1]), int(ready[2]))

    async def stop(self) -> int | None:
        """SIGTERM, wait, SIGKILL after the grace period; the exit code."""
        code = await asyncio.to_thread(_stop_proc, self.proc, STOP_GRACE_S)
        self.link.close()
        return code


def _wait_answer(cmd: Connection, proc: subprocess.Popen[bytes], timeout_s: float
                 ) -> tuple[Any, ...]:
    steps = int(timeout_s / 0.1)
    for _ in range(steps):
        if cmd.poll(0.1):
            try:
                ans = cmd.recv()
            except EOFError:
                break
            if isinstance(ans, tuple) and ans and ans[0] in ("listening", "failed"):
                return ans
            return ("failed", f"unexpected answer from the API process: {ans!r}")
        if proc.poll() is not None:
            break
    code = proc.poll()
    if code is None:
        return ("failed", f"the API process did not start listening in {timeout_s:.0f} s")
    return ("failed", f"the API process exited with code {code} before it listened")


def _stop_proc(proc: subprocess.Popen[bytes], grace_s: float) -> int | None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
    return proc.wait()


# ====================================================================== child
def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise ApiStartError(f"the API cannot listen on {host}:{port} ({e.strerror or e})"
                            ) from None
    sock.listen(2048)
    sock.set_inheritable(False)
    return sock


def _leave_realtime() -> bool:
    """Leave a real-time policy the control process may run under (systemd
    `CPUSchedulingPolicy=fifo`, inherited across fork) for the normal one: the API's start-up
    (imports, building the app) must not run ahead of the control loop. True: a thread of this
    process ran real-time, so the control process does."""
    left = False
    if hasattr(os, "sched_setscheduler"):
        for tid in _threads():  # per thread, as nice (at start-up there is only the main one)
            with contextlib.suppress(OSError):
                policy = os.sched_getscheduler(tid)
                if policy != os.SCHED_OTHER:
                    left = left or policy in (os.SCHED_FIFO, os.SCHED_RR)
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    return left


def resolve_nice(nice: int | str, control_realtime: bool) -> int:
    """`api.nice` as the API process applies it: a number as given; "auto" 0 beside a real-time
    control process (it preempts the API whatever the nice) and 19 beside a normal one."""
    if isinstance(nice, int):
        return nice
    return 0 if control_realtime else 19


def _threads() -> list[int]:
    """The ids of this process's threads (Linux: /proc/self/task), [0] (the caller) elsewhere."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def _add_nice(nice: int) -> None:
    """Add `nice` to every thread of this process: the serving API never competes with the
    control loop for a CPU. Linux nice is per thread and a thread inherits its creator's, so
    `os.nice` alone would leave the threads started before (the link's answer reader, the
    point store's) at the control loop's priority."""
    if not nice:
        return
    with contextlib.suppress(OSError):
        target = min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice)
        for tid in _threads():
            with contextlib.suppress(OSError):  # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, tid, target)


def _normal_priority(nice: int) -> None:
    """`_leave_realtime()` then `_add_nice(nice)`: where the API child ends up once it serves."""
    _leave_realtime()
    _add_nice(nice)


def serve_child(snap: Connection, cmd: Connection) -> int:
    """The API process: read the init message, bind, report, serve until SIGTERM or EOF."""
    # the real-time policy goes at once, before the imports: under the unit's FIFO (issue 16)
    # uvicorn's import would otherwise run at the loop's priority, e.g. when the daemon restarts
    # a killed API process while the loop runs
    control_realtime = _leave_realtime()
    import uvicorn

    init = cmd.recv()
    cfg = init["config"]
    logging.basicConfig(level=getattr(logging, str(init["log_level"]).upper(), logging.INFO),
                        stream=sys.stderr,
                        format="%(asctime)s %(name)s[api] %(levelname)s %(message)s")
    from service.logs import quiet_third_party

    quiet_third_party()
    # the nice only once the app is built: at nice 19 the start-up below (~1.4 s of CPU:
    # FastAPI, pydantic, the app) got ~1 % of a CPU beside two busy processes per core and did
    # not listen within START_TIMEOUT_S, so the daemon gave up (issue 13). Its start-up
    # competes at the daemon's own nice (SCHED_OTHER), before READY, like the daemon's imports
    try:
        sock = _bind(init["host"], int(init["port"]))
    except ApiStartError as e:
        cmd.send(("failed", str(e)))
        return 1
    from api.app import create_app
    from api.header_deadline import header_deadline_protocol
    from api.stream import UVICORN_WS_OPTIONS
    from service.api_link import RemoteController
    from service.store import PointStore

    store = PointStore(cfg.db_path)
    try:
        ctl = RemoteController(cfg, snap, cmd, store)
        app = create_app(ctl, token=init["token"])
        server = uvicorn.Server(uvicorn.Config(
            app, log_level="warning", lifespan="off", access_log=False,
            http=header_deadline_protocol(cfg.api.header_timeout_s), **UVICORN_WS_OPTIONS))

        def parent_gone() -> None:
            server.should_exit = True

        ctl.on_link_closed = parent_gone
        _add_nice(resolve_nice(cfg.api.nice, control_realtime))
        bound = sock.getsockname()
        cmd.send(("listening", bound[0], bound[1]))
        _run_profiled(lambda: server.run(sockets=[sock]))
    finally:
        store.close()
    return 0


def _run_profiled(run: Any) -> None:
    """`run()`, under cProfile when DSPLOTTER_API_PROFILE names an output file (bench.stream
    --profile-api: where the API process's time goes); the stats are written when it ends."""
    out = os.environ.get("DSPLOTTER_API_PROFILE")
    if not out:
        run()
        return
    import cProfile

    # uvicorn re-raises the SIGTERM it shut down on once the old handler is back: make that
    # one a no-op here, so that the stats get written
    signal.signal(signal.SIGTERM, lambda *_: None)
    prof = cProfile.Profile()
    try:
        prof.runcall(run)
    finally:
        prof.dump_stats(out)


def main(argv: list[str] | None = None) -> int:
    """`python -m service.api_process SNAP_FD CMD_FD` (started by ApiProcess only)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m service.api_process SNAP_FD CMD_FD (started by the daemon)",
              file=sys.stderr)
        return 2
    snap, cmd = Connection(int(args[0])), Connection(int(args[1]))
    try:
        return serve_child(snap, cmd)
    except (EOFError, KeyboardInterrupt):
        return 0


if __name__ == "__main__":
    sys.exit(main())
