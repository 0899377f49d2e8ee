"""deploy/examples: `dsplotter check-config` accepts the three templates, rejects invalid.toml.

The templates read the API token from `api-token` next to the config (where install.sh puts it in
/etc/dsplotter), so each is checked in a temp folder laid out the same way.
"""

from __future__ import annotations

import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "deploy" / "examples"
DSPLOTTER = REPO / ".venv" / "bin" / "dsplotter"

VALID = {
    "tcp.toml": "buses: encoders (tcp), left (tcp), right (tcp); loop period 4.00 ms",
    "rtu-shared.toml": "buses: rs485 (rtu); loop period 10.00 ms",
    "rtu-three-buses.toml": "buses: encoders (rtu), left (rtu), right (rtu); loop period 5.00 ms",
    "rtu-single-axis-drives.toml": "buses: rs485 (rtu); loop period 25.00 ms",
    "rtu-cia402-drives.toml": "buses: rs485 (rtu); loop period 100.00 ms",
    "rtu-iai-drives.toml": "buses: rs485 (rtu); loop period 66.67 ms",
}
#: the templates whose two stages are ds-stage controllers (the velocity feed-forward fields)
DS_STAGE = ("tcp.toml", "rtu-shared.toml", "rtu-three-buses.toml")


def check_config(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(DSPLOTTER), "check-config", str(path)], capture_output=True,
                          text=True, timeout=60, cwd=path.parent)


def etc_like(tmp_path: Path, name: str) -> Path:
    """A copy of example `name` as /etc/dsplotter/dsplotter.toml with its api-token beside it."""
    etc = tmp_path / "etc-dsplotter"
    etc.mkdir()
    (etc / "api-token").write_text("0123456789abcdef0123456789abcdef\n")
    return Path(shutil.copy(EXAMPLES / name, etc / "dsplotter.toml"))


def test_every_example_is_covered() -> None:
    assert {p.name for p in EXAMPLES.glob("*.toml")} == {*VALID, "invalid.toml"}


@pytest.mark.parametrize("name", sorted(VALID))
def test_template_passes_check_config(tmp_path: Path, name: str) -> None:
    proc = check_config(etc_like(tmp_path, name))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "OK" in proc.stdout and VALID[name] in proc.stdout
    assert "API on 127.0.0.1:8000" in proc.stdout
    # loop.broadcast_latch = "auto": on only on the one shared bus of two ds-stage
    # controllers; devices.*.feed_forward = "auto": on wherever the stages are ds-stage
    # controllers (the motion block: one write), on every layout (issue 14, sixth pass)
    latched = "broadcast latch on rs485; "
    assert (latched in proc.stdout) == (name == "rtu-shared.toml"), proc.stdout
    ff = "feed-forward: left_stage, right_stage; "
    assert (ff in proc.stdout) == (name in DS_STAGE), proc.stdout


