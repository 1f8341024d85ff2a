"""The statistics charts (cell/service/charts.py) and the HTML report built from them."""
import re
import time
import xml.etree.ElementTree as ET

import pytest

from cell.cli.main import main as cell_main  # `cell report`, as typed
from cell.cli import stats as stats_cli
from cell.service import charts as ch
from cell.service import stats as st

T = 1_800_000_000.0  # 2027-01-15 08:00:00 UTC
NS = "{http://www.w3.org/2000/svg}"
LONG = ("vacuum did not reach -40 kPa within 150 ms at the grasp point; the suction cup is worn "
        "or the object is porous, check cup 3 and the filter before the next shift")


def pick(db, t, cat, result="ok", reason=""):
    return db.record_pick(t=t, t_start=t - 1.0, category=cat, result=result, reason=reason,
                          tool="gripper", bin="b")


def seed(db):
    # plastic: 10 seen, 8 tried, 7 ok; glass: 4 seen, 3 tried, 2 ok; metal: 2 seen, 2 ok;
    # fruit: 1 seen, never tried; a name from the YAML with markup in it: 2 seen, 1 ok of 2
    for i in range(10):
        db.record_target(t=T + i, label="plastic_bottle", category="plastic", state="picked")
    for i in range(4):
        db.record_target(t=T + i, label="glass_bottle", category="glass", state="picked")
    for i in range(2):
        db.record_target(t=T + i, label="can", category="metal", state="picked")
        db.record_target(t=T + i, label="box", category="paper & <card>", state="picked")
    db.record_target(t=T + 5, label="fruit", state="missed", reason="passed")
    for i in range(7):
        pick(db, T + 100 + i * 10, "plastic")
    pick(db, T + 200, "plastic", "empty_grasp", "fingers closed to 2 mm")
    pick(db, T + 210, "glass")
    pick(db, T + 220, "glass")
    pick(db, T + 230, "glass", "no_vacuum", LONG)
    pick(db, T + 240, "metal")
    pick(db, T + 250, "metal")
    pick(db, T + 260, "paper & <card>")
    pick(db, T + 270, "paper & <card>", "no_vacuum", LONG)
    pick(db, T + 280, "plastic", "no_vacuum", LONG)


