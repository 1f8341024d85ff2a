"""`cell bench faults --only estop,camera`: a real cell process against the live simulator.

The rows must say the fault was named in status, the cell came back by reset and start, no
move left the workspace, the database is intact and nothing was left running.  Whether each
detection was within its limit is the benchmark's figure on a quiet host, not asserted here.
About 35 s on a loaded 2-core host (load 5), so it is in the default suite.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_estop_and_camera_are_named_recovered_and_leave_nothing_behind() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "cell", "bench", "faults", "--only", "estop,camera", "--repeat", "1",
                        "--json"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert p.stdout.strip(), p.stderr[-3000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    rows = {r["fault"]: r for r in res["rows"]}
    assert list(rows) == ["estop", "camera", "teardown"]
    assert rows["estop"]["reason"].startswith("estop:")
    assert rows["camera"]["reason"].startswith("vision_down:")
    for name, r in rows.items():
        assert r["detected"], (name, r)
        assert r["recover_ms"] is not None, (name, r)
        assert r["outside"] == 0, (name, r)
        assert r["integrity"] == "ok", (name, r)
    assert "processes gone" in rows["teardown"]["reason"]
    # a failed row fails the command (its exit status), timing included
    assert p.returncode == (0 if res["passed"] else 1)
