"""``cell check``, ``cell run`` and ``cell replay``."""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from cell.config import Config, load_config, summary
from cell.control import Controller
from cell.image import Command, CommandKind, InputImage, OutputImage
from cell.log import setup_logging
from cell.record import read_recording, replay
from cell.runtime import CellRuntime, build_planner
from cell.simio import SimulatedIO


class SimIOPlant:
    """:class:`cell.runtime.PlantIO` over the in-process stand-in (no simulator processes)."""

    def __init__(self, cfg: Config):
        self.io = SimulatedIO(belt_mm_s=cfg.belt.nominal_speed_mm_s, counts_per_mm=cfg.belt.counts_per_mm)

    def read(self) -> InputImage:
        self.io.advance(time.monotonic_ns())
        return self.io.read()

    def write(self, out: OutputImage) -> None:
        self.io.write(out)

    def safe(self) -> None:
        self.io.target = self.io.pos
        self.io.valve = False

    def close(self) -> None:
        pass


def build_controller(cfg: Config, calibration: Any, synthetic: bool) -> Controller:
    planner = build_planner(cfg, None if synthetic else calibration)
    return Controller(cfg, planner, calibrated=synthetic or calibration is not None)


def cmd_check(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    print(summary(cfg))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    cfg = load_config(args.config)
    record = Path(args.record) if args.record else cfg.paths.record
    if args.sim:
        from cell.live import build_live
        rt = build_live(cfg, args, record)
    else:
        if not args.simio:
            from cell.live import build_hardware
            rt = build_hardware(cfg, args, record)
        else:
            ctl = build_controller(cfg, None, synthetic=True)
            rt = CellRuntime(cfg, SimIOPlant(cfg), ctl, record=record,
                             header={"config": cfg, "calibration": None, "synthetic": True})
    if args.start:
        rt.submit(CommandKind.START)
    stats = rt.run(duration_s=args.seconds)
    if args.summary:
        print(json.dumps({"status": rt.status(), "scan": stats.as_dict()}, default=str))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    rec = read_recording(args.file)
    cfg: Config = rec.header["config"]
    ctl = build_controller(cfg, rec.header.get("calibration"), bool(rec.header.get("synthetic")))
    res = replay(rec, ctl.step)
    tail = " (the file ends in a torn record, ignored)" if res.torn_tail else ""
    if res.first_difference is None:
        print(f"replayed {res.scans} scans: outputs identical{tail}")
        return 0
    r = rec.records[res.first_difference]
    print(f"replay differs at scan {res.first_difference} (now={r.now_ns} ns) of {res.scans}{tail}")
    print(f"  recorded: {res.expected}")
    print(f"  replayed: {res.got}")
    return 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="validate cell.yaml and the recipes; print a summary")
    p.add_argument("--config", default="cell.yaml")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("run", help="run the cell (hardware from cell.yaml, --sim for the live simulator)")
    p.add_argument("--config", default="cell.yaml")
    p.add_argument("--sim", action="store_true", help="talk to `cell sim` on loopback through the real drivers")
    p.add_argument("--simio", action="store_true", help="in-process stand-in plant with synthetic targets")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--start", action="store_true", help="start sorting at once (else wait for `cell start`)")
    p.add_argument("--record", default="", help="record every scan to this file for `cell replay`")
    p.add_argument("--summary", action="store_true", help="print a JSON status summary at exit")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="re-run step over a recording and check the outputs are identical")
    p.add_argument("file")
    p.set_defaults(func=cmd_replay)
