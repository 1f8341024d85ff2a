"""``cell bench scan`` runs the real step with the real tracker, or a fixed step for the host's floor.

Timing figures are not asserted (benchmarks are not tests); what is asserted is what ran."""
from __future__ import annotations

from cell.bench.scan import run_scan_bench
from cell.config.loader import load_config


def test_scan_bench_runs_the_real_step_with_tracked_targets():
    d = run_scan_bench(load_config(), period_ms=2.0, seconds=1.0, load=False, targets=20)
    assert d["planner"] == "FeedPlanner" and d["state"] == "run"
    assert d["targets"] >= 15 and d["cycles"] > 100
    for key in ("overruns", "overrun_rate", "overrun_events", "longest_stall_ms"):
        assert key in d


def test_scan_bench_empty_step_is_the_hosts_floor():
    d = run_scan_bench(load_config(), period_ms=2.0, seconds=0.5, load=False, empty=True)
    assert d["planner"] == "none (a fixed 40 µs step)" and d["state"] == "idle" and d["picks"] == 0
    assert d["cycles"] > 50


def test_one_invocation_reports_the_cell_beside_the_hosts_floor(capsys):
    from cell.cli.main import main

    assert main(["bench", "scan", "--seconds", "1", "--targets", "10", "--json"]) == 0
    import json
    d = json.loads(capsys.readouterr().out)
    assert d["floor"]["planner"] == "none (a fixed 40 µs step)" and d["cell"]["planner"] == "FeedPlanner"
    assert d["floor"]["cycles"] > 50 and d["cell"]["cycles"] > 50
    assert "overrun_ratio" in d and "lateness_p99_over_floor_us" in d
    assert main(["bench", "scan", "--seconds", "1", "--targets", "10"]) == 0
    text = capsys.readouterr().out
    assert "host floor" in text and "the cell's step" in text and "against the floor" in text


def test_the_page_run_serves_the_benchs_engine_and_alternates(monkeypatch):
    from cell.bench import scan_page
    from cell.bench.scan import run_with_page

    monkeypatch.setattr(scan_page.shutil, "which", lambda name: None)  # no browser: served and scraped only
    got = run_with_page(load_config(), 2.0, 6.0, False, targets=10)
    assert [("page" in d) for d in (got["without"][0], got["with_page"][0], got["without"][1], got["with_page"][1])] \
        == [False, True, False, True]
    for d in got["with_page"]:
        assert d["page"]["metrics_scrapes"] >= 1 and d["page"]["scrape_errors"] == 0
        assert d["page"]["page_open"] is False and "not installed" in d["page"]["browser"]
        assert d["cycles"] > 500 and d["state"] == "run"
    assert len(got["figures"]["without"]) == len(got["figures"]["with_page"]) == 2
