"""``cell bench sort``: throughput and success on a scenario, in lockstep, judged by the truth log.

The cell first calibrates itself in the simulator (the three HECE-IC steps, rendered board
images, touches with the scenario's human noise), then sorts for ``--minutes`` of simulated
time.  Every figure comes from the simulator's truth log — what really landed in which bin —
and the cell's own count is printed beside it.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from typing import Any

from cell.config.loader import Config, load_config
from cell.core.fileio import write_text_atomic
from cell.core.jsonout import dumps

def _attempted(pick: dict[str, Any]) -> bool:
    """The cell's own count of attempts: picks whose tool acted on the object (fingers
    closed or the valve opened), as the truth counts a tool touching it."""
    return bool(pick.get("actuated")) or any(k == "grasp" for k, _ in pick["phases_ms"])


def _line_check(timeline: list[tuple[str, int, str]], picks: list[dict[str, Any]]) -> dict[str, int]:
    """From the cell's own events: pick starts on a target another robot's pick was still on,
    and targets picked (successfully) more than once."""
    running: dict[int, str] = {}
    twice = 0
    for kind, tid, robot in timeline:
        if kind == "start":
            twice += tid in running and running[tid] != robot
            running[tid] = robot
        elif running.get(tid) == robot:
            del running[tid]
    ok: dict[int, int] = {}
    for p in picks:
        if p["result"] == "ok":
            ok[p["target"]] = ok.get(p["target"], 0) + 1
    return {"assigned_twice": twice, "picked_twice": sum(1 for n in ok.values() if n > 1)}


def _per_robot(names: tuple[str, ...], picks: list[dict[str, Any]], records: list[dict[str, Any]],
               bin_for_label: dict[str, int], hours: float) -> dict[str, dict[str, Any]]:
    """Each robot's figures: its own count (pick.done) and the truth's (what it binned)."""
    from cell.sim.truth import binned_by_robot

    out: dict[str, dict[str, Any]] = {}
    for name, (binned, right) in zip(names, binned_by_robot(records, bin_for_label, len(names))):
        mine = [p for p in picks if p.get("robot", names[0]) == name]
        ok_ends = [p["t_end_ns"] / 1e9 for p in mine if p["result"] == "ok"]
        out[name] = {"picks": len(mine), "picks_ok": sum(1 for p in mine if p["result"] == "ok"),
                     "binned": binned, "successful": right,
                     "picks_per_hour": right / hours if hours else 0.0,
                     "last_ok_s": max(ok_ends) if ok_ends else None}
    return out


def run_sort_bench(cfg: Config, scenario_name: str, *, policy: str = "intercept", minutes: float = 10.0,
                   seed: int | None = None, detector: str = "classical", calib_seed: int = 101,
                   truth_out: str | None = None, faults: tuple[Any, ...] = (),
                   calibration: Any = None) -> dict[str, Any]:
    """``cfg`` may have several robots along the belt (``robots:`` or ``replicate``); each is
    calibrated in the simulator (``calibration``: one made before, for the same robots)."""
    from cell.bench.lockstep import LockstepCell
    from cell.bench.simcalib import chain_error, run_sim_calibration
    from cell.sim import truth as truth_mod
    from cell.sim.scenario import load_scenario

    sc = load_scenario(scenario_name)
    seed = sc.seed if seed is None else seed
    offsets = tuple(p.offset_mm for p in cfg.robots)
    names = tuple(p.name for p in cfg.robots)
    cal = calibration or run_sim_calibration(sc, calib_seed, robot_offsets=offsets, names=names)
    cell = LockstepCell(cfg, sc, cal.calib, seed=seed, policy=policy, detector=detector)
    picks: list[dict[str, Any]] = []
    timeline: list[tuple[str, int, str]] = []  # (start | done, target, robot)
    stopped: list[dict[str, Any]] = []

    def on_events(events: tuple) -> None:
        for e in events:
            if e.name == "pick.done":
                d = e.as_dict()
                picks.append(d)
                timeline.append(("done", d["target"], str(d.get("robot", names[0]))))
            elif e.name == "pick.start":
                d = e.as_dict()
                timeline.append(("start", d["target"], str(d.get("robot", names[0]))))
            elif e.name == "robot.stopped":
                stopped.append({**e.as_dict(), "t_s": cell.now / 1e9})

    run = cell.run(minutes * 60.0, on_events=on_events, faults=faults)
    records = cell.sim.world.truth.records
    if truth_out:
        write_text_atomic(truth_out, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    bin_index = {b: i for i, b in enumerate(cell.cfg.bins)}
    bin_for_label: dict[str, int] = {}
    for r in cell.cfg.recipes:
        for label in r.labels:
            if r.bin in bin_index:
                bin_for_label[label] = bin_index[r.bin]
    s = truth_mod.summary(records, bin_for_label=bin_for_label)
    binned = sum(p["items"] for p in s["purity"].values())
    right = sum(round(p["items"] * p["purity"]) for p in s["purity"].values() if not math.isnan(p["purity"]))
    hours = run.sim_s / 3600.0
    successful = s["success"]
    attempts = s["attempts"]
    grasped = [p for p in picks if _attempted(p)]
    self_ok = sum(1 for p in grasped if p["result"] == "ok")
    by_cat = {}
    for label, d in s["by_label"].items():
        by_cat[label] = {"objects": d["total"], "success": d["success"], "rate": d["rate"],
                         "attempted": d["attempted"], "missed": d["missed"], "dropped": d["dropped"],
                         "broken": d["broken"], "wrong_bin": d["binned_wrong"]}
    reasons: dict[str, int] = {}
    for p in picks:
        if p["result"] != "ok":
            reasons[p["result"]] = reasons.get(p["result"], 0) + 1
    return {
        "scenario": sc.name, "policy": policy, "seed": seed, "detector": detector, "minutes": run.sim_s / 60.0,
        "picks_per_hour": successful / hours if hours else 0.0,
        "success_rate": successful / attempts if attempts else math.nan,
        "recovery": s["success_rate"],
        "purity": right / binned if binned else math.nan,
        "attempted": attempts,
        "successful": successful,
        "objects": s["objects"],
        "by_category": by_cat,
        "self_reported": {"success_rate": self_ok / len(grasped) if grasped else math.nan,
                          "picks_ok": self_ok, "grasps": len(grasped), "picks": len(picks),
                          "failures": reasons},
        "workspace_refusals": run.refused, "robot_error_replies": run.robot_errors,
        "retry_recovery": s["recovery"]["rate"],
        "gripper_error_mm_mean": s["gripper_err_mm_mean"],
        "calibration": {"chain": chain_error(cal.calib, sc), "camera_rms_px": cal.camera_rms_px,
                        "method": cal.calib.result.method},
        "limits": {"speed_mm_s": cell.cfg.robot.max_speed_mm_s, "accel_mm_s2": cell.cfg.robot.max_accel_mm_s2},
        "robots": _per_robot(names, picks, records, bin_for_label, hours),
        "line": {**_line_check(timeline, picks), "robots": len(names), "offsets_mm": list(offsets),
                 "stopped": stopped, "degraded": cell.cfg.degraded},
        "state": cell.ctl.cell.state,
        "fault": None if cell.ctl.cell.fault is None else cell.ctl.cell.fault.reason.value,
        "wall_s": run.wall_s, "realtime_factor": run.sim_s / run.wall_s if run.wall_s else math.nan,
        "host": f"{platform.node()} {os.cpu_count()} cores {platform.machine()}",
    }


def _print(d: dict[str, Any]) -> None:
    print(f"sort benchmark: {d['scenario']}, policy {d['policy']}, seed {d['seed']}, {d['minutes']:.1f} simulated "
          f"minutes ({d['realtime_factor']:.1f}x real time on {d['host']})")
    print(f"  limits: {d['limits']['speed_mm_s']:g} mm/s, {d['limits']['accel_mm_s2']:g} mm/s²; "
          f"calibration chain error mean {d['calibration']['chain']['mean_mm']:.2f} mm, "
          f"max {d['calibration']['chain']['max_mm']:.2f} mm")
    print(f"  successful picks/h {d['picks_per_hour']:8.0f}     (truth)")
    print(f"  success rate       {d['success_rate']:8.1%}     successful / attempted ({d['successful']}/{d['attempted']})")
    print(f"  recovery           {d['recovery']:8.1%}     successful / objects that passed ({d['objects']})")
    print(f"  purity             {d['purity']:8.1%}     right bin / all binned")
    sr = d["self_reported"]
    print(f"  cell's own count   {sr['success_rate']:8.1%}     ({sr['picks_ok']}/{sr['grasps']} grasps; "
          f"failures {sr['failures']})")
    print(f"  workspace refusals {d['workspace_refusals']}, robot error replies {d['robot_error_replies']}")
    line = d["line"]
    if line["robots"] > 1:
        print(f"  line of {line['robots']} robots (at +" + ", +".join(f"{o:g}" for o in line["offsets_mm"])
              + f" mm): assigned to two robots at once {line['assigned_twice']}, picked twice {line['picked_twice']}")
        for name, r in d["robots"].items():
            print(f"    {name:<4} successful picks/h {r['picks_per_hour']:7.0f}   binned {r['binned']:4d} "
                  f"(right bin {r['successful']}), the cell's count {r['picks_ok']}/{r['picks']} picks")
        for st in line["stopped"]:
            print(f"    {st['robot']} stopped at {st['t_s']:.1f} s ({st['reason']}: {st['detail']}); "
                  f"sorting on: {', '.join(st['running']) or 'none'}")
    print("  by category:        objects  success   rate  attempted  missed dropped broken wrong_bin")
    for k, c in d["by_category"].items():
        print(f"    {k:<16} {c['objects']:8d} {c['success']:8d} {c['rate']:6.1%} {c['attempted']:9d} "
              f"{c['missed']:7d} {c['dropped']:7d} {c['broken']:6d} {c['wrong_bin']:9d}")


def compare_policies(cfg: Config, scenario_name: str, **kw: Any) -> dict[str, Any]:
    """Both policies on the same scenario, seed and calibration: the intercept / baseline ratio
    of successful picks."""
    runs = {pol: run_sort_bench(cfg, scenario_name, policy=pol, **kw) for pol in ("intercept", "baseline")}
    base = runs["baseline"]["successful"]
    # None (JSON null) when the baseline sorted nothing: no ratio, and no Infinity in the JSON
    return {**runs, "ratio": runs["intercept"]["successful"] / base if base else None}


def _print_pair(d: dict[str, Any], as_json: bool, a: str, b: str, title: str, base: str) -> None:
    """Two runs on the same scenario, seed and calibration (``b`` printed first when it is the
    line's baseline), and the ratio of their successful picks."""
    if as_json:
        print(dumps(d, default=float))
        return
    for key in ((b, a) if a == "line" else (a, b)):
        _print(d[key])
    ratio = f"n/a ({base} sorted nothing)" if d["ratio"] is None else f"{d['ratio']:.2f}x"
    print(f"{title} successful picks: {ratio} ({d[a]['successful']} / {d[b]['successful']}, same scenario, seed "
          "and calibration)")


def _parse_fault(text: str, cfg: Config) -> Any:
    from cell.bench.lockstep import RobotFault

    return RobotFault.parse(text, tuple(p.name for p in cfg.robots))


def _writable_folder(path: str) -> bool:
    folder = os.path.dirname(os.path.abspath(path))
    return os.path.isdir(folder) and os.access(folder, os.W_OK)


def compare_robots(cfg: Config, scenario_name: str, *, faults: tuple[Any, ...] = (), **kw: Any) -> dict[str, Any]:
    """The line of ``cfg``'s robots and its first robot alone, on the same scenario, seed and
    calibration (the first robot's calibration is the line's first): the ratio of successful picks."""
    from dataclasses import replace as _replace

    from cell.bench.simcalib import run_sim_calibration
    from cell.config.robots import Line
    from cell.sim.scenario import load_scenario

    sc = load_scenario(scenario_name)
    cal = run_sim_calibration(sc, kw.pop("calib_seed", 101), robot_offsets=tuple(p.offset_mm for p in cfg.robots),
                              names=tuple(p.name for p in cfg.robots))
    one_cfg = _replace(cfg, line=Line(cfg.robots[:1]))
    one = run_sort_bench(one_cfg, scenario_name, calibration=cal, **kw)
    line = run_sort_bench(cfg, scenario_name, calibration=cal, faults=faults, **kw)
    base = one["successful"]
    return {"one_robot": one, "line": line, "ratio": line["successful"] / base if base else None}


def _line_cfg(cfg: Config, args: argparse.Namespace) -> Config:
    if args.robots is None:
        return cfg
    from cell.config.robots import replicate

    return replicate(cfg, args.robots, args.spacing_mm, degraded=not args.line_stops)


def main(args: argparse.Namespace) -> int:
    try:
        cfg = _line_cfg(load_config(args.config), args)
        faults = tuple(_parse_fault(f, cfg) for f in args.fault)
    except ValueError as exc:
        print(f"cell bench sort: {exc}", file=sys.stderr)
        return 2
    kw = dict(minutes=args.minutes, seed=args.seed, detector=args.detector)
    if len(cfg.robots) > 1 and args.policy != "both":
        if args.truth_out:
            print("cell bench sort: --truth-out takes one robot count; drop it, or run one line without --robots",
                  file=sys.stderr)
            return 2
        d = compare_robots(cfg, args.scenario, faults=faults, policy=args.policy, **kw)
        _print_pair(d, args.json, "line", "one_robot", f"{len(cfg.robots)} robots / 1 robot", "one robot")
        return 0
    if faults:
        print("cell bench sort: --fault needs a line of robots (--robots N or a robots: section)", file=sys.stderr)
        return 2
    if args.policy == "both":
        if args.truth_out:
            print("cell bench sort: --truth-out takes one policy; drop it or choose --policy intercept|baseline",
                  file=sys.stderr)
            return 2
        d = compare_policies(cfg, args.scenario, **kw)
        _print_pair(d, args.json, "intercept", "baseline", "intercept / baseline", "the baseline")
        return 0
    if args.truth_out and not _writable_folder(args.truth_out):
        # checked before the run: the file is written after minutes of simulation
        print(f"cell bench sort: --truth-out {args.truth_out}: its folder does not exist or is not writable; "
              "give a path in a writable folder", file=sys.stderr)
        return 2
    d = run_sort_bench(cfg, args.scenario, policy=args.policy, truth_out=args.truth_out, **kw)
    if args.json:
        print(dumps(d, default=float))
    else:
        _print(d)
    return 0


def register_bench(bench: argparse._SubParsersAction) -> None:
    p = bench.add_parser("sort", help="sorting throughput and success in lockstep, judged by the truth log")
    p.add_argument("--config", default="cell.yaml")
    p.add_argument("--scenario", default="paper-clean")
    p.add_argument("--policy", choices=("intercept", "baseline", "both"), default="intercept",
                   help="both: run the two on the same scenario, seed and calibration and report the ratio")
    p.add_argument("--minutes", type=float, default=10.0, help="simulated minutes")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--detector", choices=("classical", "onnx"), default="classical")
    p.add_argument("--json", action="store_true")
    p.add_argument("--robots", type=int, default=None, metavar="N",
                   help="N robots along the belt (copies of the configured one, --spacing-mm apart); also runs the "
                        "first alone on the same seed and calibration and reports the ratio")
    p.add_argument("--spacing-mm", type=float, default=1200.0, help="distance between neighbouring robots (mm)")
    p.add_argument("--fault", action="append", default=[], metavar="ROBOT@S[:KIND]",
                   help="stop one robot during the line's run, e.g. r2@120:estop (its zone's e-stop) or r1@60:cut "
                        "(its robot's connection lost); repeatable")
    p.add_argument("--line-stops", action="store_true",
                   help="with --robots: one robot's fault stops the line (default: the others sort on)")
    p.add_argument("--truth-out", metavar="FILE", default=None,
                   help="write the simulator's truth log as JSON lines (one policy only): two runs with the same "
                        "seed give the same file")
    p.set_defaults(func=main)
