"""``cell bench scan --page``: the operator's page open in a real browser beside the scan.

The bench's engine and controller are served by the same :class:`cell.service.web.WebServer`
as the live cell (state pushed at ``web.push_hz``, /metrics folded once a second), a headless
Chromium keeps the page open (it renders every push), and a scraper reads /metrics once a
second as Prometheus would.  No camera here: the bench has no vision worker.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from typing import Any, Callable

from cell.config.loader import Config
from cell.core.image import InputImage


SETTLE_S = 2.0


def _idle_priority() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, 0, 19)


@dataclass
class _BenchRuntime:
    """What :func:`cell.service.status.cell_status` reads of a runtime."""

    ctl: Any
    engine: Any
    last_input: Callable[[], InputImage]

    @property
    def inputs(self) -> InputImage:
        return self.last_input()


class _BenchHandler:
    def __init__(self, rt: _BenchRuntime) -> None:
        self.rt = rt

    def cell_status(self) -> Any:
        from cell.service.status import cell_status

        return cell_status(self.rt)  # type: ignore[arg-type]

    def status(self) -> dict[str, Any]:
        return self.cell_status().as_dict()


class PageWatcher:
    """Serve the page for the bench's engine, open it in Chromium, scrape /metrics; ``close()``."""

    def __init__(self, cfg: Config, ctl: Any, engine: Any, last_input: Callable[[], InputImage]) -> None:
        from cell.service.metrics import CellMetrics
        from cell.service.web import Sources, WebServer
        from cell.track.view import belt_view

        handler = _BenchHandler(_BenchRuntime(ctl, engine, last_input))
        self.metrics = CellMetrics(handler.cell_status, engine.stats, quiet=engine.quiet_window)
        web = dataclasses.replace(cfg.web, enabled=True, host="127.0.0.1", port=0, token_file=None)
        self.server = WebServer(dataclasses.replace(cfg, web=web), Sources(
            handler=handler, api=None, belt=lambda: belt_view(ctl.planner, time.monotonic_ns()),
            metrics=self.metrics, quiet=engine.quiet_window)).start()
        self.browser_path = shutil.which("chromium") or shutil.which("chromium-browser")
        self._profile = tempfile.TemporaryDirectory(prefix="cell-bench-browser")
        self.browser: subprocess.Popen[bytes] | None = None
        if self.browser_path is not None:
            self.browser = subprocess.Popen(
                [self.browser_path, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 f"--user-data-dir={self._profile.name}", "--window-size=1400,1000", self.server.url],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                # a browser on the cell's own host runs at idle priority, as the README says to run a
                # local display: a core that runs only it counts as free when the scan wakes
                preexec_fn=_idle_priority)
        self.scrapes = 0
        self.scrape_errors = 0
        self._halt = threading.Event()
        self._scraper = threading.Thread(target=self._scrape, name="bench-scraper", daemon=True)
        self._scraper.start()
        self.viewers_seen = 0
        end = time.monotonic() + 20.0
        while time.monotonic() < end and self.browser is not None:  # the page is open and listening
            self.viewers_seen = max(self.viewers_seen, self.server.viewers)
            if self.viewers_seen:
                time.sleep(SETTLE_S)  # the browser's start-up is not the page's cost
                break
            time.sleep(0.1)

    def _scrape(self) -> None:
        while not self._halt.wait(1.0):
            try:
                with urllib.request.urlopen(self.server.url + "metrics", timeout=5) as r:
                    r.read()
                self.scrapes += 1
            except OSError:
                self.scrape_errors += 1

    def summary(self) -> dict[str, Any]:
        return {"browser": self.browser_path or "none (chromium not installed: the page was served "
                                                "and scraped, not rendered)",
                "page_open": bool(self.viewers_seen), "metrics_scrapes": self.scrapes,
                "scrape_errors": self.scrape_errors, "url": self.server.url}

    def close(self) -> None:
        self._halt.set()
        if self.browser is not None:
            self.browser.terminate()
            try:
                self.browser.wait(5)
            except subprocess.TimeoutExpired:
                self.browser.kill()
        self._scraper.join(5)
        self.server.stop()
        self._profile.cleanup()
