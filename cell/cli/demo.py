"""``cell demo``: the whole cell on the built-in simulator, live, in one command.

It does what an integrator does on a new cell, against ``cell sim`` instead of hardware:
calibrate (the three HECE-IC steps, in the simulator, when no valid calibration file exists),
start the live simulator as its own process (device peers on loopback, camera frames), run the
cell with its real drivers, vision worker and statistics, and at the end print what the
simulator's truth log says beside what the cell counted.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from cell.config.loader import Config, load_config
from cell.config.timing import period_ms_arg, rt_priority_arg


def _spawn_sim(scenario: str, seed: int | None, truth: Path, log: Path,
               offsets: tuple[float, ...] = (0.0,)) -> tuple[subprocess.Popen, dict[str, Any]]:
    from cell.sim.live import live_addresses_from_json

    args = [sys.executable, "-m", "cell.cli.sim_live", "run", "--json", "--scenario", scenario,
            "--robot-port", "0", "--modbus-port", "0", "--frame-port", "0", "--truth", str(truth), "--no-rtu"]
    if len(offsets) > 1:
        args += ["--robots", str(len(offsets)), "--spacing-mm", str(even_spacing(offsets))]
    if seed is not None:
        args += ["--seed", str(seed)]
    log.parent.mkdir(parents=True, exist_ok=True)
    err = open(log, "w")  # a pipe would fill up and stall the simulator
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.wait(timeout=10)
        raise RuntimeError(f"the live simulator did not start; see {log}")
    return proc, live_addresses_from_json(line)


def even_spacing(offsets: tuple[float, ...]) -> float:
    """The one distance between neighbouring robots; the live simulator stands them evenly."""
    spacing = {round(b - a, 6) for a, b in zip(offsets, offsets[1:])}
    if len(spacing) != 1:
        raise ValueError(f"robots.line has offsets {list(offsets)} mm: the live simulator stands its robots evenly "
                         "along the belt (use --robots N --spacing-mm D, or offsets k·D)")
    return spacing.pop()


def _calibration(cfg: Config, scenario: Any, recalibrate: bool, log: Any) -> None:
    from cell.calib.calfile import CalibFileError, write_calibration
    from cell.calib.plausible import load_for_cell

    from cell.bench.simcalib import chain_error, run_sim_calibration, scenario_digest

    offsets = tuple(p.offset_mm for p in cfg.robots)
    if not recalibrate:
        try:
            old = load_for_cell(cfg.paths.calibration, cfg)  # one result for each robot, or it fails
            if old.inputs.get("scenario_digest") == scenario_digest(scenario) \
                    and old.inputs.get("robot_offsets_mm", [0.0]) == list(offsets):
                return
            log.info("calibration.stale", path=str(cfg.paths.calibration),
                     why=f"made on {old.inputs.get('source', 'another cell')!r}, not on this scenario file")
        except CalibFileError:
            pass

    log.info("calibration.start", how="three HECE-IC steps in the simulator", scenario=scenario.name)
    cal = run_sim_calibration(scenario, 101, robot_offsets=offsets, names=tuple(p.name for p in cfg.robots))
    cal.calib.inputs["robot_offsets_mm"] = list(offsets)
    write_calibration(cfg.paths.calibration, cal.calib)
    for k, off in enumerate(offsets):
        err = chain_error(cal.calib, scenario, robot=k, offset_mm=off)
        log.info("calibration.written", path=str(cfg.paths.calibration), robot=cfg.robots[k].name,
                 chain_mean_mm=round(err["mean_mm"], 3), chain_max_mm=round(err["max_mm"], 3))


def run_demo(cfg: Config, scenario_name: str, seconds: float, seed: int | None = None,
             recalibrate: bool = False, var: Path = Path("var"), why: bool = False,
             web: bool = False) -> dict[str, Any]:
    from cell.bench.lockstep import sim_config
    from cell.sim.scenario import load_scenario
    from cell.engine.live import build_live
    from cell.core.log import get_logger
    from cell.cli.run import _stats_writer
    from cell.core.image import CommandKind
    from cell.service.status import cell_status
    from cell.sim import truth as truth_mod

    log = get_logger()
    offsets = tuple(p.offset_mm for p in cfg.robots)
    if len(offsets) > 1:
        even_spacing(offsets)  # before minutes of calibration, not after
    sc = load_scenario(scenario_name)
    cfg = sim_config(cfg, sc, None)
    _calibration(cfg, sc, recalibrate, log)
    truth_path = var / "demo-truth.jsonl"
    proc, addr = _spawn_sim(scenario_name, seed, truth_path, var / "demo-sim.log",
                            tuple(p.offset_mm for p in cfg.robots))
    try:
        host, rport = addr["robot"]
        _, mport = addr["modbus"]
        _, fport = addr["frames"]
        cfg = replace(cfg, sim=replace(cfg.sim, host=host, robot_port=rport, modbus_port=mport, frame_port=fport))
        rt = build_live(cfg, argparse.Namespace(more_robots=addr["more_robots"]), None)
        rt.neighbours.append(proc.pid)  # the plant's stand-in shares the vision worker's CPUs
        writer = _stats_writer(cfg, rt)
        # wait for the devices and the vision worker before starting (READY, as the service does)
        rt.io.wait_ready(30.0)
        floor = _host_floor(cfg, neighbours=(*rt.io.worker_pids(), proc.pid))
        probe = None
        if why:
            from cell.engine.lateness import LatenessProbe

            watch = {"simulator": proc.pid}
            vpid = getattr(rt.io, "vision", None) and rt.io.vision.pid
            if vpid:
                watch["vision worker"] = vpid
            probe = rt.engine.probe = LatenessProbe(watch=watch)
        ops = page = None
        if web:  # the control API and the operator's page, as `cell run` serves them
            from cell.cli.run import _stage_recipes
            from cell.service.api import attach_ops
            from cell.service.web import WebStartError, attach_web

            ops = attach_ops(rt, cfg, on_reload=lambda recipes: _stage_recipes(rt, recipes),
                             statistics=writer.status, sighup=False)
            try:
                page = attach_web(ops, rt, cfg)
            except WebStartError as e:  # the demo runs on without its page
                print(f"cell demo: {e}", flush=True)
            if page is not None:
                print(f"cell demo: watch it at {page.url}", flush=True)
        rt.submit(CommandKind.START)
        try:
            stats = rt.run(duration_s=seconds, install_signals=True)
        finally:
            if page is not None:
                page.stop()
            if ops is not None:
                ops.close()
        why_report = probe.report().as_dict() if probe is not None else None
        writer.close()
        status = cell_status(rt).as_dict()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    bins = {b: i for i, b in enumerate(cfg.bins)}
    bin_for_label = {lab: bins[r.bin] for r in cfg.recipes for lab in r.labels if r.bin in bins}
    records = truth_mod.read(truth_path)
    s = truth_mod.summary(records, bin_for_label=bin_for_label)
    attempts = s["attempts"]
    own = status["picks_ok"] + status["picks_failed"]
    return {"scenario": sc.name, "seconds": seconds, "successful": s["success"], "attempted": attempts,
            "success_rate": s["success"] / attempts if attempts else math.nan, "recovery": s["success_rate"],
            "picks_per_hour": s["success"] * 3600.0 / seconds,
            "self_reported": {"ok": status["picks_ok"], "picks": own,
                              "success_rate": status["picks_ok"] / own if own else math.nan},
            "state": status["state"], "fault": status["fault"], "scan": stats.as_dict(),
            "robots": _robots_truth(status["robots"], records, bin_for_label, seconds),
            "host_floor": floor, "truth_log": str(truth_path), "why": why_report}


def _robots_truth(robots: list[dict[str, Any]], records: list[dict[str, Any]], bin_for_label: dict[str, int],
                  seconds: float) -> list[dict[str, Any]]:
    """Each robot's own count beside what the truth says it binned into the right bin."""
    from cell.sim.truth import binned_by_robot

    out = []
    for r, (_, right) in zip(robots, binned_by_robot(records, bin_for_label, len(robots))):
        out.append({"name": r["name"], "picks_ok": r["picks_ok"], "picks_failed": r["picks_failed"],
                    "fault": r["fault"], "successful": right, "picks_per_hour": right * 3600.0 / seconds})
    return out


