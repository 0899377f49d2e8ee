"""`devices.*.feed_forward = "auto"` (issue 14, sixth pass): on wherever the stage's setpoints
and velocities are one write (the ds-stage motion block: no extra transaction), on every
layout, or with the broadcast latch where the map has the velocity fields at all; off
without the fields; true / false force it (`DaemonConfig.feed_forward_on`)."""

from __future__ import annotations

import copy
import tomllib
from typing import Any

from service.config import default_config_path, parse_config

STAGES = ("left_stage", "right_stage")


def _default() -> dict[str, Any]:
    return tomllib.loads(default_config_path().read_text())


def _rtu(shared: bool) -> dict[str, Any]:
    """The default config on RTU: the three devices on one bus (ids 1-3) or on three buses."""
    d = _default()
    bus = {"kind": "rtu", "port": "/dev/null", "baudrate": 115200, "timeout_s": 0.05}
    d["buses"] = {f"bus{i}": dict(bus, port=("/dev/null", "/dev/zero", "/dev/full")[i])
                  for i in range(1 if shared else 3)}
    for i, (key, did) in enumerate((("encoders", 1), ("left_stage", 2), ("right_stage", 3))):
        d["devices"][key]["bus"] = "bus0" if shared else f"bus{i}"
        d["devices"][key]["device_id"] = did
    return d


def _on(d: dict[str, Any]) -> tuple[bool, ...]:
    cfg = parse_config(d)
    return (*(cfg.feed_forward_on(n) for n in STAGES), cfg.any_feed_forward)


def test_auto_is_on_on_every_layout_of_ds_stage_controllers() -> None:
    assert _default()["devices"]["left_stage"].get("feed_forward", "auto") == "auto"
    assert _on(_default()) == (True, True, True)  # TCP, one bus per device (the default)
    assert _on(_rtu(shared=False)) == (True, True, True)  # three RTU buses: no latch
    shared = _rtu(shared=True)
    assert parse_config(shared).latch_on
    assert _on(shared) == (True, True, True)  # one shared bus, with the latch
    shared["loop"]["broadcast_latch"] = False
    assert _on(shared) == (True, True, True)  # and without it


def test_auto_is_off_without_the_velocity_fields_and_false_forces_it_off() -> None:
    d = _default()
    d["devices"]["left_stage"]["profile"] = "ds-axis"  # no velocity fields
    assert _on(d) == (False, True, True)
    d = _default()
    d["devices"]["right_stage"]["feed_forward"] = False
    assert _on(d) == (True, False, True)
    d = _rtu(shared=True)
    for k in STAGES:
        d["devices"][k]["feed_forward"] = False
    assert _on(d) == (False, False, False)


def test_auto_needs_the_motion_block_without_the_latch() -> None:
    """Velocity fields outside the setpoints' block would cost one more FC16 per stage and
    cycle: "auto" leaves them off then, unless the latch is on (as before); true forces them."""
    moved = {"velocity_x": {"address": 30}, "velocity_y": {"address": 32}}
    d = _default()
    d["devices"]["left_stage"]["registers"] = copy.deepcopy(moved)
    assert _on(d) == (False, True, True)
    d["devices"]["left_stage"]["feed_forward"] = True
    assert _on(d) == (True, True, True)
    d = _rtu(shared=True)  # with the latch: on, as before
    for k in STAGES:
        d["devices"][k]["registers"] = copy.deepcopy(moved)
    assert _on(d) == (True, True, True)
    d["loop"]["broadcast_latch"] = False
    assert _on(d) == (False, False, False)


def test_the_instrument_writes_the_feed_forward_in_the_motion_block_on_tcp() -> None:
    from service.hardware import DriverInstrument
    inst = DriverInstrument(parse_config(_default()))
    stages = [a.stage for a in inst.stage_devices.values()]
    assert inst.latch_bus is None
    assert all(st.feed_forward and st.motion_block and not st.latch for st in stages)
