"""Servo facts as data: every model file under planner/data/servos/ is complete and consistent,
the robot cannot disagree with its servo's ticks per turn, and the emulator answers as its model."""

from __future__ import annotations

from importlib.resources import files

import pytest
import tomllib

from hw.bus.bus import Bus
from hw.emulator.emulator import Emulator
from planner.core.errors import ConfigError
from planner.model.robot import load_robot, robot_from_dict
from planner.model.servos import DEFAULT_SERVO, servo_model

MODELS = sorted(p.name.removesuffix(".toml") for p in (files("planner") / "data" / "servos").iterdir()
                if p.name.endswith(".toml"))


@pytest.mark.parametrize("key", MODELS)
def test_every_servo_model_file_is_complete_and_its_tables_fit(key):
    m = servo_model(key)
    lo, hi = m.tick_range
    assert lo < m.zero_ticks < hi < m.ticks_per_rev * 1000 and m.rad_per_tick > 0
    assert m.protocols, "at least one protocol"
    for p, f in m.protocols.items():
        assert {"model_number", "id", "goal_position", "present_position", "torque_enable", "speed",
                "min_position", "max_position", "return_delay"} <= set(f.table), (key, p)
        spans = sorted((x.address, x.address + x.size) for x in f.table.values())
        assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False)), (key, p)  # no overlap
        assert spans[-1][1] <= f.table_size and f.table["model_number"].default == f.model_number


def test_the_shipped_robot_and_rig_use_the_default_model():
    robot = load_robot()
    assert robot.servo == DEFAULT_SERVO and robot.ticks_per_rev == servo_model().ticks_per_rev


def test_a_robot_whose_ticks_per_rev_disagrees_with_its_servo_is_refused():
    cfg = tomllib.loads((files("planner") / "data" / "robot.toml").read_text())
    cfg["actuation"]["ticks_per_rev"] = 4000
    with pytest.raises(ConfigError, match="ticks_per_rev = 4000 disagrees with the MX-28's"):
        robot_from_dict(cfg)
    cfg["actuation"]["servo"] = "no_such_servo"
    with pytest.raises(ConfigError, match="no servo model 'no_such_servo'"):
        robot_from_dict(cfg)


@pytest.mark.parametrize("protocol", [1, 2])
def test_the_emulator_answers_with_its_models_number_and_table(protocol):
    m = servo_model()
    with Emulator(protocol, (1,), servo=m.key) as emu, Bus(emu.port, 1_000_000, protocol) as bus:
        assert bus.ping(1) == m.facts(protocol).model_number
        assert bus.read_field(1, "present_position") == m.zero_ticks
        assert bus.read_field(1, "max_position") == m.tick_range[1]
