"""Issue 19: the topology from config, the behaviour table and the shipped profiles' citations."""

from __future__ import annotations

import asyncio
import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from drivers.behaviours import BEHAVIOURS, SetpointBehaviour, behaviour_of
from drivers.errors import ConfigError
from drivers.profiles import (
    STATUS_ALARM,
    STATUS_ENABLED,
    STATUS_MOVING,
    THIRD_PARTY_MARK,
    citation_problems,
    profiles,
)
from service.config import ConfigFileError, config_warnings, load_config, parse_config
from service.devices import EncoderSample, StageSample
from service.hardware import (
    DriverInstrument,
    EncoderAdapter,
    GroupEncoderAdapter,
    GroupStageAdapter,
    StageAdapter,
)

REPO = Path(__file__).resolve().parent.parent
FOUR = REPO / "deploy" / "examples" / "rtu-single-axis-drives.toml"
#: the CiA 402 example's site addresses of the fields kinco-fd ships no default for
KINCO_SITE = {"setpoint_x": {"address": 0x4000}, "actual_x": {"address": 0x3700},
              "mode": {"address": 0x3500}, "alarm_code": {"address": 0x2F00}}


def four_drives() -> dict:
    d = tomllib.loads(FOUR.read_text())
    d["api"].pop("token_file")
    return d


def test_today_config_is_the_default_topology() -> None:
    cfg = load_config(REPO / "service" / "data" / "default.toml")
    assert cfg.devices.topology is None
    t = cfg.devices.resolved_topology()
    assert (t.xl, t.yr, t.foot, t.foot_switch) == ("left_stage.x", "right_stage.y",
                                                    "encoders.foot", "encoders")
    assert cfg.devices.group_devices() == {"encoders": ["encoders"],
                                           "left_stage": ["left_stage"],
                                           "right_stage": ["right_stage"]}
    inst = DriverInstrument(cfg)
    # today's adapters, unchanged: one exchange per device
    assert type(inst.encoders) is EncoderAdapter
    assert type(inst.left) is StageAdapter and type(inst.right) is StageAdapter


def test_four_drives_and_two_counter_modules_on_one_bus() -> None:
    cfg = parse_config(four_drives())
    d = cfg.devices
    assert d.group_devices() == {"encoders": ["wheels", "footdisk"],
                                 "left_stage": ["drive_xl", "drive_yl"],
                                 "right_stage": ["drive_xr", "drive_yr"]}
    assert {d.group_bus(g) for g in ("encoders", "left_stage", "right_stage")} == {"rs485"}
    assert cfg.stage_watchdog_ms == 500
    offs = cfg.deadline_offsets_s()
    assert offs["encoders"] < offs["left_stage"] < offs["right_stage"]
    inst = DriverInstrument(cfg)
    assert isinstance(inst.left, GroupStageAdapter) and isinstance(inst.right, GroupStageAdapter)
    assert [a.name for a in inst.left.devices] == ["drive_xl", "drive_yl"]
    assert isinstance(inst.encoders, GroupEncoderAdapter)
    assert inst.stage_devices["drive_xl"].stage.axes == ("x",)


@pytest.mark.parametrize(("key", "value", "expect"), [
    ("xl", "nodrive.x", "unknown stage/drive 'nodrive'"),
    ("xl", "drive_xl.y", "has no axis 'y'"),
    ("yl", "drive_xl.x", "serves two axes"),
    ("foot", "wheels.counter7", "no channel 'counter7'"),
    ("foot_switch", "nomodule", "unknown module"),
])
def test_topology_errors_name_the_key(key: str, value: str, expect: str) -> None:
    d = four_drives()
    d["devices"]["topology"][key] = value
    with pytest.raises(ConfigFileError) as e:
        parse_config(d)
    assert expect in str(e.value) and "devices.topology" in str(e.value)


def test_without_topology_the_three_devices_are_needed() -> None:
    d = four_drives()
    del d["devices"]["topology"]
    with pytest.raises(ConfigFileError) as e:
        parse_config(d)
    assert "devices.left_stage" in str(e.value)


def test_two_devices_on_one_bus_slot_are_refused() -> None:
    d = four_drives()
    d["devices"]["stages"]["drive_yr"]["device_id"] = 3
    with pytest.raises(ConfigFileError) as e:
        parse_config(d)
    assert "devices.stages.drive_yr.device_id" in str(e.value)


def test_watchdog_off_on_a_drive_warns_with_its_key() -> None:
    d = four_drives()
    d["devices"]["stages"]["drive_xr"]["watchdog_ms"] = 0
    d["loop"]["comm_loss_trip_ms"] = 100
    warns = config_warnings(parse_config(d))
    assert any(w.startswith("devices.stages.drive_xr.watchdog_ms: 0") for w in warns)


