"""``cell bench scan``: the real scan engine and the real step, timed on this host.

The plant is the simulator's, in process on the monotonic clock (an empty belt: the targets
come from the planner's synthetic camera feed).  It is advanced in each scan's slack, as the
drivers' threads do their bus work beside the scan: the scan times the controller, the
lateness shows what the co-located simulator takes from it."""
from __future__ import annotations

import argparse
import sys
import json
import multiprocessing as mp
import os
import platform
import time
from dataclasses import replace
from typing import Callable

from cell.config.loader import Config, load_config
from cell.config.timing import period_ms_arg, rt_priority_arg, with_overrides
from cell.control.controller import Controller, Planner
from cell.cycle import ScanEngine
from cell.core.image import Command, CommandKind, InputImage, OutputImage
from cell.engine.lateness import LatenessProbe, why_lines
from cell.engine.priorities import apply_priorities, saved_priorities, spin_limit_ns
from cell.engine.slackplan import SlackPlanner
from cell.sim.plant_io import RealTimePlant


def _burn(stop: "mp.synchronize.Event", nice: int = 0) -> None:  # type: ignore[name-defined]
    """A CPU-bound stand-in for the vision worker (at its nice value): image-sized numpy work,
    no sleeping."""
    import numpy as np

    if nice:
        os.nice(nice)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (600, 800, 3), dtype=np.uint8)
    while not stop.is_set():
        g = frame.astype(np.float32).mean(axis=2)
        _ = (g > g.mean()).sum()


# the floor's step: pure-Python work of about the cell's own scan median on the 2-core host it
# was built on, so that the floor's scan time is what the host makes of such a step (a fixed
# 40 µs loop there had a p99 of ~130 µs on a CPU of its own)
FLOOR_WORK_US = 40.0


def fixed_work(us: float) -> Callable[[], int]:
    """A call that does ``us`` of pure-Python work on this host undisturbed (the best of
    several timings of the same loop)."""
    def loop(n: int) -> int:
        s = 0
        for i in range(n):
            s += i * i
        return s

    best = min(_timed(loop, 2000) for _ in range(20)) / 2000  # ns per iteration
    n = max(1, int(us * 1e3 / max(best, 1.0)))
    return lambda: loop(n)


def _timed(fn: Callable[[int], int], n: int) -> int:
    t0 = time.perf_counter_ns()
    fn(n)
    return time.perf_counter_ns() - t0


def make_planner(cfg: Config, n_targets: int) -> Planner:
    """The real belt tracker and scheduler, kept at about ``n_targets`` through ``feed(now)``."""
    from cell.bench.track import FeedPlanner

    return FeedPlanner(cfg, n_targets)


