"""A deadline on the request head: a client whose request line and headers are not complete
`api.header_timeout_s` after their first byte (or after the connection opened) gets 408 and
its connection is closed.

uvicorn's h11 server bounds only an idle keep-alive connection (`timeout_keep_alive`, armed
after a response); a client that sends a partial head, or trickles it a byte at a time, holds a
connection and a socket for as long as it likes (slowloris). The body has its own deadline
(`api.body_timeout_s`, api/strict.py); this is the same for the head.

The deadline is armed when the connection opens and whenever bytes of a new request arrive
while h11 waits for a request head (`their_state` IDLE); an idle keep-alive connection between
requests is left to uvicorn's `timeout_keep_alive`. It is cancelled as soon as h11 has
parsed a request (the state moves on: a body, a WebSocket upgrade). It is never reset by more
bytes of the same head.
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


class HeaderDeadlineProtocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline on each request head (`header_timeout_s`, s)."""

    header_timeout_s: float = 5.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_deadline()

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:  # bytes of a new request head: its deadline runs
            self._arm_head_deadline()
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:  # the head is parsed (or the peer errored)
            self._cancel_head_deadline()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self.conn.their_state is h11.IDLE and self.conn.trailing_data[0]:
            self._arm_head_deadline()  # part of a pipelined next head is already buffered

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_deadline()
        super().connection_lost(exc)

    def _arm_head_deadline(self) -> None:
        if self._head_deadline is None:
            self._head_deadline = self.loop.call_later(self.header_timeout_s, self._head_late)

    def _cancel_head_deadline(self) -> None:
        if self._head_deadline is not None:
            self._head_deadline.cancel()
            self._head_deadline = None

    def _head_late(self) -> None:
        """The deadline passed with no complete head: 408 (written raw: h11 has no request to
        answer yet) and close."""
        self._head_deadline = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        body = (f"request headers not complete within api.header_timeout_s "
                f"{self.header_timeout_s:g} s\n").encode("ascii")
        self.transport.write(b"HTTP/1.1 408 Request Timeout\r\n"
                             b"content-type: text/plain; charset=utf-8\r\n"
                             b"connection: close\r\n"
                             b"content-length: " + str(len(body)).encode("ascii") + b"\r\n\r\n"
                             + body)
        self.transport.close()


def header_deadline_protocol(header_timeout_s: float) -> type[HeaderDeadlineProtocol]:
    """The protocol class for `uvicorn.Config(http=...)` with this head deadline (s)."""
    return type("HeaderDeadlineProtocol", (HeaderDeadlineProtocol,),
                {"header_timeout_s": float(header_timeout_s)})
