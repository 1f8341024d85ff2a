import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cell.service import stats as st
from cell.cli import stats as stats_cli
from cell.cli.main import main as cell_main  # `cell stats` / `cell report`, as typed
from cell.core.image import Event

T = 1_800_000_000.0  # a fixed wall time


def pick(db, t, cat, result="ok", reason="", **kw):
    return db.record_pick(t=t, category=cat, result=result, reason=reason, tool="gripper",
                          bin="b", xyz=(1.0, 2.0, -950.0),
                          phases_ms={"approach": 200, "descend": 80, "grasp": 300,
                                     "lift": 90, "place": 250}, **kw)


def seed(db):
    # 10 plastic seen, 8 attempted, 7 ok; 4 glass seen, 3 attempted, 2 ok; 1 fruit seen
    for i in range(10):
        db.record_target(t=T + i, label="plastic_bottle", category="plastic", state="picked")
    for i in range(4):
        db.record_target(t=T + i, label="glass_bottle", category="glass", state="picked")
    db.record_target(t=T + 5, label="fruit", state="missed", reason="passed")
    for i in range(7):
        pick(db, T + 100 + i * 10, "plastic")
    pick(db, T + 200, "plastic", "empty_grasp", "fingers closed to 2 mm")
    pick(db, T + 210, "glass", "ok")
    pick(db, T + 220, "glass", "ok")
    pick(db, T + 230, "glass", "dropped", "object lost during the lift")


