"""The configuration DSL: the shipped files pass; broken files give file:line:col + option + rule."""
from __future__ import annotations

from pathlib import Path

import pytest

from cell.config.loader import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_configuration_is_valid() -> None:
    cfg = load_config(ROOT / "cell.yaml")
    assert cfg.timing.scan_period_ms == 2.0
    assert {r.category for r in cfg.recipes} >= {"plastic_bottle", "glass_bottle", "metal_can", "carton", "bag",
                                                 "fruit", "other"}
    glass = next(r for r in cfg.recipes if r.category == "glass_bottle")
    assert glass.force_n == 20 and glass.tool == "gripper"
    assert next(r for r in cfg.recipes if r.category == "bag").tool == "suction"
    assert cfg.devices["conveyor"].bus == "rs485"
    assert cfg.recipe_for("film").category == "bag"


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


def _line_of(path: Path, needle: str) -> int:
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if needle in line:
            return i
    raise AssertionError(needle)


# (file relative to the copy, old text, new text, option in the message, words of the rule, line needle)
BROKEN = [
    ("cell.yaml", "scan_period_ms: 2.0", "scan_period_ms: fast", "timing.scan_period_ms", "must be a number",
     "scan_period_ms"),
    ("cell.yaml", "scan_period_ms: 2.0", "scan_period_ms: 0.1", "timing.scan_period_ms", "must be >= 0.5",
     "scan_period_ms"),
    ("cell.yaml", "  watchdog_ms: 100", "  watchdog_ms: 100\n  watchdgo_ms: 5", "timing.watchdgo_ms",
     "unknown option", "watchdgo_ms"),
    ("cell.yaml", "  rt_priority: 0 ", "  rt_priority: 50\n  io_rt_priority: 50\n ", "timing.io_rt_priority",
     "must be below rt_priority (50)", "io_rt_priority"),
    ("cell.yaml", "spin_max_us: 1200", "spin_max_us: 1900", "timing.spin_max_us", "must be between spin_us",
     "spin_max_us"),
    ("cell.yaml", "  cpu_affinity: auto ", "  cpu_affinity: 1 ", "timing.cpu_affinity", "must be a list, got 1",
     "cpu_affinity"),
    ("cell.yaml", "  cpu_affinity: auto ", "  cpu_affinity: [1, 2000] ", "timing.cpu_affinity",
     "must list CPU numbers 0..1023, got 2000", "cpu_affinity"),
    ("cell.yaml", "bus: rs485,   unit: 6", "bus: rs458,   unit: 6", "devices.conveyor.bus", "not defined under buses",
     "conveyor:"),
    ("cell.yaml", "unit: 10, profile", "unit: 300, profile", "devices.encoder.unit", "must be <= 247", "encoder:"),
    ("cell.yaml", "kind: encoder,", "kind: encodr,", "devices.encoder.kind", "must be one of", "encoder:"),
    ("cell.yaml", "conveyor: {kind: conveyor,", "conveyor: {kind: encoder, ", "devices.conveyor.kind",
     "a second device of kind 'encoder'", "conveyor:"),
    ("cell.yaml", "profile: vfd-ref, ", "profile: vfd ref, ", "devices.conveyor.profile", "must be a profile name",
     "conveyor:"),
    ("cell.yaml", "every: 10, stale_ms: 1000", "every: 10, stale_ms: 40", "devices.conveyor.stale_ms",
     "must be longer than the poll interval", "conveyor:"),
    ("cell.yaml", "vacuum:   {kind: vacuum,   bus: tool485", "vacuum:   {kind: vacuum,   bus: rs485", "devices.vacuum.bus",
     "must be the gripper's bus 'tool485'", "vacuum:"),
    ("cell.yaml", "host: 192.168.0.10, port: 43000", "host: 192.168.0.10, port: 0", "devices.robot.port",
     "must be >= 1", "robot:"),
    ("cell.yaml", "fps: 60,", "fps: 0,", "devices.camera.fps", "must be > 0", "camera:"),
    ("cell.yaml", "  width_mm: 600", "  width_mm: [600", "(yaml)", "YAML syntax error", None),
    ("cell.yaml", "forward: true", "forward: yes please", "belt.forward", "must be true or false", "forward:"),
    ("cell.yaml", "home: [0, 0, -790]", "home: [0, -790]", "robot.home", "exactly 3 items", "home:"),
    ("cell.yaml", "safe_z_mm: -880", "safe_z_mm: -990", "robot.safe_z_mm", "inside the workspace", "safe_z_mm"),
    ("cell.yaml", "detector: classical ", "detector: yolo ", "vision.detector", "must be one of", "detector:"),
    ("cell.yaml", "at: [-473, 96, -810]", "at: [-473, 96, -1200]", "bins[0].at", "outside the workspace z range",
     "-473,"),
    ("cell.yaml", "port: 43000, poll_hz: 40", "port: 43000, poll_hz: 100", "devices.robot.poll_hz",
     "at most 50 Hz", "robot:"),
    ("recipes/glass_bottle.yaml", "bin: glass_metal", "bin: glass", "bin", "which cell.yaml does not define", "bin:"),
    ("recipes/glass_bottle.yaml", "force_n: 20", "force_n: 200", "gripper.force_n", "must be <= 100", "force_n"),
    ("recipes/glass_bottle.yaml", "opening_margin: 0.10", "opening_margin: 0.25", "gripper.opening_margin",
     "must be <= 0.1", "opening_margin"),
    ("recipes/metal_can.yaml", "labels: [metal_can]", "labels: [metal_can, glass_bottle]", "labels",
     "already claimed", "labels:"),
    ("recipes/carton.yaml", "tool: suction", "tool: hook", "tool", "must be one of gripper, suction", "tool:"),
    ("recipes/bag.yaml", "target_kpa: -70", "target_kpa: -90", "suction.target_kpa", "must lie between",
     "target_kpa"),
    ("recipes/fruit.yaml", "priority: 3", "priority: 3\ncolour: red", "colour", "unknown option", "colour"),
    ("recipes/metal_can.yaml", "width_mm: [42, 78]", "width_mm: [78, 42]", "size.width_mm",
     "0 <= smallest < largest", "size:"),
    ("recipes/metal_can.yaml", "width_mm: [42, 78]", "width_mm: [42, 78], depth_mm: [1, 2]", "size.depth_mm",
     "unknown option", "size:"),
]


