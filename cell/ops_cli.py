"""Operator commands against the running cell: status, start/stop/reset, recipes, jog.

``register(sub)`` adds them to the `cell` command's subparsers; ``python -m cell.ops_cli``
runs them standalone.  Exit codes: 0 done, 1 refused by the cell, 2 usage, 3 no cell
listening (as LSB `status` does).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cell.apiclient import ApiClient, ApiClientError, CellNotRunning, CellRefused, resolve_socket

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
            print(f"cell {args.ops_cmd}: refused: {e}", file=sys.stderr)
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


_DEVICE_SUMMARY: dict[str, tuple[str, ...]] = {
    "robot": ("x", "y", "z", "r", "moving", "powered", "refused", "errors", "last_error"),
    "conveyor": ("running", "forward", "freq_pct", "fault_code"),
    "encoder": ("count", "rejected_jumps"),
    "gripper": ("position_mm", "moving", "holding"),
    "vacuum": ("valve_on", "pressure_kpa"),
    "safety": ("estop", "guard_closed"),
    "vision": ("alive", "frames", "drops", "restarts"),
}


def _fault_text(fault: Any) -> str:
    if not fault:
        return "no fault"
    if isinstance(fault, Mapping):
        if fault.get("active") is False:
            return "no fault"
        parts = [str(fault[k]) for k in ("reason", "detail") if fault.get(k)]
        text = "FAULT: " + (": ".join(parts) or "no reason given")
        return text + (f" — {fault['advice']}" if fault.get("advice") else "")
    return f"FAULT: {fault}"


def _fmt_entry(v: Any) -> str:
    return _fmt_items(v) if isinstance(v, Mapping) else _fmt_value(v)


def format_status(s: Mapping[str, Any]) -> str:
    """The human summary of a status reply (tolerant: prints what it does not know)."""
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
    known = {"state", "fault", "scan", "devices", "targets", "last_picks"}
    for k, v in s.items():
        if k not in known:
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
    from cell.jog import run_jog

    return run_jog(client)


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
    p.set_defaults(func=_guard(cmd_jog), ops_cmd="jog")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cell", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
