"""The ops parts on the real CellRuntime (the simulated plant in process): API commands reach the
scan, and systemd sees READY, watchdog pings while scans run, none while the scan is stuck."""
from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from cell.service.api import ApiServer, RuntimeHandler
from cell.service.client import ApiClient, CellRefused
from cell.config.loader import load_config
from cell.engine.runtime import CellRuntime
from cell.engine.wiring import build_controller
from cell.sim.plant_io import RealTimePlant
from cell.service.sdnotify import Notifier, WatchdogPinger

from ops_cell import OpsPlant
from ops_helpers import REPO, wait_until


class Datagrams:
    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.got: list[str] = []
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while not self.done.is_set():
            try:
                msg = self.sock.recv(4096).decode()
            except socket.timeout:
                continue
            with self.lock:
                self.got.append(msg)

    def snapshot(self) -> list[str]:
        with self.lock:
            return list(self.got)

    def close(self) -> None:
        self.done.set()
        self.thread.join(5)
        self.sock.close()


def test_runtime_api_and_watchdog(short_tmp, monkeypatch):
    dg = Datagrams(str(short_tmp / "notify"))
    monkeypatch.setenv("NOTIFY_SOCKET", str(short_tmp / "notify"))
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    monkeypatch.delenv("WATCHDOG_PID", raising=False)

    cfg = load_config(REPO / "cell.yaml")
    plant = OpsPlant(cfg)
    rt = CellRuntime(cfg, plant, build_controller(cfg, None, synthetic=True))
    notifier = Notifier()
    pinger = WatchdogPinger(notifier)
    first = threading.Event()

    def slack(_left_ns: int) -> None:
        if not first.is_set():
            first.set()
            notifier.ready("idle")
        pinger.poll(rt.healthy())

    rt.add_slack_hook(slack)
    srv = ApiServer(short_tmp / "c.sock", RuntimeHandler(rt, cfg))
    srv.start()
    scan = threading.Thread(target=rt.run, kwargs={"install_signals": False}, daemon=True)
    scan.start()
    try:
        wait_until(lambda: dg.snapshot().count("WATCHDOG=1") >= 3, what="three watchdog pings")
        assert dg.snapshot()[0] == "READY=1\nSTATUS=idle"

        with ApiClient(srv.socket_path, timeout=20) as cl:
            assert cl.call("status")["state"] == "idle"
            cl.call("jog", axis="x", delta=10)
            wait_until(lambda: cl.call("status")["devices"]["robot"]["x"] == 10.0, what="the jog move")
            cl.call("start")
            wait_until(lambda: cl.call("status")["state"] == "run", what="run")
            with pytest.raises(CellRefused, match="running"):
                cl.call("jog", axis="x", delta=10)

            plant.stall.set()
            assert plant.stalled.wait(20)
            before = len(dg.snapshot())
            time.sleep(0.5)  # ten ping intervals with the scan stuck
            assert "WATCHDOG=1" not in dg.snapshot()[before:]
            # the API still answers while the scan is stuck (its own thread)
            assert cl.call("status")["state"] == "run"
    finally:
        plant.release.set()
        rt.engine.request_stop()
        scan.join(20)
        srv.stop()
        notifier.close()
        dg.close()


