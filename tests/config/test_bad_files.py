"""An empty, binary or non-UTF-8 cell.yaml or recipe file is one named problem (file, line,
what to do) from `cell check` and from the loader, never a traceback."""
from __future__ import annotations

from pathlib import Path

import pytest

from cell.cli.main import main
from cell.config.dsl import Problems, open_file
from cell.config.loader import ConfigError, load_config


def _check(cfg: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """`cell check` on ``cfg``: refused with exit 1; its stderr."""
    assert main(["check", "--config", str(cfg)]) == 1
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    return out.err


@pytest.mark.parametrize("content, where, words", [
    (b"", ":1:1: (file):", "the file is empty"),
    (b"   \n# only a comment\n", ":1:1: (file):", "the file is empty"),
    (b"name: caf\xe9\n", ":1:10: (file):", "not UTF-8 text (byte 0xe9)"),
    (b"name: x\ntiming:\n  \xff\xfe\x00\x01\n", ":3:3: (file):", "not UTF-8 text (byte 0xff)"),
    (b"name: x\n\x00\x01\x02\n", ":2:1: (file):", "character #x0000 is not allowed"),
    (b"\xff\xfeU\x00T\x00F\x00", ":1:1: (file):", "not UTF-8 text"),  # UTF-16
], ids=["empty", "comments", "latin-1", "binary", "nul", "utf-16"])
def test_bad_cell_yaml_is_one_named_problem(cellcopy: Path, capsys: pytest.CaptureFixture[str],
                                            content: bytes, where: str, words: str) -> None:
    cfg = cellcopy / "cell.yaml"
    cfg.write_bytes(content)
    err = _check(cfg, capsys)
    assert "(1 problem)" in err and f"{cfg}{where}" in err and words in err
    assert "give the right file" in err or "fill it in" in err  # says what to do


@pytest.mark.parametrize("content, where, words", [
    (b"", ":1:1:", "the file is empty (no options at all); write the recipe into it, or remove the file"),
    (b"category: glass\xff\n", ":1:16:", "not UTF-8 text (byte 0xff)"),
    (bytes(range(256)), ":2:118:", "not UTF-8 text (byte 0x80)"),  # the first newline is byte 10
], ids=["empty", "latin-1", "binary"])
def test_bad_recipe_file_is_named_by_cell_check(cellcopy: Path, capsys: pytest.CaptureFixture[str],
                                                content: bytes, where: str, words: str) -> None:
    bad = cellcopy / "recipes" / "glass_bottle.yaml"
    bad.write_bytes(content)
    err = _check(cellcopy / "cell.yaml", capsys)
    assert f"{bad}{where} (file): {words}" in err
    assert "(1 problem)" in err  # the other recipes are fine: no cascade


def test_a_value_its_tag_cannot_hold_is_named(cellcopy: Path) -> None:
    cfg = cellcopy / "cell.yaml"
    text = cfg.read_text()
    cfg.write_text(text.replace("name: reference-cell", "name: !!int abc\nwho: !mine 3", 1))
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    rules = [(p.line, p.rule) for p in err.value.problems]
    assert (3, "'abc' is not a valid !!int; write a plain value") in rules
    assert any(line == 4 and "'!mine'" in rule for line, rule in rules)


def test_an_empty_text_still_reads_as_an_empty_file() -> None:
    problems = Problems()
    sec = open_file("inline.yaml", problems, text="")
    assert not sec.valid
    assert [str(p) for p in problems.items] == [
        "inline.yaml:1:1: (file): the file is empty (no options at all); fill it in, or give the right file"]
