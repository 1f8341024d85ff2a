"""SIGTERM during a pick, live: `cell sim run` (world, peers, frames) + `cell run --sim`.

The cell calibrates itself in the simulator first (the three HECE-IC steps), then sorts
through its real drivers and vision worker.  When a pick is under way the service gets
SIGTERM: it must exit within `timing.shutdown_ms`, leave the robot halted and the valve
closed, and leave an intact statistics database.
"""
from __future__ import annotations

import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path


from cell.service.client import ApiClient

from live_cell import start_sim, write_live_config


def _robot_position(host: str, port: int) -> tuple[float, ...]:
    with socket.create_connection((host, port), timeout=2.0) as s:
        s.sendall(b"<R:p>")
        data = b""
        while not data.endswith(b">"):
            data += s.recv(4096)
    nums = re.findall(r"-?\d+\.?\d*", data.decode().split("Position:")[1])
    return tuple(float(v) for v in nums[:3])


def test_sigterm_mid_pick_halts_closes_valve_and_keeps_the_database(tmp_path: Path) -> None:
    sim, addr = start_sim()
    run = None
    try:
        rhost, rport = addr["robot"].rsplit(":", 1)
        mhost, mport = addr["modbus"].rsplit(":", 1)
        write_live_config(tmp_path, addr)
        sock = tmp_path / "cell.sock"
        run = subprocess.Popen([sys.executable, "-m", "cell.cli.main", "run", "--sim", "--start",
                                "--config", str(tmp_path / "cell.yaml")], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, cwd=tmp_path)
        client = ApiClient(str(sock), timeout=2.0)
        end = time.monotonic() + 120.0
        state = {}
        while time.monotonic() < end:
            try:
                state = client.call("status")
            except Exception:  # noqa: BLE001 - starting
                time.sleep(0.2)
                continue
            if state.get("pick") in ("descend", "grasp", "verify", "lift", "place") and state["picks_ok"] >= 1:
                break
            time.sleep(0.05)
        assert state.get("pick") not in (None, "idle"), f"no pick under way: {state.get('state')} {state.get('fault')}"
        t0 = time.monotonic()
        run.send_signal(signal.SIGTERM)
        rc = run.wait(timeout=30)
        took_ms = (time.monotonic() - t0) * 1e3
        assert rc == 0
        assert took_ms < 2000 + 1500  # shutdown_ms of cell.yaml, plus interpreter exit on a loaded host
        p1 = _robot_position(rhost, int(rport))
        time.sleep(0.3)
        p2 = _robot_position(rhost, int(rport))
        assert max(abs(a - b) for a, b in zip(p1, p2)) < 0.5  # halted (±0.1 mm repeatability noise)
        from pymodbus.client import ModbusTcpClient

        from cell.sim.plant_devices import DIRECT_OUTPUTS, VALVE_OUTPUT_BIT

        c = ModbusTcpClient(mhost, port=int(mport), timeout=1.0)
        assert c.connect()
        try:  # the simulated RM-Axis' direct output the valve hangs on (int32, high word first)
            hi, lo = c.read_holding_registers(DIRECT_OUTPUTS, count=2, device_id=2).registers
            assert not (hi << 16 | lo) >> VALVE_OUTPUT_BIT & 1
        finally:
            c.close()
        db = sqlite3.connect(tmp_path / "stats.db")
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert db.execute("SELECT COUNT(*) FROM picks WHERE result = 'ok'").fetchone()[0] >= 1
    finally:
        for p in (run, sim):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
