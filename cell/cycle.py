"""The scan engine: fixed period, absolute deadlines, read → step → write, statistics, watchdog.

Deadlines are absolute (``next += period``); the engine sleeps to just before the deadline and
spins the rest (``spin_ns``, 120 µs by default).  With ``spin_max_ns`` the spin follows the host:
as long as its sleeps overshoot (p99 of the last 512), up to that limit — a virtual CPU that went
idle may be woken a millisecond late, one that spins is already running at the deadline.  An
optional ``probe`` (``cell.engine.lateness``) sees every scan start and end.
An overrun skips the missed periods and counts them (ros2_control style) instead of running
catch-up scans.  A watchdog thread notices a scan that has not finished within the limit and
calls ``on_stall`` (which puts the outputs into a safe state through the drivers) — the next
scan sees the trip as an input and faults the cell.  Garbage collection is frozen after
start-up and generation 0 is collected only when a scan leaves enough slack.
"""
from __future__ import annotations

import ctypes
import gc
import os
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Protocol

import numpy as np

from cell.core.image import InputImage, OutputImage

ReadFn = Callable[[], InputImage]
StepFn = Callable[[InputImage, int], OutputImage]
WriteFn = Callable[[OutputImage], None]


class Probe(Protocol):
    """Optional diagnostics around each scan (``cell.engine.lateness.LatenessProbe``)."""

    def start(self) -> None: ...

    period_ns: int

    def scan_started(self, lateness_ns: int, previous_overran: bool) -> None: ...

    def end_of_scan(self) -> None: ...

_PR_SET_TIMERSLACK = 29
_SPIN_NS = 120_000  # spin this close to the deadline instead of trusting the sleep


@dataclass(frozen=True)
class Percentiles:
    p50: float
    p99: float
    p999: float
    max: float


@dataclass(frozen=True)
class ScanStatistics:
    period_ms: float
    cycles: int
    overruns: int  # scans skipped because a deadline was missed by a whole period or more
    overrun_rate: float
    lateness_us: Percentiles
    scan_us: Percentiles
    wake_us: Percentiles  # time from the end of the sleep to the deadline (spin length)
    watchdog_trips: int
    # how the overruns came: in how many stalls, the longest (one 100 ms host stall skips 50
    # periods; 50 separate late scans point at the step or the load instead)
    overrun_events: int = 0
    longest_stall_ms: float = 0.0
    spin_us: float = 0.0  # how long the engine spins before each deadline now (it adapts)

    def as_dict(self) -> dict[str, object]:
        return {
            "period_ms": self.period_ms, "cycles": self.cycles, "overruns": self.overruns,
            "overrun_rate": self.overrun_rate,
            "lateness_us": {"p50": self.lateness_us.p50, "p99": self.lateness_us.p99,
                            "p999": self.lateness_us.p999, "max": self.lateness_us.max},
            "scan_us": {"p50": self.scan_us.p50, "p99": self.scan_us.p99, "max": self.scan_us.max},
            "watchdog_trips": self.watchdog_trips, "overrun_events": self.overrun_events,
            "longest_stall_ms": self.longest_stall_ms, "spin_us": self.spin_us,
        }


