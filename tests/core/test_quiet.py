"""Work that holds the interpreter lock waits out the scan's window (cell.core.quiet)."""
import time

from cell.core.quiet import wait_out_of_scan


def _window(start_in_ns: int, length_ns: int, period_ns: int = 2_000_000):
    now = time.monotonic_ns()
    return lambda: (now + start_in_ns, now + start_in_ns + length_ns, period_ns)


def test_work_that_would_run_into_the_window_waits_for_its_end() -> None:
    slept: list[float] = []
    assert wait_out_of_scan(_window(100_000, 400_000), need_ns=300_000, sleep=slept.append)
    assert 0.0003 < slept[0] <= 0.0005  # to the end of the window, not more


def test_work_that_fits_before_the_window_goes_at_once() -> None:
    slept: list[float] = []
    assert not wait_out_of_scan(_window(900_000, 400_000), need_ns=300_000, sleep=slept.append)
    assert not wait_out_of_scan(None, need_ns=300_000, sleep=slept.append)
    assert slept == []


def test_work_too_long_to_fit_between_two_windows_never_waits() -> None:
    slept: list[float] = []
    assert not wait_out_of_scan(_window(0, 400_000), need_ns=1_500_000, sleep=slept.append)
    assert slept == []
