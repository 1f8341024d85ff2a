"""Where a late scan's lateness came from: the kernel's per-task accounting, read around each scan.

Linux keeps, for every task, the time it ran and the time it waited runnable on a run queue
(``/proc/<pid>/task/<tid>/schedstat``: run ns, wait ns, time slices).  The probe reads the scan
thread's line at the end of every scan and again when the next one starts, and those of every
other thread of the cell and of the watched processes (the vision worker, the simulator) at the
same two points.  A scan that starts more than ``late_us`` after its deadline is put down to:

* **step** — the scan before it ran past this deadline (the cell's own work);
* **cpu** — the scan thread was runnable but not running for at least half the lateness:
  another task had its core; the culprit is the task that ran most meanwhile;
* **gil** — the scan thread was woken but not runnable: it waited for the interpreter lock,
  which one of the cell's own threads held; the culprit is the cell thread that ran most;
* **host** — neither: nothing of ours ran, the virtual CPU or the timer was late (the
  hypervisor's floor, which ``--empty`` shows alone).

The culprit is the task that ran most in the whole interval (the sleep and the lateness), so a
busy neighbour can be named for a stall it only shared; the counts over thousands of scans are
what to read.  Diagnostics only: reading ~20 lines costs ~20 µs per scan, after the scan.
"""
from __future__ import annotations

import collections
import os
import threading
import time
from dataclasses import dataclass, field

CAUSES = ("step", "cpu", "gil", "host")


def _read(fd: int) -> tuple[int, int]:
    try:
        parts = os.pread(fd, 96, 0).split()
        return int(parts[0]), int(parts[1])
    except (OSError, IndexError, ValueError):  # the task ended
        return 0, 0


@dataclass
class _Task:
    name: str
    fd: int
    run: int = 0
    wait: int = 0
    run0: int = 0  # when first seen
    # may run on the scan's CPU (its affinity meets the scan's): only such a task can have
    # queued the scan; one placed elsewhere (cell.engine.cpus) is never named for "cpu"
    shares_cpu: bool = True


def _affinity(tid: int) -> set[int]:
    """A task's CPUs (empty where unknown: it then counts as sharing the scan's)."""
    try:
        return os.sched_getaffinity(tid)
    except OSError:
        return set()


@dataclass
class LatenessReport:
    late_us: float
    scans: int
    late: int
    by_cause: dict[str, int]
    lateness_ms_by_cause: dict[str, float]
    culprits: list[tuple[str, str, int]]  # (cause, task, late scans)
    cpu_share: dict[str, float]  # fraction of one core each task group used over the run
    seconds: float
    stalls_by_cause: dict[str, int] = field(default_factory=dict)  # late by a whole period or more

    def as_dict(self) -> dict[str, object]:
        return {"late_us": self.late_us, "scans": self.scans, "late": self.late, "by_cause": self.by_cause,
                "lateness_ms_by_cause": self.lateness_ms_by_cause,
                "culprits": [{"cause": c, "task": t, "scans": n} for c, t, n in self.culprits],
                "cpu_share": self.cpu_share, "seconds": self.seconds, "stalls_by_cause": self.stalls_by_cause}

    def lines(self) -> list[str]:
        out = [f"late scans (> {self.late_us:g} µs): {self.late} of {self.scans}"]
        for c in CAUSES:
            n = self.by_cause.get(c, 0)
            if n:
                who = ", ".join(f"{t} {k}" for cc, t, k in self.culprits if cc == c)
                named = sum(k for cc, _, k in self.culprits if cc == c)
                if c == "cpu" and named < n:  # queued behind a task not of the cell (kernel, other programs)
                    who = ", ".join(x for x in (who, f"not the cell's {n - named}") if x)
                st = self.stalls_by_cause.get(c, 0)
                out.append(f"  {c:5s} {n:6d} scans ({st} a period or more), {self.lateness_ms_by_cause[c]:9.1f} ms "
                           f"late in all" + (f"  ({who})" if who and c in ("cpu", "gil") else ""))
        share = ", ".join(f"{k} {v:.0%}" for k, v in sorted(self.cpu_share.items(), key=lambda kv: -kv[1]) if v >= 0.005)
        out.append(f"  CPU used (share of one core): {share}")
        return out


