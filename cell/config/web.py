"""``web:`` the operator's page and the Prometheus endpoint, served by `cell run`.

Loopback by default: another address only when written here.  Anyone who reaches the address
sees the page and the metrics (read-only); commands (start, stop, reset, calibration, recipe
edits) need the operator token of ``token_file`` — the same kind of secret as the control
API's TCP listener.  Without a token file the page is read-only and says so.
"""
from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

from cell.config.dsl import Section


@dataclass(frozen=True)
class Web:
    enabled: bool
    host: str
    port: int  # 0: any free port (tests); the bound one is logged
    token_file: Path | None  # operator token; None: the page is read-only
    preview_fps: float  # camera frames pushed to an open page
    push_hz: float  # state updates pushed to an open page
    metrics: bool  # /metrics for Prometheus


def load(top: Section, base: Path) -> Web:
    s = top.getsection("web", required=False)
    host = s.getstr("host", "127.0.0.1")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if host != "localhost":
            s.error("host", f"{host!r} is not an IP address; write one the cell listens on, e.g. "
                            "127.0.0.1 (this machine only) or the address of the cell's plant network port")
    raw_token = s.getstr("token_file", "", nonempty=False)
    token: Path | None = None
    if raw_token:
        p = Path(raw_token).expanduser()
        token = p if p.is_absolute() else base / p
    out = Web(enabled=s.getbool("enabled", True), host=host,
              port=s.getint("port", 8470, minval=0, maxval=65535),
              token_file=token,
              preview_fps=s.getfloat("preview_fps", 4.0, minval=0.5, maxval=15.0, unit="Hz"),
              push_hz=s.getfloat("push_hz", 4.0, minval=0.5, maxval=20.0, unit="Hz"),
              metrics=s.getbool("metrics", True))
    s.finish()
    return out
