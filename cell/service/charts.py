"""The statistics as charts: self-contained SVG strings for the HTML report and the web page.

Each chart is one ``<svg>`` with a viewBox (it scales to the width it is given), no script and
no external resource.  For people who cannot see it well: a ``<title>`` and ``<desc>`` that say
what it shows, a ``<title>`` tooltip on every bar and time bin, Okabe–Ito colours (distinct for
colour-blind readers) and a cue besides colour (printed values, dashes, marker shapes).
Category names and failure reasons come from the YAML and the database: all text is escaped.

The functions are pure: :func:`charts` reads the database once (one snapshot), the ``*_svg``
functions only format what :mod:`cell.service.stats` computed.
"""
from __future__ import annotations

import html
import math
import re
import sqlite3
import unicodedata
from contextlib import contextmanager
from datetime import datetime, timedelta
from typing import Iterator, Sequence

from cell.service.stats import Summary, summarize, throughput

WIDTH = 800  # viewBox width; fonts are sized for a page of about this many CSS pixels
PAD = 16
FONT = "system-ui, -apple-system, 'Segoe UI', Roboto, 'DejaVu Sans', Arial, sans-serif"
INK, MUTED, GRID, AXIS = "#1a1a1a", "#555555", "#dddddd", "#888888"
# Okabe–Ito: blue and vermillion stay apart under every common colour-vision deficiency, and
# both have ≥ 3:1 contrast on white
BLUE, VERMILLION = "#0072B2", "#D55E00"
TITLE_SIZE, SUB_SIZE, LABEL_SIZE, VALUE_SIZE = 20, 14, 13, 12
ELLIPSIS = "…"

# round bin sizes (s) for the throughput chart; after a week, whole days
BIN_SIZES = (10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 900.0, 1800.0, 3600.0, 7200.0, 10800.0,
             21600.0, 43200.0, 86400.0, 172800.0, 604800.0)
TARGET_BINS = 24  # at most this many bins over the period (about 20 on a round size)
# time-axis tick steps (s): each divides the next larger unit, so ticks fall on round local times
_TICK_STEPS = (1, 2, 5, 10, 15, 30, 60, 120, 300, 600, 900, 1800, 3600, 7200, 10800, 21600,
               43200, 86400, 172800, 604800)
_CTRL = re.compile(r"[\x00-\x1f\x7f-\x9f]")  # not allowed in XML 1.0 / invisible
_IDENT = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")


# ------------------------------------------------------------------ text
def clean(text: object) -> str:
    """One line of printable text: control characters and runs of white space become a space."""
    s = str(text).encode("utf-8", "replace").decode("utf-8")  # lone surrogates cannot be written
    return " ".join(_CTRL.sub(" ", s).split())


def _e(text: object) -> str:
    return html.escape(clean(text), quote=True)


def _char_em(c: str) -> float:
    # advance widths of DejaVu Sans (the widest usual fallback; Arial, Roboto, Segoe UI are
    # narrower), rounded up: estimates err wide, so text placed by them does not overflow
    if unicodedata.east_asian_width(c) in "WF":
        return 1.0
    base = unicodedata.normalize("NFD", c)[0]  # ü is as wide as u
    if base in " .,:;'!|`ilj":
        return 0.32
    if base in "frtI()[]{}-/\\\"*":
        return 0.45
    if base in "mwMW@%":
        return 1.0
    if base.isupper() or base in "&#~=+<>":
        return 0.78
    return 0.65


def text_width(text: str, size: float) -> float:
    """Estimated width of ``text`` at font ``size`` (user units of the viewBox)."""
    return size * sum(_char_em(c) for c in text)


def ellipsize(text: str, width: float, size: float) -> str:
    """``text`` shortened with an ellipsis until it fits ``width``."""
    if text_width(text, size) <= width:
        return text
    n = max(0, min(len(text), int(width / (0.32 * size))))
    while n > 0 and text_width(text[:n].rstrip() + ELLIPSIS, size) > width:
        n -= 1
    return text[:n].rstrip() + ELLIPSIS