def test_wal_full_and_schema(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    assert db.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    db.close()
    st.StatsDB(tmp_path / "s.db").close()  # reopening an existing file is fine


def test_paper_figures_for_a_period(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    seed(db)
    s = db.summary(T, T + 3600)
    assert s.detected == 15 and s.attempted == 11 and s.succeeded == 9
    assert s.omega_bar == pytest.approx(9 / 15)  # eq. 31
    assert s.eta_per_hour == pytest.approx(9.0)  # eq. 32 over one hour
    by = {c.category: c for c in s.categories}
    assert by["plastic"].omega == pytest.approx(7 / 10)  # eq. 30
    assert by["plastic"].success_rate == pytest.approx(7 / 8)
    assert by["glass"].omega == pytest.approx(2 / 4)
    assert by["fruit"].omega == 0.0 and by["fruit"].success_rate is None
    assert s.reasons == {"empty_grasp: fingers closed to 2 mm": 1,
                         "dropped: object lost during the lift": 1}
    assert s.mean_phase_ms["grasp"] == pytest.approx(300.0)
    # a sub-period
    s2 = db.summary(T + 195, T + 225)
    assert (s2.attempted, s2.succeeded, s2.detected) == (3, 2, 0)
    assert s2.eta_per_hour == pytest.approx(2 / (30 / 3600))
    # open period: T spans the records
    s3 = db.summary()
    assert s3.hours == pytest.approx(230 / 3600)
    db.close()


def test_events_from_the_scan(tmp_path):
    db = st.StatsDB(tmp_path / "s.db", wall_of=lambda t_ns: T + t_ns * 1e-9,
                    categories={"plastic_bottle": "plastic"})
    ev = Event("pick.done", (
        ("target", 7), ("category", "plastic"), ("tool", "gripper"), ("result", "ok"),
        ("reason", "placed in bin"), ("t_start_ns", 1_000_000_000), ("t_end_ns", 2_500_000_000),
        ("phases_ms", (("approach", 250.0), ("descend", 90.0))), ("grasp_xyz", (1.0, 2.0, 3.0)),
        ("bin", "plastic")))
    assert db.write_event(ev)
    assert db.write_event({"name": "target.gone", "target_id": 7, "label": "plastic_bottle",
                           "state": "picked", "reason": "picked", "t_first_ns": 0,
                           "t_gone_ns": 2_500_000_000, "hits": 3})
    assert not db.write_event(Event("fault.enter"))
    row = db.conn.execute("SELECT t, t_start, target_id, approach_ms, total_ms, x FROM picks"
                          ).fetchone()
    assert row == pytest.approx((T + 2.5, T + 1.0, 7, 250.0, 1500.0, 1.0))
    assert db.conn.execute("SELECT category, t_first FROM targets").fetchone() == (
        "plastic", pytest.approx(T))
    db.close()


def test_gone_records_and_pick_outcomes_are_storable(tmp_path):
    from cell.track.targets import GoneRecord

    db = st.StatsDB(tmp_path / "s.db")
    g = GoneRecord(3, "bag", 0.8, "missed", "passed", time.monotonic_ns() - 10**9,
                   time.monotonic_ns(), 2, 0, 50.0, 90.0)
    assert db.write_event(g.event())
    pm = pytest.importorskip("cell.fsm.pick_machine")
    o = pm.PickOutcome(3, "carton", "suction", pm.PickResult.NO_VACUUM, "weak", 0, 10**9,
                       {"approach": 100.0}, (1.0, 2.0, 3.0), "paper")
    assert db.write_event(pm.outcome_event(o))
    assert db.conn.execute("SELECT result, bin FROM picks").fetchone() == ("no_vacuum", "paper")
    db.close()


def test_writer_thread(tmp_path):
    w = st.StatsWriter(tmp_path / "w.db", wall_of=lambda t_ns: T + t_ns * 1e-9).start()
    for i in range(50):
        assert w.submit({"name": "pick.done", "category": "plastic", "result": "ok",
                         "t_end_ns": i * 10**9})
    for ev in (Event("other"), Event("target.gone", (("label", "x"), ("state", "missed"), ("t_gone_ns", 0)))):
        w.on_event(ev)  # as the runtime's event sink calls it
    assert w.flush()
    w.close()
    assert w.written == 51 and w.errors == 0 and w.dropped == 0
    conn = st.connect(tmp_path / "w.db")
    assert conn.execute("SELECT COUNT(*) FROM picks").fetchone()[0] == 50
    conn.close()


def test_writer_never_blocks_when_full(tmp_path):
    w = st.StatsWriter(tmp_path / "w.db", maxsize=2)  # not started: nothing drains
    assert w.submit({"name": "pick.done"}) and w.submit({"name": "pick.done"})
    assert not w.submit({"name": "pick.done"}) and w.dropped == 1


CRASH_WRITER = textwrap.dedent("""
    import sys
    from cell.service.stats import StatsDB
    db = StatsDB(sys.argv[1])
    i = 0
    while True:
        db.record_pick(t=1.8e9 + i, category="plastic", result="ok", phases_ms={"grasp": 300})
        i += 1
        print(i, flush=True)  # committed
""")


def test_kill_mid_run_keeps_every_completed_pick(tmp_path):
    path = tmp_path / "crash.db"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = subprocess.Popen([sys.executable, "-c", CRASH_WRITER, str(path)],
                            stdout=subprocess.PIPE, text=True, env=env)
    last = 0
    try:
        for line in proc.stdout:
            last = int(line)
            if last >= 40:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert last >= 40
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n = conn.execute("SELECT COUNT(*) FROM picks").fetchone()[0]
    assert n >= last  # every pick reported as committed is there (maybe one more)
    conn.close()


# ---------------------------------------------------------------- CLI
def test_parse_when():
    now = 1_800_000_000.0
    assert stats_cli.parse_when("-1h", now) == now - 3600
    assert stats_cli.parse_when("-30m", now) == now - 1800
    assert stats_cli.parse_when("2026-12-13T08:00:00+00:00") == pytest.approx(1797148800.0)
    assert stats_cli.parse_when(None) is None
    with pytest.raises(Exception):
        stats_cli.parse_when("yesterday")


def test_cli_stats_json_and_csv(tmp_path, capsys):
    db = st.StatsDB(tmp_path / "s.db")
    seed(db)
    db.close()
    csv_path = tmp_path / "p.csv"
    assert cell_main(["stats", "--db", str(tmp_path / "s.db"), "--json",
                           "--csv", str(csv_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["succeeded"] == 9 and out["by_category"]["plastic"]["omega"] == pytest.approx(0.7)
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("t,t_start,target_id,category") and len(lines) == 12
    assert cell_main(["stats", "--db", str(tmp_path / "s.db")]) == 0
    text = capsys.readouterr().out
    assert "plastic" in text and "ω̄" in text
    assert cell_main(["stats", "--db", str(tmp_path / "nope.db")]) == 1


def test_cli_report_png_and_html(tmp_path):
    db = st.StatsDB(tmp_path / "s.db")
    seed(db)
    db.close()
    png, page = tmp_path / "r.png", tmp_path / "r.html"
    assert cell_main(["report", "--db", str(tmp_path / "s.db"), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cell_main(["report", "--db", str(tmp_path / "s.db"), "--out", str(page)]) == 0
    text = page.read_text()
    assert text.count("<svg") == 3 and "plastic" in text  # the charts inline, as SVG
    assert cell_main(["report", "--db", str(tmp_path / "s.db"), "--out", "x.pdf"]) == 2


def test_a_line_of_robots_is_counted_per_robot_with_its_stops(tmp_path) -> None:  # noqa: ANN001
    from cell.core.image import Event
    from cell.service.stats import StatsDB

    db = StatsDB(tmp_path / "s.db", wall_of=lambda ns: 1000.0 + ns / 1e9)
    for robot, result in (("r1", "ok"), ("r1", "empty_grasp"), ("r2", "ok")):
        db.write_event(Event("pick.done", (("target", 1), ("category", "carton"), ("result", result),
                                           ("t_wall", 100.0), ("robot", robot))))
    db.write_event(Event("robot.stopped", (("robot", "r2"), ("reason", "estop"), ("detail", "pressed"),
                                           ("running", ("r1",)), ("t_ns", 5_000_000_000))))
    s = db.summary()
    assert s.by_robot == {"r1": {"attempted": 2, "succeeded": 1, "stops": 0},
                          "r2": {"attempted": 1, "succeeded": 1, "stops": 1}}
    assert db.conn.execute("SELECT t, robot, event, reason, running FROM robot_stops").fetchall() == [
        (1005.0, "r2", "stopped", "estop", "r1")]  # when it stopped, not when the writer got to it


def test_a_statistics_file_written_before_robots_had_a_column_gets_it(tmp_path) -> None:  # noqa: ANN001
    import sqlite3

    from cell.service.stats import StatsDB

    path = tmp_path / "old.db"
    StatsDB(path).conn.close()
    conn = sqlite3.connect(path)
    conn.execute("ALTER TABLE picks DROP COLUMN robot")  # as the file of an older cell
    conn.commit()
    conn.close()
    db = StatsDB(path)
    assert "robot" in {r[1] for r in db.conn.execute("PRAGMA table_info(picks)")}
