"""The running cell: drivers ↔ images ↔ scan engine, plus the work done outside the scan.

``CellRuntime`` owns a :class:`PlantIO` (the drivers, or an in-process stand-in), the
controller, the scan engine, the command inbox (API → next input image), the event sink
(log + statistics, on its own thread) and an optional recorder.  Signals stop the scan
loop; the outputs are then forced safe (robot halt, valve off, belt per configuration)
before the process exits.
"""
from __future__ import annotations

import collections
import itertools
import os
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Protocol

from cell.config.loader import Config
from cell.control.controller import Controller
from cell.cycle import ScanEngine, ScanStatistics
from cell.engine.priorities import apply_priorities, saved_priorities, spin_limit_ns
from cell.core.image import Command, CommandKind, Event, InputImage, JogRequest, OutputImage
from cell.core.log import get_logger, log_event
from cell.engine.record import Recorder
from cell.engine.slackplan import SlackPlanner


class PlantIO(Protocol):
    """What the runtime needs from the drivers (or a stand-in)."""

    def read(self) -> InputImage: ...

    def write(self, out: OutputImage) -> None: ...

    def safe(self) -> None: ...  # halt the robot, valve off, belt per config — directly, now

    def close(self) -> None: ...


class EventSink:
    """Takes events from the scan (a deque append) and logs/stores them on its own thread."""

    def __init__(self, handlers: list[Callable[[Event], None]]):
        self.queue: collections.deque[Event] = collections.deque()
        self.handlers = handlers
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="event-sink", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def push(self, events: tuple[Event, ...]) -> None:
        self.queue.extend(events)

    def _drain(self) -> None:
        while self.queue:
            ev = self.queue.popleft()
            for h in self.handlers:
                try:
                    h(ev)
                except Exception as exc:  # noqa: BLE001 - a failing handler must not stop the cell
                    get_logger().error("event.handler_failed", event=ev.name, error=str(exc))

    def _loop(self) -> None:
        while not self._stop.wait(0.05):
            self._drain()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._drain()


# the process exit itself (interpreter teardown, log flush) after the deadline's forced exit
_EXIT_MARGIN_S = 0.1