@pytest.mark.parametrize("rel,old,new,option,rule,needle", BROKEN, ids=[b[3] + ":" + b[4] for b in BROKEN])
def test_broken_file_names_file_line_option_rule(cellcopy: Path, rel: str, old: str, new: str, option: str,
                                                 rule: str, needle: str | None) -> None:
    target = cellcopy / rel
    _edit(target, old, new)
    with pytest.raises(ConfigError) as err:
        load_config(cellcopy / "cell.yaml")
    matching = [p for p in err.value.problems if p.option == option and rule in p.rule]
    assert matching, f"no problem for {option!r} with {rule!r} in:\n{err.value}"
    p = matching[0]
    assert Path(p.file).name == target.name
    if needle is not None:
        assert p.line == _line_of(target, needle.split()[0] if needle != "labels:" else needle), str(p)
    assert str(p).startswith(f"{p.file}:{p.line}:{p.column}: {option}: ")


def test_the_scans_cpu_is_not_shared_with_the_others(cellcopy: Path) -> None:
    cfg = cellcopy / "cell.yaml"
    _edit(cfg, "  cpu_affinity: auto ", "  cpu_affinity: [1] ")
    _edit(cfg, "  other_cpus: auto ", "  other_cpus: [0, 1] ")
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    (p,) = err.value.problems
    assert (p.option, p.line) == ("timing.other_cpus", _line_of(cfg, "other_cpus"))
    assert "must not share a CPU with cpu_affinity [1]" in p.rule


def test_all_errors_of_a_file_are_reported_at_once(cellcopy: Path) -> None:
    cfg = cellcopy / "cell.yaml"
    _edit(cfg, "scan_period_ms: 2.0", "scan_period_ms: -1")
    _edit(cfg, "unit: 10, profile", "unit: 999, profile")
    _edit(cfg, "forward: true", "forward: 3")
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    options = {p.option for p in err.value.problems}
    assert {"timing.scan_period_ms", "devices.encoder.unit", "belt.forward"} <= options


def test_missing_required_option_and_section(cellcopy: Path) -> None:
    cfg = cellcopy / "cell.yaml"
    _edit(cfg, "  speed_pct: 20.8 ", "  # speed_pct removed ")
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert any(p.option == "belt.speed_pct" and "required" in p.rule for p in err.value.problems)


