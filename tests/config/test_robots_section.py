"""``robots:`` several robots along one belt: read with bounds, wrong lines named."""
from __future__ import annotations

from pathlib import Path

import pytest

from cell.config.loader import ConfigError, load_config

TWO = """
robots:
  degraded: true
  line:
    - {name: r1}
    - name: r2
      offset_mm: 1200
      devices: {robot: robot2, gripper: gripper2, vacuum: vacuum2, safety: safety2}
"""
MORE_DEVICES = """
  robot2:   {kind: robot, driver: robot_tcp, host: 192.168.0.11, port: 43000, poll_hz: 40, stale_ms: 200}
  gripper2: {kind: gripper,  bus: tool485, unit: 12, profile: rmaxis-ref,  every: 1, stale_ms: 300}
  vacuum2:  {kind: vacuum,   bus: tool485, unit: 13, profile: vacuum-ref,  every: 1, stale_ms: 300}
  safety2:  {kind: safety,   bus: tool485, unit: 12, profile: safety-ref,  every: 2, stale_ms: 300}
"""


def _two(cellcopy: Path, robots: str = TWO, devices: str = MORE_DEVICES) -> Path:
    p = cellcopy / "cell.yaml"
    text = p.read_text()
    anchor = "  camera:"
    text = text.replace(anchor, devices.strip("\n") + "\n" + anchor, 1) + robots
    p.write_text(text)
    return p


def test_todays_file_is_one_robot_made_of_the_top_level_sections(cellcopy: Path) -> None:
    cfg = load_config(cellcopy / "cell.yaml")
    (r1,) = cfg.robots
    assert r1.name == "r1" and r1.offset_mm == 0 and r1.robot is cfg.robot and r1.bins is cfg.bins
    assert r1.devices == {"robot": "robot", "gripper": "gripper", "vacuum": "vacuum", "safety": "safety"}
    assert not cfg.degraded


def test_two_robots_each_with_its_devices_and_its_own_valve(cellcopy: Path) -> None:
    cfg = load_config(_two(cellcopy))
    r1, r2 = cfg.robots
    assert (r2.name, r2.offset_mm) == ("r2", 1200.0) and r2.devices["robot"] == "robot2"
    assert r1.devices["robot"] == "robot" and cfg.degraded
    assert cfg.devices["vacuum2"].valve_unit == 12 and cfg.devices["vacuum"].valve_unit == 2  # each on its gripper


@pytest.mark.parametrize("robots, words", [
    (TWO.replace("offset_mm: 1200", "offset_mm: 600"), ["robots.line[1].offset_mm", "overlap", "750"]),
    (TWO.replace("robot: robot2,", "robot: robot9,"), ["robots.line[1].devices.robot", "robot9", "not under devices"]),
    (TWO.replace("robot: robot2,", "robot: gripper2,"), ["devices.robot", "is a gripper, not a robot"]),
    (TWO.replace("{name: r1}", "{name: r1, offset_mm: 5}"), ["robots.line[0].offset_mm", "first robot"]),
    (TWO.replace("      devices: {robot: robot2, gripper: gripper2, vacuum: vacuum2, safety: safety2}\n", ""),
     ["robots.line[1].devices", "name their own devices"]),
    (TWO.replace("degraded: true", "degraded: maybe"), ["robots.degraded", "true or false"]),
    (TWO.replace("offset_mm: 1200", "ofset_mm: 1200"), ["robots.line[1].ofset_mm", "unknown option"]),
])
def test_a_wrong_robots_section_names_the_option(cellcopy: Path, robots: str, words: list[str]) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(_two(cellcopy, robots))
    text = str(e.value)
    for w in words:
        assert w in text, text


def test_a_second_robot_device_that_no_robot_names_is_an_error(cellcopy: Path) -> None:
    robots = TWO.replace("safety: safety2", "").replace(", }", "}")
    with pytest.raises(ConfigError, match="safety2 .safety. belongs to no robot"):
        load_config(_two(cellcopy, robots))


def test_without_a_robots_section_a_second_robot_is_still_refused(cellcopy: Path) -> None:
    with pytest.raises(ConfigError, match="a second device of kind 'robot'"):
        load_config(_two(cellcopy, robots=""))