@dataclass
class LatenessProbe:
    """Pass to :class:`cell.cycle.ScanEngine` as ``probe``; ``watch`` names other processes by pid."""

    late_us: float = 100.0
    watch: dict[str, int] = field(default_factory=dict)
    refresh_s: float = 1.0  # look for new threads this often

    def __post_init__(self) -> None:
        self._tasks: dict[int, _Task] = {}  # tid → task (every thread but the scan's)
        self._scan_fd = -1
        self._scan_tid = 0
        self._self_run = self._self_wait = 0
        self._refreshed = 0.0
        self.scans = 0
        self.late = 0
        self.by_cause: collections.Counter[str] = collections.Counter()
        self.stalls_by_cause: collections.Counter[str] = collections.Counter()  # late by a period or more
        self.period_ns = 0
        self.late_ns_by_cause: collections.Counter[str] = collections.Counter()
        self.culprits: collections.Counter[tuple[str, str]] = collections.Counter()
        self._retired: collections.Counter[str] = collections.Counter()  # CPU ns of tasks that ended
        self._scan_run0 = 0
        self._t0 = 0.0
        self._t_last = 0.0

    # -- the engine's hooks (scan thread) -----------------------------------------------------
    def start(self) -> None:
        self._scan_tid = threading.get_native_id()
        self._scan_fd = os.open(f"/proc/self/task/{self._scan_tid}/schedstat", os.O_RDONLY)
        self._refresh()
        self._scan_run0 = self._self_run = _read(self._scan_fd)[0]
        self._t0 = self._t_last = time.monotonic()

    def end_of_scan(self) -> None:
        self._self_run, self._self_wait = _read(self._scan_fd)
        for t in self._tasks.values():
            run, t.wait = _read(t.fd)
            t.run = max(t.run, run)  # a task that ended reads 0: keep what it had used
        self._t_last = time.monotonic()
        if self._t_last - self._refreshed > self.refresh_s:
            self._refresh()

    def scan_started(self, lateness_ns: int, previous_overran: bool) -> None:
        self.scans += 1
        if lateness_ns <= self.late_us * 1e3 or self._self_run == 0:
            return
        self.late += 1
        run, wait = _read(self._scan_fd)
        queued = wait - self._self_wait
        busiest, most = "", 0
        ours_busiest, ours_most = "", 0
        for t in self._tasks.values():
            r = _read(t.fd)[0] - t.run
            if r > most and t.shares_cpu:
                busiest, most = t.name, r
            if not t.name.startswith("[") and r > ours_most:
                ours_busiest, ours_most = t.name, r
        if previous_overran:
            cause, who = "step", ""
        elif queued * 2 >= lateness_ns:
            cause, who = "cpu", busiest
        elif ours_most * 2 >= lateness_ns:
            cause, who = "gil", ours_busiest
        else:
            cause, who = "host", ""
        self.by_cause[cause] += 1
        self.late_ns_by_cause[cause] += lateness_ns
        if self.period_ns and lateness_ns >= self.period_ns:
            self.stalls_by_cause[cause] += 1
        if who:
            self.culprits[(cause, who)] += 1

    # -- the result (any thread, after the run) ----------------------------------------------------
    def report(self, top: int = 4) -> LatenessReport:
        """From the readings of the last scan: callable after the run, when the watched
        processes may have stopped."""
        seconds = max(self._t_last - self._t0, 1e-9)
        share = {k: v / 1e9 / seconds for k, v in self._group_run().items()}
        per_cause: dict[str, list[tuple[str, str, int]]] = collections.defaultdict(list)
        for (c, who), n in self.culprits.most_common():
            if len(per_cause[c]) < top:
                per_cause[c].append((c, who, n))
        return LatenessReport(self.late_us, self.scans, self.late, {c: self.by_cause[c] for c in CAUSES},
                              {c: self.late_ns_by_cause[c] / 1e6 for c in CAUSES},
                              [x for c in CAUSES for x in per_cause.get(c, [])], share, seconds,
                              {c: self.stalls_by_cause[c] for c in CAUSES})

    def close(self) -> None:
        for t in self._tasks.values():
            os.close(t.fd)
        self._tasks.clear()
        if self._scan_fd >= 0:
            os.close(self._scan_fd)
            self._scan_fd = -1

    # -- tasks -----------------------------------------------------------------------------------
    def _names(self) -> dict[int, str]:
        """tid → a name a reader knows: the cell's Python threads by name, watched processes'
        threads by the process's name in brackets."""
        names = {th.native_id: th.name for th in threading.enumerate() if th.native_id}
        out: dict[int, str] = {}
        for tid in self._list(os.getpid()):
            if tid != self._scan_tid:
                out[tid] = names.get(tid, f"thread {tid}")
        for label, pid in self.watch.items():
            for tid in self._list(pid):
                out[tid] = f"[{label}]"
        return out

    @staticmethod
    def _list(pid: int) -> list[int]:
        try:
            return [int(x) for x in os.listdir(f"/proc/{pid}/task")]
        except OSError:
            return []

    def _refresh(self) -> None:
        self._refreshed = time.monotonic()
        names = self._names()
        scan_cpus = _affinity(self._scan_tid)
        for tid in list(self._tasks):
            if tid not in names:
                t = self._tasks.pop(tid)
                self._retired[t.name] += t.run - t.run0
                os.close(t.fd)
        for tid, name in names.items():
            if tid in self._tasks:
                continue
            pid = os.getpid() if not name.startswith("[") else self.watch[name[1:-1]]
            try:
                fd = os.open(f"/proc/{pid}/task/{tid}/schedstat", os.O_RDONLY)
            except OSError:
                continue
            run, wait = _read(fd)
            self._tasks[tid] = _Task(name, fd, run, wait, run)
        for tid, t in self._tasks.items():
            t.shares_cpu = not scan_cpus or bool(_affinity(tid) & scan_cpus)

    def _group_run(self) -> dict[str, int]:
        """CPU ns used since the start per name (threads of one name, a watched process's
        threads, summed), as of the last scan."""
        out: collections.Counter[str] = collections.Counter(self._retired)
        out["scan"] = self._self_run - self._scan_run0
        for t in self._tasks.values():
            out[t.name] += t.run - t.run0
        return dict(out)


def why_lines(d: dict[str, object]) -> list[str]:
    """:meth:`LatenessReport.lines` from its ``as_dict`` (what the JSON outputs carry)."""
    culprits = [(c["cause"], c["task"], c["scans"]) for c in d["culprits"]]  # type: ignore[attr-defined]
    return LatenessReport(d["late_us"], d["scans"], d["late"], d["by_cause"], d["lateness_ms_by_cause"],  # type: ignore[arg-type]
                          culprits, d["cpu_share"], d["seconds"], d.get("stalls_by_cause", {})).lines()  # type: ignore[arg-type]