def fit_lines(text: str, width: float, size: float, max_lines: int = 2) -> list[str]:
    """``text`` wrapped at spaces into lines of at most ``width`` (words longer than a line are
    cut); beyond ``max_lines`` the last line ends in an ellipsis."""
    lines: list[str] = []
    joins: list[str] = []  # what stood before each line in the text: " " or "" (inside a cut word)
    cur, cur_join = "", ""
    for word in clean(text).split(" "):
        cand = f"{cur} {word}" if cur else word
        if text_width(cand, size) <= width:
            cur = cand
            continue
        join = " " if cur or lines else ""
        if cur:
            lines.append(cur)
            joins.append(cur_join)
        while text_width(word, size) > width and len(word) > 1:
            n = max(1, len(ellipsize(word, width, size)) - 1)
            # cut after a _ - / . where one is near the end: tetra_pak_ / beverage
            n = max((i + 1 for i, c in enumerate(word[:n]) if c in "_-/." and i + 1 >= n * 0.5), default=n)
            lines.append(word[:n])
            joins.append(join)
            word, join = word[n:], ""
        cur, cur_join = word, join
    lines.append(cur)
    joins.append(cur_join)
    if len(lines) > max_lines:
        rest = zip(joins[max_lines:], lines[max_lines:], strict=True)
        tail = lines[max_lines - 1] + "".join(j + ln for j, ln in rest)
        lines = lines[:max_lines - 1] + [ellipsize(tail, width, size)]
    return lines


def pct(v: float | None, digits: int = 1) -> str:
    return "n/a" if v is None else f"{100.0 * v:.{digits}f} %"


def rate_text(v: float | None) -> str:
    """A rate per hour: one decimal below 10, else whole numbers."""
    if v is None:
        return "n/a"
    return f"{v:.1f}" if v < 10 else f"{v:,.0f}".replace(",", " ")


def bin_text(bin_s: float) -> str:
    """``10 s``, ``5 min``, ``2 h``, ``1 day``."""
    for unit, name in ((604800.0, "week"), (86400.0, "day"), (3600.0, "h"), (60.0, "min")):
        if bin_s >= unit:
            n = bin_s / unit
            plural = "s" if unit >= 86400 and n != 1 else ""
            return f"{n:g} {name}{plural}"
    return f"{bin_s:g} s"


def _local(t: float) -> datetime:
    return datetime.fromtimestamp(t).astimezone()


def _offset(dt: datetime) -> str:
    z = dt.strftime("%z")  # +0100
    return f"UTC{z[:3]}:{z[3:]}" if z else ""


def period_text(summary: Summary) -> str:
    """The period in words and local ISO time: ``all records``, ``since …``, ``until …``, ``… to …``."""
    def stamp(dt: datetime, date: bool = True) -> str:
        fmt = ("%Y-%m-%d " if date else "") + ("%H:%M:%S" if dt.second else "%H:%M")
        return dt.strftime(fmt)

    lo, hi = summary.since, summary.until
    if lo is None and hi is None:
        return "all records"
    if hi is None:
        d = _local(lo)  # type: ignore[arg-type]
        return f"since {stamp(d)} ({_offset(d)})"
    if lo is None:
        d = _local(hi)
        return f"until {stamp(d)} ({_offset(d)})"
    a, b = _local(lo), _local(hi)
    if a.date() == b.date() and a.utcoffset() == b.utcoffset():
        return f"{stamp(a)} to {stamp(b, date=False)} ({_offset(a)})"
    if a.utcoffset() == b.utcoffset():
        return f"{stamp(a)} to {stamp(b)} ({_offset(a)})"
    return f"{stamp(a)} ({_offset(a)}) to {stamp(b)} ({_offset(b)})"


# ------------------------------------------------------------------ SVG pieces
def _n(v: float) -> str:
    return f"{v:.1f}".rstrip("0").rstrip(".")


def _attrs(attrs: dict[str, object]) -> str:
    return "".join(f' {k.rstrip("_").replace("_", "-")}="{html.escape(str(v), quote=True)}"'
                   for k, v in attrs.items() if v is not None)


def _text(x: float, y: float, lines: str | Sequence[str], size: float = LABEL_SIZE,
          anchor: str = "start", fill: str = INK, line_h: float | None = None, **attrs: object) -> str:
    """A ``<text>`` (several lines as ``<tspan>``); ``y`` is the baseline of the first line."""
    if isinstance(lines, str):
        lines = [lines]
    lh = line_h if line_h is not None else size * 1.25
    body = "".join(f'<tspan x="{_n(x)}" dy="{_n(0 if i == 0 else lh)}">{_e(ln)}</tspan>'
                   for i, ln in enumerate(lines)) if len(lines) > 1 else _e(lines[0])
    return (f'<text x="{_n(x)}" y="{_n(y)}" font-size="{_n(size)}" text-anchor="{anchor}" '
            f'fill="{fill}"{_attrs(attrs)}>{body}</text>')


