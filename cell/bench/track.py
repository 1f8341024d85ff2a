"""``cell bench track``: per-call cost of the tracker and scheduler with N targets on the belt.

Synthetic, deterministic inputs (the simulator's nominal geometry, a 104 mm/s belt sampled
every 2 ms, N targets spread over the approach zone and the pick window).  Each figure is the
best of several repeats of many calls (``time.perf_counter_ns``), i.e. the host's cost without
the noise of other processes; the median is printed beside it.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from typing import Any, Callable


from cell.core.image import Detection
from cell.kin.fromconfig import workspace_from
from cell.track.belt import BeltTracker
from cell.track.frame import BeltMap
from cell.track.params import TrackParams
from cell.track.reach import FastWorkspace
from cell.track.schedule import InterceptPolicy, Stage, track_point
from cell.track.targets import TargetTable
from cell.bench.track_cell import KE, default_book, nominal_frame

def _time(fn: Callable[[], Any], number: int, repeat: int) -> tuple[float, float]:
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter_ns() - t0) / number / 1e3)
    return min(runs), statistics.median(runs)


def run(cfg: Any, n_targets: int = 50, number: int = 300, repeat: int = 5) -> dict[str, Any]:
    """``cfg``: the cell's configuration, for the robot's workspace."""
    frame = nominal_frame()
    bmap = BeltMap(frame)
    params = TrackParams(max_targets=max(64, n_targets))
    book = default_book()
    v = 104.0
    t0 = 1_000_000_000
    belt = BeltTracker(KE, capacity=params.belt_history)
    t = t0
    for _ in range(1500):  # 3 s of 2 ms samples
        belt.update(t, v * (t - t0) * 1e-9 / KE)
        t += 2_000_000
    now = t
    table = TargetTable(params, bmap)
    labels = ("plastic_bottle", "glass_bottle", "metal_can", "carton")
    # spread along the belt from 400 mm before the window to its end, across ±200 mm
    s_now = belt.position_at(now)
    c, s = bmap.c, bmap.s
    dets = []
    for k in range(n_targets):
        bx_now = 400.0 + (1500.0 - 400.0) * k / max(1, n_targets - 1)
        by = -200.0 + (k * 53) % 400
        te = now - 100_000_000
        bx_e = bx_now - (s_now - belt.position_at(te))
        dets.append(Detection(te - k, labels[k % 4], 0.9, 0.0, 0.0, c * bx_e - s * by,
                              s * bx_e + c * by, 15.0 * k, 60.0, 180.0))
    table.add_detections(dets, belt, now)
    assert len(table) == n_targets, len(table)
    pol = InterceptPolicy(params, book, bmap, in_workspace=FastWorkspace(workspace_from(cfg.robot)))
    robot = (0.0, 0.0, -790.0, 0.0)
    plan = pol.choose(now, robot, table, belt)
    assert plan is not None
    tick = [now]

    def upd() -> None:
        tick[0] += 2_000_000
        belt.update(tick[0], v * (tick[0] - t0) * 1e-9 / KE)

    # 10 new detections of objects already known (the duplicate path: 50 comparisons each)
    again = dets[:10]
    scratch = TargetTable(params, bmap)
    scratch.add_detections(dets, belt, now)
    frame_no = [0]

    def merge10() -> None:
        # a new frame each call (one detection per target per exposure), same objects
        # (a later exposure; the board point moved by the belt travel in between)
        frame_no[0] += 1
        dt = frame_no[0] * 1_000
        out = []
        for d in again:
            ds = belt.position_at(d.t_exposure_ns + dt) - belt.position_at(d.t_exposure_ns)
            out.append(Detection(d.t_exposure_ns + dt, d.label, d.confidence, 0, 0,
                                 d.x_mm + c * ds, d.y_mm + s * ds, d.angle_deg, d.width_mm,
                                 d.length_mm))
        scratch.add_detections(out, belt, now)

    results = {}
    for name, fn in (
        ("belt.update", upd),
        ("belt.position_at", lambda: belt.position_at(now - 10_000_000)),
        ("table.update", lambda: table.update(now, belt)),
        ("table.add_detections(10 duplicates)", merge10),
        ("policy.choose", lambda: pol.choose(now, robot, table, belt)),
        ("policy.move_for(GRASP)", lambda: pol.move_for(plan, Stage.GRASP, now, belt)),
        ("track_point", lambda: track_point(plan, now, belt)),
    ):
        best, med = _time(fn, number, repeat)
        results[name] = {"best_us": round(best, 2), "median_us": round(med, 2)}
    assert len(scratch) == n_targets, len(scratch)  # they merged, nothing new
    per_scan = (results["belt.update"]["best_us"] + results["table.update"]["best_us"]
                + results["track_point"]["best_us"])
    return {"targets": n_targets, "calls": number, "repeats": repeat, "timings": results,
            "per_scan_us": round(per_scan, 2),
            "note": "per_scan = belt.update + table.update + track_point (every scan); "
                    "choose runs when the robot is free"}


def format_table(r: dict[str, Any]) -> str:
    lines = [f"cell bench track: {r['targets']} targets, best/median of {r['repeats']} x "
             f"{r['calls']} calls", f"{'call':<40}{'best µs':>10}{'median µs':>12}"]
    for k, v in r["timings"].items():
        lines.append(f"{k:<40}{v['best_us']:>10.2f}{v['median_us']:>12.2f}")
    lines.append(f"{'every scan (update+expire+track)':<40}{r['per_scan_us']:>10.2f}")
    return "\n".join(lines)


def cmd_bench(args: argparse.Namespace) -> int:
    from cell.config.loader import load_config

    cfg = load_config(args.config)
    if getattr(args, "loop", False) and getattr(args, "machine", False):
        from cell.bench.track_loop import run_machine_loop

        out = {pol: run_machine_loop(cfg, pol, seconds=args.seconds, belt_mm_s=args.belt,
                                     rate_per_s=args.rate, seed=args.seed)
               for pol in ("intercept", "baseline")}
        print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
        return 0
    if getattr(args, "loop", False):
        from cell.bench.track_loop import run_loop

        out = {pol: run_loop(cfg, pol, seconds=args.seconds, belt_mm_s=args.belt,
                             rate_per_s=args.rate, seed=args.seed).as_dict()
               for pol in ("intercept", "baseline")}
        b = out["baseline"]["succeeded"]
        out["ratio"] = round(out["intercept"]["succeeded"] / b, 3) if b else None
        if args.json:
            print(json.dumps(out))
        else:
            print(f"closed loop, {args.seconds:g} s virtual, belt {args.belt:g} mm/s, "
                  f"{args.rate:g} objects/s, seed {args.seed} (the simulator's robot model)")
            print(f"{'policy':<10}{'objects':>8}{'tried':>7}{'ok':>6}{'per hour':>10}"
                  f"{'ok/tried':>10}{'err mm':>8}  failures")
            for pol in ("intercept", "baseline"):
                d = out[pol]
                rate = "-" if d["success_rate"] is None else f"{100 * d['success_rate']:.1f} %"
                print(f"{pol:<10}{d['objects']:>8}{d['attempted']:>7}{d['succeeded']:>6}"
                      f"{d['picks_per_hour']:>10.0f}{rate:>10}{d['max_err_mm']:>8.2f}  "
                      f"{d['failed']}")
            print(f"intercept / baseline successful picks: {out['ratio']}")
        return 0
    r = run(cfg, args.targets, args.calls, args.repeat)
    print(json.dumps(r) if args.json else format_table(r))
    return 0


def _along(mm: float) -> Any:
    import numpy as np

    T = np.eye(4)
    T[0, 3] = mm
    return T


class FeedPlanner:
    """The real :class:`~cell.track.planner.TrackingPlanner` kept at about ``n_targets``
    targets by a synthetic camera feed — for ``cell bench scan`` (its ``feed(now)`` hook puts
    the detections into the input image, so the scan does the real per-detection work).

    Targets are spaced evenly from the camera to the downstream line in four lanes across
    the belt (neighbours farther apart than the duplicate radius); the calibration is the
    simulator's nominal cell with the configured L1, L2 and encoder scale.
    """

    def __init__(self, cfg: Any, n_targets: int = 50) -> None:
        from dataclasses import replace

        from cell.track.planner import TrackingPlanner

        frame = replace(nominal_frame(), Ke=1.0 / cfg.belt.counts_per_mm,
                        L1=cfg.lines.upstream_mm, L2=cfg.lines.downstream_mm)
        # a robot further down the line: the same frame moved along the belt (F_B x)
        frames = [replace(frame, T_BR=frame.T_BR @ _along(-p.offset_mm), L1=frame.L1 + p.offset_mm)
                  for p in cfg.robots]
        self.inner = TrackingPlanner(cfg, frames, max_targets=max(64, 2 * n_targets), deferred=True)
        self.n = n_targets
        self.spacing = (frame.L1 + frame.L2 + cfg.robots[-1].offset_mm) / n_targets
        self.labels = sorted({lab for r in cfg.recipes if r.enabled for lab in r.labels}) \
            or ["plastic_bottle"]
        self._k = 0
        self._s_last: float | None = None
        self._frame = frame
        self.observe = self.inner.observe
        self.next_job = self.inner.next_job
        self.propose = self.inner.propose
        self.deferred = self.inner.deferred
        self.finished = self.inner.finished
        self.set_recipes = self.inner.set_recipes
        self.target_count = self.inner.target_count
        self.robot = self.inner.robot

    def _det(self, bx: float, t_e: int) -> Detection:
        k = self._k
        self._k += 1
        by = (-150.0, -50.0, 50.0, 150.0)[k % 4]
        c, s = math.cos(self._frame.theta), math.sin(self._frame.theta)
        return Detection(t_e, self.labels[k % len(self.labels)], 0.9, 0.0, 0.0,
                         c * bx - s * by, s * bx + c * by, 10.0 * (k % 18), 60.0, 180.0)

    def feed(self, now_ns: int) -> tuple[Detection, ...]:
        belt = self.inner.tracking.belt
        if not belt.ready:
            return ()
        t_e = belt.last_t_ns  # a measured sample: the exposure sits exactly on the belt
        s = belt.position_at(t_e)
        if self._s_last is None:  # first fill: the whole stretch camera → downstream line
            self._s_last = s
            return tuple(self._det(i * self.spacing, t_e) for i in range(self.n))
        if s - self._s_last >= self.spacing:
            self._s_last += self.spacing
            return (self._det(0.0, t_e),)
        return ()


def register_bench(bench_sub: Any) -> None:
    """``cell bench track [--targets N] [--calls N] [--repeat N] [--json]``
    ``cell bench track --loop [--seconds S] [--belt MM_S] [--rate N_PER_S] [--seed S]``."""
    p = bench_sub.add_parser("track", help="per-call cost of belt tracking and scheduling")
    p.add_argument("--config", default="cell.yaml", help="the cell's configuration (its robot workspace)")
    p.add_argument("--targets", type=int, default=50)
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--json", action="store_true")
    p.add_argument("--loop", action="store_true",
                   help="closed-loop check of both policies against the simulator's robot model")
    p.add_argument("--seconds", type=float, default=120.0, help="virtual seconds (--loop)")
    p.add_argument("--belt", type=float, default=300.0, help="belt speed mm/s (--loop)")
    p.add_argument("--rate", type=float, default=2.0, help="objects per second (--loop)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--machine", action="store_true",
                   help="--loop through the controller's PickMachine and TrackingPlanner")
    p.set_defaults(func=cmd_bench)