@pytest.fixture
def db_path(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    seed(db)
    db.close()
    return tmp_path / "s.db"


@pytest.fixture
def cet(monkeypatch):
    """Local time is Central European (a POSIX rule: no tz database needed)."""
    monkeypatch.setenv("TZ", "CET-1CEST,M3.5.0,M10.5.0/3")
    time.tzset()
    yield
    monkeypatch.undo()
    time.tzset()


def parse(svg: str) -> ET.Element:
    root = ET.fromstring(svg)  # well-formed XML, or this raises
    assert root.tag == NS + "svg"
    return root


def viewbox(root: ET.Element) -> tuple[float, float]:
    x, y, w, h = (float(v) for v in root.get("viewBox").split())
    assert (x, y) == (0, 0)
    return w, h


def text_of(el: ET.Element) -> list[str]:
    """The lines of a <text>: its tspans, or its own text."""
    spans = el.findall(NS + "tspan")
    return [s.text or "" for s in spans] if spans else [el.text or ""]


def by_class(root: ET.Element, tag: str, cls: str) -> list[ET.Element]:
    return [e for e in root.iter(NS + tag) if e.get("class") == cls]


def all_charts(path, since=None, until=None) -> dict[str, str]:
    return st.read(path, lambda conn: ch.charts(conn, since, until))


# ---------------------------------------------------------------- every chart
def test_charts_are_self_contained_accessible_svg(db_path):
    svgs = all_charts(db_path)
    assert list(svgs) == ["success_by_category", "throughput", "failure_reasons"]
    for name, svg in svgs.items():
        root = parse(svg)
        w, h = viewbox(root)
        assert w == ch.WIDTH and h > 100
        assert root.get("role") == "img"
        # the accessible name comes first; aria-labelledby names ids that exist
        assert root[0].tag == NS + "title" and root[0].text
        ids = {e.get("id") for e in root.iter() if e.get("id")}
        assert set(root.get("aria-labelledby").split()) <= ids
        assert root.find(NS + "desc") is not None and root.find(NS + "desc").text
        # nothing to run, nothing fetched
        assert "<script" not in svg and "href" not in svg and "url(" not in svg
        assert re.findall(r"https?://[^\"]+", svg) == ["http://www.w3.org/2000/svg"], name
        # every number of the chart has a tooltip somewhere
        assert len(list(root.iter(NS + "title"))) > 1, name


def test_category_names_are_escaped(db_path):
    svgs = all_charts(db_path)
    raw = svgs["success_by_category"]
    assert "paper &amp; &lt;card&gt;" in raw and "<card>" not in raw
    labels = [" ".join(text_of(t)) for t in by_class(parse(raw), "text", "category")]
    assert labels == ["fruit", "glass", "metal", "paper & <card>", "plastic"]  # as summarize sorts them


def test_hostile_text_cannot_break_the_svg(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    evil = "</text><script>alert(1)</script>\x01\"'"
    db.record_target(t=T, label=evil, category=evil, state="picked")
    pick(db, T + 1, evil, "dropped", evil + "\x00 and\nmore")
    db.close()
    for svg in all_charts(tmp_path / "s.db").values():
        parse(svg)  # control characters removed: still XML
        assert "<script" not in svg
        assert "\x00" not in svg and "\x01" not in svg
    titles = [t.text for t in parse(all_charts(tmp_path / "s.db")["failure_reasons"]).iter(NS + "title")]
    assert any("</text><script>alert(1)</script>" in (t or "") for t in titles)


# ---------------------------------------------------------------- success by category
def test_bar_heights_are_proportional_to_the_values(db_path):
    s = st.read(db_path, lambda c: st.summarize(c))
    root = parse(ch.success_by_category_svg(s))
    groups = by_class(root, "g", "category-group")
    bars: dict[tuple[str, str], ET.Element] = {}
    for g, c in zip(groups, s.categories, strict=True):
        assert g.find(NS + "title").text.startswith(c.category + ":")
        for r in g.iter(NS + "rect"):
            bars[(c.category, r.get("class"))] = r
    height = {k: float(r.get("height")) for k, r in bars.items()}
    full = height[("metal", "bar-omega")]  # ω_metal = 2/2: a full bar
    assert full > 100
    assert height[("plastic", "bar-omega")] == pytest.approx(0.7 * full, abs=0.01)
    assert height[("plastic", "bar-rate")] == pytest.approx(7 / 9 * full, abs=0.01)
    assert height[("glass", "bar-omega")] == pytest.approx(0.5 * full, abs=0.01)
    assert height[("glass", "bar-rate")] == pytest.approx(2 / 3 * full, abs=0.01)
    assert height[("paper & <card>", "bar-rate")] == pytest.approx(0.5 * full, abs=0.01)
    # fruit: ω 0 is a bar of no height; it was never tried, so no rate bar but a printed n/a
    assert height[("fruit", "bar-omega")] == 0
    assert ("fruit", "bar-rate") not in bars
    fruit_texts = [" ".join(text_of(t)) for t in groups[0].iter(NS + "text")]
    assert "n/a" in fruit_texts
    # all bars stand on one baseline
    bottoms = {round(float(r.get("y")) + float(r.get("height")), 2) for r in bars.values()}
    assert len(bottoms) == 1
    # the values are printed, and the overall figures are in the subtitle
    values = [t.text for t in by_class(root, "text", "value")]
    assert "70 %" in values and "78 %" in values and "100 %" in values
    sub = " ".join(text_of(by_class(root, "text", "chart-subtitle")[0]))
    assert "ω̄ = 63.2 %" in sub and "picks/h" in sub  # 12 of 19 detected


def test_no_records_gives_a_notice_not_bars(tmp_path):
    st.StatsDB(tmp_path / "s.db").close()
    root = parse(all_charts(tmp_path / "s.db")["success_by_category"])
    assert not by_class(root, "rect", "bar-omega")
    assert [t.text for t in by_class(root, "text", "empty-text")] == ["no records in this period"]


# ---------------------------------------------------------------- failure reasons
def test_long_reasons_are_shortened_with_the_full_text_in_the_tooltip(db_path):
    s = st.read(db_path, lambda c: st.summarize(c))
    root = parse(ch.failure_reasons_svg(s))
    w, _ = viewbox(root)
    rows = by_class(root, "g", "reason")
    assert len(rows) == 2
    long_row, short_row = rows  # most frequent first: the long reason 3 times, the other once
    full = f"no_vacuum: {LONG}"
    lines = text_of(long_row.find(NS + "text"))
    assert 1 < len(lines) <= 2 and lines[-1].endswith("…")
    assert " ".join(lines) != full and full.startswith(" ".join(lines)[:-1].rstrip("…").rstrip())
    assert full in long_row.find(NS + "title").text
    assert text_of(short_row.find(NS + "text")) == ["empty_grasp: fingers closed to 2 mm"]
    # the label column is capped: the bars keep more than half of the width
    x0 = float(long_row.find(NS + "rect").get("x"))
    assert x0 <= ch.PAD + 0.4 * (w - 2 * ch.PAD) + 12 + 0.01
    for line in lines:  # and the labels fit in it
        assert ch.text_width(line, ch.LABEL_SIZE) <= x0 - 12 - ch.PAD + 0.01
    # bar lengths follow the counts
    wl, ws = (float(r.find(NS + "rect").get("width")) for r in rows)
    assert wl == pytest.approx(3 * ws)


def test_label_column_fits_short_reasons(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    pick(db, T, "glass", "dropped")
    pick(db, T + 1, "glass", "late")
    db.close()
    root = parse(all_charts(tmp_path / "s.db")["failure_reasons"])
    x0 = float(by_class(root, "rect", "bar-reason")[0].get("x"))
    assert x0 < ch.PAD + 130  # a narrow column for short labels, not the 40 % cap


def test_reasons_beyond_the_listed_ones_are_counted(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    for i in range(25):  # summarize lists the 20 most frequent
        pick(db, T + i, "glass", "dropped", f"reason {i:02d}")
    db.close()
    root = parse(all_charts(tmp_path / "s.db")["failure_reasons"])
    rows = by_class(root, "g", "reason")
    assert len(rows) == 16  # 15 shown and the rest
    other = rows[-1]
    assert text_of(other.find(NS + "text")) == ["all other reasons"]
    assert other.find(NS + "rect").get("data-value") == "10"


# ---------------------------------------------------------------- throughput
def test_throughput_title_fits_and_names_bin_and_eta(db_path):
    s = st.read(db_path, lambda c: st.summarize(c))
    root = parse(all_charts(db_path)["throughput"])
    w, _ = viewbox(root)
    title = by_class(root, "text", "chart-title")[0]
    size = float(title.get("font-size"))
    lines = text_of(title)
    text = " ".join(lines)
    assert "s bins" in text and f"η = {s.eta_per_hour:.0f}/h" in text
    for line in lines:
        # both the chart's estimate and a plain 0.65 em per character stay inside the viewBox
        assert float(title.get("x")) + ch.text_width(line, size) <= w
        assert float(title.get("x")) + 0.65 * size * len(line) <= w


def test_throughput_points_follow_the_rates_and_zero_fill_gaps(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    for i in range(6):
        pick(db, T + 10 + i, "glass")  # 6 in the first minute
    pick(db, T + 75, "glass", "dropped")  # 1 attempt in the second
    pick(db, T + 250, "glass")  # nothing in the third and fourth minute
    db.close()
    bin_s = 60.0
    rows, s = st.read(tmp_path / "s.db", lambda c: (st.throughput(c, bin_s), st.summarize(c)))
    assert len(rows) == 3
    root = parse(ch.throughput_svg(rows, bin_s, s))
    ok = by_class(root, "circle", "marker-successful")
    tried = by_class(root, "rect", "marker-attempted")
    assert len(ok) == len(tried) == 5  # the two empty minutes are shown as zero
    base = float(tried[2].get("y")) + 3.5  # an empty minute: on the zero line
    up = [base - float(c.get("cy")) for c in ok]
    assert up[0] == pytest.approx(6 * up[4], rel=1e-3)  # 360/h against 60/h
    assert up[1] == up[2] == up[3] == pytest.approx(0, abs=0.06)
    tips = [r.find(NS + "title").text for r in by_class(root, "rect", "bin")]
    assert len(tips) == 5 and "6 successful, 6 attempted" in tips[0] and "0 successful, 1 attempted" in tips[1]
    # readable time labels, inside the viewBox
    w, _ = viewbox(root)
    labels = by_class(root, "text", "time-label")
    assert labels and all(re.fullmatch(r"\d\d:\d\d", text_of(t)[0]) for t in labels)
    for t in labels:
        half = max(ch.text_width(x, float(t.get("font-size"))) for x in text_of(t)) / 2
        assert 0 <= float(t.get("x")) - half and float(t.get("x")) + half <= w


def test_empty_period_gives_a_no_picks_chart(tmp_path):
    st.StatsDB(tmp_path / "s.db").close()
    svgs = all_charts(tmp_path / "s.db")
    root = parse(svgs["throughput"])
    assert [t.text for t in by_class(root, "text", "empty-text")] == ["no picks in this period"]
    assert root.find(f".//{NS}polyline") is None
    assert "no picks in this period" in root.find(NS + "desc").text
    failures = parse(svgs["failure_reasons"])
    assert [t.text for t in by_class(failures, "text", "empty-text")] == ["no picks in this period"]
    # directly, and with rows that hold no attempt
    s = st.read(tmp_path / "s.db", lambda c: st.summarize(c))
    for rows in ([], [(T, 0, 0)]):
        assert "no picks in this period" in ch.throughput_svg(rows, 300.0, s)
    with pytest.raises(ValueError):
        ch.throughput_svg([], 0.0, s)


def test_bin_size_about_twenty_round_bins():
    assert ch.throughput_bin_s(0.0) == 10.0
    assert ch.throughput_bin_s(1.0) == 300.0
    assert ch.throughput_bin_s(3.0) == 600.0
    assert ch.throughput_bin_s(24.0) == 3600.0
    for hours in (0.01, 0.5, 2, 7, 30, 100, 24 * 30, 24 * 365 * 3):
        b = ch.throughput_bin_s(hours)
        assert hours * 3600 / b <= ch.TARGET_BINS
        assert b in ch.BIN_SIZES or b % 86400 == 0
    assert ch.bin_text(300.0) == "5 min" and ch.bin_text(10.0) == "10 s" and ch.bin_text(86400.0) == "1 day"


# ---------------------------------------------------------------- period
def test_period_text_in_local_time(cet, db_path):
    def text(since, until):
        return st.read(db_path, lambda c: ch.period_text(st.summarize(c, since, until)))

    assert text(None, None) == "all records"
    assert text(T, None) == "since 2027-01-15 09:00 (UTC+01:00)"
    assert text(None, T + 90) == "until 2027-01-15 09:01:30 (UTC+01:00)"
    assert text(T, T + 3600) == "2027-01-15 09:00 to 10:00 (UTC+01:00)"
    assert text(T, T + 86400) == "2027-01-15 09:00 to 2027-01-16 09:00 (UTC+01:00)"
    summer = T + 180 * 86400  # mid-July: summer time
    assert text(T, summer) == "2027-01-15 09:00 (UTC+01:00) to 2027-07-14 10:00 (UTC+02:00)"
    s = st.read(db_path, lambda c: st.summarize(c))
    assert "- .. -" not in stats_cli.format_summary(s) and "period     all records" in stats_cli.format_summary(s)


# ---------------------------------------------------------------- one snapshot
def test_charts_read_one_snapshot(db_path):
    conn = st.connect(db_path)
    other = st.StatsDB(db_path)
    try:
        with ch.read_snapshot(conn):
            before = st.summarize(conn).attempted
            pick(other, T + 500, "glass")  # the cell writes meanwhile
            assert st.summarize(conn).attempted == before  # the figures of one report agree
            with ch.read_snapshot(conn):  # nested: part of the same read
                assert conn.in_transaction
        assert not conn.in_transaction
        assert st.summarize(conn).attempted == before + 1
    finally:
        other.close()
        conn.close()


# ---------------------------------------------------------------- the report
def svgs_in(page: str) -> list[str]:
    return re.findall(r"<svg\b.*?</svg>", page, flags=re.S)


def test_cli_report_html_has_the_three_svg_charts(db_path, tmp_path, cet):
    out = tmp_path / "x.html"
    assert cell_main(["report", "--db", str(db_path), "--out", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    charts = svgs_in(page)
    assert len(charts) == 3 and page.count("<svg") == 3
    for svg in charts:
        parse(svg)
    assert "- .. -" not in page and "data:image/png" not in page and "<script" not in page
    assert "Period: <strong>all records</strong>" in page
    assert "<pre>" in page and "paper &amp; &lt;card&gt;" in page  # the text summary is kept
    assert page.count("<figure") == 3  # one chart a row
    assert not list(tmp_path.glob(".x.html.*"))  # written through a temp file that is gone
    # a period given on the command line is named in it
    assert cell_main(["report", "--db", str(db_path), "--since", "2027-01-15T09:00",
                      "--until", "2027-01-15T10:00", "--out", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    assert "Period: <strong>2027-01-15 09:00 to 10:00 (UTC+01:00)</strong>" in page
    assert len(svgs_in(page)) == 3


def test_cli_report_png_still_works_with_an_empty_database(tmp_path):
    st.StatsDB(tmp_path / "s.db").close()
    png = tmp_path / "r.png"
    assert cell_main(["report", "--db", str(tmp_path / "s.db"), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a $ in a name or reason is text, not the start of matplotlib's math text
    db = st.StatsDB(tmp_path / "odd.db")
    db.record_target(t=T, label="$cans", category="$cans", state="picked")
    pick(db, T + 1, "$cans", "dropped", "sensor $5^$ off " + LONG)
    db.close()
    assert cell_main(["report", "--db", str(tmp_path / "odd.db"), "--out", str(png)]) == 0
    page = tmp_path / "r.html"
    assert cell_main(["report", "--db", str(tmp_path / "s.db"), "--out", str(page)]) == 0
    assert page.read_text(encoding="utf-8").count(">no picks in this period</text>") == 2


def test_text_fitting_helpers():
    assert ch.fit_lines("short", 200, 13) == ["short"]
    lines = ch.fit_lines("a" * 200, 100, 13, 2)
    assert len(lines) == 2 and lines[1].endswith("…")
    assert all(ch.text_width(x, 13) <= 100 for x in lines)
    assert ch.fit_lines("tetra_pak_beverage_cartons", 90, 13, 2)[0] == "tetra_pak_"  # cut at a _
    assert ch.text_width("漢字", 10) == 20.0 and ch.text_width("ü", 10) == ch.text_width("u", 10)
    assert ch.clean("a\x00b\n\tc  d") == "a b c d"
    with pytest.raises(ValueError):
        ch.success_by_category_svg(st.Summary(None, None, 0.0, 0, 0, 0, None, None, None, (), {}, {}, {}),
                                   ident='x" onload="')
