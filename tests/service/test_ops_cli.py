"""`cell status|start|stop|reset|recipes` as real processes against the API server."""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys

import pytest

from cell.cli.ops import _DEVICE_SUMMARY, format_status, register
from cell.core.image import CommandKind, Health
from cell.fsm.cell_machine import FAULT_ADVICE, FaultReason
from cell.service.client import ApiClient

from ops_helpers import REPO, wait_until


def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    e = dict(os.environ, PYTHONPATH=str(REPO))
    e.pop("CELL_SOCKET", None)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "cell.cli.main", *args], capture_output=True,
                          text=True, env=e, cwd=REPO, timeout=60)


def lines_of(text: str, start: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(start)]


def test_status_human_and_json(server, cell):
    cell.runtime.submit(CommandKind.START)
    wait_until(lambda: cell.state() == "run", what="run")
    cell.plant.health["encoder"] = Health.OFFLINE  # the encoder's bus goes quiet while sorting
    wait_until(lambda: cell.state() == "fault", what="the fault")
    r = run("status", "--socket", str(server.socket_path))
    assert r.returncode == 0, r.stderr
    advice = FAULT_ADVICE[FaultReason.DEVICE_LOST]
    assert f"state: fault    FAULT: device_lost: encoder is offline — {advice}\n" in r.stdout
    (scan,) = lines_of(r.stdout, "scan: ")
    assert scan.split()[1:4] == ["period_ms", "5", "cycles"] and "overruns" in scan.split()
    assert lines_of(r.stdout, "  robot     ok ") and lines_of(r.stdout, "  encoder   offline ")
    assert f"targets: {cell.runtime.ctl.planner.target_count()}" in r.stdout
    assert lines_of(r.stdout, "last picks: ")
    r = run("status", "--json", "--socket", str(server.socket_path))
    assert r.returncode == 0
    obj = json.loads(r.stdout)
    assert {"state", "fault", "scan", "devices"} <= set(obj)
    assert obj["fault"] == {"reason": "device_lost", "detail": "encoder is offline", "advice": advice}
    assert obj["devices"]["robot"]["health"] == "ok" and obj["devices"]["encoder"]["health"] == "offline"


def test_status_shows_the_robot_position_power_and_fault(server, cell):
    """`cell status` against the running cell: the device lines carry what the devices report."""
    def status() -> str:
        r = run("status", "--socket", str(server.socket_path))
        assert r.returncode == 0, r.stderr
        return r.stdout

    def robot_line(text: str) -> str:
        (line,) = lines_of(text, "  robot     ")
        return line

    text = status()
    assert text.startswith("state: idle    no fault\n")
    assert robot_line(text).split()[1:12] == ["ok", "x", "0", "y", "0", "z", "-790", "r", "0", "moving", "False"]
    assert "powered True" in robot_line(text)
    with ApiClient(server.socket_path, timeout=20) as cl:
        cl.call("jog", axis="x", delta=12.5)
        wait_until(lambda: cell.robot() == (12.5, 0.0, -790.0, 0.0), what="the x jog")
        cl.call("jog", axis="z", delta=-20)  # a jog moves from where the robot is
        wait_until(lambda: cell.robot() == (12.5, 0.0, -810.0, 0.0), what="the z jog")
    cell.plant.powered = False
    cell.plant.estop = True
    wait_until(lambda: cell.state() == "fault", what="the e-stop fault")
    text = status()
    advice = FAULT_ADVICE[FaultReason.ESTOP]
    assert text.startswith(f"state: fault    FAULT: estop: emergency stop pressed — {advice}\n")
    assert robot_line(text).split()[1:10] == ["ok", "x", "12.5", "y", "0", "z", "-810", "r", "0"]
    assert "powered False" in robot_line(text)
    assert "estop True" in lines_of(text, "  safety    ")[0]


def test_status_summary_reads_fields_the_status_has(cell):
    devices = cell.handler.status()["devices"]
    for name, keys in _DEVICE_SUMMARY.items():
        assert set(keys) <= set(devices[name]), name


def test_start_stop_reset(server, cell):
    """Each returns once the controller has answered: 0 with what it did, 1 with why not."""
    sock = ("--socket", str(server.socket_path))

    def ok(verb: str, said: str) -> None:
        r = run(verb, *sock)
        assert r.returncode == 0 and r.stdout == f"{verb}: {said}\n", (r.stdout, r.stderr)

    def refused(verb: str, why: str) -> None:
        r = run(verb, *sock)
        assert r.returncode == 1 and r.stdout == "", r.stdout
        assert r.stderr == f"cell {verb}: {verb} refused: {why}\n", r.stderr

    ok("start", "the cell is running")
    assert cell.state() == "run"
    refused("reset", "the cell is not in fault (run); nothing to reset")
    ok("stop", "the cell is idle")
    assert cell.state() == "idle"
    ok("stop", "the cell is not running (idle); nothing to stop")
    cell.plant.health["encoder"] = Health.OFFLINE
    refused("start", "encoder is offline; the cell is in fault now")
    assert cell.state() == "fault"
    refused("start", "the cell is in fault (device_lost: encoder is offline); clear the cause, "
                     "then `cell reset`")
    refused("reset", "the fault's cause is still present (device_lost: encoder is offline)")
    del cell.plant.health["encoder"]
    ok("reset", "fault cleared: the cell is idle")
    assert cell.state() == "idle"
    K = CommandKind
    assert [c.kind for c in cell.commands] == [K.START, K.RESET, K.STOP, K.STOP, K.START, K.START,
                                               K.RESET, K.RESET]


