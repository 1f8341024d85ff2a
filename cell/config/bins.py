"""``bins:`` where each bin is, in the robot frame; recipes and the policy name them."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from cell.config.dsl import Mark, Section


@dataclass(frozen=True)
class Bin:
    name: str
    at: tuple[float, float, float]
    at_mark: Mark | None = field(default=None, compare=False)  # where ``at`` is written (reach checks)


def load(top: Section, z_range: tuple[float, float]) -> dict[str, Bin]:
    """``z_range`` is the robot's workspace: a bin it cannot reach is an error here."""
    out: dict[str, Bin] = {}
    for sec in top.getseq("bins"):
        name = sec.getstr("name")
        if name in out:
            sec.error("name", f"bin {name!r} is defined twice")
        out[name] = Bin(name=name, at=sec.getxyz("at"), at_mark=sec.mark("at"))
        z = out[name].at[2]
        # NaN: the point or the workspace was wrong, and that was reported already
        if all(map(math.isfinite, (z, *z_range))) and not (z_range[0] <= z <= z_range[1]):
            sec.error("at", f"bin height {z:g} mm lies outside the workspace z range "
                            f"{z_range[0]:g}..{z_range[1]:g} mm")
        sec.finish()
    return out
