"""The operator's web page against the real cell (`--simio` runtime, real handler, real control
API, real aiohttp server on a loopback port), spoken to over HTTP with the standard library."""
from __future__ import annotations

import dataclasses
import http.client
import json
import socket
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Iterator

import pytest

from cell.service.api import ApiServer
from cell.service.web import Sources, WebServer, WebStartError

from ops_cell import OpsCell
from ops_helpers import wait_until

TOKEN = "operator-secret-1234"


def _web_cfg(cell: OpsCell, folder: Path, token: bool = True) -> Any:
    tok = folder / "web.token"
    tok.write_text(TOKEN + "\n")
    web = dataclasses.replace(cell.cfg.web, enabled=True, host="127.0.0.1", port=0,
                              token_file=tok if token else None, push_hz=10.0)
    return dataclasses.replace(cell.cfg, web=web)


@pytest.fixture
def page(short_tmp: Path, cell: OpsCell, server: ApiServer) -> Iterator[WebServer]:
    srv = WebServer(_web_cfg(cell, short_tmp), Sources(handler=cell.handler, api=server)).start()
    yield srv
    srv.stop()


class Http:
    """A tiny client that keeps the session cookie, like the page's browser."""

    def __init__(self, srv: WebServer):
        self.base = f"http://127.0.0.1:{srv.port}"
        self.cookie = ""

    def ask(self, method: str, path: str, body: Any = None, *, header: bool = True,
            auth: str | None = None) -> tuple[int, Any, Any]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method)
        req.add_header("Content-Type", "application/json")
        if header:
            req.add_header("X-Cell-Request", "1")
        if auth:
            req.add_header("Authorization", f"Bearer {auth}")
        if self.cookie:
            req.add_header("Cookie", self.cookie)
        try:
            with urllib.request.urlopen(req, timeout=20) as r:
                status, raw, headers = r.status, r.read(), r.headers
        except urllib.error.HTTPError as e:
            status, raw, headers = e.code, e.read(), e.headers
        cookie = headers.get("Set-Cookie")
        if cookie:
            self.cookie = cookie.split(";", 1)[0]
        ctype = headers.get("Content-Type", "")
        return status, (json.loads(raw) if "json" in ctype else raw), headers

    def login(self) -> None:
        status, body, headers = self.ask("POST", "/api/login", {"token": TOKEN})
        assert status == 200 and body["operator"], body
        assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]


def test_the_page_and_its_files_are_served_with_a_strict_policy(page: WebServer) -> None:
    h = Http(page)
    status, html, headers = h.ask("GET", "/")
    assert status == 200 and b"<canvas id=\"camera\"" in html
    assert "script-src" not in headers["Content-Security-Policy"]  # default-src 'self': no inline script
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    for name in ("app.js", "style.css"):
        assert h.ask("GET", f"/static/{name}")[0] == 200
    assert h.ask("GET", "/static/..%2Fweb.py")[0] == 404
    assert h.ask("GET", "/static/secrets.txt")[0] == 404


def test_status_is_the_apis_with_the_guide(page: WebServer, cell: OpsCell) -> None:
    status, st, _ = Http(page).ask("GET", "/api/status")
    assert status == 200
    assert st["state"] == cell.state() == "idle"
    assert set(st["devices"]) >= {"robot", "encoder", "conveyor", "gripper", "vacuum", "vision"}
    assert st["guide"]["text"] == "" and st["cell"]["name"] == cell.cfg.name


