"""Operator commands against the running cell: status, start/stop/reset, recipes, jog.

``register(sub)`` adds them to the `cell` command's subparsers.  start, stop, reset (and each
jog and calibration key) return once the controller has accepted or refused the command: the
API's reply waits for step's answer.  Exit codes: 0 done, 1 refused by the cell (the reason on
stderr), 2 usage, 3 no cell listening (as LSB `status` does).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cell.service.guide import GUIDE_KEYS, STEP_TEXT, progress, touch_numbers, upstream_check
from cell.service.client import ApiClient, ApiClientError, CellNotRunning, CellRefused, resolve_socket

DEFAULT_CONFIG = "/etc/cell/cell.yaml"
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NOT_RUNNING = 0, 1, 2, 3


def config_socket(config_path: str | None) -> str | None:
    """``paths.socket`` of the configuration (relative paths are relative to its folder).

    Read leniently on purpose: a broken configuration must not stop `cell status` from
    reaching a running cell, so any problem here just means "not known".  The file is the
    one given, else $CELL_CONFIG, else ./cell.yaml (as `cell run`), else /etc/cell/cell.yaml.
    """
    if config_path:
        candidates = [Path(config_path)]
    elif os.environ.get("CELL_CONFIG"):
        candidates = [Path(os.environ["CELL_CONFIG"])]
    else:
        candidates = [Path("cell.yaml"), Path(DEFAULT_CONFIG)]
    for path in candidates:
        try:
            import yaml

            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except Exception:
            continue
        paths = data.get("paths") if isinstance(data, dict) else None
        sock = paths.get("socket") if isinstance(paths, dict) else None
        if not isinstance(sock, str) or not sock:
            return None
        p = Path(sock).expanduser()
        return str(p if p.is_absolute() else path.resolve().parent / p)
    return None


def client_from_args(args: argparse.Namespace) -> ApiClient:
    path = resolve_socket(getattr(args, "socket", None),
                          config_socket(getattr(args, "config", None)))
    return ApiClient(path, timeout=getattr(args, "timeout", 5.0))


def _guard(fn: Callable[[argparse.Namespace, ApiClient], int]
           ) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        try:
            with client_from_args(args) as client:
                return fn(args, client)
        except CellNotRunning as e:
            print(f"cell {args.ops_cmd}: {e}", file=sys.stderr)
            return EXIT_NOT_RUNNING
        except CellRefused as e:
            msg = str(e)  # a command's refusal names itself ("reset refused: ...")
            print(f"cell {args.ops_cmd}: {msg if 'refused' in msg else 'refused: ' + msg}", file=sys.stderr)
            return EXIT_REFUSED
        except ApiClientError as e:
            print(f"cell {args.ops_cmd}: {e}", file=sys.stderr)
            return EXIT_REFUSED
    return run


# ---------------------------------------------------------------- status

def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-3 and v else f"{v:.2f}".rstrip("0").rstrip(".")
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))[:60]
    return str(v)


def _fmt_items(d: Mapping[str, Any], skip: Sequence[str] = ()) -> str:
    return "  ".join(f"{k} {_fmt_value(v)}" for k, v in d.items()
                     if k not in skip and v not in ("", None))


# the fields of each device's snapshot (cell.core.image) that `cell status` shows
_DEVICE_SUMMARY: dict[str, tuple[str, ...]] = {
    "robot": ("x", "y", "z", "r", "moving", "powered", "refused", "errors", "last_error", "age_ns"),
    "conveyor": ("running", "forward", "freq_pct", "fault_code"),
    "encoder": ("count", "rejected_jumps"),
    "gripper": ("position_mm", "moving", "holding"),
    "vacuum": ("valve_on", "pressure_kpa"),
    "safety": ("estop", "guard_closed", "monitored"),
    "vision": ("alive", "frames", "fps", "frame_age_ns", "drops", "restarts"),
}


def _fault_text(fault: Any) -> str:
    if not fault:
        return "no fault"
    if isinstance(fault, Mapping):
        parts = [str(fault[k]) for k in ("reason", "detail") if fault.get(k)]
        text = "FAULT: " + (": ".join(parts) or "no reason given")
        return text + (f" — {fault['advice']}" if fault.get("advice") else "")
    return f"FAULT: {fault}"


def _fmt_entry(v: Any) -> str:
    return _fmt_items(v) if isinstance(v, Mapping) else _fmt_value(v)


def format_status(s: Mapping[str, Any]) -> str:
    """The human summary of a status reply (``CellStatus.as_dict()``; tolerant: prints what it
    does not know, skips what is missing)."""
    lines = [f"state: {s.get('state', '?')}    {_fault_text(s.get('fault'))}"]
    if isinstance(s.get("scan"), Mapping) and s["scan"]:
        scan = s["scan"]
        nested = [k for k, v in scan.items() if isinstance(v, Mapping)]
        lines.append(f"scan: {_fmt_items(scan, skip=nested)}")
        lines += [f"  {k}: {_fmt_items(scan[k])}" for k in nested]
    devices = s.get("devices")
    if isinstance(devices, Mapping) and devices:
        lines.append("devices:")
        for name, d in devices.items():
            if not isinstance(d, Mapping):
                lines.append(f"  {name:<9} {_fmt_value(d)}")
                continue
            keys = _DEVICE_SUMMARY.get(name)
            shown = {k: d[k] for k in keys if k in d} if keys else \
                {k: v for k, v in d.items() if k not in ("health", "error", "t_ns")}
            health = str(d.get("health", "?"))
            err = f"  error: {d['error']}" if d.get("error") else ""
            lines.append(f"  {name:<9} {health:<8} {_fmt_items(shown)}{err}".rstrip())
    robots = s.get("robots")
    if isinstance(robots, list) and len(robots) > 1:  # a line of robots: each one's own state
        lines.append("robots:")
        for r in robots:
            if isinstance(r, Mapping):
                f = r.get("fault")
                state = "sorting" if not isinstance(f, Mapping) else \
                    f"STOPPED: {f.get('reason')}: {f.get('detail')} — {f.get('advice')}"
                pos = " ".join(f"{v:.1f}" for v in r.get("position") or ())
                lines.append(f"  {r.get('name', '?'):<4} pick {r.get('pick', '?'):<9} ok {r.get('picks_ok', 0)} "
                             f"failed {r.get('picks_failed', 0)}  at [{pos}]  {state}")
    targets = s.get("targets")
    if isinstance(targets, list):
        lines.append(f"targets: {len(targets)}")
        lines += [f"  {_fmt_entry(t)}" for t in targets[:5]]
    elif targets is not None:
        lines.append(f"targets: {_fmt_value(targets)}")
    picks = s.get("last_picks")
    if isinstance(picks, list):
        lines.append(f"last picks: {len(picks)}" + ("" if picks else " (none yet)"))
        lines += [f"  {_fmt_entry(p)}" for p in picks[-5:]]
    st = s.get("statistics")
    if isinstance(st, Mapping):
        lines.append(f"statistics: OFF — {st.get('error') or 'the database is unusable'}" if st.get("on") is False
                     else f"statistics: on  {_fmt_items(st, skip=('on',))}")
    known = {"state", "fault", "scan", "devices", "targets", "last_picks", "statistics", "robots"}
    for k, v in s.items():
        if k not in known and v is not None:
            lines.append(f"{k}: {_fmt_entry(v)}")
    return "\n".join(lines)


def cmd_status(args: argparse.Namespace, client: ApiClient) -> int:
    status = client.call("status")
    if args.json:
        print(json.dumps(status, sort_keys=True))
    else:
        print(format_status(status))
    return EXIT_OK


def _print_result(verb: str, result: Mapping[str, Any]) -> None:
    msg = result.get("message")
    print(msg if isinstance(msg, str) and msg else f"{verb}: accepted")


def _simple(verb: str) -> Callable[[argparse.Namespace, ApiClient], int]:
    def run(args: argparse.Namespace, client: ApiClient) -> int:
        _print_result(verb, client.call(verb))
        return EXIT_OK
    return run


def cmd_recipes(args: argparse.Namespace, client: ApiClient) -> int:
    cmd = "recipes_check" if args.action == "check" else "recipes_reload"
    result = client.call(cmd)
    problems = result.get("problems") or []
    if result.get("valid") is False or problems:
        print(f"recipes are NOT valid{'; the old recipes stay in use' if cmd == 'recipes_reload' else ''}:")
        for p in problems:
            print(f"  {p}")
        return EXIT_REFUSED
    names = result.get("recipes")
    what = "valid" if cmd == "recipes_check" else "reloaded (applied at the next pick boundary)"
    print(f"recipes {what}" + (f": {', '.join(map(str, names))}" if isinstance(names, list) else ""))
    if isinstance(result.get("message"), str):
        print(result["message"])
    return EXIT_OK


def cmd_jog(args: argparse.Namespace, client: ApiClient) -> int:
    from cell.cli.jog import run_jog

    return run_jog(client, robot=args.robot)


# ---------------------------------------------------------------- calibrate guide

def finish_calibration(result: Mapping[str, Any], out_path: Path, method: str,
                       write: Callable[[str], None]) -> int:
    """Write the touch log, check and solve it, show the residuals and what to redo; on a line
    of robots one touch log per robot (the first at ``out_path``, the others beside it)."""
    robots = result.get("robots")
    if not robots:
        return _finish_one(result, out_path, method, write)
    paths, rc = [], EXIT_OK
    for k, r in enumerate(robots):
        path = out_path if k == 0 else out_path.with_name(f"{out_path.stem}-{r['name']}{out_path.suffix}")
        write(f"robot {r['name']}:")
        rc = max(rc, _finish_one(r, path, method, write, hint=False))
        paths.append(str(path))
    if rc == EXIT_OK:
        write(f"good.  Store them with: cell calibrate solve {' '.join(paths)} "
              f"--names {','.join(r['name'] for r in robots)} --write")
    return rc


def _finish_one(result: Mapping[str, Any], out_path: Path, method: str, write: Callable[[str], None],
                hint: bool = True) -> int:
    import numpy as np

    from cell.calib.board import BoardSpec
    from cell.cli.calibrate import solve_report
    from cell.calib.solve import SolveError
    from cell.calib.touches import TouchLog, write_touch_log

    log = TouchLog(str(out_path), BoardSpec(), float(result["e0"]), float(result["e1"]),
                   float(result["e2"]), np.array(result["upstream"], dtype=float),
                   np.array(result["downstream"], dtype=float))
    write_touch_log(out_path, log)
    write(f"touch log written to {out_path}")
    try:
        checks, _res, rep = solve_report(log, method)
    except SolveError as e:
        write(f"cannot solve: {e}\nredo the calibration (`cell calibrate guide`)")
        return EXIT_REFUSED
    write(f"result ({rep['method']}): theta {rep['theta_deg']:.3f}°  Ke {rep['Ke']:.6g} mm/count  "
          f"L1 {rep['L1']:.1f} mm  L2 {rep['L2']:.1f} mm")
    write("touch residuals:")
    for name, mm in rep["touch_residuals_mm"].items():
        write(f"  {name:<20} {mm:7.3f} mm")
    for w in rep["warnings"]:
        write(f"warning: {w}")
    if not checks.ok:
        write("the touch checks failed: redo the named touch(es) — `cell calibrate guide` again")
        return EXIT_REFUSED
    if hint:
        write(f"good.  Store it with: cell calibrate solve {out_path} --write")
    return EXIT_OK


def calibrate_guide(client: ApiClient, inp: Any = None, out: Any = None, *,
                    touch_log: Path = Path("calibration-touches.yaml"), method: str = "joint",
                    wait_s: float = 5.0) -> int:
    """Lead the operator through the three steps against the running cell (line based)."""
    import time

    inp = inp or sys.stdin
    out = out or sys.stdout

    def write(text: str) -> None:
        out.write(text + "\n")
        out.flush()

    st = client.call("status")
    state = str(st.get("state"))
    if state == "idle":
        try:
            client.call("calibrate", action="begin")  # answered once the cell is in calibrate_1
        except CellRefused as e:
            write(f"refused: {e}")
            return EXIT_REFUSED
    elif not state.startswith("calibrate_"):
        write(f"calibration starts from idle; the cell is {state}"
              + (" — `cell stop` first" if state == "run" else " — `cell reset` first"))
        return EXIT_REFUSED
    def look() -> tuple[str, dict[str, Any], dict[str, Any]]:
        st = client.call("status")
        cal = st.get("calibration")
        ref = st.get("last_refusal")
        return (str(st.get("state")), dict(cal) if isinstance(cal, Mapping) else {},
                dict(ref) if isinstance(ref, Mapping) else {})

    def effect(action: str, arg: int, state: str, cal: Mapping[str, Any]) -> Any:
        # what the command changes once the cell has taken it (events lag the state a bit)
        if action == "capture":
            return cal.get("captures")
        if action == "touch":
            return cal.get("touch_events")
        return state

    state, cal, ref = look()
    refusal_seq = ref.get("seq")
    shown: tuple[str, str, str] = ("", "", "")
    checked = ""
    while True:
        if ref.get("seq") != refusal_seq:
            refusal_seq = ref.get("seq")
            write(f"refused: {ref.get('reason')}")
        view = (state, progress(state, cal), str(cal.get("robot", "")))
        if view != shown:
            if (state != shown[0] or view[2] != shown[2]) and state in STEP_TEXT:
                if view[2] and state in ("calibrate_2", "calibrate_3"):
                    write(f"robot {view[2]} touches now (jog it with `cell jog --robot N`, N its number on the line)")
                write(STEP_TEXT[state])
                write(GUIDE_KEYS)
            shown = view
            if view[1]:
                write(view[1])
        if state == "calibrate_2" and len(touch_numbers(cal, "upstream")) == 4:
            touches = json.dumps(cal.get("upstream"), sort_keys=True)
            if touches != checked:  # check each new set of four once
                checked = touches
                problems = upstream_check(cal)
                write("upstream touches check: " + ("ok — type n" if not problems else
                                                    "FAILED (the board must not move; redo):"))
                for msg in problems:
                    write(f"  {msg}")
        if not state.startswith("calibrate_"):
            # the state changes in the scan; the result comes as an event a moment later
            deadline = time.monotonic() + wait_s
            while cal.get("step") not in ("done", "aborted") and time.monotonic() < deadline:
                time.sleep(0.05)
                state, cal, ref = look()
            if cal.get("step") == "done" and cal.get("result"):
                return finish_calibration(cal["result"], touch_log, method, write)
            if cal.get("step") == "aborted":
                write("calibration aborted; the cell is idle")
                return EXIT_REFUSED
            write(f"the cell left calibration (state {state})")
            return EXIT_REFUSED
        line = inp.readline()
        if not line:
            write("input ended; the cell stays in calibration — resume with `cell calibrate guide`")
            return EXIT_REFUSED
        key = line.strip().lower()
        if key in ("q", "quit"):
            write("left; the cell stays in calibration — resume with `cell calibrate guide`, "
                  "or abort with a")
            return EXIT_REFUSED
        actions = {"c": ("capture", 0), "capture": ("capture", 0), "n": ("next", 0),
                   "next": ("next", 0), "a": ("abort", 0), "abort": ("abort", 0),
                   **{str(i): ("touch", i) for i in (1, 2, 3, 4)}}
        if key not in actions:
            write(progress(state, cal) if key in ("", "s", "status", "?")
                  else f"unknown key {key!r}; {GUIDE_KEYS}")
            continue
        action, n = actions[key]
        before = effect(action, n, state, cal)
        try:
            if action == "touch":
                client.call("calibrate", action="touch", n=n)
            else:
                client.call("calibrate", action=action)
        except CellRefused as e:
            write(f"refused: {e}")
            state, cal, ref = look()
            refusal_seq = ref.get("seq")  # this refusal is told: the status shows it too
            continue
        deadline = time.monotonic() + wait_s
        while True:
            state, cal, ref = look()
            if effect(action, n, state, cal) != before or ref.get("seq") != refusal_seq:
                break
            if time.monotonic() > deadline:
                write(f"no answer from the cell to '{key}' within {wait_s:g} s; type s to look again")
                break
            time.sleep(0.05)


def cmd_calibrate_guide(args: argparse.Namespace, client: ApiClient) -> int:
    return calibrate_guide(client, touch_log=Path(args.out), method=args.method)


def register_calibrate_guide(csub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add `guide` to the `cell calibrate` subcommands (owned by cell.cli.calibrate)."""
    p = csub.add_parser("guide", help="lead the operator through the three steps on the running cell")
    _common(p)
    p.add_argument("--out", default="calibration-touches.yaml", help="touch log to write")
    p.add_argument("--method", choices=("paper", "joint"), default="joint")
    p.set_defaults(func=_guard(cmd_calibrate_guide), ops_cmd="calibrate guide")


