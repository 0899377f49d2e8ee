"""The request-head deadline (api/header_deadline.py, `api.header_timeout_s`) on a real uvicorn
server over 127.0.0.1: a partial head, a trickled head and a silent connection get 408 and are
closed; complete requests, keep-alive and a WebSocket upgrade are untouched."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import pytest
from fastapi import FastAPI, WebSocket

from api.header_deadline import header_deadline_protocol
from api.stream import UVICORN_WS_OPTIONS
from service.config import ApiConfig
from tests.api_support import serve

DEADLINE_S = 0.3
#: how long a test waits for the server to act at all (a safety net, not a measured bound)
NET_S = 30.0


def _app() -> FastAPI:
    app = FastAPI()

    @app.get("/ping")
    def ping() -> dict[str, str]:
        return {"ok": "yes"}

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()
        await websocket.send_text(await websocket.receive_text())
        await websocket.close()

    return app


@pytest.fixture(scope="module")
def url() -> Iterator[tuple[str, int]]:
    with serve(_app(), http=header_deadline_protocol(DEADLINE_S), **UVICORN_WS_OPTIONS) as base:
        host, port = base.removeprefix("http://").split(":")
        yield host, int(port)


def _connect(addr: tuple[str, int]) -> socket.socket:
    s = socket.create_connection(addr, timeout=NET_S)
    return s


def _read_all(s: socket.socket) -> bytes:
    """Everything until the server closes the connection."""
    out = b""
    while chunk := s.recv(4096):
        out += chunk
    return out


def test_a_partial_head_gets_408_and_is_closed(url: tuple[str, int]) -> None:
    with _connect(url) as s:
        s.sendall(b"GET /ping HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        got = _read_all(s)
    assert got.startswith(b"HTTP/1.1 408 ")
    assert b"api.header_timeout_s 0.3 s" in got


def test_a_trickled_head_is_not_kept_alive_by_its_bytes(url: tuple[str, int]) -> None:
    """One byte at a time, each well within the deadline: the deadline runs from the first."""
    head = b"GET /ping HTTP/1.1\r\nHost: 127.0.0.1\r\n" + b"X-Pad: " + b"a" * 4000
    with _connect(url) as s:
        sent = 0
        try:
            for i in range(len(head)):  # at 20 ms a byte: 80 s, far past the deadline
                s.sendall(head[i:i + 1])
                sent += 1
                time.sleep(0.02)
        except (BrokenPipeError, ConnectionResetError):
            pass
        got = _read_all(s) if sent < len(head) else b""
    assert sent < len(head), "the server kept a trickled head open for all its bytes"
    assert got.startswith(b"HTTP/1.1 408 ")


def test_a_connection_that_sends_nothing_is_closed(url: tuple[str, int]) -> None:
    with _connect(url) as s:
        assert _read_all(s).startswith(b"HTTP/1.1 408 ")


def test_complete_requests_and_keep_alive_are_served(url: tuple[str, int]) -> None:
    """Two requests on one connection, the second sent after more than the deadline of idle
    time: the idle keep-alive gap is not a late head."""
    req = b"GET /ping HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
    with _connect(url) as s:
        s.sendall(req)
        first = s.recv(4096)
        assert first.startswith(b"HTTP/1.1 200 ") and b'{"ok":"yes"}' in first
        time.sleep(DEADLINE_S * 2)  # idle, within uvicorn's keep-alive (5 s)
        s.sendall(req)
        second = s.recv(4096)
    assert second.startswith(b"HTTP/1.1 200 "), second


def test_a_websocket_outlives_the_deadline(url: tuple[str, int]) -> None:
    from websockets.sync.client import connect

    host, port = url
    with connect(f"ws://{host}:{port}/ws", open_timeout=NET_S) as ws:
        time.sleep(DEADLINE_S * 2)
        ws.send("still here")
        assert ws.recv(timeout=NET_S) == "still here"


def test_the_config_default_and_bounds() -> None:
    assert ApiConfig().header_timeout_s == 5.0
    with pytest.raises(Exception, match="header_timeout_s"):
        ApiConfig(header_timeout_s=0)