def test_bus_slots_longer_than_the_period_trip_warn_naming_both() -> None:
    """Six devices with 50 ms timeouts on one bus: a worst cycle of 300 ms. Under a period
    trip of 250 ms check-config warns with both figures; at 350 ms it does not."""
    d = four_drives()
    d["buses"]["rs485"]["timeout_s"] = 0.05
    d["loop"]["max_period_ms"] = 250
    cfg = parse_config(d)
    worst_ms = max(cfg.deadline_offsets_s().values()) * 1000
    assert worst_ms == pytest.approx(300.0)
    warns = [w for w in config_warnings(cfg) if w.startswith("loop.max_period_ms:")]
    assert len(warns) == 1
    assert "takes 300 ms, more than the period trip's 250 ms" in warns[0]
    assert "loop.max_period_ms >= 300" in warns[0]
    d["loop"]["max_period_ms"] = 350
    assert not [w for w in config_warnings(parse_config(d))
                if w.startswith("loop.max_period_ms:")]


# --- the group adapters over fake devices -------------------------------------------------


@dataclass
class FakeStage:
    name: str
    bus: str
    pos: tuple[float, float]
    status: tuple[int, int]
    code: int = 0
    calls: list = field(default_factory=list)
    watchdog_rearms: int = 0

    async def configure(self, watchdog_ms: int, deadline_s: float | None) -> None:
        self.calls.append(("configure", watchdog_ms))

    async def read(self, deadline_s: float | None) -> StageSample:
        return StageSample(*self.pos, *self.status, self.code)

    async def exchange(self, x: float, y: float, control: int,
                       deadline_s: float | None) -> StageSample:
        self.calls.append(("exchange", x, y, control))
        return StageSample(*self.pos, *self.status, self.code)


def test_group_stage_routes_setpoints_and_composes_the_sample() -> None:
    xl = FakeStage("drive_xl", "b", (1.0, 0.0), (STATUS_ENABLED, 0))
    yl = FakeStage("drive_yl", "b", (2.0, 0.0), (STATUS_ENABLED | STATUS_MOVING, 0), code=4)
    g = GroupStageAdapter("left_stage", (xl, "x"), (yl, "x"), "b")  # type: ignore[arg-type]
    s = asyncio.run(g.exchange(10.0, 20.0, 1, None))
    assert xl.calls == [("exchange", 10.0, 0.0, 1)] and yl.calls == [("exchange", 20.0, 0.0, 1)]
    assert (s.actual_x_mm, s.actual_y_mm, s.status_x, s.status_y, s.alarm_code) == (
        1.0, 2.0, STATUS_ENABLED, STATUS_ENABLED | STATUS_MOVING, 4)
    assert s.alarm
    # each axis's view comes from its own device: the alarm (code 4) is drive_yl's, not xl's
    assert not s.view_x.alarm and s.view_x.enabled
    assert s.view_y.alarm and s.view_y.alarm_code == 4 and s.view_y.moving


def test_a_silent_drive_does_not_keep_the_other_from_its_exchange() -> None:
    from drivers.errors import ModbusTimeout as DriverTimeout

    class Silent(FakeStage):
        async def exchange(self, x: float, y: float, control: int,
                           deadline_s: float | None) -> StageSample:
            self.calls.append(("exchange", x, y, control))
            raise DriverTimeout("no answer", device=self.name, bus=self.bus)

    xl = Silent("drive_xl", "b", (0.0, 0.0), (0, 0))
    yl = FakeStage("drive_yl", "b", (0.0, 0.0), (0, 0))
    g = GroupStageAdapter("left_stage", (xl, "x"), (yl, "x"), "b")  # type: ignore[arg-type]
    with pytest.raises(DriverTimeout):
        asyncio.run(g.exchange(1.0, 2.0, 4, None))
    assert yl.calls == [("exchange", 2.0, 0.0, 4)]  # the STOP went out to the other drive


def test_group_stage_mixes_a_two_axis_controller_axis_with_a_drive() -> None:
    ctl = FakeStage("ctl", "a", (5.0, 6.0), (1, 2))
    drv = FakeStage("drv", "b", (7.0, 0.0), (3, 0))
    g = GroupStageAdapter("right_stage", (drv, "x"), (ctl, "y"), "a+b")  # type: ignore[arg-type]
    s = asyncio.run(g.exchange(1.5, 2.5, 0, None))
    assert drv.calls == [("exchange", 1.5, 0.0, 0)] and ctl.calls == [("exchange", 0.0, 2.5, 0)]
    assert (s.actual_x_mm, s.actual_y_mm, s.status_x, s.status_y) == (7.0, 6.0, 3, 2)


