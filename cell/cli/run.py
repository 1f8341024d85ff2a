"""``cell check``, ``cell run`` and ``cell replay``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cell.config.loader import Config, load_config, summary
from cell.core.image import CommandKind
from cell.core.log import setup_logging
from cell.engine.record import read_recording, replay
from cell.engine.runtime import CellRuntime
from cell.engine.wiring import build_controller
from cell.kin.reach import require_reachable


def cmd_check(args: argparse.Namespace) -> int:
    from cell.io.devices import driven
    from cell.io.profile import resolve_profiles
    from cell.vision.detectors import unmapped_classes_error

    cfg = load_config(args.config)
    resolve_profiles(driven(cfg.devices.values()))  # a device's register profile is checked too
    require_reachable(cfg)  # home and bins within the robot's reach
    v = cfg.vision
    unmapped = unmapped_classes_error(v.detector, v.model, v.labels, v.classes, cfg.recipe_labels)
    if unmapped:  # a model class no recipe takes: refused at start too, said here first
        print(f"cell check: {unmapped}", file=sys.stderr)
        return 1
    calibration = _calibration_line(cfg)  # (and the pick window within it: before "OK" is printed)
    print(summary(cfg))
    print(calibration)
    return 0


def _calibration_line(cfg: Config) -> str:
    """The calibration the cell would run with: told, not a configuration error (a new cell has none)."""
    from cell.calib.calfile import CalibFileError
    from cell.calib.plausible import load_for_cell

    try:
        cf = load_for_cell(cfg.paths.calibration, cfg)
    except CalibFileError as exc:
        return "  calibration NOT usable, the cell will not sort until it is fixed:\n" + \
            "\n".join(f"    {line}" for line in str(exc).splitlines())
    from cell.track.window import require_window_in_reach

    reach = require_window_in_reach(cfg, cf.result)  # none of it in reach: a configuration error
    shares = ", ".join(f"{tool} {share:.0%}" for tool, share in reach.items())
    return (f"  calibration {cf.path}: OK ({cf.result.method}, {cf.created_utc or 'undated'}); pick window in "
            f"reach (of points sampled a belt width either side of the board): {shares}")


def cmd_run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    cfg = load_config(args.config)
    if not args.no_api:
        from cell.service.instance import AlreadyRunning, hold_instance_lock
        try:
            lock = hold_instance_lock(cfg.paths.socket)  # noqa: F841 - held until the process exits
        except AlreadyRunning as e:
            print(f"cell run: {e}", file=sys.stderr)
            return 1
        except OSError as e:
            print(f"cell run: cannot lock {cfg.paths.socket}.lock ({e.strerror}): check paths.socket in "
                  f"{cfg.file} and that its folder is writable", file=sys.stderr)
            return 1
    record = Path(args.record) if args.record else cfg.paths.record
    if args.sim:
        from cell.engine.live import build_live
        rt = build_live(cfg, args, record)
    else:
        if not args.simio:
            from cell.engine.live import build_hardware
            rt = build_hardware(cfg, args, record)
        else:
            from cell.sim.plant_io import RealTimePlant
            ctl = build_controller(cfg, None, synthetic=True)
            plant = RealTimePlant(cfg)
            rt = CellRuntime(cfg, plant, ctl, record=record,
                             header={"config": cfg, "calibration": None, "synthetic": True})
            rt.add_slack_hook(lambda _left: plant.service())  # the simulator's work beside the scan
    # a 5 ms GIL switch interval would let a busy API or driver thread delay a scan
    writer = _stats_writer(cfg, rt)
    ops = page = None
    if not args.no_api:
        from cell.service.api import attach_ops
        ops = attach_ops(rt, cfg, on_reload=lambda recipes: _stage_recipes(rt, recipes), statistics=writer.status)
        from cell.service.web import WebStartError, attach_web
        try:
            page = attach_web(ops, rt, cfg)
        except WebStartError as e:
            ops.close()
            writer.close()
            print(f"cell run: {e}", file=sys.stderr)
            return 1
        if page is not None:
            print(f"cell run: the operator's page is at {page.url}", file=sys.stderr)
    if args.start:
        wait_ready = getattr(rt.io, "wait_ready", None)
        if wait_ready is not None and not wait_ready(30.0):  # (the start names what is missing)
            print("cell run --start: devices or camera not ready after 30 s; starting anyway", file=sys.stderr)
        rt.submit(CommandKind.START)
    try:
        stats = rt.run(duration_s=args.seconds)
    finally:
        if page is not None:
            page.stop()
        if ops is not None:
            ops.close()
        writer.close()
    if args.summary:
        from cell.service.status import cell_status

        status = cell_status(rt, statistics=writer.status()).as_dict()
        print(json.dumps({"status": status, "scan": stats.as_dict()}, default=str))
    return 0


def _stats_writer(cfg: Config, rt: CellRuntime):  # noqa: ANN202
    """Every pick and every target into SQLite, off the scan (the event sink's thread).  The file is
    opened in the writer's thread: an unusable one is logged once and the cell runs without."""
    from cell.service.stats import StatsWriter

    writer = StatsWriter(cfg.paths.stats_db, log=rt.log).start()
    rt.sink.handlers.append(writer.on_event)
    return writer


def _stage_recipes(rt: CellRuntime, recipes: tuple) -> int:
    """A validated recipe set: a command of the next scan's input image (so the recording holds
    it), applied by step at the next pick boundary."""
    return rt.submit(CommandKind.RELOAD, str(len(recipes)), recipes=tuple(recipes))


def cmd_replay(args: argparse.Namespace) -> int:
    try:
        rec = read_recording(args.file)
    except (OSError, ValueError) as exc:
        print(f"cannot replay {args.file}: {exc}", file=sys.stderr)
        return 1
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
    p.add_argument("--simio", action="store_true", help="the simulated plant in process (no camera), synthetic targets")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--start", action="store_true", help="start sorting at once (else wait for `cell start`)")
    p.add_argument("--record", default="", help="record every scan to this file for `cell replay`")
    p.add_argument("--summary", action="store_true", help="print a JSON status summary at exit")
    p.add_argument("--no-api", action="store_true", help="do not open the control socket")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="re-run step over a recording and check the outputs are identical")
    p.add_argument("file")
    p.set_defaults(func=cmd_replay)