def test_cia402_example_warns_once_per_drive_that_kinco_has_no_comm_watchdog(
        tmp_path: Path) -> None:
    proc = check_config(etc_like(tmp_path, "rtu-cia402-drives.toml"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout + proc.stderr
    for drive in ("drive_xl", "drive_yl", "drive_xr", "drive_yr"):
        assert (f"devices.stages.{drive}: profile 'kinco-fd' has no comm watchdog" in out), out
    assert "CANopen node guarding" in out


def test_cia402_example_marks_its_unshipped_kinco_addresses_for_the_site_to_verify() -> None:
    """kinco-fd ships only 0x3100/0x3200 (cited); the example gives the rest, each marked."""
    text = (EXAMPLES / "rtu-cia402-drives.toml").read_text()
    cfg = tomllib.loads(text)
    for drive in ("drive_xl", "drive_yl", "drive_xr", "drive_yr"):
        regs = cfg["devices"]["stages"][drive]["registers"]
        assert set(regs) == {"setpoint_x", "actual_x", "mode", "alarm_code"}, drive
    for line in text.splitlines():
        if line.startswith("registers."):
            assert "VERIFY" in line or "YOUR drive's manual" in line, line


def test_cia402_example_without_the_target_address_is_refused_naming_it(
        tmp_path: Path) -> None:
    config = etc_like(tmp_path, "rtu-cia402-drives.toml")
    text = config.read_text()
    first = next(ln for ln in text.splitlines() if ln.startswith("registers.setpoint_x"))
    mode = next(ln for ln in text.splitlines() if ln.startswith("registers.mode"))
    config.write_text(text.replace(first + "\n", "", 1))
    proc = check_config(config)
    assert proc.returncode == 78, proc.stdout + proc.stderr
    assert "devices.stages.drive_xl.registers.setpoint_x.address" in proc.stderr, proc.stderr
    assert "607Ah" in proc.stderr
    config.write_text(text.replace(mode + "\n", ""))  # mode left out: a warning per drive
    proc = check_config(config)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout + proc.stderr
    for drive in ("drive_xl", "drive_yl", "drive_xr", "drive_yr"):
        assert f"devices.stages.{drive}.registers.mode: not given: 6060h" in out, out


def test_template_without_its_token_file_is_refused(tmp_path: Path) -> None:
    """A missing token file is caught before the service starts, naming the file."""
    config = etc_like(tmp_path, "rtu-shared.toml")
    (config.parent / "api-token").unlink()
    proc = check_config(config)
    assert proc.returncode == 78  # service.exit_codes.CONFIG
    assert str(config.parent / "api-token") in proc.stderr


def test_rtu_shared_puts_devices_1_to_3_on_one_bus() -> None:
    cfg = tomllib.loads((EXAMPLES / "rtu-shared.toml").read_text())
    devices = cfg["devices"]
    assert {d["bus"] for d in devices.values()} == {"rs485"}
    assert sorted(d["device_id"] for d in devices.values()) == [1, 2, 3]
    assert cfg["buses"]["rs485"]["port"].startswith("/dev/dsplotter-")


def test_three_buses_one_per_device() -> None:
    cfg = tomllib.loads((EXAMPLES / "rtu-three-buses.toml").read_text())
    buses = [d["bus"] for d in cfg["devices"].values()]
    assert len(set(buses)) == 3
    assert all(cfg["buses"][b]["kind"] == "rtu" for b in buses)
    assert len({cfg["buses"][b]["port"] for b in buses}) == 3


def test_invalid_example_is_rejected_naming_key_and_value() -> None:
    path = EXAMPLES / "invalid.toml"
    proc = check_config(path)
    assert proc.returncode == 78  # service.exit_codes.CONFIG
    assert proc.stdout == ""
    assert proc.stderr.splitlines() == [
        f"{path}: invalid config:",
        "  devices.left_stage.registers.actual_x.address: field 'actual_x': 32-bit int32 at "
        "odd address 9 (the device does not allow odd 32-bit alignment) (value 9)",
        "  devices.left_stage.registers.actual_y.address: field 'actual_y' at holding "
        "address 10 overlaps field 'actual_x' (9–10) (value 10)",
        "  loop.rate_hzz: unknown key (value 250.0)",
    ]


def test_single_axis_example_shows_every_device_map(tmp_path: Path) -> None:
    """--show-maps lists the four drives and both counter modules (issue 19 topology)."""
    config = etc_like(tmp_path, "rtu-single-axis-drives.toml")
    proc = subprocess.run([str(DSPLOTTER), "check-config", "--show-maps", str(config)],
                          capture_output=True, text=True, timeout=60, cwd=config.parent)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for key in ("counters.wheels (adam-6051", "counters.footdisk (adam-6051",
                "stages.drive_xl (ds-axis", "stages.drive_yr (ds-axis"):
        assert f"devices.{key}" in proc.stdout
    assert "counter13    holding    26  uint32  little" in proc.stdout


def test_iai_example_warns_that_the_drives_have_no_comm_watchdog(tmp_path: Path) -> None:
    """Issue 19, direct-data: the ROBO Cylinder has no comm timeout; check-config says so per
    drive, with the profile's reason, and still accepts the config."""
    proc = check_config(etc_like(tmp_path, "rtu-iai-drives.toml"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for drive in ("drive_xl", "drive_yl", "drive_xr", "drive_yr"):
        assert (f"devices.stages.{drive}: profile 'iai-robo-cylinder' has no comm watchdog"
                in proc.stderr), proc.stderr
    assert "wire the emergency stop" in proc.stderr
