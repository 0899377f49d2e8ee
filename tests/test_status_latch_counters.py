"""/status shows the broadcast latch and the feed-forward (issue 14): whether each is in use
(`loop.broadcast_latch` / `devices.*.feed_forward` as resolved) and the latches sent and failed.
A real `Controller` on the fake instrument with a latch that fails on every third call; the
config puts every stage on one RTU bus (the fake instrument ignores the buses), so "auto"
resolves to the latch with feed-forward. No timing: the test waits for counts."""

from __future__ import annotations

import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from drivers.errors import DriverError
from service.config import default_config_path, parse_config
from service.controller import Controller
from service.fake_instrument import FakeInstrument
from service.store import PointStore

TOKEN = "status-latch-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WAIT_S = 30.0


@dataclass
class LatchingFake(FakeInstrument):
    """The fake instrument with a broadcast latch; every third latch fails."""

    calls: int = 0

    async def latch(self, deadline_s: float | None) -> None:
        self.calls += 1
        if self.calls % 3 == 0:
            raise DriverError("FC16 broadcast: connection lost (test)", bus="bus0")


def _config(state_dir: Path, **loop: Any) -> Any:
    d = tomllib.loads(default_config_path().read_text())
    d["state_dir"] = str(state_dir)
    d["buses"] = {"bus0": {"kind": "rtu", "port": "/dev/null", "baudrate": 115200,
                           "timeout_s": 0.05}}
    for key, did in (("encoders", 1), ("left_stage", 2), ("right_stage", 3)):
        d["devices"][key]["bus"] = "bus0"
        d["devices"][key]["device_id"] = did
    d["loop"].update({"initial_mode": "point", "auto_enable": True, **loop})
    return parse_config(d)


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Any]:
    made: list[tuple[Controller, PointStore]] = []

    def start(inst: FakeInstrument, **loop: Any) -> Controller:
        d = tmp_path / f"c{len(made)}"
        d.mkdir()
        store = PointStore(d / "dsplotter.sqlite")
        c = Controller(_config(d, **loop), inst, store)
        made.append((c, store))
        c.start()
        assert c.wait_ready(WAIT_S)
        return c

    try:
        yield start
    finally:
        for c, store in made:
            c.request_stop()
            c.join(10.0)
            store.close()


def _status(ctl: Controller) -> dict[str, Any]:
    app = create_app(ctl, token=TOKEN, api_config=ctl.config.api)
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        r = c.get("/status", headers=AUTH)
        assert r.status_code == 200, r.text
        return r.json()["loop"]


def _wait(ctl: Controller, pred: Any, what: str) -> dict[str, Any]:
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        loop = _status(ctl)
        if pred(loop):
            return loop
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}: {loop}")


def test_status_counts_the_latches_and_their_errors(run: Any) -> None:
    inst = LatchingFake()
    ctl = run(inst)  # broadcast_latch / feed_forward: the default "auto"
    loop = _wait(ctl, lambda lp: lp["latch_errors"] >= 2 and lp["latches"] >= 4,
                 "latches and latch errors in /status")
    assert loop["broadcast_latch"] is True and loop["feed_forward"] is True
    # every failed latch is counted, never a fault by itself
    snap = ctl.snapshot()
    assert snap.state != "fault" and snap.fault == ""
    assert loop["latch_errors"] <= inst.calls and loop["latches"] <= inst.calls


def test_status_without_the_latch(run: Any) -> None:
    inst = LatchingFake()
    ctl = run(inst, broadcast_latch=False)
    loop = _wait(ctl, lambda lp: lp["cycles"] > 0, "loop statistics")
    # the feed-forward ("auto") goes in the ds-stage motion block, latch or not (sixth pass)
    assert loop["broadcast_latch"] is False and loop["feed_forward"] is True
    assert loop["latches"] == 0 and loop["latch_errors"] == 0 and inst.calls == 0
