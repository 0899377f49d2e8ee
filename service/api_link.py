"""The link between the control process (loop thread) and the API process (uvicorn).

The daemon runs the REST API in a process of its own (`api.process = "separate"`, the default),
so a request flood cannot take the interpreter lock from the control loop (docs/PERFORMANCE.md,
measure 5). Two socket pairs carry pickled messages (multiprocessing.connection framing):

- the *snapshot* link, request/response, pulled by the API: `("snap", seq, tag)` is answered
  with `(tag, snapshot or None, running, orientation_id)`; None when the loop has published
  nothing newer than `seq`; the tag pairs an answer with its request (one that came after its
  request timed out is skipped). The control process pickles each snapshot at most once, and
  only when asked, so an idle API costs the loop nothing and a busy one at most one pickle per
  cycle;
- the *command* link, asynchronous: `(req_id, "submit", cmd)` / `(req_id, "orientation", doc)`
  is answered with `(req_id, "ok", CommandResult)`, `(req_id, "rejected", (reason, status))` or
  `(req_id, "error", text)`. The control process applies commands exactly as for the in-process
  API (`Controller.submit` / `load_orientation`: at a cycle boundary, answered after the snapshot
  showing the effect is out).

`LinkServer` is the control-process end (two daemon threads blocking in recv, so they hold the
interpreter lock only while answering). `RemoteController` is the API-process end: it offers the
part of `service.controller.Controller` the routers use (`snapshot()`, `submit()`,
`load_orientation()`, `points`, `orientation_id`, `running`, `period_s`, `config`).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import os
import pickle
import socket
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from service.commands import CommandRejected, CommandResult
from service.snapshot import Snapshot

log = logging.getLogger("dsplotter.api_link")

#: How long the API waits for a snapshot answer before it reports the loop as not running (s).
SNAPSHOT_TIMEOUT_S = 2.0


class LinkServer:
    """Control-process end: answers the API process's snapshot pulls and runs its commands on
    `loop` (the daemon's main event loop) through `controller`."""

    def __init__(self, controller: Any, snap_conn: Connection, cmd_conn: Connection,
                 loop: asyncio.AbstractEventLoop) -> None:
        self._ctl = controller
        self._snap = snap_conn
        self._cmd = cmd_conn
        self._loop = loop
        self._send_lock = threading.Lock()
        self._pickled: tuple[int, bytes] = (-1, b"")  # (seq of the snapshot, its pickle)
        self._threads: list[threading.Thread] = []
        self.closed = threading.Event()

    def start(self) -> None:
        """Start the two server threads (they end when the API process closes its ends)."""
        for target, name in ((self._serve_snapshots, "dsplotter-link-snap"),
                             (self._serve_commands, "dsplotter-link-cmd")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Close both links (the API process sees EOF)."""
        for c in (self._snap, self._cmd):
            shutdown(c)

    def _snapshot_reply(self, have_seq: int, tag: int) -> bytes:
        s: Snapshot = self._ctl.snapshot()
        running = bool(self._ctl.running)
        oid = self._ctl.orientation_id
        if s.seq == have_seq:
            return pickle.dumps((tag, None, running, oid), pickle.HIGHEST_PROTOCOL)
        key, data = self._pickled
        if key != s.seq:  # seq grows with every publication (an id() could be reused)
            data = pickle.dumps(s, pickle.HIGHEST_PROTOCOL)
            self._pickled = (s.seq, data)
        # the snapshot's own pickle is embedded as bytes, so it is built once per snapshot
        return pickle.dumps((tag, data, running, oid), pickle.HIGHEST_PROTOCOL)

    def _serve_snapshots(self) -> None:
        try:
            while True:
                req = self._snap.recv()
                if not (isinstance(req, tuple) and len(req) == 3 and req[0] == "snap"):
                    log.error("snapshot link: unexpected request %r", req)
                    continue
                self._snap.send_bytes(self._snapshot_reply(int(req[1]), int(req[2])))
        except (EOFError, OSError):
            pass
        finally:
            self.closed.set()

    def _serve_commands(self) -> None:
        try:
            while True:
                req = self._cmd.recv()
                if not (isinstance(req, tuple) and len(req) == 3):
                    log.error("command link: unexpected request %r", req)
                    continue
                asyncio.run_coroutine_threadsafe(self._run(*req), self._loop)
        except (EOFError, OSError):
            pass
        except RuntimeError:  # the event loop closed: the daemon is ending
            pass
        finally:
            self.closed.set()

    async def _run(self, req_id: int, kind: str, payload: Any) -> None:
        try:
            if kind == "submit":
                res = await self._ctl.submit(payload)
            elif kind == "orientation":
                res = await self._ctl.load_orientation(payload)
            else:
                raise ValueError(f"unknown command kind {kind!r}")
            reply: tuple[Any, ...] = (req_id, "ok", res)
        except CommandRejected as e:
            reply = (req_id, "rejected", (e.reason, e.http_status))
        except Exception as e:  # answered, never lost: the API turns it into a 500
            log.exception("command %s failed", kind)
            reply = (req_id, "error", f"{type(e).__name__}: {e}")
        try:
            with self._send_lock:
                self._cmd.send(reply)
        except (OSError, EOFError):
            pass


class RemoteController:
    """API-process end: what the routers use of `Controller`, answered over the link.

    `snapshot()` returns the control process's latest snapshot, re-fetched at most once per
    `max_age_s` (default one loop period: a newer one cannot exist) and after every command
    answer. `points` is this process's own PointStore on the same SQLite file (reads only; the
    control process writes points and orientations)."""

    #: `snapshot()` may wait for the control process (a round trip): the stream calls it from
    #: a worker thread, never on the event loop (api/stream.py).
    blocking_snapshot = True

    def __init__(self, config: Any, snap_conn: Connection, cmd_conn: Connection, points: Any,
                 *, max_age_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.points = points
        self.period_s: float = config.period_s
        self._snap = snap_conn
        self._cmd = cmd_conn
        self._max_age_s = config.period_s if max_age_s is None else max_age_s
        self._clock = clock
        self._snap_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._snapshot: Snapshot | None = None
        self._fetched_s = -1e300
        self._running = False
        self._orientation_id: int | None = None
        self._link_up = True
        self._ids = itertools.count(1)
        self._snap_tags = itertools.count(1)  # snapshot requests (answers echo them)
        self._pending: dict[int, tuple[asyncio.AbstractEventLoop, asyncio.Future[Any]]] = {}
        self._pending_lock = threading.Lock()
        self.on_link_closed: Callable[[], None] | None = None
        self._reader = threading.Thread(target=self._read_answers, name="dsplotter-link-answers",
                                        daemon=True)
        self._reader.start()

    # ---------------------------------------------------------------- snapshot link
    def snapshot(self) -> Snapshot:
        """The latest snapshot of the control loop (at most `max_age_s` old)."""
        with self._snap_lock:
            now = self._clock()
            if self._snapshot is not None and now - self._fetched_s < self._max_age_s:
                return self._snapshot
            if self._link_up:
                self._fetch(now)
            if self._snapshot is None:
                raise CommandRejected("the control process does not answer", 503)
            return self._snapshot

    def recent(self, max_age_s: float) -> tuple[Snapshot, bool] | None:
        """(snapshot, running) as last fetched, if that was at most `max_age_s` ago and no
        command has been answered since; else None. Never waits (GET /health on the event
        loop)."""
        snap, fetched = self._snapshot, self._fetched_s
        if snap is None or not self._link_up or self._clock() - fetched > max_age_s:
            return None
        return snap, self._running

    def _fetch(self, now: float) -> None:
        """One snapshot round trip. Every request carries a tag the answer echoes: an answer
        that came after its request had timed out is still in the pipe at the next request,
        and is skipped (read as this one's, every later answer would be one request behind:
        after an idle hour, an hour old)."""
        have = -1 if self._snapshot is None else self._snapshot.seq
        tag = next(self._snap_tags)
        try:
            self._snap.send(("snap", have, tag))
            end = time.monotonic() + SNAPSHOT_TIMEOUT_S
            while True:
                if not self._snap.poll(max(end - time.monotonic(), 0.0)):
                    log.error("the control process did not answer a snapshot request in "
                              "%.1f s", SNAPSHOT_TIMEOUT_S)
                    self._running = False
                    return
                got, data, running, oid = pickle.loads(self._snap.recv_bytes())
                if got == tag:
                    break
                log.info("skipped a late snapshot answer (request %d, now %d)", got, tag)
        except (EOFError, OSError):
            self._link_closed()
            return
        if data is not None:
            self._snapshot = pickle.loads(data)
        self._running = bool(running)
        self._orientation_id = oid
        self._fetched_s = now

    def _invalidate(self) -> None:
        self._fetched_s = -1e300

    @property
    def running(self) -> bool:
        """True while the control loop runs (as of the latest snapshot answer)."""
        self.snapshot()
        return self._running and self._link_up

    @property
    def orientation_id(self) -> int | None:
        """Id of the active orientation version (as of the latest snapshot answer)."""
        self.snapshot()
        return self._orientation_id

    # ---------------------------------------------------------------- command link
    async def submit(self, cmd: Any, timeout_s: float = 10.0) -> CommandResult:
        """`Controller.submit` over the link."""
        return await self._call("submit", cmd, timeout_s)

    async def load_orientation(self, doc: dict[str, Any], timeout_s: float = 10.0
                               ) -> CommandResult:
        """`Controller.load_orientation` over the link (validated, stored and applied by the
        control process)."""
        return await self._call("orientation", doc, timeout_s)

    async def _call(self, kind: str, payload: Any, timeout_s: float) -> CommandResult:
        if not self._link_up:
            raise CommandRejected("the control loop is not running", 503)
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        req_id = next(self._ids)
        with self._pending_lock:
            self._pending[req_id] = (loop, fut)
        try:
            await asyncio.to_thread(self._send_cmd, (req_id, kind, payload))
            return await asyncio.wait_for(asyncio.shield(fut), timeout_s)  # type: ignore[no-any-return]
        except TimeoutError:
            raise CommandRejected("the control loop did not answer in time", 503) from None
        except (OSError, EOFError):
            self._link_closed()
            raise CommandRejected("the control loop is not running", 503) from None
        finally:
            with self._pending_lock:
                self._pending.pop(req_id, None)
            self._invalidate()

    def _send_cmd(self, msg: tuple[Any, ...]) -> None:
        with self._cmd_lock:
            self._cmd.send(msg)

    def _read_answers(self) -> None:
        try:
            while True:
                req_id, status, payload = self._cmd.recv()
                with self._pending_lock:
                    waiter = self._pending.get(req_id)
                if waiter is None:  # timed out meanwhile
                    continue
                loop, fut = waiter
                loop.call_soon_threadsafe(_settle, fut, status, payload)
        except (EOFError, OSError):
            pass
        except Exception:
            log.exception("command link: bad answer")
        self._link_closed()

    def _link_closed(self) -> None:
        if not self._link_up:
            return
        self._link_up = False
        self._running = False
        log.warning("the control process closed the link")
        with self._pending_lock:
            waiters = list(self._pending.values())
        for loop, fut in waiters:
            loop.call_soon_threadsafe(_settle, fut, "rejected",
                                      ("the control loop is not running", 503))
        if self.on_link_closed is not None:
            self.on_link_closed()


def shutdown(conn: Connection) -> None:
    """Shut a socket connection down and close it: a thread blocked in recv on it wakes up
    (a bare close would leave it blocked) and the peer sees EOF."""
    with contextlib.suppress(OSError, ValueError):
        sock = socket.socket(fileno=os.dup(conn.fileno()))
        try:
            sock.shutdown(socket.SHUT_RDWR)
        finally:
            sock.close()
    with contextlib.suppress(OSError):
        conn.close()


def _settle(fut: asyncio.Future[Any], status: str, payload: Any) -> None:
    if fut.done():
        return
    if status == "ok":
        fut.set_result(payload)
    elif status == "rejected":
        reason, http_status = payload
        fut.set_exception(CommandRejected(reason, http_status))
    else:
        fut.set_exception(RuntimeError(f"the control process failed the command: {payload}"))
