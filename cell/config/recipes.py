"""``recipes/*.yaml``: one waste category per file — labels, tool and its settings, bin, priority."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Mapping

from cell.config.dsl import Problem, Problems, Section, open_file

CATEGORY_TOOLS = ("gripper", "suction")


@dataclass(frozen=True)
class Recipe:
    category: str
    file: str
    labels: tuple[str, ...]
    enabled: bool
    priority: int
    bin: str
    tool: str
    force_n: float
    opening_margin: float
    close_ms: float
    target_kpa: float
    weakest_kpa: float  # the weakest vacuum that still counts as held (e.g. −60)
    strongest_kpa: float  # never pull harder than this (e.g. −80)
    suction_timeout_ms: float
    suction_dwell_ms: float
    release_ms: float
    speed_scale: float
    # plausible detected sizes (short edge, long edge) on the belt: a detection outside them is
    # not this category (two touching objects seen as one, a piece of a pile) and is not picked
    width_range_mm: tuple[float, float] = (0.0, math.inf)
    length_range_mm: tuple[float, float] = (0.0, math.inf)


def _size_range(z: Section, key: str) -> tuple[float, float]:
    lo_hi = z.getlist(key, (0.0, math.inf), of=float, length=2)
    if len(lo_hi) != 2:
        return (0.0, math.inf)
    lo, hi = float(lo_hi[0]), float(lo_hi[1])
    if not (0.0 <= lo < hi):
        z.error(key, f"must be [smallest, largest] in mm with 0 <= smallest < largest, got {[lo, hi]}")
        return (0.0, math.inf)
    return (lo, hi)


def load(path: Path, s: Section) -> Recipe:
    """One recipe file's top section."""
    g = s.getsection("gripper", required=False)
    u = s.getsection("suction", required=False)
    z = s.getsection("size", required=False)
    r = Recipe(
        category=s.getstr("category"), file=str(path),
        labels=s.getlist("labels", of=str, minlen=1),
        enabled=s.getbool("enabled", True),
        priority=s.getint("priority", 5, minval=0, maxval=100),
        bin=s.getstr("bin"),
        tool=s.getchoice("tool", CATEGORY_TOOLS),
        force_n=g.getfloat("force_n", 13.0, minval=1.0, maxval=100.0, unit="N"),
        opening_margin=g.getfloat("opening_margin", 0.08, minval=0.0, maxval=0.10),
        close_ms=g.getfloat("close_ms", 300.0, minval=0.0, maxval=5000.0, unit="ms"),
        target_kpa=u.getfloat("target_kpa", -70.0, minval=-95.0, maxval=0.0, unit="kPa"),
        weakest_kpa=u.getfloat("weakest_kpa", -60.0, minval=-95.0, maxval=0.0, unit="kPa"),
        strongest_kpa=u.getfloat("strongest_kpa", -80.0, minval=-95.0, maxval=0.0, unit="kPa"),
        suction_timeout_ms=u.getfloat("timeout_ms", 600.0, minval=10.0, maxval=10000.0, unit="ms"),
        suction_dwell_ms=u.getfloat("dwell_ms", 200.0, minval=0.0, maxval=5000.0, unit="ms"),
        release_ms=s.getfloat("release_ms", 150.0, minval=0.0, maxval=5000.0, unit="ms"),
        speed_scale=s.getfloat("speed_scale", 1.0, above=0.0, maxval=1.0),
        width_range_mm=_size_range(z, "width_mm"),
        length_range_mm=_size_range(z, "length_mm"),
    )
    if not (r.strongest_kpa <= r.target_kpa <= r.weakest_kpa):
        u.error("target_kpa", f"must lie between strongest_kpa {r.strongest_kpa:g} and weakest_kpa {r.weakest_kpa:g}")
    if len(set(r.labels)) != len(r.labels):
        s.error("labels", "lists a label twice")
    g.finish()
    u.finish()
    z.finish()
    s.finish()
    return r


def load_recipes(folder: Path, problems: Problems, bins: Collection[str] | None = None,
                 texts: Mapping[str, str] | None = None) -> tuple[Recipe, ...]:
    """Every ``*.yaml`` in ``folder`` is one recipe; cross-checked against the bin names ``bins``.

    ``texts`` (file name → text) stands in for files on disk, new or changed: an edit is
    checked together with the other recipes before anything is written.
    """
    texts = texts or {}
    on_disk = sorted(folder.glob("*.yaml")) if folder.is_dir() else []
    files = sorted({*on_disk, *(folder / name for name in texts)})
    if not files:
        problems.items.append(Problem(str(folder), 1, 1, "recipes", "no recipe files (*.yaml) found in this folder"))
        return ()
    recipes: list[Recipe] = []
    owners: dict[str, str] = {}
    categories: dict[str, str] = {}
    for path in files:
        s = open_file(path, problems, texts.get(path.name),
                      empty="write the recipe into it, or remove the file from the folder")
        if not s.valid:
            continue
        r = load(path, s)
        if bins is not None and r.bin and r.bin not in bins:
            s.error("bin", f"names bin {r.bin!r}, which cell.yaml does not define (bins: {', '.join(bins)})")
        if r.category in categories:
            s.error("category", f"category {r.category!r} is also defined in {categories[r.category]}")
        categories.setdefault(r.category, str(path))
        for label in r.labels:
            if label in owners and r.enabled:
                s.error("labels", f"label {label!r} is already claimed by {owners[label]}")
            elif r.enabled:
                owners[label] = str(path)
        recipes.append(r)
    return tuple(recipes)
