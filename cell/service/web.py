"""The operator's web page and the Prometheus endpoint, served by the running cell.

aiohttp in its own thread and event loop, like the control API: never in the scan thread.  The
page is static (``webui/``); its data come as JSON, pushed by server-sent events: the state at
``push_hz``, and each new camera preview from the vision worker (which encodes previews only
while a page is open).  Commands go through the control API's own request path
(:meth:`ApiServer.serve`): the same requests `cell start` or `cell calibrate guide` send, and
the same answers.

Permissions: anyone who reaches the address reads (page, state, pictures, statistics, metrics);
commands and recipe edits need the operator token (``web.token_file``), given once on the page
(a session cookie, HttpOnly, SameSite=Strict) or as ``Authorization: Bearer``.  Every request
that changes something must also carry ``X-Cell-Request: 1``, which a cross-site form cannot
send.  Jogging is not offered: a browser may be out of sight of the robot; `cell jog` runs at
the cell.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import json
import re
import secrets
import threading
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Awaitable, Callable, Mapping

from aiohttp import web

from cell.core.log import get_logger
from cell.core.quiet import QuietWindow, wait_out_of_scan
from cell.service.api import ApiError, ApiServer, ApiStartError, read_token, to_jsonable
from cell.service.guide import PAGE_STEP_TEXT, progress, touch_numbers, upstream_check

if TYPE_CHECKING:
    from cell.config.loader import Config
    from cell.config.web import Web
    from cell.engine.runtime import CellRuntime
    from cell.service.api import RuntimeHandler

MAX_VIEWERS = 16  # pushed streams at once; each costs a status build per tick
MAX_SESSIONS = 64
SESSION_S = 12 * 3600.0
MAX_RECIPE_BYTES = 64 * 1024
RECIPE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}\.yaml$")
COMMANDS = {"start", "stop", "reset", "calibrate", "recipes_reload"}
COOKIE = "cell_operator"
_STATIC = {"app.js": "text/javascript", "style.css": "text/css", "index.html": "text/html"}


class WebStartError(Exception):
    """The page cannot be served (address taken, token file unreadable): the message says why."""


@dataclass(frozen=True)
class Sources:
    """Where the page's data come from; each optional part may be None (the page says so)."""

    handler: RuntimeHandler  # status, stats; commands through ``api``
    api: ApiServer | None
    belt: Callable[[], Any] | None = None  # -> BeltView | None (cell.track.view)
    vision: Any = None  # VisionSupervisor: request_preview(), preview()
    metrics: Any = None  # CellMetrics: fold(), render()
    board_png: Callable[[], bytes] | None = None
    quiet: QuietWindow | None = None  # ScanEngine.quiet_window: a status is built between scans


