"""Per-category sorting statistics in SQLite (WAL), and the paper's figures (eq. 30–32).

- ``picks``: every pick attempt — time, category, tool, bin, result, reason, intercept point,
  timing breakdown.  ``targets``: every target seen, with how it left the belt.
- One transaction per record with ``synchronous=FULL``: once a pick's commit returned, a power
  cut cannot lose it; at most the pick in progress (not yet reported) is lost.
- The writer runs outside the scan: :class:`StatsWriter` is a thread fed by a bounded queue of
  events (``Event("pick.done", ...)``, ``Event("target.gone", ...)``); the scan only enqueues.
  :class:`StatsDB` is the synchronous writer and reader underneath (one thread).

ω_i = ΣG_i / ΣN_i (per category), ω̄ = ΣG / ΣN, η = ΣG / T (eq. 30–32): N are the objects
detected on the belt (targets seen), G the successful picks, T the period (reported per hour).
"""
from __future__ import annotations

import math
import os
import queue
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, TypeVar

from cell.core.log import get_logger

SCHEMA_VERSION = 1
R = TypeVar("R")
PHASES = ("approach", "descend", "grasp", "verify", "lift", "place", "release", "retreat")

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS picks (
    id INTEGER PRIMARY KEY,
    t REAL NOT NULL,                -- wall time of the pick's end (unix seconds)
    t_start REAL,
    target_id INTEGER,
    category TEXT NOT NULL,
    tool TEXT, bin TEXT,
    result TEXT NOT NULL,           -- ok | empty_grasp | no_vacuum | dropped | ...
    reason TEXT,
    x REAL, y REAL, z REAL,         -- intercept / grasp point, robot frame (mm)
    {", ".join(f"{p}_ms REAL" for p in PHASES)},
    total_ms REAL,
    policy TEXT,
    robot TEXT                      -- which robot along the line (NULL: a one-robot cell)
);
CREATE INDEX IF NOT EXISTS picks_t ON picks (t);
CREATE TABLE IF NOT EXISTS targets (
    id INTEGER PRIMARY KEY,
    t REAL NOT NULL,                -- wall time it left the table
    t_first REAL,
    target_id INTEGER,
    label TEXT, category TEXT,
    confidence REAL,
    state TEXT, reason TEXT,        -- picked | missed; picked | passed | table_full | ...
    hits INTEGER, attempts INTEGER,
    width_mm REAL, length_mm REAL
);
CREATE INDEX IF NOT EXISTS targets_t ON targets (t);
CREATE TABLE IF NOT EXISTS robot_stops (
    id INTEGER PRIMARY KEY,
    t REAL NOT NULL,                -- wall time the robot stopped (or came back)
    robot TEXT NOT NULL,
    event TEXT NOT NULL,            -- stopped | back
    reason TEXT, detail TEXT,
    running TEXT                    -- the robots still sorting, comma separated
);
"""

PICK_COLUMNS = ("t", "t_start", "target_id", "category", "tool", "bin", "result", "reason",
                "x", "y", "z", *(f"{p}_ms" for p in PHASES), "total_ms", "policy", "robot")
# columns added after schema 1 was first written: an older file gets them, empty (NULL)
ADDED_PICK_COLUMNS = ("robot",)
TARGET_COLUMNS = ("t", "t_first", "target_id", "label", "category", "confidence", "state",
                  "reason", "hits", "attempts", "width_mm", "length_mm")


class StatsDBError(Exception):
    """The statistics database cannot be used; the message names the file and what to do."""


def _unusable(path: Path, exc: BaseException) -> StatsDBError:
    text = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    if isinstance(exc, OSError) or (isinstance(exc, sqlite3.OperationalError)
                                    and any(w in text for w in ("unable to open", "readonly", "read-only"))):
        todo = "check that its folder exists and that the cell's user may write there"
    elif isinstance(exc, sqlite3.OperationalError) and "locked" in text:
        todo = "another process holds it locked: stop it, or give the cell its own file (paths.stats_db)"
    else:
        todo = f"it is damaged or not a statistics database: move it aside (`mv {path} {path}.bad`) and the cell " \
               "starts a new one"
    return StatsDBError(f"{path}: statistics database unusable ({text}); {todo}")


def _check_file(conn: sqlite3.Connection, p: Path) -> None:
    """Raise StatsDBError for a file that opened but cannot be this database (cheap: no full scan).
    Called before the schema is created: tables that do not exist yet are fine."""
    wal = p.with_name(p.name + "-wal")
    pages, page_size = (conn.execute(f"PRAGMA {k}").fetchone()[0] for k in ("page_count", "page_size"))
    if (not wal.exists() or wal.stat().st_size == 0) and p.stat().st_size < pages * page_size:
        # without a write-ahead log the file holds every page its header counts; a copy cut short does not
        raise StatsDBError(f"{p}: statistics database truncated ({p.stat().st_size} of {pages * page_size} bytes); "
                           f"move it aside (`mv {p} {p}.bad`) and the cell starts a new one")
    why = ""
    for table, wanted in (("picks", PICK_COLUMNS), ("targets", TARGET_COLUMNS)):
        have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
        if table == "picks" and have:
            for col in ADDED_PICK_COLUMNS:
                if col not in have:
                    conn.execute(f"ALTER TABLE picks ADD COLUMN {col} TEXT")
                    have.add(col)
        missing = [c for c in wanted if c not in have]
        if have and missing:
            why = why or f"its {table} table has no column {missing[0]}"
    if conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'").fetchone():
        row = conn.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
        if row is not None and row[0] != str(SCHEMA_VERSION):
            why = why or f"schema {row[0]}, this cell writes {SCHEMA_VERSION}"
    if why:
        raise StatsDBError(f"{p}: not this cell's statistics database ({why}); give the cell another file "
                           f"(paths.stats_db) or move this one aside (`mv {p} {p}.bad`)")


def connect(path: str | Path, synchronous: str = "FULL") -> sqlite3.Connection:
    """Open (and create) the statistics database in WAL mode; StatsDBError when it is unusable."""
    if synchronous not in ("NORMAL", "FULL", "EXTRA"):
        raise ValueError("synchronous must be NORMAL, FULL or EXTRA")
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(p), timeout=10.0, isolation_level=None, check_same_thread=False)
    except (OSError, sqlite3.Error) as exc:
        raise _unusable(p, exc) from None
    try:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute(f"PRAGMA synchronous={synchronous}")
        conn.execute("PRAGMA busy_timeout=10000")
        _check_file(conn, p)
        conn.executescript(_SCHEMA)
        conn.execute("INSERT OR IGNORE INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
    except (sqlite3.Error, OSError, StatsDBError) as exc:
        conn.close()
        if isinstance(exc, StatsDBError):
            raise
        raise _unusable(p, exc) from None
    return conn


def read(path: str | Path, reader: Callable[[sqlite3.Connection], R]) -> R:
    """``reader(conn)`` on a short-lived connection; StatsDBError names the file when it is unusable
    (a damaged page is often found only by the query that reads it)."""
    p = Path(path)
    conn = connect(p)
    try:
        return reader(conn)
    except sqlite3.DatabaseError as exc:
        raise _unusable(p, exc) from None
    finally:
        conn.close()


def _wall_from_mono(t_ns: int) -> float:
    # events carry monotonic times; map to wall time at the moment of writing
    lag = (time.monotonic_ns() - int(t_ns)) * 1e-9
    if not 0.0 <= lag <= 3600.0:  # a virtual (lockstep) clock: stamp with now
        lag = 0.0
    return time.time() - lag


def _fields(event: Any) -> tuple[str, dict[str, Any]]:
    if isinstance(event, Mapping):
        d = dict(event)
        return str(d.pop("name", d.pop("event", ""))), d
    return event.name, event.as_dict()


class StatsDB:
    """Synchronous writer/reader on one connection (use from one thread)."""

    def __init__(self, path: str | Path, synchronous: str = "FULL",
                 wall_of: Callable[[int], float] | None = None,
                 categories: Mapping[str, str] | None = None, policy: str = "") -> None:
        self.path = Path(path)
        self.conn = connect(path, synchronous)
        self.wall_of = wall_of or _wall_from_mono  # monotonic ns → wall seconds
        self.categories = dict(categories or {})  # label → category for target records
        self.policy = policy

    def close(self) -> None:
        self.conn.close()

    # ---------------------------------------------------------------- writing
    def record_pick(self, *, t: float, category: str, result: str, reason: str = "",
                    tool: str = "", bin: str = "", target_id: int | None = None,
                    xyz: Iterable[float] = (math.nan, math.nan, math.nan),
                    phases_ms: Mapping[str, float] | None = None, t_start: float | None = None,
                    policy: str | None = None, robot: str | None = None) -> int:
        ph = dict(phases_ms or {})
        x, y, z = (None if v is None or not math.isfinite(v) else float(v) for v in xyz)
        total = (t - t_start) * 1e3 if t_start is not None else (sum(ph.values()) or None)
        row = (t, t_start, target_id, category, tool, bin, result, reason, x, y, z,
               *(ph.get(p) for p in PHASES), total, self.policy if policy is None else policy, robot)
        with self.conn:  # one transaction per pick
            self.conn.execute("BEGIN")
            cur = self.conn.execute(
                f"INSERT INTO picks ({','.join(PICK_COLUMNS)}) "
                f"VALUES ({','.join('?' * len(PICK_COLUMNS))})", row)
        return int(cur.lastrowid)

    def record_target(self, *, t: float, label: str, state: str, reason: str = "",
                      category: str | None = None, target_id: int | None = None,
                      confidence: float | None = None, t_first: float | None = None,
                      hits: int | None = None, attempts: int | None = None,
                      width_mm: float | None = None, length_mm: float | None = None) -> int:
        cat = category if category is not None else self.categories.get(label, label)
        row = (t, t_first, target_id, label, cat, confidence, state, reason, hits, attempts,
               width_mm, length_mm)
        with self.conn:
            self.conn.execute("BEGIN")
            cur = self.conn.execute(
                f"INSERT INTO targets ({','.join(TARGET_COLUMNS)}) "
                f"VALUES ({','.join('?' * len(TARGET_COLUMNS))})", row)
        return int(cur.lastrowid)

    def write_event(self, event: Any) -> bool:
        """Store a ``pick.done``, ``target.gone``, ``robot.stopped`` or ``robot.back`` event; others are ignored."""
        name, f = _fields(event)
        if name == "pick.done":
            t_end = f.get("t_end_ns")
            t = f["t_wall"] if "t_wall" in f else self.wall_of(t_end) if t_end is not None \
                else time.time()
            t_start = None
            if f.get("t_start_ns") is not None and t_end is not None:
                t_start = t - (int(t_end) - int(f["t_start_ns"])) * 1e-9
            ph = f.get("phases_ms") or {}
            if not isinstance(ph, Mapping):
                ph = dict(ph)
            self.record_pick(
                t=t, t_start=t_start, category=str(f.get("category", "")),
                result=str(f.get("result", "")), reason=str(f.get("reason", "")),
                tool=str(f.get("tool", "")), bin=str(f.get("bin", "")),
                target_id=f.get("target", f.get("target_id")),
                xyz=f.get("grasp_xyz", f.get("xyz", (math.nan,) * 3)), phases_ms=ph,
                policy=f.get("policy"), robot=f.get("robot"))
            return True
        if name in ("robot.stopped", "robot.back"):
            t = f["t_wall"] if "t_wall" in f else self.wall_of(f["t_ns"]) if f.get("t_ns") is not None \
                else time.time()
            running = f.get("running")
            with self.conn:
                self.conn.execute("BEGIN")
                self.conn.execute("INSERT INTO robot_stops (t, robot, event, reason, detail, running) "
                                  "VALUES (?, ?, ?, ?, ?, ?)",
                                  (t, str(f.get("robot", "")), name.split(".")[1], f.get("reason"), f.get("detail"),
                                   None if running is None else ",".join(map(str, running))))
            return True
        if name == "target.gone":
            t_gone = f.get("t_gone_ns")
            t = f["t_wall"] if "t_wall" in f else self.wall_of(t_gone) if t_gone is not None \
                else time.time()
            t_first = None
            if f.get("t_first_ns") is not None and t_gone is not None:
                t_first = t - (int(t_gone) - int(f["t_first_ns"])) * 1e-9
            self.record_target(
                t=t, t_first=t_first, label=str(f.get("label", "")),
                category=f.get("category"), state=str(f.get("state", "")),
                reason=str(f.get("reason", "")), target_id=f.get("target_id"),
                confidence=f.get("confidence"), hits=f.get("hits"),
                attempts=f.get("attempts"), width_mm=f.get("width_mm"),
                length_mm=f.get("length_mm"))
            return True
        return False

    # ---------------------------------------------------------------- reading
    def summary(self, since: float | None = None, until: float | None = None) -> "Summary":
        return summarize(self.conn, since, until)


class StatsWriter:
    """Background thread that stores events; ``submit`` never blocks the scan.

    The database is opened in the thread, so a damaged or locked file never holds up the
    cell's start: when it cannot be used the cell runs on without statistics, ``status()``
    says so and one ``stats.unavailable`` event goes to the log.
    """

    def __init__(self, path: str | Path, maxsize: int = 10000, log: Any = None, **db_kwargs: Any) -> None:
        self.path = Path(path)
        self._db_kwargs = db_kwargs
        self._q: queue.Queue[Any] = queue.Queue(maxsize)
        self._thread: threading.Thread | None = None
        self.log = log if log is not None else get_logger()
        self.dropped = 0  # queue full: events lost (counted, reported)
        self.written = 0
        self.errors = 0
        self.last_error = ""
        self.unusable = ""  # why the database cannot be used ("" while it can)
        self._opened = threading.Event()

    def start(self) -> "StatsWriter":
        self._thread = threading.Thread(target=self._run, name="stats-writer", daemon=True)
        self._thread.start()
        return self

    def wait_open(self, timeout: float = 10.0) -> bool:
        """True once the thread has opened the database or found it unusable."""
        return self._opened.wait(timeout)

    def status(self) -> dict[str, Any]:
        """For the cell's status: on (with counts) or off (with why and what to do)."""
        if self.unusable:
            return {"on": False, "path": str(self.path), "error": self.unusable}
        return {"on": True, "path": str(self.path), "written": self.written, "errors": self.errors,
                "dropped": self.dropped, "last_error": self.last_error}

    def submit(self, event: Any) -> bool:
        if self.unusable:
            return False
        try:
            self._q.put_nowait(event)
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def on_event(self, event: Any) -> None:
        """Event-sink handler: submits the events the statistics keep, drops the others."""
        name = event.get("name") if isinstance(event, Mapping) else getattr(event, "name", "")
        if name in ("pick.done", "target.gone", "robot.stopped", "robot.back"):
            self.submit(event)

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until everything submitted so far is written."""
        done = threading.Event()
        if not self.submit(done):
            return False
        return done.wait(timeout) and not self.unusable

    def close(self, timeout: float = 10.0) -> None:
        if self._thread is None:
            return
        if self._thread.is_alive():  # a finished thread drains nothing: a full queue would block here
            self._q.put(None)
            self._thread.join(timeout)
        self._thread = None

    def _run(self) -> None:
        try:
            db = StatsDB(self.path, **self._db_kwargs)
        except StatsDBError as exc:
            self.unusable = str(exc)
            self.log.error("stats.unavailable", path=str(self.path), error=str(exc),
                           effect="the cell runs without statistics")
            self._opened.set()
            self._release_waiters()
            return
        self._opened.set()
        try:
            while True:
                ev = self._q.get()
                if ev is None:
                    break
                if isinstance(ev, threading.Event):
                    ev.set()
                    continue
                try:
                    if db.write_event(ev):
                        self.written += 1
                except (sqlite3.Error, KeyError, TypeError, ValueError) as e:
                    self.errors += 1
                    self.last_error = f"{type(e).__name__}: {e}"
                    if self.errors == 1:  # once: a full disk must not flood the log
                        self.log.error("stats.write_failed", path=str(self.path), error=self.last_error,
                                       effect="this record is lost; later ones are tried, counted in status")
        finally:
            db.close()

    def _release_waiters(self) -> None:
        """Drop what was queued before the database was found unusable; wake any flush()."""
        while True:
            try:
                ev = self._q.get_nowait()
            except queue.Empty:
                return
            if isinstance(ev, threading.Event):
                ev.set()


# -------------------------------------------------------------------- figures
@dataclass(frozen=True)
class CategoryStats:
    category: str
    detected: int  # N_i: targets seen
    attempted: int  # picks tried
    succeeded: int  # G_i
    omega: float | None  # ω_i = G_i / N_i
    success_rate: float | None  # G_i / attempts


@dataclass(frozen=True)
class Summary:
    since: float | None
    until: float | None
    hours: float
    detected: int
    attempted: int
    succeeded: int
    omega_bar: float | None  # ω̄ = ΣG / ΣN
    success_rate: float | None  # ΣG / Σattempts
    eta_per_hour: float | None  # η = ΣG / T
    categories: tuple[CategoryStats, ...]
    results: dict[str, int]
    reasons: dict[str, int]  # failure reasons (result: reason), most frequent first
    mean_phase_ms: dict[str, float]
    # a line of robots: each robot's attempts and successes, and its stops in the period
    by_robot: dict[str, dict[str, int]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "since": self.since, "until": self.until, "hours": self.hours,
            "detected": self.detected, "attempted": self.attempted,
            "succeeded": self.succeeded, "omega_bar": self.omega_bar,
            "success_rate": self.success_rate, "eta_per_hour": self.eta_per_hour,
            "by_category": {c.category: {"detected": c.detected, "attempted": c.attempted,
                                         "succeeded": c.succeeded, "omega": c.omega,
                                         "success_rate": c.success_rate}
                            for c in self.categories},
            "results": self.results, "failure_reasons": self.reasons,
            "mean_phase_ms": self.mean_phase_ms,
            **({"by_robot": self.by_robot} if self.by_robot else {}),
        }


def _ratio(a: int, b: int) -> float | None:
    return a / b if b else None


def _where(since: float | None, until: float | None) -> tuple[str, tuple[float, ...]]:
    cond, args = [], []
    if since is not None:
        cond.append("t >= ?")
        args.append(since)
    if until is not None:
        cond.append("t < ?")
        args.append(until)
    return (" WHERE " + " AND ".join(cond)) if cond else "", tuple(args)


def summarize(conn: sqlite3.Connection, since: float | None = None,
              until: float | None = None) -> Summary:
    """ω_i, ω̄, η and friends for the period [since, until) (wall seconds; None = open)."""
    w, a = _where(since, until)
    det = dict(conn.execute(
        f"SELECT category, COUNT(*) FROM targets{w} GROUP BY category", a).fetchall())
    rows = conn.execute(
        f"SELECT category, COUNT(*), SUM(result = 'ok') FROM picks{w} GROUP BY category",
        a).fetchall()
    att = {r[0]: int(r[1]) for r in rows}
    ok = {r[0]: int(r[2] or 0) for r in rows}
    cats = sorted(set(det) | set(att))
    categories = tuple(
        CategoryStats(c, det.get(c, 0), att.get(c, 0), ok.get(c, 0),
                      _ratio(ok.get(c, 0), det.get(c, 0)), _ratio(ok.get(c, 0), att.get(c, 0)))
        for c in cats)
    n, g, tries = sum(det.values()), sum(ok.values()), sum(att.values())
    # T: the period asked for, else the span of the records
    lo, hi = since, until
    if lo is None or hi is None:
        span = conn.execute(
            f"SELECT MIN(t), MAX(t) FROM (SELECT t FROM picks{w} UNION ALL "
            f"SELECT t FROM targets{w})", a + a).fetchone()
        first = conn.execute(
            f"SELECT MIN(t_start) FROM picks{w}", a).fetchone()[0]
        starts = [v for v in (span[0], first) if v is not None]
        if lo is None:
            lo = min(starts) if starts else None
        if hi is None:
            hi = span[1]
    hours = max(0.0, (hi - lo) / 3600.0) if lo is not None and hi is not None else 0.0
    results = dict(conn.execute(
        f"SELECT result, COUNT(*) FROM picks{w} GROUP BY result ORDER BY COUNT(*) DESC",
        a).fetchall())
    w2 = (w + " AND " if w else " WHERE ") + "result != 'ok'"
    reasons = {f"{r}: {why}" if why else r: cnt for r, why, cnt in conn.execute(
        f"SELECT result, reason, COUNT(*) FROM picks{w2} GROUP BY result, reason "
        f"ORDER BY COUNT(*) DESC LIMIT 20", a).fetchall()}
    means = conn.execute(
        f"SELECT {', '.join(f'AVG({p}_ms)' for p in PHASES)}, AVG(total_ms) FROM picks{w}",
        a).fetchone()
    mean_phase = {p: round(v, 1) for p, v in zip((*PHASES, "total"), means) if v is not None}
    by_robot: dict[str, dict[str, int]] = {}
    w3 = (w + " AND " if w else " WHERE ") + "robot IS NOT NULL"
    for robot, tried, good in conn.execute(
            f"SELECT robot, COUNT(*), SUM(result = 'ok') FROM picks{w3} GROUP BY robot ORDER BY robot", a):
        by_robot[robot] = {"attempted": int(tried), "succeeded": int(good or 0), "stops": 0}
    for robot, stops in conn.execute(
            f"SELECT robot, COUNT(*) FROM robot_stops{w + (' AND ' if w else ' WHERE ')}event = 'stopped' "
            "GROUP BY robot", a):
        by_robot.setdefault(robot, {"attempted": 0, "succeeded": 0, "stops": 0})["stops"] = int(stops)
    return Summary(
        since=since, until=until, hours=hours, detected=n, attempted=tries, succeeded=g,
        omega_bar=_ratio(g, n), success_rate=_ratio(g, tries),
        eta_per_hour=(g / hours) if hours > 0 else None, categories=categories,
        results=results, reasons=reasons, mean_phase_ms=mean_phase, by_robot=by_robot)


def pick_rows(conn: sqlite3.Connection, since: float | None = None,
              until: float | None = None) -> list[tuple[Any, ...]]:
    w, a = _where(since, until)
    return conn.execute(f"SELECT {','.join(PICK_COLUMNS)} FROM picks{w} ORDER BY t", a).fetchall()


def throughput(conn: sqlite3.Connection, bin_s: float = 300.0, since: float | None = None,
               until: float | None = None) -> list[tuple[float, int, int]]:
    """(bin start, successful, attempted) per ``bin_s`` seconds."""
    w, a = _where(since, until)
    return [(b * bin_s, int(g or 0), int(n)) for b, g, n in conn.execute(
        f"SELECT CAST(t / ? AS INTEGER) AS b, SUM(result = 'ok'), COUNT(*) FROM picks{w} "
        f"GROUP BY b ORDER BY b", (bin_s, *a)).fetchall()]
