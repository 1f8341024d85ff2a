"""``cell stats`` and ``cell report``: the statistics database for people.

    cell stats [--db PATH] [--since ISO|-1h] [--until ISO|-0m] [--json] [--csv FILE]
    cell report [--db PATH] [--since ...] --out FILE.html|FILE.png
"""
from __future__ import annotations

import argparse
import csv
import html
import io
import json
import re
import sys
import textwrap
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from cell.service import charts as ch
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
        f"period     {ch.period_text(s)}  ({s.hours * 60:.1f} min of records)",
        f"detected   {s.detected}    attempted {s.attempted}    succeeded {s.succeeded}",
        f"ω̄ (eq. 31) {_pct(s.omega_bar)}    success/attempt {_pct(s.success_rate)}    "
        f"η (eq. 32) {'-' if s.eta_per_hour is None else f'{s.eta_per_hour:.0f}'} per hour",
        "",
        f"{'category':<16}{'N':>7}{'tried':>7}{'G':>7}{'ω_i':>10}{'G/tried':>10}",
    ]
    for c in s.categories:
        lines.append(f"{c.category:<16}{c.detected:>7}{c.attempted:>7}{c.succeeded:>7}"
                     f"{_pct(c.omega):>10}{_pct(c.success_rate):>10}")
    if s.by_robot:  # a line of robots
        lines += ["", f"{'robot':<16}{'tried':>7}{'G':>7}{'G/tried':>10}{'stops':>7}"]
        for name, r in s.by_robot.items():
            rate = r["succeeded"] / r["attempted"] if r["attempted"] else None
            lines.append(f"{name:<16}{r['attempted']:>7}{r['succeeded']:>7}{_pct(rate):>10}{r['stops']:>7}")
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


def _wrap_label(text: str, width: int = 32, lines: int = 2) -> str:
    """A category or failure reason for a matplotlib axis: wrapped, then cut with an ellipsis
    (the text report lists the full reasons)."""
    parts = textwrap.wrap(text, width) or [""]
    if len(parts) > lines:
        parts = parts[:lines - 1] + [textwrap.shorten(" ".join(parts[lines - 1:]), width, placeholder="…")]
    return "\n".join(parts).replace("$", r"\$")  # a $ would start matplotlib's math text


def render_figure(conn: Any, since: float | None = None, until: float | None = None) -> tuple[Any, st.Summary]:
    """Matplotlib figure (for ``--out FILE.png``): success by category, throughput over time,
    failure reasons; one sub-figure each, so long reasons do not narrow the other plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.dates as mdates
    import matplotlib.pyplot as plt

    with ch.read_snapshot(conn):
        summ = st.summarize(conn, since, until)
        bin_s = ch.throughput_bin_s(summ.hours)
        tp = st.throughput(conn, bin_s, since, until)
    blue, red = ch.BLUE, ch.VERMILLION
    fig = plt.figure(figsize=(9, 12), layout="constrained")
    fig.suptitle(f"Sorting report, {ch.period_text(summ)}", fontsize=13)
    top, mid, bottom = fig.subfigures(3, 1, height_ratios=(1.0, 1.0, 1.1))
    ax = top.subplots()
    cats = [c.category for c in summ.categories]
    xs = range(len(cats))
    for dx, vals, colour, label in ((-0.2, [c.omega for c in summ.categories], blue, "ω_i = G/N (detected)"),
                                    (0.2, [c.success_rate for c in summ.categories], red, "G / attempted")):
        bars = ax.bar([x + dx for x in xs], [100 * min(v or 0.0, 1.0) for v in vals], 0.4,
                      color=colour, label=label)
        ax.bar_label(bars, ["n/a" if v is None else f"{100 * v:.0f} %" for v in vals], fontsize=8)
    ax.set_xticks(list(xs), [_wrap_label(c, 14) for c in cats])
    ax.set_ylim(0, 112)
    ax.set_ylabel("%")
    ax.set_title(f"Success by category: ω̄ {_pct(summ.omega_bar).strip()}, "
                 f"η {ch.rate_text(summ.eta_per_hour)}/h")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the plot: never over a bar
    ax = mid.subplots()
    if tp and any(n for _, _, n in tp):
        t = [datetime.fromtimestamp(b + bin_s / 2) for b, _, _ in tp]
        ax.plot(t, [g * 3600.0 / bin_s for _, g, _ in tp], marker="o", color=blue, label="successful")
        ax.plot(t, [n * 3600.0 / bin_s for _, _, n in tp], marker="s", ls="--", color=red, label="attempted")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
        loc = mdates.AutoDateLocator()
        ax.xaxis.set_major_locator(loc)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
    else:
        ax.text(0.5, 0.5, "no picks in this period", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylim(bottom=0)
    ax.set_ylabel("picks per hour")
    ax.set_title(f"Throughput ({ch.bin_text(bin_s)} bins), η {ch.rate_text(summ.eta_per_hour)}/h")
    ax = bottom.subplots()
    reasons = list(summ.reasons.items())[:10]
    if reasons:
        ax.barh([_wrap_label(r[0]) for r in reasons][::-1], [r[1] for r in reasons][::-1], color=red)
        ax.tick_params(axis="y", labelsize=8)
    else:
        ax.text(0.5, 0.5, "no failed picks", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("Failure reasons")
    ax.set_xlabel("picks")
    return fig, summ


_CSS = ("body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',Arial,sans-serif;"
        "color:#1a1a1a;max-width:64em;margin:0 auto;padding:0 1em 2em}"
        "figure{margin:1.5em 0}figure svg{display:block;width:100%;height:auto}"
        "pre{background:#f4f4f4;padding:1em;overflow-x:auto}"
        "@media print{figure{break-inside:avoid}}")


def report_html(db: Path, summ: st.Summary, svgs: dict[str, str], generated: float | None = None) -> str:
    """The HTML report: period, the charts one per full-width row, the text summary."""
    period = html.escape(ch.period_text(summ))
    figures = "".join(f'<figure class="chart" id="chart-{html.escape(k)}">{svg}</figure>' for k, svg in svgs.items())
    return ("<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>Sorting report, {period}</title><style>{_CSS}</style></head><body>"
            f"<h1>Sorting report</h1><p class='period'>Period: <strong>{period}</strong> · "
            f"database {html.escape(str(db))} · generated "
            f"{html.escape(_iso(time.time() if generated is None else generated))}</p>"
            f"{figures}<h2>Summary</h2><pre>{html.escape(format_summary(summ))}</pre></body></html>\n")


def write_report(db: Path, out: Path, since: float | None = None,
                 until: float | None = None) -> None:
    """``.png``: the matplotlib figure; else an HTML page with the SVG charts inline."""
    if out.suffix.lower() == ".png":
        import matplotlib.pyplot as plt

        fig, _ = st.read(db, lambda conn: render_figure(conn, since, until))
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        plt.close(fig)
        write_atomic(out, lambda f: f.write(buf.getvalue()))
        return

    def gather(conn: Any) -> tuple[st.Summary, dict[str, str]]:
        with ch.read_snapshot(conn):  # the text and the charts from the same records
            return st.summarize(conn, since, until), ch.charts(conn, since, until)

    summ, svgs = st.read(db, gather)
    write_text_atomic(out, report_html(db, summ, svgs))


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
    p.add_argument("--since", type=parse_when, help="ISO date/time, or relative: -1h, -30m, -2d")
    p.add_argument("--until", type=parse_when, help="ISO date/time, or relative: -1h (default: now)")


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