def test_commands_need_the_header_the_token_and_a_session(page: WebServer, cell: OpsCell) -> None:
    h = Http(page)
    assert h.ask("POST", "/api/command", {"cmd": "start"}, header=False)[0] == 400
    status, body, _ = h.ask("POST", "/api/command", {"cmd": "start"})
    assert status == 401 and "operator token" in body["error"]
    status, body, _ = h.ask("POST", "/api/login", {"token": "wrong-token"})
    assert status == 401 and not h.cookie
    assert h.ask("GET", "/api/session")[1]["operator"] is False
    assert cell.state() == "idle"  # nothing reached the cell
    status, body, _ = h.ask("POST", "/api/command", {"cmd": "jog", "args": {"axis": "x", "value": 1}},
                            auth=TOKEN)
    assert status == 400  # the page does not jog
    h.login()
    assert h.ask("GET", "/api/session")[1]["operator"] is True
    status, body, _ = h.ask("POST", "/api/command", {"cmd": "start"})
    assert status == 200 and body["ok"], body
    assert "start:" in body["result"]["message"]  # step's own answer, as `cell start` gets it
    wait_until(lambda: cell.state() == "run", what="the cell to run")
    status, body, _ = h.ask("POST", "/api/command", {"cmd": "stop"})
    assert status == 200 and body["ok"], body
    wait_until(lambda: cell.state() == "idle", what="the cell to stop")
    h.ask("POST", "/api/logout", {})
    assert h.ask("POST", "/api/command", {"cmd": "start"})[0] == 401


def test_a_refused_command_says_why(page: WebServer, cell: OpsCell) -> None:
    h = Http(page)
    h.login()
    status, body, _ = h.ask("POST", "/api/command", {"cmd": "calibrate", "args": {"action": "next"}})
    assert status == 409 and not body["ok"] and "refused" in body["error"], body
    assert cell.state() == "idle"


def test_without_a_token_file_the_page_is_read_only(short_tmp: Path, cell: OpsCell, server: ApiServer) -> None:
    srv = WebServer(_web_cfg(cell, short_tmp, token=False), Sources(handler=cell.handler, api=server)).start()
    try:
        h = Http(srv)
        assert h.ask("GET", "/api/status")[0] == 200
        status, body, _ = h.ask("POST", "/api/command", {"cmd": "start"}, auth=TOKEN)
        assert status == 403 and "web.token_file" in body["error"]
        assert h.ask("GET", "/api/session")[1] == {"operator": False, "commands": False, "metrics": True}
    finally:
        srv.stop()


def test_an_invalid_recipe_edit_is_refused_with_its_line_and_changes_nothing(page: WebServer, cell: OpsCell) -> None:
    h = Http(page)
    h.login()
    status, listing, _ = h.ask("GET", "/api/recipes")
    files = {f["file"]: f["text"] for f in listing["files"]}
    assert "fruit.yaml" in files
    path = cell.cfg.paths.recipes / "fruit.yaml"
    before = path.read_bytes()
    staged = cell.staged_recipes()
    text = files["fruit.yaml"].replace("force_n: 8", "force_n: 800")
    line = 1 + text[: text.index("force_n: 800")].count("\n")
    status, body, _ = h.ask("PUT", "/api/recipes/fruit.yaml", {"text": text})
    assert status == 422 and not body["ok"]
    (p,) = body["problems"]
    assert (p["file"], p["line"], p["option"]) == ("fruit.yaml", line, "gripper.force_n")
    assert "<= 100" in p["rule"]
    assert path.read_bytes() == before and cell.staged_recipes() is staged
    # a check alone never writes either
    status, body, _ = h.ask("POST", "/api/recipes/fruit.yaml/check", {"text": text})
    assert status == 422 and body["problems"][0]["line"] == line
    assert path.read_bytes() == before


def test_a_valid_recipe_edit_is_saved_and_applied(page: WebServer, cell: OpsCell) -> None:
    h = Http(page)
    text = (cell.cfg.paths.recipes / "fruit.yaml").read_text().replace("force_n: 8", "force_n: 9.5")
    assert h.ask("PUT", "/api/recipes/fruit.yaml", {"text": text})[0] == 401  # not logged in
    h.login()
    status, body, _ = h.ask("PUT", "/api/recipes/fruit.yaml", {"text": text})
    assert status == 200 and body["ok"], body
    assert (cell.cfg.paths.recipes / "fruit.yaml").read_text() == text
    wait_until(lambda: next(r for r in cell.staged_recipes() if r.category == "fruit").force_n == 9.5,
               what="the edited recipe to be staged")
    assert not list(cell.cfg.paths.recipes.glob("*.tmp*"))  # written atomically, no leftovers