class WebServer:
    """``start()`` returns once the page is served (``port`` is then the bound one)."""

    def __init__(self, cfg: Config, sources: Sources, options: Web | None = None):
        self.cfg = cfg
        self.src = sources
        self.opt = options if options is not None else cfg.web
        self.host = self.opt.host
        self.port = self.opt.port
        self.log = get_logger()
        self._token = b""
        self._sessions: dict[str, float] = {}  # id -> expiry (monotonic s)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._stop: asyncio.Event | None = None
        self._failure: BaseException | None = None
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="cell-web-call")
        self._viewers = 0
        self._feed = _Feed()
        self._board: bytes | None = None
        self._snapshot_ns = 300_000  # what building the page's state takes here (running mean)

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> "WebServer":
        if self.opt.token_file is not None:
            try:
                self._token = read_token(self.opt.token_file).encode()
            except ApiStartError as e:
                raise WebStartError(f"web.token_file: {e}") from None
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), name="cell-web", daemon=True)
        self._thread.start()
        ready.wait(15.0)
        if self._failure is not None or not ready.is_set():
            self._thread.join(2.0)
            why = self._failure if self._failure is not None else "no answer within 15 s"
            raise WebStartError(f"the web page cannot be served on {self.host}:{self.opt.port}: {why}; "
                                f"choose another web.port in {self.cfg.file} or turn it off (web.enabled: false)")
        self.log.info("web.serving", url=self.url, operator_token=self._token != b"",
                      metrics=self.opt.metrics)
        return self

    @property
    def viewers(self) -> int:
        """Pages open now (pushed streams)."""
        return self._viewers

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def stop(self, timeout: float = 5.0) -> None:
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        if self._stop is not None:
            loop.call_soon_threadsafe(self._stop.set)
        thread.join(timeout)
        self._thread = None
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _run(self, ready: threading.Event) -> None:
        from cell.cycle import apply_nice

        apply_nice(5)  # this thread: a browser yields to the scan and the bus loops
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main(ready))
        except BaseException as e:  # never a silent dead thread
            self._failure = e
            if ready.is_set():
                self.log.exception("web.loop_failed", error=str(e))
        finally:
            ready.set()
            loop.close()

    async def _main(self, ready: threading.Event) -> None:
        self._stop = asyncio.Event()
        app = web.Application(client_max_size=2 * MAX_RECIPE_BYTES, middlewares=[self._headers])
        r = app.router
        r.add_get("/", self._index)
        r.add_get("/static/{name}", self._static)
        r.add_get("/api/status", self._status)
        r.add_get("/api/events", self._events)
        r.add_get("/api/frame.jpg", self._frame)
        r.add_get("/api/session", self._session)
        r.add_post("/api/login", self._login)
        r.add_post("/api/logout", self._logout)
        r.add_post("/api/command", self._command)
        r.add_get("/api/recipes", self._recipes)
        r.add_put("/api/recipes/{name}", self._recipe_save)
        r.add_post("/api/recipes/{name}/check", self._recipe_check)
        r.add_get("/api/stats", self._stats)
        r.add_get("/api/board.png", self._board_png)
        if self.opt.metrics:
            r.add_get("/metrics", self._metrics)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.opt.port, reuse_address=True)
        await site.start()
        addrs = self._runner.addresses
        if addrs:
            self.port = int(addrs[0][1])
        folder = asyncio.ensure_future(self._fold_metrics()) if self.src.metrics is not None else None
        ready.set()
        await self._stop.wait()
        if folder is not None:
            folder.cancel()
        self._feed.close()
        await self._runner.cleanup()

    @web.middleware
    async def _headers(self, request: web.Request,
                       handler: Callable[[web.Request], Awaitable[web.StreamResponse]]) -> web.StreamResponse:
        resp = await handler(request)
        resp.headers.setdefault("Content-Security-Policy",
                                "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; "
                                "frame-ancestors 'none'")
        resp.headers.setdefault("X-Content-Type-Options", "nosniff")
        resp.headers.setdefault("Referrer-Policy", "no-referrer")
        return resp

    async def _fold_metrics(self) -> None:
        loop = asyncio.get_running_loop()
        while True:  # the scan's histograms, folded off the scan thread once a second
            await asyncio.sleep(1.0)
            try:
                await loop.run_in_executor(self._pool, self.src.metrics.fold)
            except Exception:  # noqa: BLE001 - metrics must never take the page down
                self.log.exception("web.metrics_fold_failed")

    # -- permissions -----------------------------------------------------------------
    def _operator(self, request: web.Request) -> bool:
        if not self._token:
            return False
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer ") and hmac.compare_digest(auth[7:].strip().encode(), self._token):
            return True
        sid = request.cookies.get(COOKIE, "")
        exp = self._sessions.get(sid)
        if exp is None:
            return False
        if exp < time.monotonic():
            self._sessions.pop(sid, None)
            return False
        return True

    def _refuse(self, request: web.Request) -> web.Response | None:
        """None when ``request`` may change the cell; else the answer that says why not."""
        if request.headers.get("X-Cell-Request") != "1":
            return _json({"ok": False, "error": "a command needs the header X-Cell-Request: 1"}, 400)
        if not self._token:
            return _json({"ok": False, "error": "commands from the page are off: set web.token_file in "
                                                f"{self.cfg.file} to a file holding the operator token"}, 403)
        if not self._operator(request):
            return _json({"ok": False, "error": "operator token needed: log in on the page "
                                                "(the token is in the file web.token_file names)"}, 401)
        return None

    async def _session(self, request: web.Request) -> web.Response:
        return _json({"operator": self._operator(request), "commands": bool(self._token),
                      "metrics": self.opt.metrics})

    async def _login(self, request: web.Request) -> web.Response:
        if request.headers.get("X-Cell-Request") != "1":
            return _json({"ok": False, "error": "a login needs the header X-Cell-Request: 1"}, 400)
        if not self._token:
            return _json({"ok": False, "error": f"no operator token is configured (web.token_file in {self.cfg.file})"}, 403)
        body = await _body(request)
        token = body.get("token") if isinstance(body, dict) else None
        if not isinstance(token, str) or not hmac.compare_digest(token.strip().encode(), self._token):
            await asyncio.sleep(0.5)  # a guesser gets two tries a second per connection
            self.log.warning("web.login_refused", peer=request.remote)
            return _json({"ok": False, "error": "wrong operator token"}, 401)
        now = time.monotonic()
        for sid in [s for s, exp in self._sessions.items() if exp < now]:
            del self._sessions[sid]
        while len(self._sessions) >= MAX_SESSIONS:
            self._sessions.pop(min(self._sessions, key=self._sessions.__getitem__))
        sid = secrets.token_urlsafe(24)
        self._sessions[sid] = now + SESSION_S
        self.log.info("web.login", peer=request.remote)
        resp = _json({"ok": True, "operator": True})
        resp.set_cookie(COOKIE, sid, httponly=True, samesite="Strict", max_age=int(SESSION_S), path="/")
        return resp

    async def _logout(self, request: web.Request) -> web.Response:
        self._sessions.pop(request.cookies.get(COOKIE, ""), None)
        resp = _json({"ok": True, "operator": False})
        resp.del_cookie(COOKIE, path="/")
        return resp

    # -- page ------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(body=_asset("index.html"), content_type="text/html", charset="utf-8",
                            headers={"Cache-Control": "no-cache"})

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in _STATIC or name == "index.html":
            raise web.HTTPNotFound(text=f"no such file {name!r}")
        return web.Response(body=_asset(name), content_type=_STATIC[name], charset="utf-8",
                            headers={"Cache-Control": "no-cache"})

    # -- state -------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The state the page shows: the API's status, the tracked targets, the guide's words.

        Built right after a scan, not into the next one: it holds the interpreter lock for a
        few hundred µs (statistics, the target table, JSON)."""
        wait_out_of_scan(self.src.quiet, self._snapshot_ns)
        t0 = time.monotonic_ns()
        st = self.src.handler.status()
        belt = self.src.belt() if self.src.belt is not None else None
        st["belt_view"] = belt.as_dict() if belt is not None else None
        st["guide"] = _guide(st)
        st["cell"] = {"name": self.cfg.name, "config": self.cfg.file}
        self._snapshot_ns += (time.monotonic_ns() - t0 - self._snapshot_ns) // 8
        return st

    async def _status(self, request: web.Request) -> web.Response:
        loop = asyncio.get_running_loop()
        st = await loop.run_in_executor(self._pool, self.snapshot)
        return _json(st)

    async def _events(self, request: web.Request) -> web.StreamResponse:
        if self._viewers >= MAX_VIEWERS:
            return _json({"ok": False, "error": f"{MAX_VIEWERS} pages are open already; close one"}, 503)
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        self._viewers += 1
        if self._viewers == 1:
            self._feed.start(self._produce, self._tick_s())
        try:
            version = self._feed.version  # from the next tick on
            while True:
                got = await self._feed.next(version)
                if got is None:
                    break  # the server stops
                version, chunks = got
                for chunk in chunks:
                    await resp.write(chunk)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._viewers -= 1
            if self._viewers == 0:
                self._feed.stop()
        return resp

    async def _produce(self) -> list[bytes]:
        """One tick of the pushed stream (one producer for all open pages)."""
        loop = asyncio.get_running_loop()
        chunks: list[bytes] = []
        now = time.monotonic()
        if now >= self._feed.next_status:
            self._feed.next_status = now + 1.0 / self.opt.push_hz
            st = await loop.run_in_executor(self._pool, self.snapshot)
            chunks.append(_sse("status", st))
        vision = self.src.vision
        if vision is not None:
            vision.request_preview()
            pv = vision.preview()
            if pv is not None and pv.seq != self._feed.frame_seq:
                self._feed.frame_seq = pv.seq
                self._feed.frame = pv
                belt = self.src.belt() if self.src.belt is not None else None
                chunks.append(_sse("frame", {"seq": pv.seq, "overlay": pv.overlay,
                                             "belt_view": belt.as_dict() if belt is not None else None}))
        return chunks

    def _tick_s(self) -> float:
        return 1.0 / max(self.opt.push_hz, self.opt.preview_fps * 2)

    async def _frame(self, request: web.Request) -> web.Response:
        pv = self._feed.frame
        if pv is None and self.src.vision is not None:
            self.src.vision.request_preview()
            pv = self.src.vision.preview()
        if pv is None:
            raise web.HTTPNotFound(text="no camera picture yet (the vision worker sends one while a page is open)")
        return web.Response(body=pv.jpeg, content_type="image/jpeg",
                            headers={"Cache-Control": "no-store", "X-Frame-Seq": str(pv.seq)})

    async def _board_png(self, request: web.Request) -> web.Response:
        if self._board is None:
            make = self.src.board_png
            if make is None:
                raise web.HTTPNotFound(text="no board picture in this cell")
            self._board = await asyncio.get_running_loop().run_in_executor(self._pool, make)
        return web.Response(body=self._board, content_type="image/png",
                            headers={"Cache-Control": "max-age=3600"})

    # -- commands --------------------------------------------------------------------------
    async def _command(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        body = await _body(request)
        cmd = body.get("cmd") if isinstance(body, dict) else None
        args = body.get("args", {}) if isinstance(body, dict) else {}
        if cmd not in COMMANDS or not isinstance(args, dict):
            return _json({"ok": False, "error": f"the page sends one of {sorted(COMMANDS)} with an args object"}, 400)
        self.log.info("web.command", cmd=cmd, args=args, peer=request.remote)
        return await self._via_api({"cmd": cmd, "args": args})

    async def _via_api(self, req: Mapping[str, Any]) -> web.Response:
        api = self.src.api
        if api is None:
            return _json({"ok": False, "error": "this cell has no control API; commands are off"}, 503)
        try:
            reply = await asyncio.wrap_future(api.serve({"id": "web", **req}))
        except ApiError as e:
            return _json({"ok": False, "error": str(e)}, 503)
        return _json(reply, 200 if reply.get("ok") else 409)

    # -- recipes ------------------------------------------------------------------------------
    def _recipe_files(self) -> list[Path]:
        folder = self.cfg.paths.recipes
        return sorted(folder.glob("*.yaml")) if folder.is_dir() else []

    async def _recipes(self, request: web.Request) -> web.Response:
        def read() -> list[dict[str, Any]]:
            out = []
            for p in self._recipe_files():
                try:
                    text = p.read_text(encoding="utf-8")[:MAX_RECIPE_BYTES]
                except (OSError, UnicodeDecodeError) as e:
                    text, err = "", f"cannot read: {e}"
                else:
                    err = ""
                out.append({"file": p.name, "text": text, "error": err})
            return out
        files = await asyncio.get_running_loop().run_in_executor(self._pool, read)
        return _json({"folder": str(self.cfg.paths.recipes), "files": files})

    def _edit(self, request: web.Request, body: Any) -> tuple[str, str] | web.Response:
        name = request.match_info["name"]
        if not RECIPE_NAME.match(name) or not (self.cfg.paths.recipes / name).is_file():
            return _json({"ok": False, "error": f"no recipe file {name!r} in {self.cfg.paths.recipes}; the page "
                                                "edits the recipes that are there"}, 404)
        text = body.get("text") if isinstance(body, dict) else None
        if not isinstance(text, str):
            return _json({"ok": False, "error": "send {\"text\": \"...the recipe...\"}"}, 400)
        if len(text.encode("utf-8")) > MAX_RECIPE_BYTES:
            return _json({"ok": False, "error": f"a recipe is at most {MAX_RECIPE_BYTES} bytes"}, 413)
        return name, text

    def _check(self, name: str, text: str) -> list[dict[str, Any]]:
        """The edit checked with all the other recipes, by the same rules as `cell recipes check`."""
        from cell.config.dsl import Problems
        from cell.config.recipes import load_recipes

        problems = Problems()
        load_recipes(self.cfg.paths.recipes, problems, self.cfg.bins, texts={name: text})
        return [{"file": Path(p.file).name, "line": p.line, "column": p.column, "option": p.option,
                 "rule": p.rule, "text": str(p)} for p in problems.items]

    async def _recipe_check(self, request: web.Request) -> web.Response:
        edit = self._edit(request, await _body(request))
        if isinstance(edit, web.Response):
            return edit
        problems = await asyncio.get_running_loop().run_in_executor(self._pool, self._check, *edit)
        return _json({"ok": not problems, "problems": problems}, 200 if not problems else 422)

    async def _recipe_save(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        edit = self._edit(request, await _body(request))
        if isinstance(edit, web.Response):
            return edit
        name, text = edit
        loop = asyncio.get_running_loop()
        problems = await loop.run_in_executor(self._pool, self._check, name, text)
        if problems:  # nothing written, nothing applied
            self.log.warning("web.recipe_refused", file=name, problems=[p["text"] for p in problems])
            return _json({"ok": False, "error": "the recipe was not saved: fix the marked lines",
                          "problems": problems}, 422)
        from cell.core.fileio import write_text_atomic

        path = self.cfg.paths.recipes / name
        await loop.run_in_executor(self._pool, lambda: write_text_atomic(path, text))
        self.log.info("web.recipe_saved", file=str(path), peer=request.remote)
        resp = await self._via_api({"cmd": "recipes_reload", "args": {}})
        return resp

    # -- statistics and metrics -------------------------------------------------------------
    async def _stats(self, request: web.Request) -> web.Response:
        try:  # the last N seconds; all records without
            last_s = float(request.query.get("last_s", "0"))
        except ValueError:
            return _json({"ok": False, "error": "last_s is a number of seconds"}, 400)
        since = time.time() - last_s if last_s > 0 else None
        db = self.cfg.paths.stats_db

        def read() -> dict[str, Any]:
            from cell.service.charts import charts
            from cell.service.stats import read as read_db, summarize

            return read_db(db, lambda conn: {"summary": summarize(conn, since, None).as_dict(),
                                             "charts": charts(conn, since, None)})
        try:
            out = await asyncio.get_running_loop().run_in_executor(self._pool, read)
        except Exception as e:  # a damaged or missing database: the page says so
            return _json({"ok": False, "error": f"statistics unavailable: {e}"}, 503)
        return _json({"ok": True, **out})

    async def _metrics(self, request: web.Request) -> web.Response:
        m = self.src.metrics
        if m is None:
            raise web.HTTPNotFound(text="metrics are not available in this cell")
        body, ctype = await asyncio.get_running_loop().run_in_executor(self._pool, m.render)
        resp = web.Response(body=body)
        resp.headers["Content-Type"] = ctype
        return resp


def board_png() -> bytes:
    """The calibration board as the page shows it (the printable one is `cell calibrate board`)."""
    import cv2

    from cell.calib.board import render_board

    ok, buf = cv2.imencode(".png", render_board(dpi=60.0))
    if not ok:
        raise RuntimeError("could not encode the board picture")
    return buf.tobytes()


def attach_web(ops: Any, rt: CellRuntime, cfg: Config) -> WebServer | None:
    """Serve the page and the metrics for a running cell (``ops``: its :class:`Ops`); None when
    ``web.enabled`` is false.  Call before ``rt.run()``: the pick counters start here."""
    if not cfg.web.enabled:
        return None
    from cell.service.metrics import CellMetrics
    from cell.track.view import belt_view

    planner = rt.ctl.planner
    tracking = getattr(planner, "tracking", None)
    metrics = None
    if cfg.web.metrics:
        belt = tracking.belt if tracking is not None else None
        metrics = CellMetrics(ops.handler.cell_status, rt.engine.stats, quiet=rt.engine.quiet_window,
                              belt_speed_mm_s=(lambda: belt.velocity if belt.ready else None) if belt is not None
                              else None)
        rt.sink.handlers.append(metrics.on_event)
    sources = Sources(handler=ops.handler, api=ops.server,
                      belt=lambda: belt_view(planner, time.monotonic_ns()),
                      vision=getattr(rt.io, "vision", None), metrics=metrics, board_png=board_png,
                      quiet=rt.engine.quiet_window)
    return WebServer(cfg, sources).start()


class _Feed:
    """One producer of pushed chunks for every open page; runs only while a page is open."""

    def __init__(self) -> None:
        self.version = 0
        self.chunks: list[bytes] = []
        self.next_status = 0.0
        self.frame_seq: int | None = None
        self.frame: Any = None  # the latest preview, for /api/frame.jpg
        self._cond: asyncio.Condition | None = None
        self._task: asyncio.Task[None] | None = None
        self._closed = False

    def start(self, produce: Callable[[], Awaitable[list[bytes]]], tick_s: float = 0.1) -> None:
        self._cond = self._cond or asyncio.Condition()
        self.next_status = 0.0
        self._task = asyncio.ensure_future(self._loop(produce, tick_s))

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None

    def close(self) -> None:
        self._closed = True
        self.stop()
        if self._cond is not None:
            asyncio.ensure_future(self._wake())

    async def _wake(self) -> None:
        assert self._cond is not None
        async with self._cond:
            self._cond.notify_all()

    async def _loop(self, produce: Callable[[], Awaitable[list[bytes]]], tick_s: float) -> None:
        assert self._cond is not None
        log = get_logger()
        while True:
            try:
                chunks = await produce()
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - a bad tick costs a tick, not the stream
                log.exception("web.push_failed")
                chunks = []
            if chunks:
                async with self._cond:
                    self.version += 1
                    self.chunks = chunks
                    self._cond.notify_all()
            await asyncio.sleep(tick_s)

    async def next(self, seen: int) -> tuple[int, list[bytes]] | None:
        """The chunks of the tick after version ``seen``; None when the server closes."""
        if self._cond is None:
            self._cond = asyncio.Condition()
        async with self._cond:
            await self._cond.wait_for(lambda: self.version != seen or self._closed)
            if self._closed:
                return None
            return self.version, list(self.chunks)


def _guide(st: Mapping[str, Any]) -> dict[str, Any] | None:
    """The calibration guide's words for the state now, as `cell calibrate guide` prints them."""
    state = str(st.get("state"))
    cal = st.get("calibration") if isinstance(st.get("calibration"), Mapping) else {}
    out: dict[str, Any] = {"text": PAGE_STEP_TEXT.get(state, ""), "progress": progress(state, cal or {}),
                           "check": None, "result": None}
    if state == "calibrate_2" and len(touch_numbers(cal or {}, "upstream")) == 4:
        problems = upstream_check(cal or {})
        out["check"] = {"ok": not problems, "problems": problems}
    if cal and cal.get("step") == "done" and cal.get("result"):
        r = cal["result"]
        out["result"] = {"e0": r.get("e0"), "e1": r.get("e1"), "e2": r.get("e2"),
                         "upstream": len(r.get("upstream") or ()), "downstream": len(r.get("downstream") or ())}
    return out


def _sse(event: str, data: Any) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, default=to_jsonable, separators=(',', ':'))}\n\n".encode()


def _json(obj: Any, status: int = 200) -> web.Response:
    return web.Response(text=json.dumps(obj, default=to_jsonable, separators=(",", ":")), status=status,
                        content_type="application/json", headers={"Cache-Control": "no-store"})


async def _body(request: web.Request) -> Any:
    try:
        return await request.json()
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
        return None


def _asset(name: str) -> bytes:
    return resources.files("cell.service").joinpath("webui", name).read_bytes()
