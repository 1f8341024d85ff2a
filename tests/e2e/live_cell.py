"""The calibrated live cell of the end-to-end tests: `cell sim run` (world, device peers, camera
frames on loopback) and a cell.yaml in a temporary folder pointing at it."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def start_sim(scenario: str = "paper-clean") -> tuple[subprocess.Popen[str], dict[str, Any]]:
    """`cell sim run` on free ports; its addresses (robot, modbus, frames)."""
    sim = subprocess.Popen([sys.executable, "-m", "cell.cli.sim_live", "run", "--json", "--no-rtu",
                            "--scenario", scenario, "--robot-port", "0", "--modbus-port", "0",
                            "--frame-port", "0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert sim.stdout is not None
    return sim, json.loads(sim.stdout.readline())


def write_live_config(tmp: Path, addr: dict[str, Any], *, scenario: str = "paper-clean",
                      web_port: int = 0, token_file: Path | None = None) -> Path:
    """cell.yaml in ``tmp`` for the simulator at ``addr``, calibrated in the simulator first (the
    three HECE-IC steps); recipes, socket, statistics and the page's port of its own."""
    from cell.bench.simcalib import run_sim_calibration
    from cell.calib.calfile import write_calibration
    from cell.sim.scenario import load_scenario

    cal = run_sim_calibration(load_scenario(scenario), 101)
    write_calibration(tmp / "calibration.yaml", cal.calib)
    shutil.copytree(ROOT / "recipes", tmp / "recipes")
    text = (ROOT / "cell.yaml").read_text()
    ports = {key: str(addr[name]).rsplit(":", 1)[1]
             for key, name in (("modbus_port", "modbus"), ("robot_port", "robot"), ("frame_port", "frames"))}
    for key, val in ports.items():
        text = re.sub(rf"  {key}: \d+", f"  {key}: {val}", text)
    text = text.replace("socket: var/cell.sock", f"socket: {tmp / 'cell.sock'}")
    text = text.replace("calibration: var/calibration.yaml", f"calibration: {tmp / 'calibration.yaml'}")
    text = text.replace("stats_db: var/stats.db", f"stats_db: {tmp / 'stats.db'}")
    text = re.sub(r"  port: 8470", f"  port: {web_port}", text)  # 0: any free port, never a clash
    if token_file is not None:
        text = text.replace('token_file: ""', f"token_file: {token_file}")
    (tmp / "cell.yaml").write_text(text)
    return tmp / "cell.yaml"
