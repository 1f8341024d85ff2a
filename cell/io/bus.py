"""One bus loop per bus: a thread that owns the link, polls on a schedule, writes on request.

Devices on one RS485 line (or one Modbus TCP connection) share a :class:`Bus`.  The loop:

* (re)connects with exponential backoff; on each connect it runs the registered
  ``on_connect`` hooks (device setup registers, re-asserting the last outputs);
* runs queued write jobs first and again between reads, so a write requested by the scan
  waits at most one transaction;
* reads every poll that is due; period 0 means "every bus turn" (the encoder), slower
  devices poll less often;
* paces turns with ``min_turn_s`` so a fast peer does not turn the loop into a spin;
* starts no transaction that would run into the scan's window (``quiet``, set by the running
  cell: from just before each deadline to just after the scan): a transaction's framing,
  parsing and the devices' handlers hold the interpreter lock, and a scan that wakes while a
  bus loop holds it starts late.

It never runs inside the scan and never raises: the devices see replies (with request
midpoint timestamps) and the scan sees staleness through the devices' snapshots.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Callable

from cell.core.quiet import wait_out_of_scan
from cell.io.modbus import BusSpec, ModbusLink, Reply, ReplyKind


@dataclass
class Poll:
    """A periodic read.  ``on_reply`` runs in the bus thread and must be quick."""

    unit: int
    table: str
    address: int
    count: int
    period_ns: int
    on_reply: Callable[[Reply], None]
    next_due_ns: int = 0


@dataclass
class BusStats:
    turns: int = 0
    reads: int = 0
    writes: int = 0
    timeouts: int = 0
    exceptions: int = 0
    connects: int = 0
    connect_failures: int = 0
    handler_errors: int = 0
    quiet_waits: int = 0  # transactions held back until the scan had run


Job = Callable[[ModbusLink], None]
# the scan's next window: (start_ns, end_ns, scan period ns)
QuietFn = Callable[[], tuple[int, int, int]]


class Bus:
    def __init__(self, spec: BusSpec, name: str = ""):
        self.spec = spec
        self.name = name or spec.label
        self.link = ModbusLink(spec)
        self.stats = BusStats()
        self._polls: list[Poll] = []
        self._jobs: collections.deque[Job] = collections.deque()
        self._on_connect: list[Callable[[], None]] = []
        self._fails: dict[int, int] = {}  # unit -> consecutive timeouts
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = False
        self.last_error = ""
        self._running_job = False
        self.quiet: QuietFn | None = None
        self._txn_ns = 300_000  # what a transaction takes here (moving average)

    @property
    def polls(self) -> tuple[Poll, ...]:
        return tuple(self._polls)

    # -- set-up (before start) ---------------------------------------------------------
    def add_poll(self, poll: Poll) -> None:
        self._polls.append(poll)

    def add_on_connect(self, hook: Callable[[], None]) -> None:
        self._on_connect.append(hook)

    # -- from any thread ---------------------------------------------------------------
    def submit(self, job: Job) -> None:
        """Queue a write job; it runs before the next read on this bus."""
        self._jobs.append(job)  # deque.append is atomic
        self._wake.set()

    @property
    def thread(self) -> "threading.Thread | None":
        return self._thread

    @property
    def busy(self) -> bool:
        """Write jobs queued or running (a command sequence takes tens of ms)."""
        return bool(self._jobs) or self._running_job

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"bus {self.name}", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self.link.close()
        self.connected = False

    # -- the loop (bus thread only) ------------------------------------------------------
    def _run(self) -> None:
        backoff = self.spec.backoff_min_s
        timeouts = 0
        silent: set[int] = set()  # units that timed out since the last answer from anyone
        units = {p.unit for p in self._polls}
        min_turn_ns = int(self.spec.min_turn_s * 1e9)
        while not self._stop.is_set():
            if not self.link.connected:
                self.connected = False
                if not self.link.connect():
                    self.stats.connect_failures += 1
                    self.last_error = self.link.last_error
                    self._wait(backoff)
                    backoff = min(backoff * 2, self.spec.backoff_max_s)
                    continue
                self.stats.connects += 1
                self.connected = True
                self.last_error = ""
                backoff = self.spec.backoff_min_s
                timeouts = 0
                silent.clear()
                self._fails.clear()
                for p in self._polls:
                    p.next_due_ns = 0
                for hook in self._on_connect:
                    hook()
            turn_start = time.monotonic_ns()
            self.stats.turns += 1
            lost = self._run_jobs()
            for poll in self._turn_polls(turn_start):
                if lost or self._stop.is_set():
                    break
                self._keep_out_of_scan()
                now = time.monotonic_ns()
                reply = self.link.read(poll.unit, poll.table, poll.address, poll.count)
                self._txn_ns += (time.monotonic_ns() - now - self._txn_ns) // 8
                poll.next_due_ns = now + poll.period_ns
                self.stats.reads += 1
                if reply.kind == ReplyKind.TIMEOUT:
                    self.stats.timeouts += 1
                    timeouts += 1
                    silent.add(poll.unit)
                    self._back_off(poll.unit, now)
                elif reply.kind in (ReplyKind.OK, ReplyKind.EXCEPTION):
                    self.stats.exceptions += reply.kind == ReplyKind.EXCEPTION
                    timeouts = 0
                    silent.clear()
                    self._fails.pop(poll.unit, None)
                self._call(poll.on_reply, reply)
                if reply.kind == ReplyKind.CONNECTION:
                    lost = True
                    self.last_error = reply.error
                elif self._jobs:
                    lost = self._run_jobs()
            if timeouts >= self.spec.drop_after_timeouts and silent >= units:
                # every unit is silent: a half-open TCP connection or a hung gateway, start
                # afresh (one dead slave on a live RS485 line is not a reason)
                self.last_error = f"{timeouts} timeouts in a row, reconnecting"
                self.link.close()
                timeouts = 0
                silent.clear()
                continue
            if lost:
                self.link.close()
                continue
            # sleep until the next poll is due (or a write arrives), at least min_turn
            next_due = min((p.next_due_ns for p in self._polls), default=turn_start + 50_000_000)
            wake_at = max(next_due, turn_start + min_turn_ns)
            delay = (wake_at - time.monotonic_ns()) / 1e9
            if delay > 0 and not self._jobs:
                self._wait(delay)

    def _turn_polls(self, now: int) -> list[Poll]:
        """Every-turn polls (period 0, the encoder) plus the most overdue of the slower ones,
        so a burst of slow reads never holds the encoder back for more than one read each."""
        fast = [p for p in self._polls if p.period_ns == 0 and p.next_due_ns <= now]
        due = [p for p in self._polls if p.period_ns > 0 and p.next_due_ns <= now]
        due.sort(key=lambda p: p.next_due_ns)
        return fast + due[: self.spec.slow_per_turn]

    def _call(self, fn: Callable, arg: object) -> None:  # type: ignore[type-arg]
        """A device bug must not kill the bus loop (every device on it would go stale)."""
        try:
            fn(arg)
        except Exception as exc:  # noqa: BLE001 - counted and shown, loop goes on
            self.stats.handler_errors += 1
            self.last_error = f"device handler failed: {type(exc).__name__}: {exc}"[:160]

    def _back_off(self, unit: int, now: int) -> None:
        """A silent unit is retried less and less often (up to dead_retry_max_s), so one dead
        slave cannot eat the line: each retry costs a whole timeout."""
        n = self._fails[unit] = self._fails.get(unit, 0) + 1
        delay = int(min(self.spec.timeout_s * 2 ** (n - 1), self.spec.dead_retry_max_s) * 1e9)
        for p in self._polls:
            if p.unit == unit:
                p.next_due_ns = max(p.next_due_ns, now + max(delay, p.period_ns))

    def _keep_out_of_scan(self) -> None:
        """Wait for the end of the scan's window if a transaction started now would run into it
        (not on a line so slow that no transaction fits between two windows: a serial line at
        low baud spends its transactions waiting on the wire, without the lock)."""
        if wait_out_of_scan(self.quiet, self._txn_ns, lambda s: self._stop.wait(s)):
            self.stats.quiet_waits += 1

    def _wait(self, seconds: float) -> None:
        self._wake.wait(seconds)
        self._wake.clear()

    def _run_jobs(self) -> bool:
        """Run queued jobs; True if the connection was lost meanwhile."""
        while self._jobs:
            self._running_job = True  # before popleft: `busy` never sees an empty queue in between
            self._keep_out_of_scan()
            job = self._jobs.popleft()
            self._call(job, self.link)
            self._running_job = False
            self.stats.writes += 1
            if not self.link.connected:
                return True
        return False


__all__ = ["Bus", "BusStats", "Job", "Poll"]
