"""`cell calibrate solve|camera|board` and `cell bench calib`."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cell.core.fileio import write_text_atomic

DEFAULT_CALFILE = "var/calibration.yaml"


def register(sub: argparse._SubParsersAction) -> None:
    cal = sub.add_parser("calibrate", help="HECE-IC calibration: solve touches, camera, print the board")
    csub = cal.add_subparsers(dest="calibrate_cmd", metavar="STEP")
    csub.required = True

    p = csub.add_parser("solve", help="solve a touch log (robot <-> belt <-> encoder)")
    p.add_argument("touches", nargs="+",
                   help="touch log YAML; on a line of robots one per robot, upstream first (r1.yaml r2.yaml ...)")
    p.add_argument("--names", default="",
                   help="the robots' names for several touch logs, comma separated (default r1,r2,...)")
    p.add_argument("--method", choices=("paper", "joint"), default="joint",
                   help="paper = eqs. 4-22 as published; joint = one least-squares fit of all touches (default)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--write", action="store_true", help="write the calibration file")
    p.add_argument("--calfile", default=DEFAULT_CALFILE, help=f"calibration file to write (default {DEFAULT_CALFILE})")
    p.add_argument("--camera", help="camera file from `cell calibrate camera --out` to include")
    p.add_argument("--force", action="store_true", help="write even if the touch checks fail")
    p.set_defaults(func=cmd_solve)

    p = csub.add_parser("camera", help="camera intrinsics + belt-plane map from >= 10 board images")
    p.add_argument("--images", required=True, help="directory of images; the last by name is the board at E0")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", help="write the camera file (YAML or JSON by suffix)")
    p.add_argument("--min-images", type=int, default=10)
    p.set_defaults(func=cmd_camera)

    p = csub.add_parser("board", help="print file of the A4 calibration board at exact scale")
    p.add_argument("--out", required=True, help="FILE.pdf or FILE.png")
    p.add_argument("--dpi", type=float, default=300.0)
    p.set_defaults(func=cmd_board)


def _load_camera(path: str) -> Any:
    from cell.calib.calfile import CalibFileError
    from cell.calib.camera import CameraModel

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        d = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
        return CameraModel.from_dict(d["camera"] if isinstance(d, dict) and "camera" in d else d)
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise CalibFileError(f"{path}: not a camera file from `cell calibrate camera --out`: {exc}") from None


def solve_report(log: Any, method: str) -> tuple[Any, Any, dict[str, Any]]:
    """Checks + solve + validation for a touch log: (check report, result, JSON-ready dict)."""
    from cell.calib.checks import check_touches
    from cell.calib.solve import solve

    t = log.touches()
    checks = check_touches(t)
    res = solve(t, method)
    per = []
    for v in log.validation:
        p = log.board.corner(*v.corner)
        count = res.e1 if v.at == "upstream" else res.e2
        pred = res.predict_at(p[None], count)[0]
        per.append({"corner": list(v.corner), "at": v.at, "error_mm": float(np.linalg.norm(pred - v.robot)),
                    "line": v.line})
    errs = [x["error_mm"] for x in per]
    validation = {"mean_mm": float(np.mean(errs)) if errs else None,
                  "max_mm": float(np.max(errs)) if errs else None, "points": per}
    out = {
        "method": res.method,
        "T_BR": res.T_BR.tolist(),
        "theta_deg": math.degrees(res.theta),
        "Ke": res.Ke,
        "L1": res.L1,
        "L2": res.L2,
        "touch_residuals_mm": {r.name: r.norm_mm for r in res.residuals},
        "warnings": [f"check: {m}" for m in checks.messages()] + list(res.warnings),
        "validation": validation,
        "checks_ok": checks.ok,
    }
    return checks, res, out


def cmd_solve(args: argparse.Namespace) -> int:
    from cell.calib.calfile import CalibFile, CalibFileError, write_calibration
    from cell.calib.solve import SolveError
    from cell.calib.touches import read_touch_log

    names = [n.strip() for n in args.names.split(",") if n.strip()] or [f"r{k + 1}" for k in range(len(args.touches))]
    if len(names) != len(args.touches) or len(set(names)) != len(names):
        print(f"--names: give one distinct name per touch log ({len(args.touches)}), got {args.names!r}",
              file=sys.stderr)
        return 2
    logs = [read_touch_log(t) for t in args.touches]  # ConfigError -> file:line list by the top-level cli
    solved = []
    for path, log in zip(args.touches, logs):
        try:
            solved.append(solve_report(log, args.method))
        except SolveError as exc:
            print(f"{path}: cannot solve: {exc}", file=sys.stderr)
            return 2
    e0 = {round(log.e0, 3) for log in logs}
    if len(e0) > 1:
        print(f"{', '.join(args.touches)}: the touch logs have different e0 {sorted(e0)}: every robot of a line "
              "touches the one board photographed once (step 1) — calibrate the line in one session", file=sys.stderr)
        return 2
    try:
        camera = _load_camera(args.camera) if args.camera else None
    except CalibFileError as exc:
        print(f"{args.camera}: {exc}", file=sys.stderr)
        return 2
    outs = [o for _, _, o in solved]
    if args.json:
        print(json.dumps(outs[0] if len(outs) == 1 else {"robots": dict(zip(names, outs))}))
    else:
        for name, o, log in zip(names, outs, logs):
            if len(logs) > 1:
                print(f"robot {name} ({log.path}):")
            _print_solve(o, log)
    ok = all(c.ok for c, _, _ in solved)
    if args.write:
        if not ok and not args.force:
            print(f"not written: the touch checks failed (redo the named touches, or --force)", file=sys.stderr)
            return 2
        first = logs[0]
        cf = CalibFile(solved[0][1], camera, inputs=first.to_dict(), validation=outs[0]["validation"],
                       encoder_wrap=first.wrap, others=tuple((n, r) for n, (_, r, _) in zip(names[1:], solved[1:])))
        path = write_calibration(args.calfile, cf)
        if not args.json:
            print(f"written {path}" + ("" if camera else " (no camera part: add --camera CAMERA.yaml)"))
    return 0 if ok else 2


def _print_solve(out: dict[str, Any], log: Any) -> None:
    T = np.array(out["T_BR"])
    print(f"method {out['method']}")
    print("T_B^R =")
    for row in T:
        print("  [" + " ".join(f"{v:11.5f}" for v in row) + "]")
    print(f"theta = {out['theta_deg']:.4f} deg   Ke = {out['Ke']:.6g} mm/count   "
          f"L1 = {out['L1']:.2f} mm   L2 = {out['L2']:.2f} mm")
    print("touch residuals:")
    for name, mm in out["touch_residuals_mm"].items():
        line = log.lines.get(name)
        print(f"  {name:<20} {mm:7.3f} mm" + (f"   ({log.path}:{line})" if line else ""))
    v = out["validation"]
    if v["points"]:
        print(f"validation: mean {v['mean_mm']:.3f} mm, max {v['max_mm']:.3f} mm")
        for p in v["points"]:
            print(f"  corner {p['corner']} at {p['at']:<10} {p['error_mm']:7.3f} mm   ({log.path}:{p['line']})")
    for w in out["warnings"]:
        print(f"warning: {w}")


def cmd_camera(args: argparse.Namespace) -> int:
    from cell.calib.camera import CameraCalibrationError, calibrate, load_images

    try:
        images = load_images(args.images)
        cal = calibrate(images, min_images=args.min_images)
    except (CameraCalibrationError, OSError) as exc:
        print(f"camera calibration failed: {exc}", file=sys.stderr)
        return 2
    d = cal.to_dict()
    if args.out:
        p = Path(args.out)
        write_text_atomic(p, json.dumps(d, indent=2) if p.suffix.lower() == ".json" else
                          yaml.safe_dump(d, sort_keys=False, default_flow_style=None))
    if args.json:
        print(json.dumps(d))
        return 0
    m = cal.model
    print(f"{sum(i.accepted for i in cal.images)} of {len(cal.images)} images used, RMS reprojection {m.rms_px:.3f} px, "
          f"coverage {cal.coverage * 100:.0f} %")
    print(f"fx {m.K[0, 0]:.2f} fy {m.K[1, 1]:.2f} cx {m.K[0, 2]:.2f} cy {m.K[1, 2]:.2f}  dist "
          + " ".join(f"{v:.5f}" for v in m.dist))
    for i in cal.images:
        state = f"{i.reproj_rms_px:.3f} px ({i.method})" if i.accepted else f"rejected: {i.reason}"
        print(f"  {i.name:<30} {state}")
    for w in cal.warnings:
        print(f"warning: {w}")
    if args.out:
        print(f"written {args.out}")
    return 0


def cmd_board(args: argparse.Namespace) -> int:
    from cell.calib.board import write_board

    try:
        path = write_board(args.out, dpi=args.dpi)
    except ValueError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    print(f"written {path}: A4 landscape, print at 100 % and check the 100 mm ruler")
    return 0
