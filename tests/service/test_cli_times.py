"""`cell stats --since -1h` as the help writes it (argparse alone takes -1h for an option)."""
import subprocess
import sys

from cell.cli.main import join_relative_times

from ops_helpers import REPO


def test_relative_times_are_joined_to_their_option() -> None:
    assert join_relative_times(["stats", "--since", "-1h", "--until", "-30m", "--json"]) == \
        ["stats", "--since=-1h", "--until=-30m", "--json"]
    assert join_relative_times(["stats", "--since", "2026-12-13T08:00"]) == ["stats", "--since", "2026-12-13T08:00"]
    assert join_relative_times(["stats", "--since", "--json"]) == ["stats", "--since", "--json"]  # argparse says why
    assert join_relative_times(["stats", "--since"]) == ["stats", "--since"]


def test_cell_stats_since_minus_one_hour(tmp_path) -> None:
    from cell.service.stats import StatsDB

    db = tmp_path / "s.db"
    StatsDB(db).close()
    r = subprocess.run([sys.executable, "-m", "cell", "stats", "--since", "-1h", "--db", str(db)],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("period     since ")
