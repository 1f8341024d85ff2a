from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def cellcopy(tmp_path: Path) -> Path:
    """The shipped cell.yaml and recipes in tmp_path, for tests that break them."""
    shutil.copy(ROOT / "cell.yaml", tmp_path / "cell.yaml")
    shutil.copytree(ROOT / "recipes", tmp_path / "recipes")
    return tmp_path
