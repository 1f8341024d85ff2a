"""Polling for tests on a shared, noisy machine: a generous timeout, never a timing assertion."""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(pred: Callable[[], T], timeout: float = 5.0, step: float = 0.005) -> T:
    """Call ``pred`` until it returns something true or ``timeout`` s pass; its last value."""
    end = time.monotonic() + timeout
    while True:
        v = pred()
        if v or time.monotonic() > end:
            return v
        time.sleep(step)
