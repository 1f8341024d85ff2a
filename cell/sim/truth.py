"""The truth log: what really happened to every object, for benchmarks that trust nobody.

Records are plain dicts (JSON-lines friendly), in time order:

* ``spawn``   – an object entered the belt (id, label, size, mass, material, pose);
* ``attempt`` – one grasp attempt with its true errors (along / across the closing axis or the
  cup's offset in the object, yaw, depth, force, vacuum) and result;
* ``picked``, ``fell_on_belt`` – intermediate events;
* ``fate``    – final: ``binned`` (with bin index), ``missed`` (left the belt end), ``dropped``
  (floor), ``broken``.

:func:`summary` turns a log into success, recovery and purity by category.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Iterable


@dataclass
class Truth:
    records: list[dict[str, Any]] = field(default_factory=list)
    sink: IO[str] | None = None  # optional JSON-lines stream, written as records arrive

    def _add(self, rec: dict[str, Any]) -> None:
        self.records.append(rec)
        if self.sink is not None:
            self.sink.write(json.dumps(rec, sort_keys=True) + "\n")

    def spawn(self, obj: Any, t_ns: int, travel: float) -> None:
        self._add({"t_ns": t_ns, "kind": "spawn", "oid": obj.oid, "label": obj.label,
                   "distractor": obj.distractor, "shape": obj.shape,
                   "length_mm": round(obj.length, 3), "width_mm": round(obj.width, 3),
                   "height_mm": round(obj.height, 3), "mass_g": round(obj.mass_kg * 1000, 2),
                   "porous": obj.porous, "flat": obj.flat, "fragile": obj.fragile,
                   "x_mm": round(obj.bx + travel, 3), "y_mm": round(obj.y, 3),
                   "yaw_deg": round(obj.yaw, 3), "base_z_mm": round(obj.base_z, 3)})

    def attempt(self, att: Any, **extra: Any) -> None:
        rec = {"kind": "attempt", **extra}
        for k, v in asdict(att).items():
            rec[k] = (None if isinstance(v, float) and math.isnan(v) else
                      round(v, 4) if isinstance(v, float) else v)
        rec["t_ns"] = att.t_contact_ns or att.t_start_ns
        self._add(rec)

    def event(self, t_ns: int, kind: str, oid: int, **extra: Any) -> None:
        self._add({"t_ns": t_ns, "kind": kind, "oid": oid, **extra})

    def fate(self, obj: Any, t_ns: int, fate: str, **extra: Any) -> None:
        self._add({"t_ns": t_ns, "kind": "fate", "oid": obj.oid, "label": obj.label,
                   "distractor": obj.distractor, "fate": fate, **extra})

    def write(self, path: Path | str) -> None:
        with open(path, "w", encoding="utf-8") as f:
            for rec in self.records:
                f.write(json.dumps(rec, sort_keys=True) + "\n")


def read(path: Path | str) -> list[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def binned_by_robot(records: Iterable[dict[str, Any]], bin_for_label: dict[str, int],
                    robots: int) -> list[tuple[int, int]]:
    """For each robot of a line (index 0 = the first): (objects it binned, of them in their own bin)."""
    records = list(records)
    labels = {r["oid"]: r["label"] for r in records if r["kind"] == "spawn"}
    out = [[0, 0] for _ in range(robots)]
    for r in records:
        if r["kind"] == "fate" and r["fate"] == "binned" and 0 <= r.get("robot", 0) < robots:
            cell = out[r.get("robot", 0)]
            cell[0] += 1
            cell[1] += bin_for_label.get(labels.get(r["oid"], "")) == r.get("bin")
    return [(a, b) for a, b in out]


def summary(records: Iterable[dict[str, Any]], bin_for_label: dict[str, int] | None = None,
            include_open: bool = False) -> dict[str, Any]:
    """Success, recovery and purity from a truth log.

    * success of a label = objects binned (into *their* bin when ``bin_for_label`` is given)
      / objects of that label with a final fate (plus, with ``include_open``, those still on the
      belt) — the paper's ω_i = ΣG_i / ΣN_i with N counted by the truth, not the detector;
    * recovery = objects binned after at least one failed attempt / objects with a failed attempt;
    * purity of a bin = share of its content that belongs there (by ``bin_for_label``, else the
      bin's most common label); distractors in a bin count against it.
    """
    labels: dict[int, str] = {}
    distr: set[int] = set()
    fates: dict[int, dict[str, Any]] = {}
    failed: set[int] = set()
    attempts: dict[int, int] = {}
    pick_err: list[float] = []
    for r in records:
        k = r["kind"]
        if k == "spawn":
            labels[r["oid"]] = r["label"]
            if r.get("distractor"):
                distr.add(r["oid"])
        elif k == "attempt":
            attempts[r["oid"]] = attempts.get(r["oid"], 0) + 1
            if r["result"] != "held":
                failed.add(r["oid"])
            if r["tool"] == "gripper" and r.get("err_along_mm") is not None and r.get("err_across_mm") is not None:
                pick_err.append(math.hypot(r["err_along_mm"], r["err_across_mm"]))
        elif k == "fate":
            fates[r["oid"]] = r
    by: dict[str, dict[str, int]] = {}
    bins: dict[int, dict[str, int]] = {}
    for oid, label in labels.items():
        if oid in distr:
            continue
        f = fates.get(oid)
        if f is None and not include_open:
            continue
        d = by.setdefault(label, {"total": 0, "success": 0, "binned_wrong": 0, "missed": 0,
                                  "dropped": 0, "broken": 0, "attempted": 0})
        d["total"] += 1
        d["attempted"] += oid in attempts
        if f is None:
            continue
        if f["fate"] == "binned":
            right = bin_for_label is None or bin_for_label.get(label) == f.get("bin")
            d["success" if right else "binned_wrong"] += 1
        elif f["fate"] in d:
            d[f["fate"]] += 1
    for oid, f in fates.items():
        if f["fate"] == "binned":
            name = "distractor" if oid in distr else labels.get(oid, f["label"])
            b = bins.setdefault(f["bin"], {})
            b[name] = b.get(name, 0) + 1
    purity = {}
    for b, content in sorted(bins.items()):
        n = sum(content.values())
        if bin_for_label is not None:
            good = sum(v for lab, v in content.items() if bin_for_label.get(lab) == b)
        else:
            good = max((v for lab, v in content.items() if lab != "distractor"), default=0)
        purity[b] = {"items": n, "purity": good / n if n else math.nan, "content": content}
    rec_base = [o for o in failed if o not in distr and o in fates]
    recovered = [o for o in rec_base if fates[o]["fate"] == "binned"]
    total = sum(d["total"] for d in by.values())
    succ = sum(d["success"] for d in by.values())
    for d in by.values():
        d["rate"] = d["success"] / d["total"] if d["total"] else math.nan
    return {
        "objects": total, "success": succ, "success_rate": succ / total if total else math.nan,
        "by_label": dict(sorted(by.items())),
        "recovery": {"failed_first": len(rec_base), "recovered": len(recovered),
                     "rate": len(recovered) / len(rec_base) if rec_base else math.nan},
        "purity": purity,
        "attempts": sum(attempts.values()),
        "gripper_err_mm_mean": sum(pick_err) / len(pick_err) if pick_err else math.nan,
    }