def run_scan_bench(cfg: Config, period_ms: float, seconds: float, load: bool, rt: int = 0,
                   cpus: tuple[int, ...] | None = None, targets: int = 50, empty: bool = False,
                   why: bool = False, page: bool = False, neighbours: tuple[int, ...] = ()) -> dict[str, object]:
    """``empty``: the engine with a step of fixed work (``FLOOR_WORK_US`` of Python, no I/O) — the
    host's own floor (what its scheduler and hypervisor alone cost in lateness, scan time and
    overruns).  ``cpus``: the scan's CPUs in
    place of ``timing.cpu_affinity``; ``neighbours``: processes placed with the load (``timing.other_cpus``)."""
    planner = make_planner(cfg, targets)
    ctl = Controller(cfg, planner, calibrated=True)
    plant = RealTimePlant(cfg)
    feed: Callable[[int], tuple] = getattr(planner, "feed", lambda now: ())
    started = [False]
    idle_in, idle_out = InputImage(), OutputImage()

    def read() -> InputImage:
        if empty:
            return idle_in
        inp = planning.take(plant.read()) if planning is not None else plant.read()
        dets = feed(inp.encoder.t_ns)
        if dets:
            inp = replace(inp, detections=dets)
        if not started[0]:
            started[0] = True
            inp = replace(inp, commands=(Command(CommandKind.START),))
        return inp

    def write(out: OutputImage) -> None:
        if not empty:
            plant.write(out)

    work = fixed_work(FLOOR_WORK_US) if empty else (lambda: 0)

    def fixed_step(inp: InputImage, now: int) -> OutputImage:
        work()
        return idle_out

    last_in = [InputImage()]

    def stepped(inp: InputImage, now: int) -> OutputImage:
        last_in[0] = inp
        return ctl.step(inp, now)

    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    worker = None
    if load:
        worker = ctx.Process(target=_burn, args=(stop, cfg.vision.nice), daemon=True)
        worker.start()
        time.sleep(0.5)
    # the planner's search in the slack after each scan, as the live cell does it; the
    # simulator's work (the drivers' stand-in) after it
    planning = None if empty else SlackPlanner(ctl.propose, lambda: last_in[0],
                                               lambda: engine.next_deadline_ns)

    def slack(left: int) -> None:
        if planning is not None:
            planning.hook(left)
        plant.service()

    # the cell's own priorities and CPUs (timing:), with --rt and --cpu in place of rt_priority
    # and cpu_affinity; no bus loops here (the plant is in process)
    timing = replace(with_overrides(cfg.timing, rt_priority=rt, scan_period_ms=period_ms), io_rt_priority=0,
                     cpu_affinity=cpus if cpus is not None else cfg.timing.cpu_affinity)
    engine = ScanEngine(int(period_ms * 1e6), read, fixed_step if empty else stepped, write,
                        window=max(1000, int(seconds * 1000 / period_ms)),
                        watchdog_ns=cfg.timing.watchdog_ms * 1_000_000, gc_slack_ns=int(cfg.timing.gc_slack_ms * 1e6),
                        slack=None if empty else slack, spin_ns=int(timing.spin_us * 1e3),
                        hold_lock=timing.scan_holds_lock)
    watcher = None
    if page and not empty:
        from cell.bench.scan_page import PageWatcher

        watcher = PageWatcher(cfg, ctl, engine, lambda: last_in[0])
    placed = [*neighbours, *([worker.pid] if worker is not None and worker.pid else []),
              *([watcher.browser.pid] if watcher is not None and watcher.browser is not None else [])]
    restore = saved_priorities()
    got = apply_priorities(timing, (), neighbours=placed)
    engine.spin_max_ns = spin_limit_ns(timing, got)
    engine.watchdog.cpus = got["placement"].others
    notes = got["refused"]
    probe = LatenessProbe(watch={"vision stand-in": worker.pid} if worker is not None and worker.pid else {}) \
        if why else None
    engine.probe = probe
    why = None
    try:
        stats = engine.run(duration_ns=int(seconds * 1e9))
        if probe is not None:  # before the stand-in stops: its CPU time is read from its tasks
            why = probe.report().as_dict()
            probe.close()
    finally:
        restore()
        if watcher is not None:
            watcher.close()
        stop.set()
        if worker is not None:
            worker.join(timeout=2.0)
            if worker.is_alive():
                worker.terminate()
    d = stats.as_dict()
    d.update({"load": load, "targets": planner.target_count(), "state": ctl.cell.state,
              "picks": ctl.picks_ok + ctl.picks_failed, "rt_priority": rt if not notes else 0,
              "priority": got["scan"], "cpus": got["cpus"], "gil_switch_us": cfg.timing.gil_switch_us,
              "notes": notes, "host": f"{platform.node()} {os.cpu_count()} cores {platform.machine()}",
              "planner": f"none (a fixed {FLOOR_WORK_US:g} µs step)" if empty else type(planner).__name__,
              "planning": planning.summary() if planning is not None else None})
    if why is not None:
        d["why"] = why
    if watcher is not None:
        d["page"] = watcher.summary()
    return d


