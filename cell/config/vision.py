"""``vision:`` the detector, its model and what the cell does when vision is lost.

``classes`` maps a user's model's class names (its metadata's ``names`` or ``labels``) to the
labels the recipes claim, e.g. ``classes: {bottle: plastic_bottle, can: metal_can}``; a name
it does not list is used as it is (the default: an empty table).
"""
from __future__ import annotations

from dataclasses import dataclass

from cell.config.dsl import Section


@dataclass(frozen=True)
class Vision:
    detector: str  # classical | onnx
    model: str
    labels: str
    threads: int
    min_confidence: float
    on_down: str  # pause | fault
    restart_backoff_ms: float
    nice: int = 10  # the worker's nice value: the scan and the bus loops have the CPU first
    # model class name → recipe label, as pairs: immutable and picklable for the worker process
    classes: tuple[tuple[str, str], ...] = ()

    def class_map(self) -> dict[str, str]:
        """``classes`` as a dict (model class name → recipe label)."""
        return dict(self.classes)


def _classes(s: Section) -> tuple[tuple[str, str], ...]:
    c = s.getsection("classes", required=False)
    if not c.valid:  # absent (nothing mapped), or not a mapping (already reported)
        return ()
    pairs = tuple((str(k), c.getstr(k)) for k in c.keys())
    c.finish()
    return pairs


def load(top: Section) -> Vision:
    s = top.getsection("vision", required=False)
    v = Vision(detector=s.getchoice("detector", ("classical", "onnx"), "classical"),
               model=s.getstr("model", "", nonempty=False),
               labels=s.getstr("labels", "", nonempty=False),
               threads=s.getint("threads", 1, minval=1, maxval=16),
               min_confidence=s.getfloat("min_confidence", 0.5, minval=0.0, maxval=1.0),
               on_down=s.getchoice("on_down", ("pause", "fault"), "pause"),
               restart_backoff_ms=s.getfloat("restart_backoff_ms", 500.0, minval=10.0, maxval=60000.0, unit="ms"),
               nice=s.getint("nice", 10, minval=0, maxval=19),
               classes=_classes(s))
    if v.detector == "onnx" and not v.model:
        s.error("model", "an ONNX model file is required when detector is onnx")
    s.finish()
    return v