def test_recipes_check_and_reload(server, cell):
    def reloads() -> int:
        return sum(c.kind is CommandKind.RELOAD for c in cell.commands)

    categories = ", ".join(r.category for r in cell.cfg.recipes)
    r = run("recipes", "check", "--socket", str(server.socket_path))
    assert r.returncode == 0 and f"recipes valid: {categories}" in r.stdout
    r = run("recipes", "reload", "--socket", str(server.socket_path))
    assert r.returncode == 0 and "reloaded" in r.stdout and reloads() == 1
    bad = cell.cfg.paths.recipes / "glass_bottle.yaml"
    bad.write_text(bad.read_text().replace("force_n: 20,", "force_n: 250,"))
    r = run("recipes", "check", "--socket", str(server.socket_path))
    assert r.returncode == 1 and re.search(r"recipes/glass_bottle\.yaml:\d+:\d+: .*force_n", r.stdout), r.stdout
    r = run("recipes", "reload", "--socket", str(server.socket_path))
    assert r.returncode == 1 and "old recipes stay in use" in r.stderr
    assert reloads() == 1


def test_not_running(short_tmp):
    r = run("status", "--socket", str(short_tmp / "cell.sock"))
    assert r.returncode == 3
    assert f"no cell is listening on {short_tmp / 'cell.sock'}" in r.stderr
    assert "systemctl status cell" in r.stderr


def test_socket_from_env_and_config(server, cell, short_tmp):
    # CELL_SOCKET overrides the configuration
    cfg = short_tmp / "cell.yaml"
    cfg.write_text(f"paths:\n  socket: {short_tmp / 'elsewhere.sock'}\n")
    r = run("start", env={"CELL_SOCKET": str(server.socket_path), "CELL_CONFIG": str(cfg)})
    assert r.returncode == 0, r.stderr
    # the configuration's api.socket, when nothing overrides it
    cfg.write_text(f"paths:\n  socket: {server.socket_path}\n")
    r = run("stop", env={"CELL_CONFIG": str(cfg)})
    assert r.returncode == 0, r.stderr
    # relative to the configuration's folder, given with --config
    sub = server.socket_path.parent
    (sub / "cell.yaml").write_text(f"paths:\n  socket: {server.socket_path.name}\n")
    r = run("status", "--config", str(sub / "cell.yaml"))
    assert r.returncode == 0, r.stderr
    # --socket beats both
    r = run("reset", "--socket", str(short_tmp / "nothing.sock"),
            env={"CELL_SOCKET": str(server.socket_path)})
    assert r.returncode == 3
    assert [c.kind for c in cell.commands] == [CommandKind.START, CommandKind.STOP]


def test_register_wires_subcommands():
    parser = argparse.ArgumentParser(prog="cell")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    for argv in (["status", "--json"], ["start"], ["stop"], ["reset"], ["recipes", "check"],
                 ["recipes", "reload"], ["jog", "--socket", "/tmp/x.sock"]):
        args = parser.parse_args(argv)
        assert callable(args.func)
    with pytest.raises(SystemExit):
        parser.parse_args(["recipes", "delete"])


def test_format_status_of_the_real_status(cell):
    cell.runtime.submit(CommandKind.START)
    wait_until(lambda: cell.state() == "run", what="run")
    cell.plant.last_error = "connect: connection refused"
    cell.plant.health["robot"] = Health.OFFLINE
    wait_until(lambda: cell.state() == "fault", what="the fault")
    text = format_status(cell.handler.status())
    advice = FAULT_ADVICE[FaultReason.DEVICE_LOST]
    assert f"FAULT: device_lost: robot is offline (connect: connection refused) — {advice}" in text
    assert f"targets: {cell.runtime.ctl.planner.target_count()}" in text
    assert f"picks_ok: {cell.runtime.ctl.picks_ok}" in text and "calibrated: True" in text
    assert "robot     offline" in text and "last_error connect: connection refused" in text
    assert "last_refusal" not in text  # nothing refused: the empty parts are left out


def test_format_status_tolerates_sparse_replies():
    text = format_status({"state": "idle"})
    assert text.startswith("state: idle    no fault")
    text = format_status({"state": "run", "devices": {"robot": "odd"}, "calibration": {"step": 2}})
    assert "robot" in text and "calibration: step 2" in text
