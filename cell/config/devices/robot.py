"""``kind: robot`` — the Delta robot's controller, reached over TCP."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Collection

from cell.config.devices.common import DeviceSpec, read_stale_ms
from cell.config.dsl import Section


@dataclass(frozen=True, kw_only=True)
class RobotSpec(DeviceSpec):
    kind: ClassVar[str] = "robot"
    driver: str = "robot_tcp"
    host: str
    port: int = 43000
    poll_hz: float = 40.0
    timeout_ms: float = 500.0
    reply_delay_ms: float = 10.0  # the server answers no sooner (it sleeps after every read)

    @property
    def command_latency_ms(self) -> float:
        """A move written in a scan reaches the robot after the server's reply delay, and after
        the poll that may hold the one connection (at 40 Hz and 10 ms, 40 % of the time, half a
        delay left on average): about a quarter of one more delay."""
        return 1.25 * self.reply_delay_ms


def load(name: str, s: Section, buses: Collection[str]) -> RobotSpec:
    spec = RobotSpec(name=name, stale_ms=read_stale_ms(s),
                     driver=s.getchoice("driver", ("robot_tcp",), "robot_tcp"), host=s.getstr("host"),
                     port=s.getint("port", 43000, minval=1, maxval=65535),
                     poll_hz=s.getfloat("poll_hz", 40.0, minval=1.0, maxval=2000.0, unit="Hz"),
                     timeout_ms=s.getfloat("timeout_ms", 500.0, minval=1.0, maxval=10000.0, unit="ms"),
                     reply_delay_ms=s.getfloat("reply_delay_ms", 10.0, minval=0.0, maxval=1000.0, unit="ms"))
    # polls and commands share the one connection and each request holds it for the reply
    # delay: polling faster than every second slot leaves the moves no time
    if spec.reply_delay_ms > 0 and spec.poll_hz > 1000.0 / (2.0 * spec.reply_delay_ms):
        s.error("poll_hz", f"at most {1000.0 / (2.0 * spec.reply_delay_ms):g} Hz: the robot server answers no "
                           f"sooner than reply_delay_ms ({spec.reply_delay_ms:g} ms) after a request, and "
                           f"polls and moves share its one connection")
    if spec.timeout_ms <= spec.reply_delay_ms:
        s.error("timeout_ms", f"must be above reply_delay_ms ({spec.reply_delay_ms:g} ms)")
    return spec