@dataclass
class _Ch:
    count: int


@dataclass
class _Reading:
    channels: dict
    foot_switch: bool | None


@dataclass
class FakeModule:
    name: str
    bus: str
    reading: _Reading
    jumps: int = 0

    async def poll(self, deadline_s: float | None) -> _Reading:
        return self.reading


def test_group_encoders_fan_two_modules_into_one_sample() -> None:
    wheels = FakeModule("wheels", "b", _Reading({"counter0": _Ch(11), "counter1": _Ch(-22)},
                                                None))
    foot = FakeModule("footdisk", "b", _Reading({"counter0": _Ch(33)}, True))
    g = GroupEncoderAdapter({"wheels": wheels, "footdisk": foot},  # type: ignore[dict-item]
                            {"wheel_x": ("wheels", "counter0"),
                             "wheel_y": ("wheels", "counter1"),
                             "foot": ("footdisk", "counter0")}, "footdisk", "b")
    assert asyncio.run(g.read(None)) == EncoderSample(11, -22, 33, True)


# --- behaviours and profiles ----------------------------------------------------------------


def test_every_stage_profile_names_a_known_behaviour_and_its_axes() -> None:
    for name, prof in profiles().items():
        if prof.device_kind != "stage":
            continue
        assert behaviour_of(prof) in BEHAVIOURS.values(), name
        assert prof.axes in (("x",), ("x", "y")), name


def test_setpoint_behaviour_common_view() -> None:
    v = SetpointBehaviour.axis_view(STATUS_ENABLED | STATUS_ALARM, 1)
    assert v.enabled and v.alarm and v.alarm_code == 1 and v.alarm_text == "comm watchdog expired"
    assert not v.moving and not v.limit_pos
    assert SetpointBehaviour.axis_view(STATUS_ENABLED, 0).alarm_text == ""


def test_every_field_of_every_shipped_profile_has_a_manufacturer_citation() -> None:
    """Every field has a source; every shipped address of a real device cites the maker's
    manual, its edition (or that none is printed) and a page, and none is third-party only."""
    for name, prof in profiles().items():
        assert citation_problems(prof) == [], name
        for f in prof.optional_fields:  # an unshipped field says why it has no default
            assert f not in prof.fields and prof.sources[f].strip(), (name, f)


def test_the_citation_check_fails_a_third_party_address_in_a_shipped_map() -> None:
    """The rule has teeth: a real device's field whose address only a third party gives, or
    whose source names no manual, edition and page, is a problem unless it is not shipped."""
    kinco = profiles()["kinco-fd"]
    bad = kinco.model_copy(update={
        "fields": {**kinco.fields, "setpoint_x": kinco.optional_fields["setpoint_x"].model_copy(
            update={"address": 0x4000})},
        "sources": {**kinco.sources, "setpoint_x": (
            f"{THIRD_PARTY_MARK}: 607Ah at 0x4000 in a third-party driver, see Manual edition "
            "2, p.7")}})
    assert any("setpoint_x" in p and "third-party" in p for p in citation_problems(bad))
    vague = kinco.model_copy(update={"sources": {**kinco.sources, "control": "Kinco, 3100"}})
    assert any("control" in p and "edition and page" in p for p in citation_problems(vague))
    unsourced = kinco.model_copy(update={"sources": {
        k: v for k, v in kinco.sources.items() if k != "alarm_code"}})
    assert citation_problems(unsourced) == ["kinco-fd.alarm_code: no source"]


def test_kinco_profile_ships_only_the_addresses_kinco_states() -> None:
    prof = profiles()["kinco-fd"]
    assert set(prof.fields) == {"control", "status_x"}
    assert (prof.fields["control"].address, prof.fields["status_x"].address) == (0x3100, 0x3200)
    for f in ("control", "status_x"):
        assert "FD5P" in prof.sources[f] and "p.13" in prof.sources[f], prof.sources[f]
    assert set(prof.optional_fields) == {"setpoint_x", "actual_x", "mode", "alarm_code"}
    for f in prof.optional_fields:
        assert prof.sources[f].startswith("not shipped:"), prof.sources[f]
    assert {"setpoint_x", "actual_x"} <= set(prof.required)
    assert set(prof.absent_warnings) == {"mode", "alarm_code"}
    for f in ("setpoint_x", "actual_x"):  # the word order and type stay the profile's
        spec = prof.optional_fields[f]
        assert (spec.dtype, spec.word_order, spec.kind) == ("int32", "little", "holding")
    assert prof.no_watchdog_reason and prof.behaviour == "cia402" and prof.axes == ("x",)