def run_with_page(cfg: Config, period_ms: float, seconds: float, load: bool, rt: int = 0,
                  cpus: tuple[int, ...] | None = None, targets: int = 50, why: bool = False) -> dict[str, object]:
    """The cell's step without and with the operator's page open in a browser, alternated in
    four quarters (without, with, without, with) so a drift of the host falls on both; the two
    runs of each kind show the noise a difference is read against."""
    runs = [run_scan_bench(cfg, period_ms, seconds / 4.0, load, rt, cpus, targets, why=why, page=bool(i % 2))
            for i in range(4)]
    without, with_page = runs[0::2], runs[1::2]

    def fig(d: dict[str, object]) -> dict[str, float]:
        return {"lateness_p99_us": d["lateness_us"]["p99"], "scan_p99_us": d["scan_us"]["p99"],  # type: ignore[index]
                "overrun_rate": float(d["overrun_rate"])}  # type: ignore[arg-type]
    return {"without": without, "with_page": with_page,
            "figures": {"without": [fig(d) for d in without], "with_page": [fig(d) for d in with_page]}}


def run_with_floor(cfg: Config, period_ms: float, seconds: float, load: bool, rt: int = 0,
                   cpus: tuple[int, ...] | None = None, targets: int = 50, why: bool = False) -> dict[str, object]:
    """The host's floor (a fixed step) and the cell's step, back to back under the same load,
    so a figure is always read against what the host alone did in the same minute: half the
    time each, the floor first."""
    floor = run_scan_bench(cfg, period_ms, seconds / 2.0, load, rt, cpus, targets, empty=True, why=why)
    cell = run_scan_bench(cfg, period_ms, seconds / 2.0, load, rt, cpus, targets, why=why)
    f_rate, c_rate = float(floor["overrun_rate"]), float(cell["overrun_rate"])  # type: ignore[arg-type]
    return {"cell": cell, "floor": floor,
            # the cell's overrun rate against the host's own (inf: the floor had none, the cell some)
            "overrun_ratio": (c_rate / f_rate) if f_rate > 0 else (0.0 if c_rate == 0 else float("inf")),
            "lateness_p99_over_floor_us": cell["lateness_us"]["p99"] - floor["lateness_us"]["p99"],  # type: ignore[index]
            "scan_p99_over_floor_us": cell["scan_us"]["p99"] - floor["scan_us"]["p99"]}  # type: ignore[index]


def _cpu_text(cpus: object) -> str:
    return ",".join(map(str, cpus)) if isinstance(cpus, list) else "any"


