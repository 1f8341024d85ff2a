"""`cell bench sort --robots N`: a line of robots against its first robot alone, one invocation."""
from __future__ import annotations

import json

import pytest

from cell.cli.main import main


def _run(capsys, *extra: str) -> dict:  # noqa: ANN001
    rc = main(["bench", "sort", "--scenario", "dense", "--robots", "2", "--minutes", "0.75", "--json", *extra])
    assert rc == 0
    return json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))


def test_one_robot_stopped_mid_run_leaves_its_targets_to_the_other(capsys) -> None:  # noqa: ANN001
    d = _run(capsys, "--fault", "r1@20:estop", "--minutes", "0.6")
    one, line = d["one_robot"], d["line"]
    assert one["seed"] == line["seed"] and one["calibration"]["chain"] == line["calibration"]["chain"]
    assert line["line"]["robots"] == 2 and one["line"]["robots"] == 1
    # never two robots on one target, never a target picked twice
    assert line["line"]["assigned_twice"] == 0 and line["line"]["picked_twice"] == 0
    (stop,) = line["line"]["stopped"]
    assert stop["robot"] == "r1" and stop["reason"] == "estop" and stop["running"] == ["r2"]
    assert 19.9 < stop["t_s"] < 20.1
    r1, r2 = line["robots"]["r1"], line["robots"]["r2"]
    assert r1["last_ok_s"] is not None and r1["last_ok_s"] <= 20.1  # r1 sorted before its stop, not after
    assert r2["last_ok_s"] is not None and r2["last_ok_s"] > 25.0 and r2["successful"] > 0  # r2 sorts on
    assert line["state"] == "run" and line["fault"] is None
    assert line["purity"] == 1.0
    assert d["ratio"] == line["successful"] / one["successful"]


def test_without_degraded_running_one_robots_stop_stops_the_line(capsys) -> None:  # noqa: ANN001
    d = _run(capsys, "--fault", "r2@10:cut", "--line-stops", "--minutes", "0.25")
    line = d["line"]
    assert line["state"] == "fault" and line["fault"] == "device_lost"
    assert line["line"]["stopped"] == [] and not line["line"]["degraded"]


@pytest.mark.parametrize("argv, words", [
    (["--robots", "2", "--fault", "r3@10"], ["--fault", "r3@10", "r1, r2"]),
    (["--robots", "2", "--fault", "r2@soon"], ["ROBOT@SECONDS"]),
    (["--fault", "r1@10"], ["needs a line of robots"]),
    (["--robots", "2", "--spacing-mm", "500"], ["overlap", "750"]),
    (["--robots", "9"], ["--robots must be 1..8"]),
])
def test_bad_line_options_are_named(argv, words, capsys) -> None:  # noqa: ANN001
    assert main(["bench", "sort", "--minutes", "0.01", *argv]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, err


def test_the_demo_refuses_a_line_the_live_simulator_cannot_stand_before_calibrating() -> None:
    from dataclasses import replace
    from pathlib import Path

    from cell.cli.demo import even_spacing, run_demo
    from cell.config.loader import load_config
    from cell.config.robots import Line, replicate

    assert even_spacing((0.0, 1200.0, 2400.0)) == 1200.0
    cfg = replicate(load_config(Path(__file__).resolve().parents[3] / "cell.yaml"), 3)
    r1, r2, r3 = cfg.robots
    uneven = replace(cfg, line=Line((r1, r2, replace(r3, offset_mm=3000.0)), True))
    with pytest.raises(ValueError, match=r"offsets \[0.0, 1200.0, 3000.0\] mm.*evenly"):
        run_demo(uneven, "paper-clean", 1.0)
