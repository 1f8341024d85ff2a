"""``web:`` in cell.yaml: each bad option is named with its line, and nothing half-applies."""
from pathlib import Path

import pytest

from cell.config.loader import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[2]
TEXT = (ROOT / "cell.yaml").read_text()


def _load(old: str, new: str):
    assert old in TEXT
    return load_config(ROOT / "cell.yaml", text=TEXT.replace(old, new, 1))


def test_the_shipped_section_is_loopback_read_only_with_metrics() -> None:
    w = load_config(ROOT / "cell.yaml").web
    assert (w.enabled, w.host, w.port, w.token_file, w.metrics) == (True, "127.0.0.1", 8470, None, True)


def test_a_relative_token_file_is_beside_cell_yaml() -> None:
    w = _load('token_file: ""', "token_file: secrets/web.token").web
    assert w.token_file == ROOT / "secrets" / "web.token"


@pytest.mark.parametrize("old, new, option, rule", [
    ("host: 127.0.0.1            # this machine", "host: cell.local  # this machine", "web.host", "not an IP address"),
    ("  port: 8470", "  port: 70000", "web.port", "<= 65535"),
    ("preview_fps: 4 ", "preview_fps: 0 ", "web.preview_fps", ">= 0.5"),
    ("push_hz: 4 ", "push_hz: 50 ", "web.push_hz", "<= 20"),
    ("metrics: true ", "metrics: maybe ", "web.metrics", ""),
    ("  metrics: true", "  metric: true", "web.metric", "unknown option"),
])
def test_a_bad_option_is_named_with_its_line(old: str, new: str, option: str, rule: str) -> None:
    with pytest.raises(ConfigError) as e:
        _load(old, new)
    (p,) = e.value.problems
    line = 1 + TEXT[: TEXT.index(old)].count("\n")
    assert p.option == option and rule in p.rule and p.line == line, str(p)