def _tip(text: str) -> str:
    return f"<title>{_e(text)}</title>"


def _svg(ident: str, height: float, title: str, desc: str, body: str) -> str:
    if not _IDENT.match(ident):
        raise ValueError(f"{ident!r}: an SVG id is a letter, then letters, digits, - or _")
    h = _n(math.ceil(height))
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {h}" width="100%" '
            f'role="img" aria-labelledby="{ident}-title {ident}-desc" class="cell-chart" '
            f'font-family="{html.escape(FONT, quote=True)}">'
            f'<title id="{ident}-title">{_e(title)}</title><desc id="{ident}-desc">{_e(desc)}</desc>'
            f'<rect width="{WIDTH}" height="{h}" fill="#ffffff"/>{body}</svg>')


def _header(title: str, subtitle: str) -> tuple[str, float]:
    """Title and subtitle wrapped to the width; returns the SVG and the y below them."""
    width = WIDTH - 2 * PAD
    t_lines = fit_lines(title, width, TITLE_SIZE, 2)
    y = PAD + TITLE_SIZE
    out = _text(PAD, y, t_lines, TITLE_SIZE, font_weight="bold", class_="chart-title")
    y += (len(t_lines) - 1) * TITLE_SIZE * 1.25
    if subtitle:
        s_lines = fit_lines(subtitle, width, SUB_SIZE, 3)
        y += SUB_SIZE * 1.6
        out += _text(PAD, y, s_lines, SUB_SIZE, fill=MUTED, class_="chart-subtitle")
        y += (len(s_lines) - 1) * SUB_SIZE * 1.25
    return out, y + 10


def _legend(y: float, items: Sequence[tuple[str, str]]) -> tuple[str, float]:
    """Swatches in a row: (kind, label) with kind ``bar:<colour>`` or ``line:<colour>:<dash>:<marker>``."""
    x, out, cy = PAD, [], y + 8
    for kind, label in items:
        parts = kind.split(":")
        if parts[0] == "bar":
            out.append(f'<rect x="{_n(x)}" y="{_n(cy - 6)}" width="12" height="12" fill="{parts[1]}"/>')
            x += 18
        else:
            colour, dash, marker = parts[1], parts[2], parts[3]
            out.append(f'<line x1="{_n(x)}" y1="{_n(cy)}" x2="{_n(x + 26)}" y2="{_n(cy)}" stroke="{colour}" '
                       f'stroke-width="2.5"{_attrs({"stroke_dasharray": dash or None})}/>')
            out.append(_marker(marker, x + 13, cy, colour))
            x += 32
        out.append(_text(x, cy + 4.5, label, LABEL_SIZE))
        x += text_width(label, LABEL_SIZE) + 22
    return "".join(out), y + 26


def _marker(kind: str, x: float, y: float, colour: str) -> str:
    if kind == "square":
        return f'<rect x="{_n(x - 3.5)}" y="{_n(y - 3.5)}" width="7" height="7" fill="{colour}" class="marker"/>'
    return f'<circle cx="{_n(x)}" cy="{_n(y)}" r="4" fill="{colour}" class="marker"/>'


def _message(y: float, text: str, detail: str = "") -> tuple[str, float]:
    """A framed notice in place of a plot (no data)."""
    h = 150
    out = (f'<rect x="{PAD}" y="{_n(y)}" width="{WIDTH - 2 * PAD}" height="{h}" fill="#f6f6f6" '
           f'stroke="{GRID}" class="empty"/>'
           + _text(WIDTH / 2, y + h / 2 - 2, text, 18, anchor="middle", class_="empty-text"))
    if detail:
        out += _text(WIDTH / 2, y + h / 2 + 24, detail, SUB_SIZE, anchor="middle", fill=MUTED)
    return out, y + h + PAD


def _tick(v: float) -> str:
    return f"{v:,.6g}".replace(",", " ")


