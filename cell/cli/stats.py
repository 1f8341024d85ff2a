"""``cell stats`` and ``cell report``: the statistics database for people.

    cell stats [--db PATH] [--since ISO|-1h] [--until ISO|-0m] [--json] [--csv FILE]
    cell report [--db PATH] [--since ...] --out FILE.html|FILE.png
"""
from __future__ import annotations

import argparse
import base64
import csv
import html
import io
import json
import re
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from cell.service import stats as st
from cell.core.fileio import write_atomic, write_text_atomic

_REL = re.compile(r"^-(\d+(?:\.\d+)?)\s*([smhdw])$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}


def parse_when(text: str | None, now: float | None = None) -> float | None:
    """``-1h`` / ``-30m`` / ``-2d`` relative to now, or an ISO date/time (local if naive)."""
    if text is None or text == "":
        return None
    now = time.time() if now is None else now
    m = _REL.match(text.strip())
    if m:
        return now - float(m.group(1)) * _UNIT_S[m.group(2)]
    try:
        dt = datetime.fromisoformat(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected an ISO date/time (2026-12-13T08:00) or -1h, -30m, -2d") from None
    if dt.tzinfo is None:
        dt = dt.astimezone()  # naive: local time
    return dt.timestamp()


def _default_db() -> Path:
    try:
        from cell.config.loader import load_config

        return Path(load_config(with_recipes=False).paths.stats_db)
    except Exception:  # no or invalid cell.yaml here: the documented default
        return Path("var/stats.db")


def _iso(t: float | None) -> str:
    if t is None:
        return "-"
    return datetime.fromtimestamp(t, timezone.utc).astimezone().isoformat(timespec="seconds")


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100.0 * v:5.1f} %"


def format_summary(s: st.Summary) -> str:
    lines = [
        f"period     {_iso(s.since)} .. {_iso(s.until)}  ({s.hours * 60:.1f} min of records)",
        f"detected   {s.detected}    attempted {s.attempted}    succeeded {s.succeeded}",
        f"ω̄ (eq. 31) {_pct(s.omega_bar)}    success/attempt {_pct(s.success_rate)}    "
        f"η (eq. 32) {'-' if s.eta_per_hour is None else f'{s.eta_per_hour:.0f}'} per hour",
        "",
        f"{'category':<16}{'N':>7}{'tried':>7}{'G':>7}{'ω_i':>10}{'G/tried':>10}",
    ]
    for c in s.categories:
        lines.append(f"{c.category:<16}{c.detected:>7}{c.attempted:>7}{c.succeeded:>7}"
                     f"{_pct(c.omega):>10}{_pct(c.success_rate):>10}")
    if s.reasons:
        lines += ["", "failures"]
        lines += [f"  {n:>6}  {why}" for why, n in s.reasons.items()]
    if s.mean_phase_ms:
        lines += ["", "mean ms  " + "  ".join(f"{k} {v:.0f}" for k, v in s.mean_phase_ms.items())]
    return "\n".join(lines)


def cmd_stats(args: argparse.Namespace) -> int:
    db = Path(args.db) if args.db else _default_db()
    if not db.exists():
        print(f"cell stats: no statistics database at {db}", file=sys.stderr)
        return 1
    try:
        summ, rows = st.read(db, lambda conn: (st.summarize(conn, args.since, args.until),
                                               st.pick_rows(conn, args.since, args.until) if args.csv else []))
    except st.StatsDBError as exc:
        print(f"cell stats: {exc}", file=sys.stderr)
        return 1
    if args.csv:
        buf = io.StringIO(newline="")
        w = csv.writer(buf)
        w.writerow(st.PICK_COLUMNS)
        w.writerows(rows)
        write_text_atomic(args.csv, buf.getvalue())
    if args.json:
        print(json.dumps(summ.as_dict(), indent=2, sort_keys=True))
    else:
        print(format_summary(summ))
        if args.csv:
            print(f"\npicks written to {args.csv}")
    return 0


def render_figure(conn: Any, since: float | None = None, until: float | None = None):
    """Matplotlib figure: success by category, throughput over time, failure reasons."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summ = st.summarize(conn, since, until)
    fig, axes = plt.subplots(3, 1, figsize=(9, 11))
    ax = axes[0]
    cats = [c.category for c in summ.categories]
    xs = range(len(cats))
    ax.bar([x - 0.2 for x in xs], [100 * (c.omega or 0) for c in summ.categories], 0.4,
           label="ω_i = G/N (detected)")
    ax.bar([x + 0.2 for x in xs], [100 * (c.success_rate or 0) for c in summ.categories], 0.4,
           label="G / attempted")
    ax.set_xticks(list(xs), cats)
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right")
    ax.set_ylim(0, 105)
    ax.set_ylabel("%")
    ax.set_title(f"Success by category (ω̄ {_pct(summ.omega_bar).strip()})")
    ax.legend(loc="lower right")
    ax = axes[1]
    span = summ.hours * 3600.0
    # about 20 bins over the period, on a round size
    bin_s = next((b for b in (10.0, 30.0, 60.0, 300.0, 600.0, 1800.0, 3600.0)
                  if span / b <= 24), 86400.0)
    tp = st.throughput(conn, bin_s, since, until)
    if tp:
        t = [datetime.fromtimestamp(b + bin_s / 2) for b, _, _ in tp]
        ax.plot(t, [g * 3600.0 / bin_s for _, g, _ in tp], marker="o", label="successful")
        ax.plot(t, [n * 3600.0 / bin_s for _, _, n in tp], marker=".", alpha=0.6,
                label="attempted")
        ax.legend()
        plt.setp(ax.get_xticklabels(), rotation=20, ha="right")
    ax.set_ylabel("picks per hour")
    eta = "-" if summ.eta_per_hour is None else f"{summ.eta_per_hour:.0f}"
    size = f"{bin_s:.0f} s" if bin_s < 60 else f"{bin_s / 60:.0f} min"
    ax.set_title(f"Throughput over time ({size} bins, first and last partial; η {eta}/h)")
    ax = axes[2]
    reasons = list(summ.reasons.items())[:10]
    if reasons:
        ax.barh([r[0][:60] for r in reasons][::-1], [r[1] for r in reasons][::-1])
    else:
        ax.text(0.5, 0.5, "no failures", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("Failure reasons")
    ax.set_xlabel("picks")
    fig.tight_layout()
    return fig, summ


def write_report(db: Path, out: Path, since: float | None = None,
                 until: float | None = None) -> None:
    import matplotlib.pyplot as plt

    fig, summ = st.read(db, lambda conn: render_figure(conn, since, until))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    if out.suffix.lower() == ".png":
        write_atomic(out, lambda f: f.write(buf.getvalue()))
    else:
        png = base64.b64encode(buf.getvalue()).decode()
        write_text_atomic(out, (
            "<!doctype html><meta charset='utf-8'><title>cell report</title>"
            "<style>body{font-family:sans-serif;max-width:60em;margin:auto}"
            "pre{background:#f4f4f4;padding:1em}</style>"
            f"<h1>Sorting report</h1><p>database {html.escape(str(db))}, "
            f"generated {html.escape(_iso(time.time()))}</p>"
            f"<pre>{html.escape(format_summary(summ))}</pre>"
            f"<img alt='report' src='data:image/png;base64,{png}'>"))


def cmd_report(args: argparse.Namespace) -> int:
    db = Path(args.db) if args.db else _default_db()
    if not db.exists():
        print(f"cell report: no statistics database at {db}", file=sys.stderr)
        return 1
    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".html", ".htm"):
        print("cell report: --out must end in .html or .png", file=sys.stderr)
        return 2
    try:
        write_report(db, out, args.since, args.until)
    except st.StatsDBError as exc:
        print(f"cell report: {exc}", file=sys.stderr)
        return 1
    print(f"report written to {out}")
    return 0


def _period(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", help="statistics database (default: paths.stats_db of cell.yaml)")
    p.add_argument("--since", type=parse_when, help="ISO date/time or -1h, -30m, -2d")
    p.add_argument("--until", type=parse_when, help="ISO date/time or -1h (default: now)")


def register(sub: Any) -> None:
    """Add ``stats`` and ``report`` to an argparse subparsers object."""
    p = sub.add_parser("stats", help="sorting statistics (paper eq. 30-32) from the database")
    _period(p)
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--csv", metavar="FILE", help="also export the picks of the period as CSV")
    p.set_defaults(func=cmd_stats)
    p = sub.add_parser("report", help="plots: success by category, throughput, failures")
    _period(p)
    p.add_argument("--out", required=True, help="FILE.html or FILE.png")
    p.set_defaults(func=cmd_report)

