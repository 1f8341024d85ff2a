"""Helpers: the live simulator as a real subprocess, read its JSON line, stop it with SIGTERM."""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from pathlib import Path
from typing import Callable, Iterator

import pytest

from tests.waiting import wait_until as _wait_until

ROOT = Path(__file__).resolve().parents[3]


def wait_until(pred: Callable[[], object], timeout: float = 8.0) -> object:
    return _wait_until(pred, timeout)  # live processes start slower: 8 s


class SimProcess:
    def __init__(self, args: list[str]):
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen([sys.executable, "-m", "cell.cli.sim_live", *args], cwd=ROOT, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def first_line(self, timeout: float = 30.0) -> str:
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            self.kill()
            raise AssertionError("the simulator printed nothing")
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise AssertionError(f"the simulator exited (rc {self.proc.wait()}): {err}")
        return line

    def terminate(self, timeout: float = 15.0) -> tuple[int, str, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=5)


@pytest.fixture
def sim_process() -> Iterator[Callable[[list[str]], SimProcess]]:
    procs: list[SimProcess] = []

    def start(args: list[str]) -> SimProcess:
        p = SimProcess(args)
        procs.append(p)
        return p
    yield start
    for p in procs:
        p.kill()