def _host_floor(cfg: Config, seconds: float = 5.0, neighbours: tuple[int, ...] = ()) -> dict[str, Any]:
    """The host's own lateness and overruns just before the run, with the simulator, the vision
    worker and the drivers already going (on the CPUs the run gives them): the same engine with a
    step of fixed work (``cell.bench.scan.FLOOR_WORK_US``)."""
    from cell.bench.scan import run_scan_bench

    d = run_scan_bench(cfg, cfg.timing.scan_period_ms, seconds, load=False, rt=cfg.timing.rt_priority,
                       empty=True, neighbours=neighbours)
    return {"seconds": seconds, "lateness_us": d["lateness_us"], "overrun_rate": d["overrun_rate"],
            "overruns": d["overruns"], "overrun_events": d["overrun_events"], "longest_stall_ms": d["longest_stall_ms"]}


def cmd_demo(args: argparse.Namespace) -> int:
    from cell.core.log import setup_logging

    setup_logging(args.log_level)
    cfg = load_config(args.config)
    if args.robots is not None:
        from cell.config.robots import replicate

        try:
            cfg = replicate(cfg, args.robots, args.spacing_mm)
        except ValueError as exc:
            print(f"cell demo: {exc}", file=sys.stderr)
            return 2
    if args.rt is not None or args.period_ms is not None:
        from cell.config.timing import with_overrides

        cfg = replace(cfg, timing=with_overrides(cfg.timing, rt_priority=args.rt, scan_period_ms=args.period_ms))
    try:
        d = run_demo(cfg, args.scenario, args.seconds, args.seed, args.recalibrate, why=args.why, web=args.web)
    except ValueError as exc:  # a line the live simulator cannot stand (uneven robots)
        print(f"cell demo: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(d, default=str))
        return 0
    print(f"\ncell demo on {d['scenario']} for {d['seconds']:g} s (live: real drivers, sockets, vision worker)")
    print(f"  truth: {d['successful']} sorted of {d['attempted']} attempts ({d['success_rate']:.1%}), "
          f"{d['picks_per_hour']:.0f} successful picks/h, recovery {d['recovery']:.1%}")
    sr = d["self_reported"]
    print(f"  cell's own count: {sr['ok']} of {sr['picks']} picks ({sr['success_rate']:.1%})")
    sc, fl = d["scan"], d["host_floor"]
    la, fla = sc["lateness_us"], fl["lateness_us"]
    print(f"  scan lateness p50 {la['p50']:.0f} µs, p99 {la['p99']:.0f} µs; overruns {sc['overruns']} "
          f"(rate {sc['overrun_rate']:.1e}) in {sc['overrun_events']} stalls, the longest {sc['longest_stall_ms']:.1f} ms")
    host = fl["overrun_rate"] * sc["cycles"]
    print(f"  host floor ({fl['seconds']:g} s, a fixed step, just before): lateness p99 {fla['p99']:.0f} µs, overrun rate "
          f"{fl['overrun_rate']:.1e}: about {host:.0f} of the {sc['overruns']} overruns are the host's own")
    if d["why"] is not None:
        from cell.engine.lateness import why_lines

        for line in why_lines(d["why"]):
            print(f"  {line}")
    if len(d["robots"]) > 1:
        for r in d["robots"]:
            state = "sorting" if r["fault"] is None else f"stopped ({r['fault']['reason']}: {r['fault']['detail']})"
            print(f"  {r['name']}: truth {r['successful']} sorted ({r['picks_per_hour']:.0f}/h); its own count "
                  f"{r['picks_ok']} ok, {r['picks_failed']} failed; {state}")
    print(f"  final state {d['state']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="calibrate and sort on the built-in live simulator (one command)")
    p.add_argument("--config", default="cell.yaml")
    p.add_argument("--scenario", default="paper-clean")
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--recalibrate", action="store_true", help="calibrate again even if a valid file exists")
    p.add_argument("--rt", type=rt_priority_arg, default=None, metavar="PRIORITY",
                   help="the scan at SCHED_FIFO PRIORITY and the bus loops one below (timing.rt_priority)")
    p.add_argument("--period-ms", type=period_ms_arg, default=None,
                   help="the scan period (timing.scan_period_ms)")
    p.add_argument("--why", action="store_true",
                   help="put each late scan down to its cause (step, cpu, gil, host) and show who used the CPU")
    p.add_argument("--web", action="store_true",
                   help="serve the operator's page (web: in cell.yaml) and the control API while it runs")
    p.add_argument("--robots", type=int, default=None, metavar="N",
                   help="N robots along the belt (copies of the configured one, --spacing-mm apart; "
                        "or a robots: section in the configuration)")
    p.add_argument("--spacing-mm", type=float, default=1200.0, help="distance between neighbouring robots (mm)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--log-level", default="warning")
    p.set_defaults(func=cmd_demo)


__all__ = ["run_demo", "register"]