def test_cell_check_command(cellcopy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cell.cli.main import main

    assert main(["check", "--config", str(cellcopy / "cell.yaml")]) == 0
    assert "recipes (7)" in capsys.readouterr().out
    _edit(cellcopy / "recipes" / "glass_bottle.yaml", "force_n: 20", "force_n: -5")
    assert main(["check", "--config", str(cellcopy / "cell.yaml")]) == 1
    errout = capsys.readouterr().err
    assert "glass_bottle.yaml:" in errout and "gripper.force_n" in errout


def test_a_wrong_device_kind_is_one_problem_not_a_cascade(cellcopy: Path) -> None:
    cfg = cellcopy / "cell.yaml"
    _edit(cfg, "robot:    {kind: robot,", "robot:    {kind: robto,")
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert [p.option for p in err.value.problems] == ["devices.robot.kind"], str(err.value)


def test_each_device_kind_has_its_own_typed_spec() -> None:
    from cell.config.devices import (CameraSpec, ConveyorSpec, EncoderSpec, GripperSpec, RobotSpec, SafetySpec,
                                     VacuumSpec)

    cfg = load_config(ROOT / "cell.yaml")
    types = {name: type(d) for name, d in cfg.devices.items()}
    assert types == {"encoder": EncoderSpec, "conveyor": ConveyorSpec, "gripper": GripperSpec,
                     "vacuum": VacuumSpec, "safety": SafetySpec, "robot": RobotSpec, "camera": CameraSpec}
    assert cfg.device(RobotSpec) is cfg.devices["robot"] and cfg.device(RobotSpec).poll_hz == 40.0
    enc, conv = cfg.devices["encoder"], cfg.devices["conveyor"]
    assert (enc.poll_s, enc.stale_s, conv.poll_s, conv.stale_s) == (0.0, 0.15, 0.04, 1.0)
    assert not hasattr(cfg.devices["robot"], "profile") and not hasattr(enc, "latency_ms")


def test_a_bin_or_home_out_of_the_robots_reach_is_refused_by_check_and_at_start(cellcopy: Path, capsys) -> None:
    from cell.cli.main import main
    from cell.engine.wiring import build_controller

    cfg = cellcopy / "cell.yaml"
    assert main(["check", "--config", str(cfg)]) == 0
    capsys.readouterr()
    # z is within the workspace range (the loader's own check passes); x is beyond the arms
    _edit(cfg, "{name: plastic,     at: [-473, 96, -810]}", "{name: plastic,     at: [-900, 96, -810]}")
    assert main(["check", "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert "cell.yaml:" in err and "bins[0].at" in err and "bin 'plastic' [-900, 96, -810]" in err
    assert "outside the robot's workspace" in err and "xy radius" in err
    with pytest.raises(ConfigError) as e:
        build_controller(load_config(cfg), None, synthetic=True)  # `cell run` / `cell demo`: no motion
    assert "bin 'plastic'" in str(e.value)
    _edit(cfg, "{name: plastic,     at: [-900, 96, -810]}", "{name: plastic,     at: [-473, 96, -810]}")
    _edit(cfg, "home: [0, 0, -790]", "home: [380, 300, -790]")  # the server's frame rule
    assert main(["check", "--config", str(cfg)]) == 1
    assert "home [380, 300, -790]" in capsys.readouterr().err


def test_a_pick_window_out_of_reach_for_a_tool_is_refused_by_check_and_at_start(cellcopy: Path, capsys) -> None:
    from cell.bench.simcalib import run_sim_calibration
    from cell.calib.calfile import write_calibration
    from cell.cli.main import main
    from cell.engine.wiring import build_controller
    from cell.sim.scenario import load_scenario

    cfg = cellcopy / "cell.yaml"
    cal = run_sim_calibration(load_scenario("paper-clean"), 101)
    _edit(cfg, "calibration: var/calibration.yaml", f"calibration: {cellcopy / 'calibration.yaml'}")
    write_calibration(cellcopy / "calibration.yaml", cal.calib)
    assert main(["check", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "pick window in reach" in out and "gripper" in out and "suction" in out
    # the cup's offset typed ten times too long: no carton or bag could ever be picked
    _edit(cfg, "offset_mm: [157, 0, -20]", "offset_mm: [1570, 0, -20]")
    assert main(["check", "--config", str(cfg)]) == 1
    captured = capsys.readouterr()
    assert "OK" not in captured.out  # nothing said fine before the refusal
    assert "tools.suction.offset_mm" in captured.err and "never pick bag, carton" in captured.err
    with pytest.raises(ConfigError):
        build_controller(load_config(cfg), cal.calib, synthetic=False)


def test_command_line_timing_overrides_carry_what_follows_from_them() -> None:
    from cell.config.timing import Timing, with_overrides

    t = with_overrides(Timing(), rt_priority=50, scan_period_ms=1.0)
    assert (t.rt_priority, t.io_rt_priority, t.scan_period_ms) == (50, 49, 1.0)
    assert t.spin_us <= 200.0 and t.spin_max_us <= 600.0  # the spin stays inside the shorter period
    with pytest.raises(ValueError, match="--rt must be 0..99"):
        with_overrides(Timing(), rt_priority=120)


@pytest.mark.parametrize("argv, words", [
    (["demo", "--rt", "120"], "argument --rt: must be 0..99"),
    (["demo", "--rt", "high"], "argument --rt: must be a whole number"),
    (["bench", "scan", "--period-ms", "0.1"], "argument --period-ms: must be 0.5..100 ms"),
])
def test_a_bad_timing_option_on_the_command_line_is_named(argv, words, capsys) -> None:
    from cell.cli.main import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2 and words in capsys.readouterr().err