def _nice_step(top: float, ticks: int = 5) -> float:
    """A 1-2-5 step giving about ``ticks`` intervals up to ``top``."""
    raw = max(top, 1e-9) / ticks
    mag = 10 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)


# ------------------------------------------------------------------ charts
def success_by_category_svg(summary: Summary, *, ident: str = "success") -> str:
    """Grouped bars per category: ω_i = G/N and G/attempted, 0–100 %, values on the bars."""
    s = summary
    title = "Success by category"
    sub = " · ".join((
        f"ω̄ = {pct(s.omega_bar)} of detected objects sorted" if s.omega_bar is not None else "ω̄ n/a (nothing detected)",
        f"{pct(s.success_rate)} of attempts succeeded" if s.success_rate is not None else "no attempts",
        f"η = {rate_text(s.eta_per_hour)} picks/h" if s.eta_per_hour is not None else "η n/a"))
    desc = f"{title}, {period_text(s)}. {sub}. " + "; ".join(
        f"{c.category}: ω_i {pct(c.omega)} ({c.succeeded} of {c.detected} detected), "
        f"{pct(c.success_rate)} of {c.attempted} attempts" for c in s.categories)
    head, y = _header(title, sub)
    if not s.categories:
        body, y = _message(y, "no records in this period", period_text(s))
        return _svg(ident, y, title, desc, head + body)
    leg, y = _legend(y, [(f"bar:{BLUE}", "ω_i = G/N, of detected"), (f"bar:{VERMILLION}", "G/attempted")])
    y_label_w = text_width("100 %", VALUE_SIZE) + 8
    left, right = PAD + y_label_w, WIDTH - PAD
    top = y + 18  # room for the value printed above a full bar
    plot_h = 240.0
    base = top + plot_h
    out = [head, leg]
    for v in (0, 25, 50, 75, 100):
        gy = base - plot_h * v / 100
        out.append(f'<line x1="{_n(left)}" y1="{_n(gy)}" x2="{_n(right)}" y2="{_n(gy)}" '
                   f'stroke="{AXIS if v == 0 else GRID}" stroke-width="1"/>')
        out.append(_text(left - 6, gy + 4, f"{v} %", VALUE_SIZE, anchor="end", fill=MUTED))
    n = len(s.categories)
    group_w = (right - left) / n
    bar_w = min(56.0, group_w * 0.38)
    gap = min(6.0, group_w * 0.05)
    # values must not run into the next bar: drop the space, then shrink the font
    tight = text_width("100 %", VALUE_SIZE) > bar_w + gap
    value_size = max(7.0, min(VALUE_SIZE, (bar_w + gap) / text_width("100%" if tight else "100 %", 1)))
    label_lines = 1
    for i, c in enumerate(s.categories):
        cx = left + group_w * (i + 0.5)
        group = [_tip(f"{c.category}: {c.succeeded} sorted, {c.detected} detected, {c.attempted} attempted")]
        for k, (value, colour, cls, what) in enumerate((
                (c.omega, BLUE, "bar-omega", f"ω_i = G/N {pct(c.omega)} ({c.succeeded} of {c.detected} detected)"),
                (c.success_rate, VERMILLION, "bar-rate",
                 f"G/attempted {pct(c.success_rate)} ({c.succeeded} of {c.attempted} attempts)"))):
            x = cx - gap / 2 - bar_w if k == 0 else cx + gap / 2
            tip = _tip(f"{c.category}: {what}")
            if value is None:
                why = "no detections (N = 0)" if k == 0 else "no attempts"
                group.append(f'<g>{_tip(f"{c.category}: {why}")}'
                             + _text(x + bar_w / 2, base - 5, "n/a", value_size, anchor="middle", fill=MUTED)
                             + "</g>")
                continue
            h = plot_h * min(max(value, 0.0), 1.0)  # ω_i can pass 100 % at period edges: the bar stops at the top
            group.append(f'<rect x="{_n(x)}" y="{base - h:.3f}" width="{_n(bar_w)}" height="{h:.3f}" '
                         f'fill="{colour}" class="{cls}" data-value="{value:.6g}">{tip}</rect>')
            shown = pct(value, 0).replace(" ", "") if tight else pct(value, 0)
            group.append(_text(x + bar_w / 2, base - h - 5, shown, value_size, anchor="middle",
                               class_="value"))
        lines = fit_lines(c.category, group_w - 6, LABEL_SIZE, 2)
        label_lines = max(label_lines, len(lines))
        group.append(_text(cx, base + 18, lines, LABEL_SIZE, anchor="middle", class_="category"))
        out.append('<g class="category-group">' + "".join(group) + "</g>")
    # counts under the names, on one line below the tallest label
    cy = base + 18 + label_lines * LABEL_SIZE * 1.25 + 2
    count_lines = 1
    for i, c in enumerate(s.categories):
        cx = left + group_w * (i + 0.5)
        counts = fit_lines(f"G {c.succeeded} · N {c.detected} · tried {c.attempted}", group_w - 6, 11, 2)
        count_lines = max(count_lines, len(counts))
        out.append(_text(cx, cy, counts, 11, anchor="middle", fill=MUTED, class_="counts"))
    return _svg(ident, cy + (count_lines - 1) * 11 * 1.25 + PAD, title, desc, "".join(out))


