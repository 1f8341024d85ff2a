"""SIGTERM while a device will not let go: the cell still exits by timing.shutdown_ms."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_CELL = """
import sys, time
from dataclasses import replace
from cell.config.loader import load_config
from cell.engine.runtime import CellRuntime
from cell.engine.wiring import build_controller
from cell.sim.plant_io import RealTimePlant

cfg = load_config(sys.argv[1])
cfg = replace(cfg, timing=replace(cfg.timing, shutdown_ms=600.0))


class FrozenClose(RealTimePlant):
    def safe(self):
        super().safe()
        print("safe outputs written", flush=True)

    def close(self):  # a bus thread stuck on a peer that stopped answering
        time.sleep(120)


rt = CellRuntime(cfg, FrozenClose(cfg), build_controller(cfg, None, synthetic=True))
print("ready", flush=True)
rt.run()
"""


def test_sigterm_with_a_device_that_never_closes_exits_at_the_deadline_outputs_safe() -> None:
    p = subprocess.Popen([sys.executable, "-c", _CELL, str(ROOT / "cell.yaml")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        time.sleep(0.5)  # some scans
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=60)  # without the deadline: the 120 s close
    finally:
        if p.poll() is None:
            p.kill()
    err = p.stderr.read() if p.stderr else ""
    out = p.stdout.read() if p.stdout else ""
    assert rc == 0, err[-2000:]
    assert "safe outputs written" in out  # before the deadline cut the close short
    assert "cell.shutdown_overdue" in out + err and "outputs were made safe" in out + err
    assert "Traceback" not in err