def test_attach_ops_on_runtime(short_tmp, monkeypatch):
    import signal

    dg = Datagrams(str(short_tmp / "notify"))
    monkeypatch.setenv("NOTIFY_SOCKET", str(short_tmp / "notify"))
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    import dataclasses

    cfg = load_config(REPO / "cell.yaml")
    cfg = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, stats_db=short_tmp / "s.db"))
    rt = CellRuntime(cfg, RealTimePlant(cfg, robot_noise=False), build_controller(cfg, None, synthetic=True))
    old = signal.getsignal(signal.SIGHUP)
    from cell.service.api import attach_ops

    ops = attach_ops(rt, cfg, socket_path=short_tmp / "c.sock", check_s=0.05)
    scan = threading.Thread(target=rt.run, kwargs={"install_signals": False}, daemon=True)
    scan.start()
    try:
        wait_until(lambda: dg.snapshot().count("WATCHDOG=1") >= 2, what="watchdog pings")
        assert dg.snapshot()[0] == "READY=1\nSTATUS=idle"
        with ApiClient(short_tmp / "c.sock", timeout=20) as cl:
            with pytest.raises(CellRefused, match="calibrate refused: not calibrating"):
                cl.call("calibrate", action="touch", n=1)  # out of order: step refuses it
            wait_until(lambda: "not calibrating" in
                       (cl.call("status")["last_refusal"] or {}).get("reason", ""),
                       what="the refusal from step in the status")
            cl.call("start")
            stats = cl.call("stats")  # from the statistics database (empty here)
            assert stats["attempted"] == 0 and "by_category" in stats
        wait_until(lambda: "STATUS=run" in dg.snapshot(), what="STATUS=run")
    finally:
        rt.engine.request_stop()
        scan.join(20)
        ops.close()
        signal.signal(signal.SIGHUP, old)
        try:
            wait_until(lambda: "STOPPING=1\nSTATUS=stopped" in dg.snapshot(), what="STOPPING")
        finally:
            dg.close()
    assert dg.snapshot()[-1] == "STOPPING=1\nSTATUS=stopped"
    assert not (short_tmp / "c.sock").exists()


SERVICE = """
import sys
from cell.service.api import attach_ops
from cell.config.loader import load_config
from cell.engine.runtime import CellRuntime
from cell.engine.wiring import build_controller
from cell.sim.plant_io import RealTimePlant
cfg = load_config(sys.argv[1])
rt = CellRuntime(cfg, RealTimePlant(cfg, robot_noise=False), build_controller(cfg, None, synthetic=True))
ops = attach_ops(rt, cfg, socket_path=None if sys.argv[2] == "-" else sys.argv[2], check_s=0.05)
try:
    rt.run()
finally:
    ops.close("stopped")
"""


def test_service_process_sigterm_mid_pick(short_tmp):
    """A separate process as systemd runs it: READY, `start`, SIGTERM during a pick →
    STOPPING=1, clean exit, socket removed."""
    import os
    import signal
    import subprocess
    import sys

    dg = Datagrams(str(short_tmp / "notify"))
    sock = short_tmp / "c.sock"
    env = dict(os.environ, NOTIFY_SOCKET=str(short_tmp / "notify"), WATCHDOG_USEC="200000",
               PYTHONPATH=str(REPO), CELL_SOCKET=str(sock))  # as the unit file sets it
    env.pop("WATCHDOG_PID", None)
    log = open(short_tmp / "log", "w")  # a file, not a pipe: a full pipe would block the cell
    proc = subprocess.Popen([sys.executable, "-c", SERVICE, str(REPO / "cell.yaml"), "-"],
                            env=env, cwd=short_tmp, stdout=log, stderr=log)
    try:
        wait_until(lambda: any(m.startswith("READY=1") for m in dg.snapshot()), timeout=60,
                   what="READY=1")
        with ApiClient(sock, timeout=20) as cl:
            cl.call("start")
            wait_until(lambda: cl.call("status").get("pick") not in (None, "idle"), timeout=60,
                       what="a pick in progress")
        # the real `cell` command finds the service through $CELL_SOCKET
        r = subprocess.run([sys.executable, "-m", "cell.cli.main", "status", "--json"], env=env,
                           cwd=short_tmp, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)
        assert st["state"] == "run" and {"fault", "scan", "devices"} <= set(st)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
        assert rc == 0, (short_tmp / "log").read_text()
        wait_until(lambda: "STOPPING=1\nSTATUS=stopped" in dg.snapshot(), what="STOPPING=1")
        assert "WATCHDOG=1" in dg.snapshot()
        assert not sock.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        log.close()
        dg.close()