def throughput_bin_s(hours: float) -> float:
    """Bin size for ``hours`` of records: the smallest round size giving at most ~24 bins."""
    span = max(0.0, hours) * 3600.0
    for b in BIN_SIZES:
        if span / b <= TARGET_BINS:
            return b
    return 86400.0 * math.ceil(span / TARGET_BINS / 86400.0)


def _time_ticks(lo: float, hi: float, max_ticks: int) -> tuple[list[float], float]:
    """Tick times on round local wall-clock times (naive local arithmetic keeps them round across DST)."""
    span = max(hi - lo, 1.0)
    step = next((s for s in _TICK_STEPS if span / s <= max_ticks), None)
    if step is None:
        step = 86400 * math.ceil(span / max_ticks / 86400)
    start = datetime.fromtimestamp(lo)
    origin = start.replace(hour=0, minute=0, second=0, microsecond=0)
    k = math.ceil((start - origin).total_seconds() / step)
    ticks = []
    while len(ticks) <= max_ticks + 2:
        t = (origin + timedelta(seconds=k * step)).timestamp()
        if t > hi + 1e-6:
            break
        if t >= lo - 1e-6:
            ticks.append(t)
        k += 1
    return ticks, float(step)


def throughput_svg(rows: Sequence[tuple[float, int, int]], bin_s: float, summary: Summary, *,
                   ident: str = "throughput") -> str:
    """Successful and attempted picks per hour in each ``bin_s`` bin over the period."""
    if not bin_s > 0:
        raise ValueError("bin_s must be > 0")
    eta = "η n/a" if summary.eta_per_hour is None else f"η = {rate_text(summary.eta_per_hour)}/h"
    title = f"Throughput per hour ({bin_text(bin_s)} bins), {eta}"
    sub = ("successful and attempted picks in each bin, scaled to one hour; "
           "bins at the ends of the period may be partial")
    head, y = _header(title, sub)
    rows = sorted((float(b), int(g), int(n)) for b, g, n in rows)
    if not rows or not any(n for _, _, n in rows):
        desc = f"{title}, {period_text(summary)}: no picks in this period."
        body, y = _message(y, "no picks in this period", period_text(summary))
        return _svg(ident, y, title, desc, head + body)
    # every bin of the period, those without picks as zero: a stop shows as a gap in the work
    by_bin = {round(b / bin_s): (g, n) for b, g, n in rows}
    lo = min(rows[0][0], summary.since if summary.since is not None else math.inf)
    hi = max(rows[-1][0] + bin_s, summary.until if summary.until is not None else -math.inf)
    k0, k1 = math.floor(lo / bin_s + 1e-9), math.ceil(hi / bin_s - 1e-9)
    keys = range(k0, max(k1, k0 + 1)) if k1 - k0 <= 5000 else sorted(by_bin)  # a huge period: data only
    bins = [(k * bin_s, *by_bin.get(k, (0, 0))) for k in keys]
    d_lo, d_hi = bins[0][0], bins[-1][0] + bin_s
    per_h = 3600.0 / bin_s
    top_v = max(n for _, _, n in bins) * per_h
    step = _nice_step(top_v)
    y_max = step * math.ceil(top_v / step - 1e-9)
    tick_vals = [step * i for i in range(int(round(y_max / step)) + 1)]
    y_label_w = max(text_width(_tick(v), VALUE_SIZE) for v in tick_vals)
    leg, y = _legend(y, [(f"line:{BLUE}::circle", "successful"),
                         (f"line:{VERMILLION}:6 4:square", "attempted")])
    left, right = PAD + 22 + y_label_w + 8, WIDTH - PAD - 8
    top, plot_h = y + 8, 240.0
    base = top + plot_h
    plot_w = right - left

    def xs(t: float) -> float:
        return left + (t - d_lo) / (d_hi - d_lo) * plot_w

    def ys(v: float) -> float:
        return base - plot_h * v / y_max

    out = [head, leg]
    for v in tick_vals:
        out.append(f'<line x1="{_n(left)}" y1="{_n(ys(v))}" x2="{_n(right)}" y2="{_n(ys(v))}" '
                   f'stroke="{AXIS if v == 0 else GRID}" stroke-width="1"/>')
        out.append(_text(left - 6, ys(v) + 4, _tick(v), VALUE_SIZE, anchor="end", fill=MUTED))
    out.append(f'<text transform="translate({_n(PAD + 12)} {_n(top + plot_h / 2)}) rotate(-90)" '
               f'font-size="{VALUE_SIZE}" text-anchor="middle" fill="{MUTED}">picks per hour</text>')
    ticks, tstep = _time_ticks(d_lo, d_hi, max(2, min(8, int(plot_w / 90))))
    prev_date = None
    for t in ticks:
        d = datetime.fromtimestamp(t)
        tx = xs(t)
        if tstep >= 86400:
            lines = [d.strftime("%Y-%m-%d")]
        else:
            lines = [d.strftime("%H:%M:%S" if tstep < 60 else "%H:%M")]
            if d.date() != prev_date:
                lines.append(d.strftime("%Y-%m-%d"))  # the date at the first tick and where it changes
        prev_date = d.date()
        out.append(f'<line x1="{_n(tx)}" y1="{_n(base)}" x2="{_n(tx)}" y2="{_n(base + 5)}" stroke="{AXIS}"/>')
        half = max(text_width(ln, VALUE_SIZE) for ln in lines) / 2
        lx = min(max(tx, half + 2), WIDTH - half - 2)  # the end labels stay inside the viewBox
        out.append(_text(lx, base + 19, lines, VALUE_SIZE, anchor="middle", fill=MUTED, class_="time-label"))
    axis_y = base + 19 + VALUE_SIZE * 1.25 + 16
    out.append(_text(right, axis_y, f"local time ({_offset(_local(d_lo))})", VALUE_SIZE, anchor="end", fill=MUTED))
    markers = len(bins) <= 80  # beyond that markers would only blur the lines
    for idx, colour, dash, marker, cls in ((2, VERMILLION, "6 4", "square", "attempted"),
                                           (1, BLUE, None, "circle", "successful")):
        pts = [(xs(b[0] + bin_s / 2), ys(b[idx] * per_h)) for b in bins]
        if len(pts) > 1:
            out.append(f'<polyline points="{" ".join(f"{_n(px)},{_n(py)}" for px, py in pts)}" fill="none" '
                       f'stroke="{colour}" stroke-width="2.5" stroke-linejoin="round" class="line-{cls}"'
                       f'{_attrs({"stroke_dasharray": dash})}/>')
        if markers or len(pts) == 1:
            out.extend(_marker(marker, px, py, colour).replace('class="marker"', f'class="marker-{cls}"')
                       for px, py in pts)
    # a transparent column per bin on top: hovering anywhere over a bin shows its numbers
    for b, g, n in bins:
        a, z = _local(b), _local(b + bin_s)
        when = f"{a:%Y-%m-%d %H:%M:%S}–{z:%H:%M:%S}" if bin_s < 60 else f"{a:%Y-%m-%d %H:%M}–{z:%H:%M}"
        tip = (f"{when}: {g} successful, {n} attempted "
               f"({rate_text(g * per_h)} and {rate_text(n * per_h)} per hour)")
        out.append(f'<rect x="{_n(xs(b))}" y="{_n(top)}" width="{_n(xs(b + bin_s) - xs(b))}" '
                   f'height="{_n(plot_h)}" fill="#000000" fill-opacity="0" class="bin">{_tip(tip)}</rect>')
    total_g, total_n = sum(g for _, g, _ in bins), sum(n for _, _, n in bins)
    desc = (f"{title}, {period_text(summary)}. {len(bins)} bins; {total_g} successful of {total_n} attempted; "
            f"at most {rate_text(max(g for _, g, _ in bins) * per_h)} successful picks per hour in one bin.")
    return _svg(ident, axis_y + PAD, title, desc, "".join(out))