def test_a_kinco_config_without_the_position_addresses_is_refused_naming_them() -> None:
    prof = profiles()["kinco-fd"]
    with pytest.raises(ConfigError) as e:
        prof.register_map("d", {"actual_x": {"address": 0x3700}})
    assert e.value.key == "registers.setpoint_x.address"
    assert "607Ah" in str(e.value) and "no shipped address" in str(e.value)
    with pytest.raises(ConfigError) as e:
        prof.register_map("d", {})
    assert "'setpoint_x'" in str(e.value) and "'actual_x'" in str(e.value)
    d = four_drives()
    d["devices"]["stages"]["drive_xl"] = {"bus": "rs485", "device_id": 3, "profile": "kinco-fd"}
    with pytest.raises(ConfigFileError) as fe:
        parse_config(d)
    assert "registers.setpoint_x.address" in str(fe.value), str(fe.value)


def test_an_optional_field_needs_its_address_from_the_config() -> None:
    prof = profiles()["kinco-fd"]
    with pytest.raises(ConfigError, match=r"registers\.alarm_code\.address"):
        prof.register_map("d", {**KINCO_SITE, "alarm_code": {"dtype": "uint16"}})
    rmap = prof.register_map("d", KINCO_SITE, scale_overrides={"setpoint_x": 2000.0,
                                                               "actual_x": 2000.0})
    assert (rmap["alarm_code"].address, rmap["alarm_code"].dtype) == (0x2F00, "uint16")
    assert (rmap["setpoint_x"].address, rmap["setpoint_x"].word_order) == (0x4000, "little")
    assert rmap["setpoint_x"].scale == rmap["actual_x"].scale == 2000.0  # counts_per_mm


def test_check_config_warns_naming_the_unshipped_optional_fields_a_config_leaves_out() -> None:
    d = four_drives()
    site = {k: v for k, v in KINCO_SITE.items() if k in ("setpoint_x", "actual_x")}
    d["devices"]["stages"]["drive_xl"] = {"bus": "rs485", "device_id": 3, "profile": "kinco-fd",
                                          "registers": site}
    warnings = config_warnings(parse_config(d))
    for f, obj in (("mode", "6060h"), ("alarm_code", "603Fh")):
        assert any(w.startswith(f"devices.stages.drive_xl.registers.{f}: not given: {obj}")
                   for w in warnings), warnings
    d["devices"]["stages"]["drive_xl"]["registers"] = KINCO_SITE
    assert not any(".registers." in w for w in config_warnings(parse_config(d)))


def test_adam_6051_counters_are_uint32_low_word_first() -> None:
    prof = profiles()["adam-6051"]
    for n in range(14):
        spec = prof.fields[f"counter{n}"]
        assert (spec.kind, spec.address, spec.dtype, spec.word_order) == (
            "holding", 2 * n, "uint32", "little")
    assert prof.open_points  # what the manual leaves open is said in the file


def test_adam_module_needs_named_channels() -> None:
    d = four_drives()
    d2 = copy.deepcopy(d)
    del d2["devices"]["counters"]["wheels"]["channels"]
    with pytest.raises(ConfigFileError) as e:
        parse_config(d2)
    assert "no channels" in str(e.value)


def test_a_drive_without_a_comm_watchdog_never_counts_as_stopped_by_itself() -> None:
    """kinco-fd has no watchdog register: its `watchdog_ms` is not a device timeout, so the
    group's watchdog is 0 (the fault latch waits for STOP delivered) and the trip bounds fall
    back to the bus timeouts; the setpoint drives keep theirs."""
    d = four_drives()
    for name in ("drive_xl", "drive_yl"):
        d["devices"]["stages"][name] = {"bus": "rs485", "device_id": d["devices"]["stages"][
            name]["device_id"], "profile": "kinco-fd", "watchdog_ms": 500,
            "registers": KINCO_SITE}
    cfg = parse_config(d)
    assert cfg.devices.stages["drive_xl"].device_watchdog_ms == 0
    assert cfg.devices.stages["drive_xr"].device_watchdog_ms == 500
    assert cfg.devices.group_watchdog_ms("left_stage") == 0
    assert cfg.devices.group_watchdog_ms("right_stage") == 500
    warnings = config_warnings(cfg)
    assert any("drive_xl: profile 'kinco-fd' has no comm watchdog" in w for w in warnings)
    inst = DriverInstrument(cfg)
    beh = inst.stage_devices["drive_xl"].stage.behaviour
    assert type(beh).__name__ == "Cia402Behaviour"
    assert type(inst.stage_devices["drive_xr"].stage.behaviour).__name__ == "SetpointBehaviour"
