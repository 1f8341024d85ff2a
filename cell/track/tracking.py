"""One object the scan holds for everything in this package: belt, targets and pick policy.

    trk = Tracking(frame, params, recipes, in_workspace=ws)   # once, when calibration/recipes load
    trk.step(now_ns, inp.encoder, inp.detections)      # every scan, first thing
    plan = trk.policy.choose(now_ns, inp.robot, trk.table, trk.belt)   # when the robot is free
    trk.table.assign(plan.target_id) ... trk.table.mark_picked(id, now_ns) / mark_missed / release
    events = trk.gone_events()                          # target.gone → statistics writer
"""
from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping

from cell.core.image import Detection, Event, Health
from cell.track.belt import BeltTracker
from cell.track.frame import BeltMap
from cell.track.movetime import MoveTimeModel
from cell.track.params import BeltFrame, RecipeView, ToolGeometry, TrackParams, recipe_book
from cell.track.schedule import BaselinePolicy, InterceptPolicy, make_policy
from cell.track.targets import TargetTable


class Tracking:
    __slots__ = ("frame", "params", "map", "belt", "table", "policy", "book")

    def __init__(
        self,
        frame: BeltFrame,
        params: TrackParams,
        recipes: Iterable[RecipeView] | Mapping[str, RecipeView],
        policy: str = "intercept",
        tools: ToolGeometry = ToolGeometry(),
        move_time: MoveTimeModel | None = None,
        *,
        in_workspace: Callable[..., bool],
        policy_params: TrackParams | None = None,
    ) -> None:
        """``params`` are the line's (the table keeps targets to its downstream end);
        ``policy_params`` the first robot's own window, when the line has more robots."""
        self.frame = frame
        self.params = params
        self.book = dict(recipes) if isinstance(recipes, Mapping) else recipe_book(recipes)
        self.map = BeltMap(frame)
        self.belt = BeltTracker(frame.Ke, params.belt_history, params.velocity_window_ns,
                                params.stale_ns)
        self.table = TargetTable(params, self.map)
        self.policy: InterceptPolicy | BaselinePolicy = make_policy(
            policy, policy_params or params, self.book, self.map, tools=tools, move_time=move_time,
            in_workspace=in_workspace)

    def step(self, now_ns: int, encoder: Any, detections: Iterable[Detection] = ()) -> None:
        """Feed the encoder sample and new detections; expire targets past the window."""
        if encoder is not None and getattr(encoder, "health", Health.OK) in (Health.OK,
                                                                             Health.STALE):
            if encoder.t_ns:
                self.belt.update(encoder.t_ns, encoder.count)
        if detections:
            self.table.add_detections(detections, self.belt, now_ns)
        self.table.update(now_ns, self.belt)

    def gone_events(self) -> list[Event]:
        return [g.event() for g in self.table.drain_gone()]

    def set_recipes(self, recipes: Iterable[RecipeView]) -> None:
        """A validated reload: new recipes for the next choice (targets stay)."""
        self.book = recipe_book(recipes)
        self.policy.book = self.book