def _print(d: dict[str, object], title: str) -> None:
    la, sc = d["lateness_us"], d["scan_us"]  # type: ignore[index]
    print(f"{title} on {d['host']} ({'with' if d['load'] else 'without'} load, {d['targets']} targets, "
          f"{d['planner']}, state {d['state']})")
    cpus = d.get("cpus") or {}
    print(f"  period        {d['period_ms']:.3f} ms   cycles {d['cycles']}   scan thread {d['priority']}, "
          f"spin {d['spin_us']:.0f} µs, lock switch {d['gil_switch_us']:g} µs, "
          f"CPUs: scan {_cpu_text(cpus.get('scan'))}, load {_cpu_text(cpus.get('others'))}")
    print(f"  lateness  µs  p50 {la['p50']:8.1f}  p99 {la['p99']:8.1f}  p99.9 {la['p999']:8.1f}  max {la['max']:8.1f}")
    print(f"  scan      µs  p50 {sc['p50']:8.1f}  p99 {sc['p99']:8.1f}  max {sc['max']:8.1f}")
    print(f"  overruns      {d['overruns']}  (rate {d['overrun_rate']:.2e}; in {d['overrun_events']} stalls, "
          f"the longest {d['longest_stall_ms']:.1f} ms)")
    pl = d.get("planning")
    if pl and pl.get("searches"):  # type: ignore[union-attr]
        print(f"  planning  µs  p50 {pl['p50_us']:8.1f}  p99 {pl['p99_us']:8.1f}  max {pl['max_us']:8.1f}  "  # type: ignore[index]
              f"({pl['searches']} searches in the slack after a scan, {pl['skipped']} put off to the next)")  # type: ignore[index]
    for n in d["notes"]:  # type: ignore[attr-defined]
        print(f"  note: {n}")
    if "why" in d:
        for line in why_lines(d["why"]):  # type: ignore[arg-type]
            print(f"  {line}")


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.robots is not None:
        from cell.config.robots import replicate

        try:
            cfg = replicate(cfg, args.robots)
        except ValueError as exc:
            print(f"cell bench scan: {exc}", file=sys.stderr)
            return 2
    cpus = tuple(args.cpu) if args.cpu else None
    if args.page:
        got = run_with_page(cfg, args.period_ms, args.seconds, args.load, args.rt, cpus, args.targets, args.why)
        if args.json:
            print(json.dumps(got))
            return 0
        for i, (a, b) in enumerate(zip(got["without"], got["with_page"])):  # type: ignore[call-overload]
            _print(a, f"the cell's step, no page (quarter {2 * i + 1})")
            _print(b, f"the cell's step, page open (quarter {2 * i + 2})")
            pg = b["page"]
            print(f"  page: {pg['browser']}, open {pg['page_open']}, {pg['metrics_scrapes']} /metrics scrapes")
        f = got["figures"]  # type: ignore[index]
        for key in ("lateness_p99_us", "scan_p99_us", "overrun_rate"):
            print(f"  {key:<16} without {', '.join(f'{x[key]:.4g}' for x in f['without'])}   "
                  f"with the page {', '.join(f'{x[key]:.4g}' for x in f['with_page'])}")
        return 0
    if args.empty or args.no_floor:
        d = run_scan_bench(cfg, args.period_ms, args.seconds, args.load, args.rt, cpus, args.targets, args.empty,
                           args.why)
        if args.json:
            print(json.dumps(d))
        else:
            _print(d, "host floor (fixed step)" if args.empty else "scan benchmark")
        return 0
    both = run_with_floor(cfg, args.period_ms, args.seconds, args.load, args.rt, cpus, args.targets, args.why)
    if args.json:
        print(json.dumps(both))
        return 0
    _print(both["floor"], "host floor (fixed step, first half)")  # type: ignore[arg-type]
    _print(both["cell"], "the cell's step (second half)")  # type: ignore[arg-type]
    print(f"  against the floor: overrun rate x{both['overrun_ratio']:.2f}, "
          f"lateness p99 {both['lateness_p99_over_floor_us']:+.1f} µs, scan p99 {both['scan_p99_over_floor_us']:+.1f} µs")
    return 0


def register_bench(bench: argparse._SubParsersAction) -> None:
    p = bench.add_parser("scan", help="time the scan engine with the real step on this host")
    p.add_argument("--config", default="cell.yaml")
    p.add_argument("--period-ms", type=period_ms_arg, default=2.0)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--load", action="store_true", help="run a CPU-bound process standing in for vision")
    p.add_argument("--rt", type=rt_priority_arg, default=0, help="SCHED_FIFO priority for the scan (0 = off)")
    p.add_argument("--cpu", type=int, action="append", help="pin the scan to this CPU (repeatable)")
    p.add_argument("--targets", type=int, default=50)
    p.add_argument("--robots", type=int, default=None, metavar="N",
                   help="N robots along the belt (copies of the configured one, 1200 mm apart), one scan")
    p.add_argument("--empty", action="store_true",
                   help="only a step of fixed work (40 µs of Python): the host's own lateness, scan time and overruns")
    p.add_argument("--no-floor", action="store_true",
                   help="only the cell's step (by default the host's floor runs first, half the time each)")
    p.add_argument("--why", action="store_true",
                   help="put each late scan down to its cause (step, cpu, gil, host) from the kernel's accounting")
    p.add_argument("--page", action="store_true",
                   help="the operator's page open in a headless Chromium (and /metrics scraped) in the 2nd and "
                        "4th quarter of the time, none in the 1st and 3rd: its cost on the scan, against the noise")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=main)
