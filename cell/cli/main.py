"""The ``cell`` command: assembles the commands and benchmarks of the modules listed below and
turns a configuration error into its list of problems (file:line:column, option, rule)."""
from __future__ import annotations

import argparse
import importlib
import os
import re
import select
import sys
from typing import Sequence

from cell.config.dsl import ConfigError

#: Modules that add top-level commands (``register(sub)``).
COMMANDS = (
    "cell.cli.run",
    "cell.cli.demo",
    "cell.cli.calibrate",
    "cell.cli.sim",
    "cell.cli.ops",
    "cell.cli.stats",
    "cell.cli.modbus",
    "cell.cli.robot",
    "cell.bench.simcalib",
)

#: Modules that add a benchmark under ``cell bench`` (``register_bench(bench)``).
BENCHES = (
    "cell.bench.scan",
    "cell.bench.sort",
    "cell.bench.calib",
    "cell.bench.vision",
    "cell.bench.track",
    "cell.bench.world",
    "cell.bench.sim_live",
    "cell.bench.faults",
    "cell.cli.modbus",
    "cell.cli.robot",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cell", description="Vision-guided Delta-robot sorting cell controller")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    bench = sub.add_parser("bench", help="benchmarks: is this host / geometry / feed good enough?")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH")
    bench_sub.required = True
    for name in BENCHES:
        importlib.import_module(name).register_bench(bench_sub)
    return parser


EXIT_READER_GONE = 128 + 13  # as a process that SIGPIPE ended (`cell status | head -1`)


def _stdout_gone() -> bool:
    """Nobody reads our stdout any more (the write end of a pipe whose reader closed)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _fd, ev in poll.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


_RELATIVE_TIME = re.compile(r"^-\d+(?:\.\d+)?\s*[smhdw]$")


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            rc = _run(argv)
        finally:  # also after --help or a usage error (SystemExit)
            sys.stdout.flush()  # a reader that left shows here, not as a traceback at exit
        return rc
    except BrokenPipeError:
        if not _stdout_gone():
            raise  # some other pipe (a child process, a socket): a real error
        # the rest of the output has nowhere to go: stop quietly, and keep the interpreter's
        # own flush at exit from failing again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_READER_GONE


def join_relative_times(argv: Sequence[str]) -> list[str]:
    """``--since -1h`` as ``--since=-1h``: argparse takes a value that starts with ``-`` for an
    option (only negative numbers pass), so the form the help shows would be refused."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in ("--since", "--until"):
            nxt = next(it, None)
            if nxt is not None and _RELATIVE_TIME.match(nxt):
                out.append(f"{a}={nxt}")
                continue
            out.append(a)
            if nxt is not None:
                out.append(nxt)
            continue
        out.append(a)
    return out


def _run(argv: Sequence[str] | None) -> int:
    argv = join_relative_times(sys.argv[1:] if argv is None else list(argv))
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"configuration error ({len(exc.problems)} problem{'s' if len(exc.problems) != 1 else ''}):",
              file=sys.stderr)
        for p in exc.problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
