"""`cell calibrate guide` as a real process, driving the real controller (the simulated plant
in process) through the three steps; the test plays the operator: it jogs the robot onto the
markers of a board whose true pose it knows, and types the keys."""
from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from cell.service.api import attach_ops
from cell.service.client import ApiClient
from cell.calib.board import BoardSpec
from cell.calib.touches import read_touch_log
from cell.config.loader import load_config
from cell.engine.runtime import CellRuntime
from cell.engine.wiring import build_controller
from cell.sim.plant_io import RealTimePlant

from ops_cell import WATCHDOG_MS
from ops_helpers import REPO, wait_until

OFFSET = np.array([-150.0, -50.0, -950.0])  # true board pose at the upstream line (robot frame)


class Lines:
    def __init__(self, proc: subprocess.Popen[str]):
        self.proc = proc
        self.lines: list[str] = []
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def done(self) -> None:
        self.thread.join(10)  # the reader ends at EOF, once the process is gone
        assert self.proc.stdout is not None
        self.proc.stdout.close()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self.lock:
                self.lines.append(line.rstrip("\n"))

    def text(self) -> str:
        with self.lock:
            return "\n".join(self.lines)

    def type(self, key: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(key + "\n")
        self.proc.stdin.flush()


def robot_at(cl: ApiClient) -> np.ndarray:
    r = cl.call("status")["devices"]["robot"]
    return np.array([r["x"], r["y"], r["z"]])


def jog_to(cl: ApiClient, target: np.ndarray) -> None:
    for i, axis in enumerate("xyz"):
        while True:
            left = target[i] - robot_at(cl)[i]
            if abs(left) < 1e-9:
                break
            step = float(np.clip(left, -100.0, 100.0))
            goal = robot_at(cl)[i] + step
            cl.call("jog", axis=axis, delta=step)
            wait_until(lambda: abs(robot_at(cl)[i] - goal) < 1e-9, what=f"the robot at {axis}={goal}")


def run_belt(cl: ApiClient, seconds: float) -> None:
    cl.call("jog", belt="forward")
    time.sleep(seconds)
    cl.call("jog", belt="stop")
    last = None
    while last != cl.call("status")["devices"]["encoder"]["count"]:  # until the count stands still
        last = cl.call("status")["devices"]["encoder"]["count"]
        time.sleep(0.05)


@pytest.fixture
def live_cell(short_tmp):
    cfg = load_config(REPO / "cell.yaml")
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, watchdog_ms=WATCHDOG_MS))
    rt = CellRuntime(cfg, RealTimePlant(cfg, robot_noise=False), build_controller(cfg, None, synthetic=True))
    old = signal.getsignal(signal.SIGHUP)
    ops = attach_ops(rt, cfg, socket_path=short_tmp / "c.sock", sighup=False, watch_recipes=False)
    scan = threading.Thread(target=rt.run, kwargs={"install_signals": False}, daemon=True)
    scan.start()
    yield cfg, short_tmp / "c.sock"
    rt.engine.request_stop()
    scan.join(20)
    ops.close()
    signal.signal(signal.SIGHUP, old)


def test_guide_three_steps_with_a_redone_touch(live_cell, short_tmp):
    cfg, sock = live_cell
    out = short_tmp / "touches.yaml"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli.main", "calibrate", "guide",
                             "--socket", str(sock), "--out", str(out)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, cwd=short_tmp)
    g = Lines(proc)
    markers = BoardSpec().marker_points()
    try:
        _drive(g, proc, sock, cfg, markers)
    except AssertionError as e:
        raise AssertionError(f"{e}\n--- guide output ---\n{g.text()}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        proc.stdin.close()
        g.done()
    text = g.text()
    assert "upstream touches check: FAILED" in text
    assert "touch residuals:" in text and "good.  Store it with: cell calibrate solve" in text
    log = read_touch_log(out)
    np.testing.assert_allclose(log.upstream, OFFSET + markers, atol=1e-6)
    assert log.e2 > log.e1 > log.e0


def _drive(g: Lines, proc: subprocess.Popen[str], sock, cfg, markers) -> None:
    if True:
        with ApiClient(sock, timeout=20) as cl:
            wait_until(lambda: "Step 1 of 3" in g.text() or proc.poll() is not None, what="step 1")
            assert proc.poll() is None, g.text()
            g.type("3")  # out of order: the controller refuses, the guide says so
            wait_until(lambda: "refused: unknown calibration action 'touch:3'" in g.text(),
                       what="the refusal of a touch in step 1")
            g.type("c")
            wait_until(lambda: "photos captured: 1" in g.text(), what="a capture")
            g.type("n")
            wait_until(lambda: "Step 2 of 3" in g.text(), what="step 2")
            run_belt(cl, 0.4)  # camera → upstream line
            for n in (1, 2, 3, 4):
                p = OFFSET + markers[n - 1] + (np.array([0.0, 6.0, 0.0]) if n == 3 else 0.0)
                jog_to(cl, p)
                g.type(str(n))
                wait_until(lambda: f"upstream touches done: [{', '.join(map(str, range(1, n + 1)))}]"
                           in g.text(), what=f"touch {n}")
            wait_until(lambda: "redo touch 3" in g.text(), what="the live check naming touch 3")
            jog_to(cl, OFFSET + markers[2])  # redo it properly
            g.type("3")
            wait_until(lambda: "upstream touches check: ok" in g.text(), what="the check passing")
            g.type("n")
            wait_until(lambda: "Step 3 of 3" in g.text(), what="step 3")
            e1 = cl.call("status")["devices"]["encoder"]["count"]
            run_belt(cl, 1.0)  # upstream → downstream line
            shift = (cl.call("status")["devices"]["encoder"]["count"] - e1) / cfg.belt.counts_per_mm
            assert shift > 50
            for n in (1, 2, 3, 4):
                jog_to(cl, OFFSET + markers[n - 1] + np.array([shift, 0.0, 0.0]))
                g.type(str(n))
                wait_until(lambda: f"downstream touches done: [{', '.join(map(str, range(1, n + 1)))}]"
                           in g.text(), what=f"downstream touch {n}")
            g.type("n")
            assert proc.wait(60) == 0, g.text()