def test_recipe_names_cannot_leave_the_folder(page: WebServer, cell: OpsCell) -> None:
    h = Http(page)
    h.login()
    for name in ("..%2Fcell.yaml", "new.yaml", "fruit.yml"):
        status, body, _ = h.ask("PUT", f"/api/recipes/{name}", {"text": "category: x\n"})
        assert status == 404, (name, body)


def test_state_is_pushed_by_server_sent_events(page: WebServer, cell: OpsCell) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", page.port, timeout=20)
    conn.request("GET", "/api/events")
    r = conn.getresponse()
    assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
    events = []
    buf = b""
    while len(events) < 3:
        buf += r.read1(65536)
        while b"\n\n" in buf:
            chunk, buf = buf.split(b"\n\n", 1)
            lines = dict(line.split(": ", 1) for line in chunk.decode().splitlines())
            events.append((lines["event"], json.loads(lines["data"])))
    conn.close()
    assert all(name == "status" for name, _ in events)
    cycles = [st["scan"]["cycles"] for _, st in events]
    assert cycles == sorted(cycles) and cycles[-1] > cycles[0]  # live, not one snapshot repeated


def test_a_taken_port_is_a_named_error(short_tmp: Path, cell: OpsCell, server: ApiServer) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        cfg = _web_cfg(cell, short_tmp)
        cfg = dataclasses.replace(cfg, web=dataclasses.replace(cfg.web, port=s.getsockname()[1]))
        with pytest.raises(WebStartError, match="web.port"):
            WebServer(cfg, Sources(handler=cell.handler, api=server)).start()


def test_an_unreadable_token_file_is_a_named_error(short_tmp: Path, cell: OpsCell, server: ApiServer) -> None:
    cfg = _web_cfg(cell, short_tmp)
    cfg = dataclasses.replace(cfg, web=dataclasses.replace(cfg.web, token_file=short_tmp / "missing.token"))
    with pytest.raises(WebStartError, match="web.token_file.*missing.token"):
        WebServer(cfg, Sources(handler=cell.handler, api=server)).start()


def test_the_guided_calibration_goes_through_the_apis_commands(short_tmp: Path, cell: OpsCell,
                                                             server: ApiServer) -> None:
    from cell.service.guide import PAGE_STEP_TEXT, STEP_TEXT
    from cell.service.web import board_png

    srv = WebServer(_web_cfg(cell, short_tmp), Sources(handler=cell.handler, api=server,
                                                       board_png=board_png)).start()
    try:
        h = Http(srv)
        status, png, headers = h.ask("GET", "/api/board.png")
        assert status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n" and headers["Content-Type"] == "image/png"
        h.login()
        status, body, _ = h.ask("POST", "/api/command", {"cmd": "calibrate", "args": {"action": "begin"}})
        assert status == 200 and body["ok"], body
        wait_until(lambda: cell.state() == "calibrate_1", what="step 1")
        st = h.ask("GET", "/api/status")[1]
        assert st["guide"]["text"] == PAGE_STEP_TEXT["calibrate_1"] and st["guide"]["progress"].startswith("photos captured")
        assert "Press Capture photo" in st["guide"]["text"] and STEP_TEXT["calibrate_1"].count("Type c") == 1
        status, body, _ = h.ask("POST", "/api/command", {"cmd": "calibrate", "args": {"action": "touch", "n": 9}})
        assert status == 409 and not body["ok"] and "1..4" in body["error"], body  # the API's own check
        status, body, _ = h.ask("POST", "/api/command", {"cmd": "calibrate", "args": {"action": "abort"}})
        assert status == 200 and body["ok"], body
        wait_until(lambda: cell.state() == "idle", what="the abort")
    finally:
        srv.stop()
