"""bench.dynamic's goal check (the issue's 2 / 1 µm, per layout and variant, at 5 mm/s and during
the 60 mm step) and its choice of the simulator's drive model. No simulator, no daemon."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import bench.dynamic as bd
from hil_tests.sim.devices import StageModel
from hil_tests.sim.scenario import parse_scenario
from hil_tests.sim.world import World


def _row(x: float, y: float, state: str = "running") -> dict[str, Any]:
    return {"xpar_med": x / 2, "xpar_p99": x, "xpar_max": x, "ypar_p99": y, "ypar_max": y,
            "state": state}


def _res() -> dict[str, Any]:
    return {"variants": ["off", "default"], "layouts": {
        "rtu-shared": {
            "off": {"5 mm/s": _row(64.0, 0.9), "60 mm step": _row(204.0, 2.3)},
            "default": {"5 mm/s": _row(0.08, 0.13), "60 mm step": _row(1.9, 1.55)}},
        "tcp": {"default": {"5 mm/s": _row(1.5, 0.02),
                            "60 mm step": _row(0.5, 0.1, "travelled 3.0 mm")}}}}


def test_every_layout_and_variant_gets_both_checks_and_a_miss_is_a_miss() -> None:
    checks = {(c["layout"], c["variant"], c["motion"]): c["met"]
              for c in bd.goal_checks(_res())}
    assert checks == {
        ("rtu-shared", "off", "5 mm/s"): False, ("rtu-shared", "off", "60 mm step"): False,
        ("rtu-shared", "default", "5 mm/s"): True,
        ("rtu-shared", "default", "60 mm step"): False,  # y 1.55 > 1 µm
        ("tcp", "default", "5 mm/s"): True,
        ("tcp", "default", "60 mm step"): None}  # void: the stages did not go


def test_the_goal_lines_name_each_miss() -> None:
    lines = bd.goal_lines(_res())
    assert len(lines) == 3
    shared_default = next(x for x in lines if "shipped defaults" in x and "shared" in x)
    assert "5 mm/s x 0.08 / y 0.13 µm met" in shared_default
    assert "60 mm step x 1.90 / y 1.55 µm MISSED" in shared_default
    assert "void (travelled 3.0 mm)" in next(x for x in lines if "TCP" in x)


def test_the_bench_scenario_carries_the_chosen_drive(tmp_path: Path) -> None:
    for drive, want in ((None, ("position-loop", 40.0)), (bd.drive_spec("profile"), ("profile",)),
                        (bd.drive_spec("position-loop", 70.0, 70.0), ("position-loop", 70.0))):
        sc = parse_scenario(bd.drive_scenario(tmp_path, "tcp", drive), base_dir=tmp_path)
        world = World(sc, clock=lambda: 0.0)
        for dev in ("left", "right"):
            stage = world.devices[dev]
            assert isinstance(stage, StageModel)
            for ax in stage.axes.values():
                got = (ax.phys.drive, ax.phys.kp_per_s)[:len(want)]
                assert got == want
