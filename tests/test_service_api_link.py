"""service.api_link: the control-process end (LinkServer) and the API-process end
(RemoteController) over real socket pairs, with a stand-in controller."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Iterator
from dataclasses import replace
from multiprocessing.connection import Connection
from typing import Any

import pytest

from service.api_link import LinkServer, RemoteController
from service.commands import CommandRejected, CommandResult, SetMode
from service.snapshot import ModelPoint, Snapshot


class _Cfg:
    period_s = 0.001


class _Ctl:
    """Stand-in for Controller: a settable snapshot and scripted command answers."""

    def __init__(self) -> None:
        self.snap = Snapshot(seq=1, t_mono_s=0.0, t_wall_s=0.0, state="disabled", mode="point")
        self.running = True
        self.orientation_id: int | None = 7
        self.commands: list[Any] = []
        self.docs: list[Any] = []

    def snapshot(self) -> Snapshot:
        return self.snap

    async def submit(self, cmd: Any, timeout_s: float = 10.0) -> CommandResult:
        self.commands.append(cmd)
        if getattr(cmd, "mode", "") == "nonsense":
            raise CommandRejected("unknown mode 'nonsense'", 422)
        if getattr(cmd, "mode", "") == "crash":
            raise ValueError("boom")
        self.snap = replace(self.snap, seq=self.snap.seq + 1, mode=cmd.mode)
        return CommandResult(message=f"mode {cmd.mode}", seq=self.snap.seq)

    async def load_orientation(self, doc: dict[str, Any]) -> CommandResult:
        self.docs.append(doc)
        self.orientation_id = 8
        return CommandResult(message="orientation 8 active", seq=self.snap.seq,
                             data={"orientation_id": 8})


def _pair() -> tuple[Connection, Connection]:
    a, b = socket.socketpair()
    return Connection(a.detach()), Connection(b.detach())


class _Link:
    def __init__(self) -> None:
        self.ctl = _Ctl()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        snap_srv, snap_cli = _pair()
        cmd_srv, cmd_cli = _pair()
        self.server = LinkServer(self.ctl, snap_srv, cmd_srv, self.loop)
        self.server.start()
        self.closed = threading.Event()
        self.remote = RemoteController(_Cfg(), snap_cli, cmd_cli, points=None, max_age_s=0.0)
        self.remote.on_link_closed = self.closed.set

    def close(self) -> None:
        self.server.close()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture
def link() -> Iterator[_Link]:
    lk = _Link()
    yield lk
    lk.close()


def test_snapshot_pull_follows_the_loop(link: _Link) -> None:
    first = link.remote.snapshot()
    assert (first.seq, first.state, first.mode) == (1, "disabled", "point")
    assert link.remote.running is True and link.remote.orientation_id == 7
    link.ctl.snap = replace(link.ctl.snap, seq=2, state="running",
                            model=ModelPoint(1.5, -2.0, 30.25, True))
    s = link.remote.snapshot()
    assert (s.seq, s.state, s.model) == (2, "running", ModelPoint(1.5, -2.0, 30.25, True))
    # the same snapshot again: not re-sent, the remote keeps its object
    assert link.remote.snapshot() is s
    link.ctl.running = False
    assert link.remote.running is False


def test_every_publication_is_seen_even_when_objects_are_reused(link: _Link) -> None:
    """The control end caches the pickle per snapshot seq: a new snapshot that happens to get
    the address of a freed one (the same id()) must not be answered with the old pickle."""
    for seq in range(2, 60):
        link.ctl.snap = Snapshot(seq=seq, t_mono_s=float(seq), t_wall_s=0.0, state="running",
                                 mode="point", orientation_id=seq)
        s = link.remote.snapshot()
        assert (s.seq, s.orientation_id) == (seq, seq)


def test_snapshot_is_cached_for_max_age(link: _Link) -> None:
    now = [0.0]
    snap_srv, snap_cli = _pair()
    cmd_srv, cmd_cli = _pair()
    server = LinkServer(link.ctl, snap_srv, cmd_srv, link.loop)
    server.start()
    remote = RemoteController(_Cfg(), snap_cli, cmd_cli, points=None, max_age_s=0.5,
                              clock=lambda: now[0])
    try:
        assert remote.snapshot().seq == 1
        link.ctl.snap = replace(link.ctl.snap, seq=5)
        now[0] = 0.4
        assert remote.snapshot().seq == 1  # within max_age: no round trip
        now[0] = 0.6
        assert remote.snapshot().seq == 5
    finally:
        server.close()


def test_recent_never_waits_and_ages_out(link: _Link) -> None:
    """`recent` (GET /health on the event loop) answers only from what was fetched, while it is
    at most `max_age_s` old; a command answer makes the next one fetch."""
    now = [0.0]
    snap_srv, snap_cli = _pair()
    cmd_srv, cmd_cli = _pair()
    server = LinkServer(link.ctl, snap_srv, cmd_srv, link.loop)
    server.start()
    remote = RemoteController(_Cfg(), snap_cli, cmd_cli, points=None, max_age_s=0.0,
                              clock=lambda: now[0])
    try:
        assert remote.recent(0.25) is None  # nothing fetched yet
        assert remote.snapshot().seq == 1
        link.ctl.snap = replace(link.ctl.snap, seq=5)
        now[0] = 0.2
        got = remote.recent(0.25)
        assert got is not None and got[0].seq == 1 and got[1] is True
        now[0] = 0.3
        assert remote.recent(0.25) is None  # too old: the caller fetches
        assert remote.snapshot().seq == 5
        assert remote.recent(0.25) is not None
        remote._invalidate()  # what every command answer does
        assert remote.recent(0.25) is None
    finally:
        server.close()


def test_commands_are_answered_with_result_rejection_or_error(link: _Link) -> None:
    async def run() -> None:
        res = await link.remote.submit(SetMode("contour"))
        assert res.message == "mode contour" and res.seq == 2
        assert link.remote.snapshot().mode == "contour"  # invalidated after the answer
        with pytest.raises(CommandRejected) as e:
            await link.remote.submit(SetMode("nonsense"))
        assert (e.value.reason, e.value.http_status) == ("unknown mode 'nonsense'", 422)
        with pytest.raises(RuntimeError, match="ValueError: boom"):
            await link.remote.submit(SetMode("crash"))
        res = await link.remote.load_orientation({"version": 1})
        assert res.data == {"orientation_id": 8} and link.remote.orientation_id == 8

    asyncio.run(run())
    assert [c.mode for c in link.ctl.commands] == ["contour", "nonsense", "crash"]
    assert link.ctl.docs == [{"version": 1}]


def test_concurrent_commands_get_their_own_answers(link: _Link) -> None:
    async def run() -> list[str]:
        res = await asyncio.gather(*(link.remote.submit(SetMode(f"m{i}")) for i in range(20)))
        return [r.message for r in res]

    assert asyncio.run(run()) == [f"mode m{i}" for i in range(20)]


def test_closed_link_rejects_commands_with_503(link: _Link) -> None:
    before = link.remote.snapshot()
    link.server.close()
    # the server's end is gone: the remote sees EOF (answer reader) and tells its owner
    assert link.closed.wait(5)

    async def run() -> None:
        with pytest.raises(CommandRejected) as e:
            await link.remote.submit(SetMode("point"))
        assert e.value.http_status == 503

    asyncio.run(run())
    assert link.remote.running is False
    assert link.remote.snapshot() is before  # the last snapshot stays readable


def test_an_answer_after_its_request_timed_out_is_not_taken_for_the_next(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The control process answers one snapshot request only after the API gave up on it (a
    stalled loop): that late answer sits in the pipe when the next request goes out. The next
    fetch skips it and returns the snapshot current at its own request, not the stale one."""
    import service.api_link as api_link

    monkeypatch.setattr(api_link, "SNAPSHOT_TIMEOUT_S", 0.2)
    ctl = _Ctl()
    gate = threading.Event()
    real = ctl.snapshot
    calls = [0]

    def slow_first() -> Snapshot:
        calls[0] += 1
        if calls[0] == 1:
            stale = real()  # the snapshot of the request's time, answered late
            assert gate.wait(10.0)  # held until the API side has timed out
            return stale
        return real()

    ctl.snapshot = slow_first  # type: ignore[method-assign]
    loop = asyncio.new_event_loop()
    snap_srv, snap_cli = _pair()
    cmd_srv, cmd_cli = _pair()
    server = LinkServer(ctl, snap_srv, cmd_srv, loop)
    server.start()
    remote = RemoteController(_Cfg(), snap_cli, cmd_cli, points=None, max_age_s=0.0)
    try:
        with pytest.raises(CommandRejected, match="does not answer"):
            remote.snapshot()  # timed out: nothing fetched yet
        ctl.snap = replace(ctl.snap, seq=9, state="running")
        gate.set()  # the late answer (seq 1, "disabled") is now written
        s = remote.snapshot()
        assert (s.seq, s.state) == (9, "running")
        ctl.snap = replace(ctl.snap, seq=10, state="fault")
        assert remote.snapshot().seq == 10  # and the next one is current too, not one behind
    finally:
        gate.set()
        server.close()
        loop.close()
