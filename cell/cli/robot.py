"""Robot command-line tools: ``cell bench robot``, ``cell robot-sim``, ``cell robot-cmd``."""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

from cell.core.image import RobotCommand, RobotOp
from cell.io.robot import RobotConnection, RobotDriver
from cell.kin.motion import DEFAULT_LIMITS
from cell.kin.workspace import Workspace


def register(sub) -> None:
    p = sub.add_parser("robot-sim", help="serve a simulated Delta robot on the reference protocol")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=43000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_sim)
    p = sub.add_parser("robot-cmd", help="send raw requests to a robot server and print the replies")
    p.add_argument("requests", nargs="+", help='e.g. "<R:p>" "<MA:x0,y0,z-800,w1>"')
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=43000)
    p.add_argument("--timeout", type=float, default=10.0)
    p.add_argument("--config", default="cell.yaml", help="the cell's configuration: moves must stay in its workspace")
    p.add_argument("--unchecked", action="store_true",
                   help="send requests as they are: no check of the request or of the move's destination")
    p.set_defaults(func=_cmd_send)


def register_bench(bench_sub) -> None:
    p = bench_sub.add_parser("robot", help="robot command round trip (loopback sim unless --port)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0, help="0 = start a simulated robot in a subprocess")
    p.add_argument("-n", type=int, default=2000, help="requests per kind")
    p.add_argument("--config", default="cell.yaml", help="the cell's configuration (the driver's workspace)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)


def _cmd_sim(a: argparse.Namespace) -> int:
    from cell.sim.robot_server import main  # the tool, not the driver, needs the simulator

    argv = ["--host", a.host, "--port", str(a.port), "--seed", str(a.seed)] + (["--json"] if a.json else [])
    return main(argv)


def _cmd_send(a: argparse.Namespace) -> int:
    from cell.io import robot_protocol as rp

    try:
        c = RobotConnection(a.host, a.port)
    except OSError as e:
        print(f"cannot connect to {a.host}:{a.port}: {e}", file=sys.stderr)
        return 2
    ws = None
    if not a.unchecked:
        from cell.config.loader import load_config
        from cell.kin.fromconfig import workspace_from
        ws = workspace_from(load_config(a.config, with_recipes=False).robot)
    rc = 0
    try:
        for req in a.requests:
            why = None if ws is None else _refusal(req, c, ws, a.timeout)
            if why is not None:
                print(f"{req} -> not sent: {why} (--unchecked sends it anyway)", file=sys.stderr)
                return 2
            try:
                reply, t0, t1 = c.request(req, a.timeout)
            except Exception as e:  # a tool prints the fault and stops
                print(f"{req} -> {e}")
                return 1
            ok = isinstance(reply, rp.Reply) and reply.ok
            rc = rc or (0 if ok else 1)
            print(f"{req} -> {reply}  ({(t1 - t0) / 1e6:.3f} ms)")
    finally:
        c.close()
    return rc


def _refusal(req: str, conn: RobotConnection, ws: Workspace, timeout: float) -> str | None:
    """Why ``req`` must not go to the robot: not a request the server handles safely, or a
    move whose destination is outside the workspace (an ``MI`` from where the robot is now,
    composed in the tool frame as the server does; a missing coordinate is 0, as there)."""
    from cell.io import robot_protocol as rp
    from cell.kin.pose import tool_step

    why = rp.check_request(req)
    if why is not None or not req.startswith(("<MA:", "<MI:")):
        return why
    args = {p[0]: float(p[1:]) for p in req[4:-1].split(",")}
    xyzr = tuple(args.get(k, 0.0) for k in "xyzr")
    if req.startswith("<MI:"):
        reply, _, _ = conn.request(rp.READ_POSITION, timeout)
        pos = rp.parse_position(reply) if isinstance(reply, rp.Reply) and reply.ok else None
        if not isinstance(pos, rp.Position):
            return f"cannot read the robot's position to check the incremental move ({reply})"
        xyzr = tool_step((pos.x, pos.y, pos.z, pos.r), xyzr)
    why = ws.check(*xyzr)
    return None if why is None else f"destination ({', '.join(f'{v:g}' for v in xyzr)}) outside the workspace: {why}"


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]


def _spawn_sim() -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "cell.sim.robot_server", "--port", "0", "--json"],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    return proc, int(json.loads(line)["robot"].rsplit(":", 1)[1])


def bench(host: str, port: int, n: int, workspace: Workspace) -> dict[str, object]:
    """Round trips in ms over one connection, then through the driver thread."""
    out: dict[str, object] = {"n": n, "limits": {"v_max_mm_s": DEFAULT_LIMITS.v_max,
                                                 "a_max_mm_s2": DEFAULT_LIMITS.a_max}}
    c = RobotConnection(host, port)
    try:
        for name, reqs in (("R:p", ["<R:p>"]),
                           ("MA w0", ["<MA:x0,y0,z-800,r0,f100,a100,d100,s0,l0,w0>",
                                      "<MA:x0.5,y0,z-800,r0,f100,a100,d100,s0,l0,w0>"])):
            rtt = []
            for i in range(n):
                _, t0, t1 = c.request(reqs[i % len(reqs)], 2.0)
                rtt.append((t1 - t0) / 1e6)
            out[name] = {"p50_ms": _pct(rtt, 50), "p99_ms": _pct(rtt, 99), "max_ms": max(rtt),
                         "mean_ms": statistics.fmean(rtt)}
    finally:
        c.close()
    # submit() from a scan until acked_seq shows it in snapshot(): what the logic experiences
    d = RobotDriver(host, port, workspace, poll_hz=40.0)
    d.start()
    try:
        t_end = time.monotonic() + 5
        while d.snapshot().health.name != "OK" and time.monotonic() < t_end:
            time.sleep(0.001)
        lat = []
        for i in range(1, min(n, 500) + 1):
            cmd = RobotCommand(RobotOp.MOVE, i, x=0.5 * (i % 2), y=0.0, z=-800.0)
            t0 = time.monotonic_ns()
            d.submit((cmd,))
            while d.snapshot().acked_seq < i:
                time.sleep(0.0001)
            lat.append((time.monotonic_ns() - t0) / 1e6)
        out["submit->ack"] = {"p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99), "max_ms": max(lat),
                              "n": len(lat)}
    finally:
        d.stop()
    return out


def _cmd_bench(a: argparse.Namespace) -> int:
    from cell.config.loader import load_config
    from cell.kin.fromconfig import workspace_from

    workspace = workspace_from(load_config(a.config).robot)
    proc = None
    port = a.port
    if port == 0:
        proc, port = _spawn_sim()
    try:
        res = bench(a.host, port, a.n, workspace)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(5)
    res["peer"] = "simulated robot (subprocess, loopback)" if proc is not None else f"{a.host}:{port}"
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"robot round trip, {res['peer']}, n={a.n}, limits 5 m/s, 50 m/s^2")
    print(f"{'request':<14}{'p50 ms':>10}{'p99 ms':>10}{'max ms':>10}")
    for k in ("R:p", "MA w0", "submit->ack"):
        v = res[k]
        print(f"{k:<14}{v['p50_ms']:>10.3f}{v['p99_ms']:>10.3f}{v['max_ms']:>10.3f}")
    # the reference server sleeps 10 ms after every read: that is the floor, 5 ms above it the goal
    ok = res["R:p"]["p99_ms"] <= 15.0 and res["MA w0"]["p99_ms"] <= 15.0
    print(f"goal p99 <= 15 ms (the server's 10 ms + 5): {'met' if ok else 'NOT met'}")
    return 0