class RollingStats:
    """Lateness and scan duration of the last ``window`` scans (preallocated, no allocation per scan)."""

    def __init__(self, window: int, period_ns: int):
        self.window = window
        self.period_ns = period_ns
        self.lateness = np.zeros(window, dtype=np.int64)
        self.duration = np.zeros(window, dtype=np.int64)
        self.wake = np.zeros(window, dtype=np.int64)
        self.n = 0
        self.overruns = 0
        self.overrun_events = 0
        self.longest_stall_ns = 0
        self.watchdog_trips = 0
        self.max_lateness = 0
        self.max_duration = 0

    def add(self, lateness_ns: int, duration_ns: int, wake_ns: int) -> None:
        i = self.n % self.window
        self.lateness[i] = lateness_ns
        self.duration[i] = duration_ns
        self.wake[i] = wake_ns
        self.n += 1
        if lateness_ns > self.max_lateness:
            self.max_lateness = lateness_ns
        if duration_ns > self.max_duration:
            self.max_duration = duration_ns

    def snapshot(self, all_time_max: bool = True) -> ScanStatistics:
        k = min(self.n, self.window)

        # one sort per series, on the integers (faster than numpy's percentile or a multi-point
        # partition): each numpy call holds the interpreter lock, and the status is read from
        # other threads while the scan runs
        ranks = np.array([50.0, 99.0, 99.9]) / 100.0 * (k - 1) if k else np.zeros(3)
        lo = np.floor(ranks).astype(np.intp)
        hi = np.minimum(lo + 1, max(k - 1, 0))
        frac = ranks - lo

        def pct(a: np.ndarray, mx: int) -> Percentiles:
            if k == 0:
                return Percentiles(0.0, 0.0, 0.0, 0.0)
            srt = np.sort(a[:k])
            p = (srt[lo] * (1.0 - frac) + srt[hi] * frac) / 1e3  # numpy's default (linear) percentile
            top = mx if all_time_max else int(srt[k - 1])
            return Percentiles(float(p[0]), float(p[1]), float(p[2]), float(top / 1e3))

        total = self.n + self.overruns
        return ScanStatistics(
            period_ms=self.period_ns / 1e6, cycles=self.n, overruns=self.overruns,
            overrun_rate=(self.overruns / total) if total else 0.0,
            lateness_us=pct(self.lateness, self.max_lateness), scan_us=pct(self.duration, self.max_duration),
            wake_us=pct(self.wake, int(self.wake[:k].max()) if k else 0), watchdog_trips=self.watchdog_trips,
            overrun_events=self.overrun_events, longest_stall_ms=self.longest_stall_ns / 1e6)


class Watchdog:
    """Trips when a scan runs longer than ``limit_ns``; calls ``on_stall`` from its own thread."""

    def __init__(self, limit_ns: int, on_stall: Callable[[], None], clock: Callable[[], int] = time.monotonic_ns):
        self.limit_ns = limit_ns
        self.on_stall = on_stall
        self.clock = clock
        self.scan_started = 0  # 0 = no scan in progress
        self.trips = 0
        self._tripped_scan = -1
        self._scan_no = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="scan-watchdog", daemon=True)
        # started by the scan thread, it would inherit the scan's CPU: a SCHED_FIFO scan stuck
        # in a loop there would starve the one thread that is to notice (cell.engine.cpus)
        self.cpus: tuple[int, ...] = ()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def begin(self, now: int) -> None:
        self._scan_no += 1
        self.scan_started = now

    def end(self) -> None:
        self.scan_started = 0

    def _loop(self) -> None:
        if self.cpus:
            try:
                os.sched_setaffinity(0, set(self.cpus))
            except (OSError, ValueError):
                pass
        interval = max(self.limit_ns / 4e9, 0.001)
        while not self._stop.wait(interval):
            started = self.scan_started
            if started and self.clock() - started > self.limit_ns and self._tripped_scan != self._scan_no:
                self._tripped_scan = self._scan_no
                self.trips += 1
                try:
                    self.on_stall()
                except Exception:  # noqa: BLE001 - the watchdog must survive a failing handler
                    pass


def set_timer_slack(ns: int = 1000) -> bool:
    """Ask the kernel for precise sleeps (default slack is 50 µs); False if refused."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def apply_realtime(priority: int, tid: int = 0) -> list[str]:
    """Best-effort SCHED_FIFO for one thread (0: the calling one); returns log lines for what
    was refused.  Linux applies it per thread, so the scan can have it and the threads started
    before it keep theirs (their CPUs: ``cell.engine.cpus``)."""
    if priority <= 0:
        return []
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return []
    except (OSError, AttributeError) as exc:
        return [f"real-time priority {priority} refused: {exc} (needs CAP_SYS_NICE or LimitRTPRIO)"]


def apply_nice(nice: int, tid: int = 0) -> list[str]:
    """A thread's nice value (Linux keeps one per thread); a log line if refused (a value
    below 0 needs CAP_SYS_NICE, or the unit's ``Nice=``/``LimitNICE=``)."""
    try:
        if os.getpriority(os.PRIO_PROCESS, tid) != nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        return []
    except OSError as exc:
        return [f"nice {nice} refused: {exc} (needs CAP_SYS_NICE or LimitNICE)"]


