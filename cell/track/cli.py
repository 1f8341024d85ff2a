"""CLI hooks of the tracking area (wired into ``cell`` by the lead)."""
from __future__ import annotations

from typing import Any


def register(sub: Any) -> None:
    """No top-level commands of its own (statistics: ``cell.stats_cli.register``)."""


def register_bench(bench_sub: Any) -> None:
    """``cell bench track [--targets N] [--calls N] [--repeat N] [--json]``."""
    from cell.track.bench import cmd_bench

    p = bench_sub.add_parser("track", help="per-call cost of belt tracking and scheduling")
    p.add_argument("--targets", type=int, default=50)
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