def _calibrate_subparsers(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:  # type: ignore[type-arg]
    # `cell calibrate` belongs to cell.cli.calibrate; join its subcommands when it is there
    cal = sub.choices.get("calibrate")
    if cal is None:
        cal = sub.add_parser("calibrate", help="HECE-IC calibration")
        return cal.add_subparsers(dest="calibrate_cmd", metavar="STEP", required=True)
    for action in cal._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise RuntimeError("`cell calibrate` has no subcommands to join")


# ---------------------------------------------------------------- wiring

def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", default=None,
                   help="control socket (default: $CELL_SOCKET, else paths.socket of the "
                        "configuration, else /run/cell/cell.sock)")
    p.add_argument("--config", default=None,
                   help="configuration to take paths.socket from (default: $CELL_CONFIG, "
                        "./cell.yaml, /etc/cell/cell.yaml)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the cell")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add status, start, stop, reset, recipes and jog to the `cell` subcommands."""
    p = sub.add_parser("status", help="state, fault, scan statistics, devices, picks")
    _common(p)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=_guard(cmd_status), ops_cmd="status")
    for verb, text in (("start", "start sorting (idle → run)"),
                       ("stop", "stop sorting at a safe point (run → idle)"),
                       ("reset", "clear a fault once its cause is gone (fault → idle)")):
        p = sub.add_parser(verb, help=text)
        _common(p)
        p.set_defaults(func=_guard(_simple(verb)), ops_cmd=verb)
    p = sub.add_parser("recipes", help="check or reload the recipe files")
    _common(p)
    p.add_argument("action", choices=("check", "reload"))
    p.set_defaults(func=_guard(cmd_recipes), ops_cmd="recipes")
    p = sub.add_parser("jog", help="move the robot, belt, gripper and valve from the keyboard")
    _common(p)
    p.add_argument("--robot", type=int, default=1, choices=range(1, 9), metavar="N",
                   help="on a line of robots: jog robot N (1 = the first along the belt)")
    p.set_defaults(func=_guard(cmd_jog), ops_cmd="jog")
    register_calibrate_guide(_calibrate_subparsers(sub))

