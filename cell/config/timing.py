"""``timing:`` the scan period and the deadlines around it."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import yaml

from cell.config.dsl import Section


@dataclass(frozen=True)
class Timing:
    scan_period_ms: float = 2.0
    watchdog_ms: float = 100.0  # a scan longer than this is a stall → fault
    stats_window: int = 5000  # scans in the rolling statistics
    rt_priority: int = 0  # SCHED_FIFO priority, 0 = off
    io_rt_priority: int = 0  # SCHED_FIFO of the bus loops and the robot driver (0 = off)
    scan_nice: int = -10  # without rt_priority: the scan thread's nice value (needs CAP_SYS_NICE)
    io_nice: int = -5  # likewise for the bus loops and the robot driver
    gil_switch_us: float = 25.0  # a thread holding the interpreter lock yields it this soon
    bus_quiet: bool = True  # bus loops start no transaction in the scan's window
    scan_holds_lock: bool = True  # the scan keeps the interpreter lock from its wake-up to its write
    spin_us: float = 120.0  # the scan thread spins (does not sleep) at least this long before a deadline
    spin_max_us: float = 1200.0  # ... and, at rt_priority, up to this long while its sleeps overshoot (0: fixed)
    # None: auto (cell.engine.cpus: the scan alone on the last CPU, the rest on the others);
    # (): where the kernel puts it
    cpu_affinity: tuple[int, ...] | None = None
    other_cpus: tuple[int, ...] | None = None  # every other thread, the vision worker (None: auto)
    gc_slack_ms: float = 1.0  # collect generation 0 only when this much slack is left
    shutdown_ms: float = 2000.0  # SIGTERM → safe outputs → exit within this
    pick_timeout_ms: float = 4000.0  # any single pick state longer than this fails the pick


def load(top: Section) -> Timing:
    s = top.getsection("timing", required=False)
    t = Timing(
        scan_period_ms=(period := s.getfloat("scan_period_ms", 2.0, minval=0.5, maxval=100.0, unit="ms")),
        watchdog_ms=s.getfloat("watchdog_ms", 100.0, minval=5.0, maxval=10000.0, unit="ms"),
        stats_window=s.getint("stats_window", 5000, minval=10, maxval=1_000_000),
        rt_priority=(rt := s.getint("rt_priority", 0, minval=0, maxval=99)),
        # just below the scan: a bus loop holding the interpreter lock is never preempted by
        # the vision worker while the scan waits for that lock
        io_rt_priority=s.getint("io_rt_priority", max(rt - 1, 0), minval=0, maxval=99),
        scan_nice=s.getint("scan_nice", -10, minval=-20, maxval=19),
        io_nice=s.getint("io_nice", -5, minval=-20, maxval=19),
        bus_quiet=s.getbool("bus_quiet", True),
        scan_holds_lock=s.getbool("scan_holds_lock", True),
        gil_switch_us=s.getfloat("gil_switch_us", 25.0, minval=20.0, maxval=5000.0, unit="µs"),
        spin_us=s.getfloat("spin_us", 120.0, minval=0.0, maxval=100000.0, unit="µs"),
        spin_max_us=s.getfloat("spin_max_us", min(1200.0, 0.6 * period * 1e3), minval=0.0, maxval=100000.0,
                               unit="µs"),
        cpu_affinity=_cpus(s, "cpu_affinity"),
        other_cpus=_cpus(s, "other_cpus"),
        gc_slack_ms=s.getfloat("gc_slack_ms", 1.0, minval=0.0, maxval=100.0, unit="ms"),
        shutdown_ms=s.getfloat("shutdown_ms", 2000.0, minval=100.0, maxval=60000.0, unit="ms"),
        pick_timeout_ms=s.getfloat("pick_timeout_ms", 4000.0, minval=100.0, maxval=60000.0, unit="ms"),
    )
    if t.watchdog_ms <= t.scan_period_ms:
        s.error("watchdog_ms", "must be longer than scan_period_ms")
    if t.io_rt_priority > 0 and t.rt_priority and t.io_rt_priority >= t.rt_priority:
        s.error("io_rt_priority", f"must be below rt_priority ({t.rt_priority}): the scan comes first")
    if t.spin_us >= t.scan_period_ms * 1e3:
        s.error("spin_us", f"must be shorter than the scan period ({t.scan_period_ms:g} ms)")
    if t.spin_max_us and not t.spin_us <= t.spin_max_us <= 0.8 * t.scan_period_ms * 1e3:
        s.error("spin_max_us", f"must be between spin_us ({t.spin_us:g}) and 80 % of the scan period "
                               f"({0.8 * t.scan_period_ms * 1e3:g} µs), or 0 for a fixed spin")
    if t.cpu_affinity and t.other_cpus and set(t.cpu_affinity) & set(t.other_cpus):
        s.error("other_cpus", f"must not share a CPU with cpu_affinity {list(t.cpu_affinity)}: the scan's CPU is its own")
    s.finish()
    return t


def _cpus(s: Section, key: str) -> tuple[int, ...] | None:
    """``auto`` (None), or a list of CPU numbers (``[]``: leave it to the kernel)."""
    node = s.node_of(key)
    if node is None or (isinstance(node, yaml.ScalarNode) and node.value == "auto"):
        s.getstr(key, "auto")
        return None
    cpus = s.getlist(key, (), of=int)  # anything else: a list, or the error says so
    for c in cpus:
        if not 0 <= c < 1024:
            s.error(key, f"must list CPU numbers 0..1023, got {c}")
    return cpus


def _bounded_arg(text: str, convert: type, lo: float, hi: float, what: str, kind: str, shown: str) -> Any:
    """A command-line value in [lo, hi] (argparse names the option on error)."""
    import argparse

    try:
        v = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {kind}, got {text!r}") from None
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"must be {what}, got {v:{shown}}")
    return v


def rt_priority_arg(text: str) -> int:
    """``--rt`` on a command line: a SCHED_FIFO priority."""
    return _bounded_arg(text, int, 0, 99, "0..99 (a SCHED_FIFO priority)",
                        "a whole number 0..99 (a SCHED_FIFO priority)", "d")


def period_ms_arg(text: str) -> float:
    """``--period-ms`` on a command line: the scan period, within ``timing.scan_period_ms``'s bounds."""
    return _bounded_arg(text, float, 0.5, 100.0, "0.5..100 ms (as timing.scan_period_ms)",
                        "a number of milliseconds", "g")


def with_overrides(t: Timing, *, rt_priority: int | None = None, scan_period_ms: float | None = None) -> Timing:
    """``t`` with a command line's ``--rt`` / ``--period-ms`` in place, the options that follow
    from them with it (the bus loops just below the scan, the spin within the period)."""
    from dataclasses import replace

    if rt_priority is not None:
        if not 0 <= rt_priority <= 99:
            raise ValueError(f"--rt must be 0..99 (a SCHED_FIFO priority), got {rt_priority}")
        t = replace(t, rt_priority=rt_priority, io_rt_priority=max(rt_priority - 1, 0))
    if scan_period_ms is not None:
        if not 0.5 <= scan_period_ms <= 100.0:
            raise ValueError(f"--period-ms must be 0.5..100, got {scan_period_ms:g}")
        t = replace(t, scan_period_ms=scan_period_ms,
                    spin_us=min(t.spin_us, 0.2 * scan_period_ms * 1e3),
                    spin_max_us=min(t.spin_max_us, 0.6 * scan_period_ms * 1e3))
    return t
