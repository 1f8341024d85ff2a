"""Keeping a thread's lock-holding work out of the scan's window.

Threads of the cell's process that hold the interpreter lock (a bus transaction, a status
built for the web page, a metrics fold) delay a scan that wakes meanwhile.  The engine says
where its next window is (``ScanEngine.quiet_window``: from before its spin to a little past its
deadline); work that would run into it waits for its end instead.
"""
from __future__ import annotations

import time
from typing import Callable

QuietWindow = Callable[[], tuple[int, int, int]]  # (start, end, period) in monotonic ns


def wait_out_of_scan(quiet: QuietWindow | None, need_ns: int = 0,
                     sleep: Callable[[float], object] = time.sleep) -> bool:
    """Wait until work of about ``need_ns`` started now would end before the scan's next window;
    True if it waited.  Not when no work of that length fits between two windows (it would only
    wait for ever) or ``quiet`` is None."""
    if quiet is None:
        return False
    start, end, period = quiet()
    if need_ns + (end - start) > 0.8 * period:
        return False
    now = time.monotonic_ns()
    if start - need_ns < now < end:
        sleep((end - now) / 1e9)
        return True
    return False
