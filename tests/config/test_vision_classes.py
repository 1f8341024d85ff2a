"""``vision.classes``: a user's model's class names → the recipes' labels."""
from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from cell.config.loader import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[2]
import re as _re

# cell.yaml's own (empty) table out, so that each test writes the one it checks
TEXT = _re.sub(r"  classes: \{\}[^\n]*\n", "", (ROOT / "cell.yaml").read_text(), count=1)
ANCHOR = "  restart_backoff_ms:"


def _with(option: str):
    assert ANCHOR in TEXT
    return load_config(ROOT / "cell.yaml", text=TEXT.replace(ANCHOR, option + ANCHOR, 1))


def test_default_is_an_empty_table() -> None:
    v = load_config(ROOT / "cell.yaml").vision
    assert v.classes == () and v.class_map() == {}


def test_a_table_is_read_in_order_and_pickles_for_the_worker() -> None:
    v = _with("  classes: {bottle: plastic_bottle, can: metal_can}\n").vision
    assert v.classes == (("bottle", "plastic_bottle"), ("can", "metal_can"))
    assert v.class_map() == {"bottle": "plastic_bottle", "can": "metal_can"}
    assert pickle.loads(pickle.dumps(v)) == v


def test_block_style_table() -> None:
    v = _with("  classes:\n    bottle: plastic_bottle\n    0: carton\n").vision
    assert v.class_map() == {"bottle": "plastic_bottle", "0": "carton"}


@pytest.mark.parametrize("option, rule", [
    ("  classes: [bottle]\n", "vision.classes: must be a mapping"),
    ("  classes: {bottle: 3}\n", "vision.classes.bottle: must be a text string"),
    ("  classes: {bottle: ''}\n", "vision.classes.bottle: must not be empty"),
])
def test_bad_tables_are_named(option: str, rule: str) -> None:
    with pytest.raises(ConfigError) as e:
        _with(option)
    assert rule in str(e.value)


def test_cell_check_names_a_model_class_no_recipe_takes(tmp_path: Path) -> None:
    import re
    import shutil
    import subprocess
    import sys

    model = ROOT / "tests/vision/fixtures/ultralytics/yolov8-detect.onnx"  # classes bottle, can, carton
    shutil.copytree(ROOT / "recipes", tmp_path / "recipes")
    text = re.sub(r"  detector: \w+", "  detector: onnx", TEXT, count=1)
    text = re.sub(r'  model: "?[^\n"]*"?', f"  model: {model}", text, count=1)

    def check(extra: str) -> subprocess.CompletedProcess[str]:
        (tmp_path / "cell.yaml").write_text(text.replace(ANCHOR, extra + ANCHOR, 1))
        return subprocess.run([sys.executable, "-m", "cell", "check", "--config", str(tmp_path / "cell.yaml")],
                              capture_output=True, text=True, cwd=ROOT, timeout=120)
    bad = check("")
    assert bad.returncode == 1 and "vision.classes" in bad.stderr and "'bottle'" in bad.stderr, bad.stderr
    good = check("  classes: {bottle: plastic_bottle, can: metal_can}\n")
    assert good.returncode == 0, good.stderr