class CellRuntime:
    def __init__(self, cfg: Config, io: PlantIO, controller: Controller, *, record: Path | None = None,
                 header: dict[str, Any] | None = None, handlers: list[Callable[[Event], None]] | None = None):
        self.cfg = cfg
        self.io = io
        self.ctl = controller
        self.log = get_logger()
        self.inbox: collections.deque[Command] = collections.deque()
        self.sink = EventSink([lambda ev: log_event(self.log, ev)] + list(handlers or []))
        self.recorder = Recorder(record, header or {}) if record else None
        self._cmd_seq = itertools.count(1)
        self._watchdog_trips = 0
        self.engine = ScanEngine(cfg.period_ns, self._read, self._step, self._write,
                                 window=cfg.timing.stats_window, watchdog_ns=int(cfg.timing.watchdog_ms * 1e6),
                                 on_stall=self._on_stall, gc_slack_ns=int(cfg.timing.gc_slack_ms * 1e6),
                                 slack=self._slack, spin_ns=int(cfg.timing.spin_us * 1e3),
                                 hold_lock=cfg.timing.scan_holds_lock)
        self._inp: InputImage | None = None
        self._slack_hooks: list[Callable[[int], None]] = []
        # the planner's search in the slack after each scan, when the planner plans that way
        self.planning: SlackPlanner | None = None
        if getattr(controller.planner, "deferred", False):
            self.planning = SlackPlanner(controller.propose, lambda: self.inputs,
                                         lambda: self.engine.next_deadline_ns)
            self._slack_hooks.append(self.planning.hook)
        self._deadline: threading.Timer | None = None  # armed by a stop signal (timing.shutdown_ms)
        # other processes placed on the CPUs of the cell's other work (timing.other_cpus): a
        # co-located simulator; the vision worker is the drivers' own (``worker_pids``)
        self.neighbours: list[int] = []

    # -- command inbox (any thread) ------------------------------------------------------------
    def submit(self, kind: CommandKind, arg: str = "", *, jog: JogRequest | None = None,
               recipes: tuple[Any, ...] | None = None) -> int:
        seq = next(self._cmd_seq)  # atomic: the API submits from several worker threads
        self.inbox.append(Command(kind, arg, seq, jog, recipes))
        return seq

    # -- the scan ------------------------------------------------------------------------------
    def _read(self) -> InputImage:
        inp = self.io.read()
        if self.planning is not None:
            inp = self.planning.take(inp)
        cmds = []
        while self.inbox:
            cmds.append(self.inbox.popleft())
        if cmds or self._watchdog_trips:
            inp = replace(inp, commands=inp.commands + tuple(cmds), watchdog_trips=self._watchdog_trips)
        self._inp = inp
        return inp

    def _step(self, inp: InputImage, now: int) -> OutputImage:
        out = self.ctl.step(inp, now)
        if self.recorder is not None:
            self.recorder.add(now, inp, out)
        return out

    def _write(self, out: OutputImage) -> None:
        self.io.write(out)
        if out.events:
            self.sink.push(out.events)

    def _on_stall(self) -> None:
        # The scan thread is stuck: make the plant safe from here, fault on the next scan.
        self._watchdog_trips += 1
        try:
            self.io.safe()
        finally:
            self.log.error("scan.watchdog", limit_ms=self.cfg.timing.watchdog_ms, trips=self._watchdog_trips)

    def _slack(self, left_ns: int) -> None:
        for hook in self._slack_hooks:
            hook(left_ns)

    def add_slack_hook(self, hook: Callable[[int], None]) -> None:
        self._slack_hooks.append(hook)

    # -- what the status reads (any thread; reads only) -----------------------------------------
    @property
    def inputs(self) -> InputImage:
        """The input image of the latest scan (an empty one before the first)."""
        return self._inp or InputImage()

    def healthy(self) -> bool:
        """Scans are running on time (for the systemd watchdog)."""
        last = self.engine.last_scan_end_ns
        return self.engine.running and last > 0 and time.monotonic_ns() - last < self.cfg.timing.watchdog_ms * 1e6

    # -- life cycle ------------------------------------------------------------------------------
    def _priorities(self) -> None:
        io_threads = getattr(self.io, "io_threads", lambda: ())()
        workers = getattr(self.io, "worker_pids", lambda: ())()
        got = apply_priorities(self.cfg.timing, io_threads, self.log, neighbours=(*workers, *self.neighbours))
        self.engine.spin_max_ns = spin_limit_ns(self.cfg.timing, got)
        self.engine.watchdog.cpus = got["placement"].others
        set_quiet = getattr(self.io, "set_quiet", None)
        if set_quiet is not None and self.cfg.timing.bus_quiet:  # bus loops keep their lock-holding work out of the scan
            set_quiet(self.engine.quiet_window)

    def run(self, duration_s: float | None = None, install_signals: bool = True) -> ScanStatistics:
        if install_signals:
            signal.signal(signal.SIGTERM, lambda *_: self.stop_within_deadline())
            signal.signal(signal.SIGINT, lambda *_: self.stop_within_deadline())
        self.sink.start()  # before the priorities: it writes files and must not inherit the scan's
        restore = saved_priorities()
        self._priorities()
        self.log.info("cell.start", period_ms=self.cfg.timing.scan_period_ms, config=self.cfg.file)
        stats: ScanStatistics | None = None
        try:
            stats = self.engine.run(duration_ns=int(duration_s * 1e9) if duration_s else None)
        finally:
            try:
                self.shutdown()
            finally:
                restore()
        assert stats is not None
        return stats

    def stop_within_deadline(self) -> None:
        """Stop the scan (a signal): the outputs go safe and everything closes, and if a device
        or a thread still holds the exit when ``timing.shutdown_ms`` is up, the process exits
        then anyway (a frozen peer's timeouts must not keep systemd waiting)."""
        if self._deadline is None:
            budget = self.cfg.timing.shutdown_ms / 1e3
            self._deadline = threading.Timer(max(0.05, budget - _EXIT_MARGIN_S), self._overdue, (budget,))
            self._deadline.daemon = True
            self._deadline.start()
        self.engine.request_stop()

    def _overdue(self, budget_s: float) -> None:
        self.log.error("cell.shutdown_overdue", shutdown_ms=round(budget_s * 1e3),
                       detail="outputs were made safe; devices still closing: exiting now "
                              "(timing.shutdown_ms)")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)

    def shutdown(self) -> None:
        t0 = time.monotonic()
        try:
            self.io.safe()
        finally:
            if self.recorder is not None:
                self.recorder.close()
            self.sink.stop()
            self.io.close()
            if self._deadline is not None:
                self._deadline.cancel()
            self.log.info("cell.stopped", shutdown_ms=round((time.monotonic() - t0) * 1e3, 1))
