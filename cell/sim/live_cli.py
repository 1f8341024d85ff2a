"""``cell sim devices`` / ``cell sim run`` (also ``cell sim-devices`` / ``cell sim-live``): the live simulator.

``register(sub)`` adds the top-level ``sim-devices`` and ``sim-live`` commands;
``add_sim_subcommands(sim_sub)`` adds ``devices`` and ``run`` under an existing ``cell sim``
subparsers object (idempotent).  ``register`` also attaches them to a ``sim`` command that is
already registered, so ``cell sim devices`` works whichever module the lead wires first.

Both run until SIGINT/SIGTERM (or ``--seconds``).  With ``--json`` the first stdout line is the
addresses, e.g. ``{"robot": "127.0.0.1:43000", "modbus": "127.0.0.1:5020", "rtu": "/dev/pts/4"}``
(``run`` adds ``"frames"``); parse it with :func:`cell.sim.live.live_addresses_from_json`.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence

from cell.sim.frame_link import DEFAULT_FRAME_PORT

DEFAULT_ROBOT_PORT = 43000  # cell.yaml sim.robot_port
DEFAULT_MODBUS_PORT = 5020  # cell.yaml sim.modbus_port


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback)")
    p.add_argument("--robot-port", type=int, default=DEFAULT_ROBOT_PORT, help="robot server port (0 = any free)")
    p.add_argument("--modbus-port", type=int, default=DEFAULT_MODBUS_PORT, help="Modbus TCP port (0 = any free)")
    p.add_argument("--no-rtu", action="store_true", help="do not serve Modbus RTU over a pty")
    p.add_argument("--baud", type=int, default=38400, help="RTU wire-time emulation on the pty (0 = none)")
    p.add_argument("--period-ms", type=float, default=2.0, help="real-time loop period")
    p.add_argument("--seconds", type=float, default=0.0, help="exit after this long (0 = until SIGINT/SIGTERM)")
    p.add_argument("--belt-pct", type=float, default=0.0,
                   help="start the belt at this drive setpoint (%%) without a controller")
    p.add_argument("--json", action="store_true", help="first stdout line: the addresses as JSON")


def _devices_parser(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--seed", type=int, default=0, help="robot repeatability-noise seed")
    p.set_defaults(func=cmd_devices)


def _run_parser(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--scenario", default="paper-clean", help="scenario name or .yaml file")
    p.add_argument("--seed", type=int, default=None, help="scenario seed (default: the scenario's)")
    p.add_argument("--frame-port", type=int, default=DEFAULT_FRAME_PORT, help="frame server TCP port (0 = any free)")
    p.add_argument("--frame-socket", default="", help="serve frames on this Unix socket instead of TCP")
    p.add_argument("--no-render", action="store_true", help="no camera frames (devices and world only)")
    p.add_argument("--truth", default="", metavar="FILE", help="write the truth log (JSON lines) here at exit")
    p.set_defaults(func=cmd_run)


def add_sim_subcommands(sim_sub: argparse._SubParsersAction) -> None:
    """``devices`` and ``run`` under ``cell sim`` (skips names already there)."""
    if "devices" not in sim_sub.choices:
        _devices_parser(sim_sub.add_parser("devices", help="the device peers on loopback, in real time"))
    if "run" not in sim_sub.choices:
        _run_parser(sim_sub.add_parser("run", help="live mode: world + device peers + camera frames, in real time"))


def _sim_subparsers(sub: argparse._SubParsersAction) -> argparse._SubParsersAction | None:
    sim = sub.choices.get("sim")
    if sim is None or sim._subparsers is None:  # noqa: SLF001 -- argparse keeps it private
        return None
    for a in sim._subparsers._group_actions:  # noqa: SLF001
        if isinstance(a, argparse._SubParsersAction):
            return a
    return None


def register(sub: argparse._SubParsersAction) -> None:
    if "sim-devices" not in sub.choices:
        _devices_parser(sub.add_parser("sim-devices", help="simulated device peers on loopback (real time)"))
    if "sim-live" not in sub.choices:
        _run_parser(sub.add_parser("sim-live", help="live simulator: world, peers and frames (real time)"))
    sim_sub = _sim_subparsers(sub)
    if sim_sub is not None:
        add_sim_subcommands(sim_sub)


# --------------------------------------------------------------------------- running
def _wait_for_signal(seconds: float) -> None:
    done = threading.Event()
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, lambda *_: done.set())
    try:
        done.wait(seconds if seconds > 0 else None)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _options(args: argparse.Namespace, frames: object = None):  # noqa: ANN202
    from cell.sim.live import LiveOptions
    opt = LiveOptions(host=args.host, robot_port=args.robot_port, modbus_port=args.modbus_port,
                      rtu=not args.no_rtu, baud=args.baud, period_ms=args.period_ms,
                      seed=args.seed if args.seed is not None else 0, belt_pct=args.belt_pct)
    if frames is not None:
        opt.frames = frames  # type: ignore[assignment]
    return opt


def _say(line: str) -> None:
    try:
        print(line, flush=True)
    except BrokenPipeError:  # the reader went away; keep serving
        pass


def cmd_devices(args: argparse.Namespace) -> int:
    from cell.sim.live import LiveDevices
    live = LiveDevices(_options(args))
    try:
        addr = live.start()
    except OSError as e:
        print(f"cell sim devices: cannot listen: {e}", file=sys.stderr)
        return 1
    try:
        if args.json:
            _say(addr.to_json())
        else:
            _say(f"robot   {addr.robot}   (reference robot protocol)")
            _say(f"modbus  {addr.modbus}   (Modbus TCP)")
            if addr.rtu:
                _say(f"rtu     {addr.rtu}   (Modbus RTU, {args.baud} baud 8N1)")
            h = live.modbus
            if h is not None:
                _say("units   " + ", ".join(f"{u}={n}" for u, n in sorted(h.units.items())))
            _say("Ctrl-C to stop")
        _wait_for_signal(args.seconds)
    finally:
        live.stop()
    if not args.json:
        _say(f"stopped: {json.dumps(live.status())}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from cell.confdsl import ConfigError
    from cell.sim.live import LiveSim
    frames: object = (args.host, args.frame_port)
    if args.frame_socket:
        frames = args.frame_socket.removeprefix("unix:")
    try:
        live = LiveSim(args.scenario, _options(args, frames), render=not args.no_render, seed=args.seed)
    except (ConfigError, FileNotFoundError, KeyError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        print(f"cell sim run: {e}", file=sys.stderr)
        return 1
    try:
        addr = live.start()
    except OSError as e:
        print(f"cell sim run: cannot listen: {e}", file=sys.stderr)
        return 1
    try:
        if args.json:
            _say(addr.to_json())
        else:
            sc = live.scenario
            cam = sc.camera
            _say(f"scenario {sc.name} (seed {live.world.seed}), belt {'at ' + format(args.belt_pct, 'g') + ' %' if args.belt_pct else 'waits for the controller'}")
            _say(f"robot   {addr.robot}")
            _say(f"modbus  {addr.modbus}")
            if addr.rtu:
                _say(f"rtu     {addr.rtu}")
            if not args.no_render:
                _say(f"frames  {addr.frames}   ({cam.width}x{cam.height} @ {cam.fps:g} fps, "
                     f"latency {cam.latency_ms:g} ms; camera source net:{addr.frames})")
            _say("Ctrl-C to stop")
        _wait_for_signal(args.seconds)
    finally:
        live.stop()
        if args.truth:
            n = live.write_truth(args.truth)
            if not args.json:
                _say(f"truth log: {args.truth} ({n} records)")
    st = live.status()
    print(f"cell sim run: {json.dumps(st)}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cell.sim.live_cli devices|run ...`` (the same commands without the rest of ``cell``)."""
    ap = argparse.ArgumentParser(prog="python -m cell.sim.live_cli", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")
    sub.required = True
    add_sim_subcommands(sub)
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
