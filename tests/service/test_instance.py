"""One cell per socket: a second `cell run` refuses with one line; a killed cell leaves no lock."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from cell.service.instance import AlreadyRunning, hold_instance_lock


def test_the_lock_is_held_once_and_dies_with_its_process(tmp_path: Path) -> None:
    sock = tmp_path / "run" / "cell.sock"
    held = hold_instance_lock(sock)
    try:
        try:
            hold_instance_lock(sock)  # a second open file description: flock refuses it
        except AlreadyRunning as e:
            msg = str(e)
        else:
            raise AssertionError("the second lock was granted")
        assert f"pid {os.getpid()}" in msg and str(sock) in msg and "cell stop" in msg and "\n" not in msg
    finally:
        held.close()
    # a process that holds it and is killed: the kernel releases it
    code = f"from cell.service.instance import hold_instance_lock as h; import time; f = h({str(sock)!r}); " \
           "print('held', flush=True); time.sleep(60)"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held"
        try:
            hold_instance_lock(sock)
            raise AssertionError("granted while the other process holds it")
        except AlreadyRunning as e:
            assert f"pid {p.pid}" in str(e)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    hold_instance_lock(sock).close()  # free again, no stale lock to clean


def test_a_second_cell_run_refuses_with_one_line(tmp_path: Path) -> None:
    from cell.cli.main import main

    root = Path(__file__).resolve().parents[2]
    text = (root / "cell.yaml").read_text().replace("socket: var/cell.sock", f"socket: {tmp_path / 'cell.sock'}")
    (tmp_path / "cell.yaml").write_text(text)
    import shutil
    shutil.copytree(root / "recipes", tmp_path / "recipes")
    held = hold_instance_lock(tmp_path / "cell.sock")  # the first cell
    try:
        r = subprocess.run([sys.executable, "-m", "cell", "run", "--simio", "--seconds", "1",
                            "--config", str(tmp_path / "cell.yaml")], capture_output=True, text=True,
                           timeout=120, cwd=tmp_path)
    finally:
        held.close()
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("cell run: another cell is already running"), r.stderr
    assert "Traceback" not in r.stderr