def failure_reasons_svg(summary: Summary, *, ident: str = "failures", max_rows: int = 15) -> str:
    """Horizontal bars of the failure reasons, most frequent first.  The label column is as wide
    as the labels need, at most 40 % of the chart; longer labels wrap to two lines and end in an
    ellipsis, the full text in the row's tooltip."""
    s = summary
    failed = max(0, s.attempted - s.succeeded)
    title = "Failure reasons"
    sub = (f"{failed} failed picks of {s.attempted} attempted ({pct(failed / s.attempted)}) · most frequent first"
           if s.attempted else "")
    head, y = _header(title, sub)
    items = [(clean(k), int(v)) for k, v in s.reasons.items() if v > 0]
    shown = items[:max_rows]
    other = sum(v for _, v in items[max_rows:]) + max(0, failed - sum(v for _, v in items))
    if other:  # the summary lists the 20 most frequent; the rest still count
        shown.append(("all other reasons", other))
    if not shown:
        msg = "no failed picks in this period" if s.attempted else "no picks in this period"
        body, y = _message(y, msg, period_text(s))
        return _svg(ident, y, title, f"{title}, {period_text(s)}: {msg}.", head + body)
    cap = 0.4 * (WIDTH - 2 * PAD)
    label_w = min(cap, max(60.0, max(text_width(k, LABEL_SIZE) for k, _ in shown)))
    top_n = max(v for _, v in shown)
    room = text_width(f"{top_n} (100 %)", VALUE_SIZE) + 12
    x0 = PAD + label_w + 12
    bar_max = WIDTH - PAD - x0 - room
    out, y = [head], y + 4
    for label, v in shown:
        lines = fit_lines(label, label_w, LABEL_SIZE, 2)
        row_h = max(28.0, len(lines) * LABEL_SIZE * 1.25 + 10)
        mid = y + row_h / 2
        share = v / failed if failed else None
        w = bar_max * v / top_n
        ty = mid + 4.5 - (len(lines) - 1) * LABEL_SIZE * 1.25 / 2
        out.append(
            f'<g class="reason">{_tip(f"{label}: {v} picks ({pct(share)} of the failures)")}'
            + _text(x0 - 10, ty, lines, LABEL_SIZE, anchor="end", class_="reason-label")
            + f'<rect x="{_n(x0)}" y="{_n(mid - 9)}" width="{w:.3f}" height="18" fill="{VERMILLION}" '
              f'class="bar-reason" data-value="{v}"/>'
            + _text(x0 + w + 6, mid + 4.5, f"{v} ({pct(share, 0)})", VALUE_SIZE, class_="value")
            + "</g>")
        y += row_h
    desc = f"{title}, {period_text(s)}. {sub}. " + "; ".join(f"{k}: {v}" for k, v in shown)
    return _svg(ident, y + PAD, title, desc, "".join(out))


# ------------------------------------------------------------------ from the database
@contextmanager
def read_snapshot(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """Run the enclosed reads in one read transaction, so figures computed by several queries
    agree while the cell keeps writing (WAL keeps the snapshot).  Nested use is a no-op."""
    if conn.in_transaction:
        yield conn
        return
    conn.execute("BEGIN")
    try:
        yield conn
    finally:
        if conn.in_transaction:
            conn.execute("ROLLBACK")  # nothing was written: ending the read is all it does


def charts(conn: sqlite3.Connection, since: float | None = None,
           until: float | None = None) -> dict[str, str]:
    """The three charts for the period [since, until) (wall seconds; None = open), keyed
    ``success_by_category``, ``throughput``, ``failure_reasons`` in that order."""
    with read_snapshot(conn):
        s = summarize(conn, since, until)
        bin_s = throughput_bin_s(s.hours)
        rows = throughput(conn, bin_s, since, until)
    return {"success_by_category": success_by_category_svg(s),
            "throughput": throughput_svg(rows, bin_s, s),
            "failure_reasons": failure_reasons_svg(s)}