def normal_priority(tid: int = 0) -> None:
    """Back to SCHED_OTHER (a helper thread started by a real-time one inherits its policy)."""
    try:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def describe_priority(tid: int = 0) -> str:
    """``fifo 50`` or ``other nice 0``: what a thread got, for the log."""
    try:
        pol = os.sched_getscheduler(tid)
        if pol in (os.SCHED_FIFO, os.SCHED_RR):
            return f"{'fifo' if pol == os.SCHED_FIFO else 'rr'} {os.sched_getparam(tid).sched_priority}"
        return f"other nice {os.getpriority(os.PRIO_PROCESS, tid)}"
    except (OSError, AttributeError):
        return "unknown"


class ScanEngine:
    """Runs ``read → step → write`` every ``period_ns`` until :meth:`request_stop`."""

    def __init__(self, period_ns: int, read: ReadFn, step: StepFn, write: WriteFn, *,
                 window: int = 5000, watchdog_ns: int = 100_000_000,
                 on_stall: Callable[[], None] | None = None,
                 slack: Callable[[int], None] | None = None, gc_slack_ns: int = 1_000_000,
                 clock: Callable[[], int] = time.monotonic_ns, probe: Probe | None = None,
                 spin_ns: int = _SPIN_NS, spin_max_ns: int = 0, hold_lock: bool = False):
        self.period_ns = period_ns
        self.read = read
        self.step = step
        self.write = write
        self.clock = clock
        self.stats = RollingStats(window, period_ns)
        self.watchdog = Watchdog(watchdog_ns, on_stall or (lambda: None), clock)
        self.slack = slack  # called after each scan with the ns left to the next deadline
        self.gc_slack_ns = gc_slack_ns
        self.probe = probe
        self.spin_ns = spin_ns
        # hold_lock: from its wake-up to its write the scan keeps the interpreter lock (the
        # switch interval is a whole period then, so a thread waiting for the lock does not
        # force a hand-over in the spin or the step); the interval set before ``run`` is
        # what the others get in the scan's slack
        self.hold_lock = hold_lock
        # spin_max_ns > 0: the spin adapts to this host, as long as its sleeps overshoot (p99
        # of the last 512, plus a quarter), between spin_ns and spin_max_ns.  A virtual CPU left
        # idle may wake a millisecond late; one that spins is already running at the deadline.
        self.spin_min_ns = spin_ns
        self.spin_max_ns = spin_max_ns
        self._overshoot = np.zeros(512, dtype=np.int64)
        self._n_over = 0
        self._schedstat_fd = -1
        self._stop = threading.Event()
        self.running = False
        self.last_scan_end_ns = 0
        self.next_deadline_ns = 0  # of the scan after the one that just ran (for the slack hook)

    def quiet_window(self, after_ns: int = 200_000, guard_ns: int = 100_000) -> tuple[int, int, int]:
        """(start, end, period) of the next scan's window: from before its spin (less ``guard``)
        to ``after`` past its deadline; threads that share the interpreter lock keep out of it."""
        d = self.next_deadline_ns
        return d - self.spin_ns - guard_ns, d + after_ns, self.period_ns

    def request_stop(self) -> None:
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def run(self, max_cycles: int | None = None, duration_ns: int | None = None) -> ScanStatistics:
        clock, period, stats = self.clock, self.period_ns, self.stats
        set_timer_slack()
        gc.collect()
        gc.freeze()  # everything built at start-up is immortal for the collector
        gc.disable()  # generation 0 only in slack, below
        self.watchdog.start()
        probe = self.probe
        if probe is not None:
            probe.period_ns = period
            probe.start()
        if self.spin_max_ns and self._schedstat_fd < 0:
            try:
                self._schedstat_fd = os.open(f"/proc/self/task/{threading.get_native_id()}/schedstat", os.O_RDONLY)
            except OSError:
                pass
        self.running = True
        hold_s = period / 1e9 if self.hold_lock else 0.0
        yield_s = sys.getswitchinterval()
        busy_until = 0  # when the scan thread's own work (scan, collection, slack hooks) ended
        start = clock()
        deadline = start + period
        self.next_deadline_ns = deadline
        end = start + duration_ns if duration_ns else None
        try:
            while not self._stop.is_set():
                woke = self._wait_until(deadline, hold_s)
                t0 = clock()
                lateness = t0 - deadline
                if probe is not None:
                    probe.scan_started(lateness, busy_until > deadline)
                if lateness >= period:  # missed whole periods: skip them, count them
                    missed = lateness // period
                    stats.overruns += int(missed)
                    stats.overrun_events += 1
                    stats.longest_stall_ns = max(stats.longest_stall_ns, lateness)
                    deadline += missed * period
                    lateness = t0 - deadline
                self.watchdog.begin(t0)
                out = self.step(self.read(), t0)
                self.write(out)
                if hold_s:
                    sys.setswitchinterval(yield_s)
                t1 = clock()
                self.watchdog.end()
                stats.watchdog_trips = self.watchdog.trips
                stats.add(lateness, t1 - t0, deadline - woke if woke < deadline else 0)
                self.last_scan_end_ns = t1
                deadline += period
                self.next_deadline_ns = deadline
                left = deadline - clock()
                if left > self.gc_slack_ns:
                    gc.collect(0)
                if self.slack is not None:
                    self.slack(deadline - clock())
                if probe is not None:
                    busy_until = clock()
                    probe.end_of_scan()
                if (max_cycles is not None and stats.n >= max_cycles) or (end is not None and t1 >= end):
                    break
        finally:
            self.running = False
            sys.setswitchinterval(yield_s)
            self.watchdog.stop()
            if self._schedstat_fd >= 0:
                os.close(self._schedstat_fd)
                self._schedstat_fd = -1
            gc.enable()
            gc.unfreeze()
        return self.snapshot()

    def snapshot(self) -> ScanStatistics:
        """The statistics so far (any thread) with the spin in use."""
        return replace(self.stats.snapshot(), spin_us=self.spin_ns / 1e3)

    def _wait_until(self, deadline: int, hold_s: float = 0.0) -> int:
        """Sleep until shortly before ``deadline``, then spin (keeping the interpreter lock
        with ``hold_s``); returns when the sleep ended."""
        clock, spin = self.clock, self.spin_ns
        left = deadline - clock()
        slept = left > spin
        if slept:
            queued = self._queued_ns()
            time.sleep((left - spin) / 1e9)
        if hold_s:
            sys.setswitchinterval(hold_s)
        woke = clock()
        if slept and self.spin_max_ns:
            # the time spent runnable behind other tasks is not a late wake-up: spinning
            # would not help against it (under CFS it would only use up the scan's share)
            self._note_overshoot(woke - (deadline - spin) - (self._queued_ns() - queued))
        while clock() < deadline:
            pass
        return woke

    def _queued_ns(self) -> int:
        """The scan thread's time on a run queue so far (Linux schedstat), 0 where unknown."""
        fd = self._schedstat_fd
        if fd < 0:
            return 0
        try:
            return int(os.pread(fd, 96, 0).split()[1])
        except (OSError, IndexError, ValueError):
            return 0

    def _note_overshoot(self, ns: int) -> None:
        a = self._overshoot
        a[self._n_over % len(a)] = ns
        self._n_over += 1
        if self._n_over % len(a) == 0:
            want = int(np.percentile(a, 99) * 1.25)
            # never the whole period: the engine must still sleep (and let the others run)
            self.spin_ns = min(max(want, self.spin_min_ns), self.spin_max_ns, int(0.8 * self.period_ns))
