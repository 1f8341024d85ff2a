"""Record → replay gives identical outputs; an altered input is reported at the first differing scan.

Recorded against the simulated plant in process (``cell run --simio``'s), on a virtual clock."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from cell.track.synthetic import SyntheticPlanner
from cell.control.controller import Controller
from cell.core.image import Command
from cell.core.image import CommandKind as K
from cell.engine.record import Recorder, read_recording, replay
from cell.sim.plant_io import RealTimePlant

from .conftest import MS, cmd


def _record(cfg, path: Path, scans: int = 1500, reload_at: int | None = None) -> None:  # noqa: ANN001
    ctl = Controller(cfg, SyntheticPlanner(cfg, 50), calibrated=True)
    now = [10 * MS]
    io = RealTimePlant(cfg, clock=lambda: now[0])
    rec = Recorder(path, {"config": cfg, "calibration": None, "synthetic": True})
    for i in range(scans):
        inp = io.read()
        if i == 0:
            inp = replace(inp, commands=(cmd(K.START),))
        if i == reload_at:  # as `cell recipes reload` hands it to the scan: the recipes in the command
            faster = tuple(replace(r, speed_scale=0.5) for r in cfg.recipes)
            inp = replace(inp, commands=(Command(K.RELOAD, str(len(faster)), 99, recipes=faster),))
        out = ctl.step(inp, now[0])
        io.write(out)
        rec.add(now[0], inp, out)
        now[0] += 2 * MS + (i % 7) * 1000  # jitter: the logic uses the measured now
    rec.close()


def _fresh(cfg):  # noqa: ANN001, ANN202
    return Controller(cfg, SyntheticPlanner(cfg, 50), calibrated=True)


def test_recorded_run_replays_identically(cfg, tmp_path: Path) -> None:
    path = tmp_path / "run.rec"
    _record(cfg, path)
    rec = read_recording(path)
    assert len(rec.records) == 1500 and not rec.torn_tail
    assert any(r.output.robot for r in rec.records)  # the run did something worth replaying
    res = replay(rec, _fresh(cfg).step)
    assert res.first_difference is None and res.scans == 1500


def test_a_recipe_reload_is_in_the_recording_and_replays_identically(cfg, tmp_path: Path) -> None:
    path = tmp_path / "run.rec"
    _record(cfg, path, scans=3000, reload_at=600)
    rec = read_recording(path)
    applied = [r for r in rec.records if any(e.name == "recipes.applied" for e in r.output.events)]
    assert applied, "the reload never reached a pick boundary in the run"
    res = replay(rec, _fresh(cfg).step)  # a fresh controller, nothing but the recording
    assert res.first_difference is None and res.scans == 3000
    # the recipes changed the outputs: without them the replay differs after the reload
    stripped = [replace(r, input=replace(r.input, commands=())) if i == 600 else r for i, r in enumerate(rec.records)]
    res = replay(replace(rec, records=stripped), _fresh(cfg).step)
    assert res.first_difference is not None and res.first_difference >= 600


def test_altered_input_reports_first_differing_scan(cfg, tmp_path: Path) -> None:
    path = tmp_path / "run.rec"
    _record(cfg, path)
    rec = read_recording(path)
    k = 400
    r = rec.records[k]
    rec.records[k] = replace(r, input=replace(r.input, commands=(cmd(K.STOP),)))
    res = replay(rec, _fresh(cfg).step)
    assert res.first_difference == k


def test_torn_tail_survives_up_to_last_complete_record(cfg, tmp_path: Path) -> None:
    path = tmp_path / "run.rec"
    _record(cfg, path, scans=300)
    data = path.read_bytes()
    path.write_bytes(data[:-37])  # a crash mid-write of the last record
    rec = read_recording(path)
    assert rec.torn_tail and len(rec.records) == 299
    assert replay(rec, _fresh(cfg).step).first_difference is None


def test_replay_command(cfg, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    from cell.cli.main import main

    path = tmp_path / "run.rec"
    _record(cfg, path, scans=200)
    assert main(["replay", str(path)]) == 0
    assert "outputs identical" in capsys.readouterr().out
    rec = read_recording(path)
    # rewrite with one altered encoder sample: the replay command reports where
    r = rec.records[50]
    rec.records[50] = replace(r, input=replace(r.input, commands=(cmd(K.STOP),)))
    from cell.engine.record import MAGIC, _frame
    path.write_bytes(MAGIC + _frame({"kind": "header", **{k: v for k, v in rec.header.items() if k != "kind"}})
                     + b"".join(_frame((x.now_ns, x.input, x.output)) for x in rec.records))
    assert main(["replay", str(path)]) == 1
    assert "differs at scan 50" in capsys.readouterr().out


def test_replay_of_a_file_that_is_not_a_recording_is_a_named_error(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    from cell.cli.main import main

    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    assert main(["replay", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "notes.txt" in err and "not a cell recording" in err
    assert main(["replay", str(tmp_path / "missing.rec")]) == 1
    assert "missing.rec" in capsys.readouterr().err
